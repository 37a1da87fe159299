/* beamcald event log lines (stderr, i.e. the journal under systemd): one line when a loss burst
 * begins and one when it ends (a clean second), one when the CAN status channel goes down and one
 * when it is up again, one per second with sensor time jumps. Checked once per second from
 * housekeeping. */
#ifndef BCD_EVENTS_H
#define BCD_EVENTS_H

#include <stdint.h>

#include "stats.h"

typedef struct bcd_loss {
    uint64_t kernel_drops, malformed, rotation_gaps, forward_dropped, source_mismatch, time_jumps;
} bcd_loss;

typedef struct bcd_events {
    int started;
    uint64_t last_check_ns;
    bcd_loss last;               /* totals at the last check */
    int in_burst;
    uint64_t burst_start_ns;
    bcd_loss burst_start;        /* totals when the burst began */
    uint64_t bursts;
    uint64_t can_errors_last;
    int can_down;
    uint64_t can_down_since_ns;
    uint64_t can_sent_at_error;  /* can_frames_sent at the last failed frame */
} bcd_events;

void bcd_events_tick(bcd_events *e, const bcd_counters *c, uint64_t now_mono_ns, const char *can_iface);

#endif
