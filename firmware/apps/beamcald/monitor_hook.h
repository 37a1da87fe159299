/* beamcald's calibration health monitor (firmware/monitor, issue 12): the point path offers every
 * corrected packet (bc_monitor_offer: bursts of 32 consecutive packets of every 512 enter a
 * bounded queue; a full queue drops and counts, never waits), the monitor's own thread does the
 * work; housekeeping publishes: per-laser health in the stats JSON, the BEAMCAL_MONITOR CAN frame,
 * a journal line per state change, an evidence snapshot (the last revolutions as a pcap and the
 * estimates as JSON) when a laser or the common mode turns stale.
 *
 * Switched on by beamcald's options (or the same keys in its --config file): --monitor on|sync|off
 * (sync: the monitor's work done in the point path, for reproducible replays),
 * --monitor-decimation N (1 for a capture already decimated, as the drive simulator's) and
 * --evidence-dir DIR for the snapshots (none without it). Where an option is not given, the
 * environment variables of the first version still apply as aliases: BEAMCALD_MONITOR=1|sync|0,
 * BEAMCALD_MONITOR_DECIMATION=N, BEAMCALD_EVIDENCE_DIR=DIR. Without the C++ monitor
 * (BEAMCAL_MONITOR off at build time) every call is a no-op. */
#ifndef BCD_MONITOR_HOOK_H
#define BCD_MONITOR_HOOK_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "beamcal/bc_can.h"
#include "beamcal/bc_correct.h"

#define BCD_MONITOR_EVIDENCE_PACKETS 1160u   /* two revolutions at 600 rpm */

typedef struct bcd_monitor {
    void *mon;                  /* bc_monitor *, NULL: off */
    int enabled;
    int decimation;             /* --monitor-decimation (0: the monitor's 16) */
    int sync;                   /* BEAMCALD_MONITOR=sync: processed in the point path, no thread
                                   (reproducible replays and tests; a full queue cannot happen) */
    char evidence_dir[1024];
    uint32_t table_id;
    uint8_t laser_state[64];    /* last published state of each laser (bc_monitor_state) */
    uint8_t common_state, state;
    uint64_t windows_seen;
    uint64_t last_can_ns;
    uint8_t can_counter;
    uint64_t state_changes, evidence_written, evidence_failed, can_frames_sent, can_send_errors;
    /* the evidence ring: raw sensor packets with their receive times */
    uint8_t *ring;
    uint64_t *ring_ns;
    uint16_t *ring_len;
    size_t ring_head, ring_count;
} bcd_monitor;

/* Starts the monitor on the table file (the one just loaded, id table_id). mode: -1 unset
 * (BEAMCALD_MONITOR decides), 0 off, 1 own thread, 2 sync; decimation 0: BEAMCALD_MONITOR_DECIMATION
 * or the monitor's 16; evidence_dir NULL: BEAMCALD_EVIDENCE_DIR or none. 0 also when off; -1 on
 * failure (logged). */
int bcd_monitor_open(bcd_monitor *m, const char *table_path, uint32_t table_id, int mode, unsigned decimation,
                     const char *evidence_dir);
/* After a reload that succeeded: a new monitor on the new table (the old one is joined). */
void bcd_monitor_reload(bcd_monitor *m, const char *table_path, uint32_t table_id);
/* Point path, after a successful bc_correct_packet (pts with block, azimuth_cdeg, range_raw). */
void bcd_monitor_packet(bcd_monitor *m, const uint8_t *raw, size_t length, const bc_points *pts, uint64_t rx_ns);
/* Housekeeping: journal lines, evidence, and (can != NULL) one BEAMCAL_MONITOR frame per interval. */
void bcd_monitor_tick(bcd_monitor *m, uint64_t now_ns, const bc_can_transport *can, uint64_t can_interval_ns);
/* Appends ,"monitor":{...} to a stats line being written (nothing when off). */
void bcd_monitor_stats_json(bcd_monitor *m, FILE *out);
/* At exit: stop the thread, process what is queued, close the last window, publish. */
void bcd_monitor_finish(bcd_monitor *m);
void bcd_monitor_close(bcd_monitor *m);

#endif
