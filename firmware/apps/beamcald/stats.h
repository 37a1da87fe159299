/* beamcald accounting: counters, rotation-gap tracker, latency histogram, JSON lines. */
#ifndef BCD_STATS_H
#define BCD_STATS_H

#include <stdint.h>
#include <stdio.h>

#include "beamcal/bc_correct.h"
#include "gps_time.h"

#define BCD_LAT_BUCKETS 10000u  /* 1 us buckets up to 10 ms, then one overflow bucket */

typedef struct bcd_latency {
    uint64_t bucket[BCD_LAT_BUCKETS + 1];
    uint64_t count;
    uint64_t max_ns;
} bcd_latency;

typedef struct bcd_counters {
    uint64_t datagrams_in;          /* every datagram received on the data port (from --source) */
    uint64_t source_mismatch;       /* datagrams from another sender than --source: not corrected */
    uint64_t time_jumps;            /* sensor time steps that disagree with the packet spacing */
    uint64_t bytes_in;
    bc_correct_counters correct;    /* packets (valid), points, no_return, malformed by reason */
    uint64_t kernel_drops;          /* SO_RXQ_OVFL */
    uint64_t dropped_at_exit;       /* still queued at exit after the drain: read, not corrected */
    uint64_t rotation_gaps;         /* gap events */
    uint64_t missing_packets;       /* estimated packets missing in those gaps */
    uint64_t datagrams_out;         /* stream datagrams produced */
    uint64_t points_out;            /* points in them */
    uint64_t datagrams_sent;        /* summed over destinations */
    uint64_t points_sent;
    uint64_t forward_send_errors;   /* failed send calls/datagrams, summed over destinations */
    uint64_t forward_datagrams_dropped;
    uint64_t forward_points_dropped;
    uint64_t position_in, position_forwarded, position_dropped;
    uint64_t pcap_written, pcap_write_errors;  /* --out-pcap datagrams written / lost to write errors */
    uint64_t pcap_in_frames, pcap_in_skipped, pcap_in_malformed;  /* --pcap reader */
    uint64_t table_reloads, table_reload_failures;
    uint64_t can_frames_sent, can_send_errors;  /* CAN status frames (--can) sent / not sent */
    uint64_t rotation_cdeg;         /* rotation progress, for rpm */
    uint64_t sensor_time_us;        /* GPS time progress over the same packets, for rpm */
    uint64_t last_errno;
    uint64_t receive_wakeups;       /* data-port receive calls that returned datagrams */
    uint64_t receive_gro;           /* 1: UDP_GRO on the data socket; 0: off or refused (logged) */
} bcd_counters;

typedef struct bcd_rotation {
    int have_prev;
    uint16_t prev;
    uint32_t prev_gps_us;
    double step_avg;                /* smoothed per-packet rotation step [0.01 deg] */
    uint32_t samples;
} bcd_rotation;

/* Feed block 0 rotation and the GPS timestamp of each valid packet. */
void bcd_rotation_update(bcd_rotation *r, uint16_t rotation, uint32_t gps_us, bcd_counters *c);

/* Head speed between two counter snapshots, in sensor time (GPS timestamps), so that a replay
 * faster than real time still reports the recorded rpm; 0 if no sensor time elapsed. */
double bcd_rpm(const bcd_counters *now, const bcd_counters *before);

void bcd_latency_add(bcd_latency *l, uint64_t ns);
/* percentile p in [0, 1], microseconds (bucket upper edge); 0 if empty */
double bcd_latency_percentile(const bcd_latency *l, double p);
void bcd_latency_merge(bcd_latency *into, const bcd_latency *from);
void bcd_latency_clear(bcd_latency *l);

/* One JSON line. prev: counters at the start of the interval (for rates). */
void bcd_stats_print(FILE *out, const char *kind, double uptime_s, double interval_s,
                     const bcd_counters *now, const bcd_counters *prev, const bcd_latency *interval_lat,
                     const bcd_latency *total_lat, uint32_t table_id, const char *table_path,
                     const char *kernel_path, const bcd_gps_time *gps,
                     void (*extra)(void *context, FILE *out), void *extra_context);
/* extra (may be NULL): appends its own ,"key":value members before the line closes (the monitor) */

#endif
