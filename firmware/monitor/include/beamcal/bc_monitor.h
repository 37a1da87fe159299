/* Calibration health monitor (firmware/monitor, C++17 + Eigen behind a C API): compares each
 * laser's points with local surfaces of its neighbouring lasers in the same and nearby firing
 * columns, estimates per-laser biases of delta, beta, D, s and a common-mode delta from the ground,
 * and turns them into ok / suspect / stale with two-sided CUSUMs of each parameter's bound (the
 * estimate times N~_pp / max_q |N~_pq|: no single-parameter change reads larger than its office
 * size) (design: docs/design.md, "Calibration health monitor"). BEAMCAL_MONITOR_TRACE=FILE: every
 * window's time, laser, parameter, bound, its sigma, the factor, comparisons, estimate and sigma in
 * office units, windows in the block and whether it entered the CUSUM (1/0) (for beta these are the
 * block's values; diagnostics). BEAMCAL_MONITOR_TRACE_N=FILE: every window's time, laser, bursts,
 * comparisons, the four right-hand sides, the 4 x 4 normal matrix (row-major; internal units 0.001
 * deg, 0.001 deg, 1 mm, 1e-5) and the four variance ratios.
 *
 * Threading: one producer (the point path) calls bc_monitor_push; it copies one corrected packet
 * into a bounded lock-free single-producer single-consumer queue and never blocks (a full queue
 * drops the packet and counts it). One consumer drains the queue: bc_monitor_process (offline, or
 * a thread of the caller's) or the monitor's own thread (bc_monitor_start). The getters may be
 * called from any thread; they take a short lock on the published results, never the queue. */
#ifndef BC_MONITOR_H
#define BC_MONITOR_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_can.h"
#include "beamcal/bc_correct.h"
#include "beamcal/bc_error.h"
#include "beamcal/bc_table.h"

#ifdef __cplusplus
extern "C" {
#endif

#define BC_MONITOR_PARAMETERS 4   /* delta [rad], beta [rad], D [m], s [1] (s: relative) */
#define BC_MONITOR_NO_LASER 127

typedef enum bc_monitor_state {
    BC_MONITOR_OK = 0,
    BC_MONITOR_SUSPECT = 1,
    BC_MONITOR_STALE = 2,
    BC_MONITOR_NO_DATA = 3        /* nothing judged yet */
} bc_monitor_state;

typedef struct bc_monitor_config {
    double window_s;              /* one estimate and one CUSUM step per window of data time (1 s) */
    double h_suspect, h_stale;    /* CUSUM thresholds, log likelihood ratio (12, 18) */
    double m0_sigma, m1_sigma;    /* tolerated / detected drift of a channel's bound, in office
                                     sigmas (1, 2.2; docs/design.md: the bound) */
    double max_step;              /* largest CUSUM step of one window (3: stale takes >= 6) */
    double sigma_inflation;       /* starting window sigma x this (2: the comparisons share
                                     returns); then the measured between-burst variance ratio */
    double vif_windows;           /* windows the variance ratio is pooled over (EWMA, 30) */
    double max_window_sigma;      /* a parameter is tested in windows (beta: blocks of windows,
                                     block_windows) whose sigma is at most this x its office
                                     sigma (1) */
    /* office calibration sigma per parameter when the table carries none (documented default):
     * delta 0.0075 deg, beta 0.0125 deg, D 5 mm, s 0.05 %; common delta 0.025 deg */
    double office_sigma[BC_MONITOR_PARAMETERS];
    double office_sigma_common_delta_rad;
    double range_sigma_m;         /* range noise of one return (0.015 m) */
    double ewma_tau_s;            /* time constant of the reported estimates (20 s) */
    double azimuth_sigma_rad;     /* firing-angle noise of one return (0.01 deg) */
    uint32_t queue_capacity;      /* packets (128) */
    int neighbour_ranks;          /* lasers above and below in elevation order searched (6) */
    int neighbour_columns;        /* firing columns either side of the aligned one (2) */
    int align_azimuth;            /* unused (neighbours are always aligned in azimuth) */
    double neighbour_beta_rad;    /* only lasers whose beta is within this of p's (4 deg: their
                                     aligned firing is <= 1.1 ms away; 0: any); where a side in
                                     elevation has fewer than two such, the next nearest in beta
                                     on that side among the ranks searched, three in all at least:
                                     a patch needs the returns of three lasers (two strips always
                                     lie on one plane) */
    /* Bursts: the comparisons need consecutive packets (a neighbour's beam points the same way
     * up to ~100 firing columns, 17 packets, later). burst_packets: the longest burst (32);
     * bc_monitor_offer pushes burst_packets consecutive packets of every
     * burst_packets x decimation (16: 1/16 of the packets, a burst every 0.15 s) */
    int burst_packets;
    int decimation;
    int centre_stride;            /* comparison centres on every k-th firing column of a burst (3) */
    double patch_outlier_sigma;   /* a patch is one surface if every neighbour lies within this many
                                     of its own noise sigmas of the plane (4) */
    int block_windows;            /* beta, where its window sigma exceeds max_window_sigma, sums
                                     the normal equations of up to this many consecutive windows
                                     into one CUSUM step (8; 1: every window alone; delta, D, s
                                     are tested per window; docs/design.md: blocks) */
    int steep_centres;            /* 1: next to a centre whose patch is steep (a wall, a pole, a
                                     car's side) every column is a centre, for beta only (1) */
} bc_monitor_config;

typedef struct bc_monitor_laser {
    int laser;
    bc_monitor_state state;
    double estimate[BC_MONITOR_PARAMETERS];   /* true - office, recent windows (EWMA) */
    double sigma[BC_MONITOR_PARAMETERS];      /* its 1-sigma */
    double window_estimate[BC_MONITOR_PARAMETERS]; /* the last window's */
    double window_sigma[BC_MONITOR_PARAMETERS];
    double statistic;             /* largest CUSUM of the laser (log likelihood ratio) */
    int worst_parameter;          /* 0 delta, 1 beta, 2 D, 3 s */
    int worst_sign;               /* +1 / -1: the side of that CUSUM */
    uint64_t observations;        /* point-against-surface comparisons used */
} bc_monitor_laser;

typedef struct bc_monitor_summary {
    bc_monitor_state state;       /* worst of the lasers and the common mode */
    int worst_laser;              /* BC_MONITOR_NO_LASER if none judged */
    int worst_parameter;
    double worst_statistic;
    int suspect_lasers, stale_lasers;
    bc_monitor_state common_state;
    double common_delta_rad, common_delta_sigma_rad;      /* EWMA estimate, true - office */
    double common_window_delta_rad, common_window_sigma_rad;
    double common_statistic;
    double tilt_roll_rad, tilt_pitch_rad;   /* ground slope along sensor x and y (atan of the fit) */
    double time_s;                /* data time of the last window end */
    uint64_t windows;
    uint64_t packets_pushed, packets_dropped, packets_processed;
    uint64_t observations, ground_points;
} bc_monitor_summary;

typedef struct bc_monitor bc_monitor;

void bc_monitor_default_config(bc_monitor_config *config);
/* Copies what it needs of the table. office_sigma: NULL (config defaults) or
 * laser_count x BC_MONITOR_PARAMETERS values (SI units) from the office covariance. */
BC_MUST_USE bc_status bc_monitor_create(const bc_table *table, const bc_monitor_config *config,
                                        const double *office_sigma, bc_monitor **monitor);
void bc_monitor_destroy(bc_monitor *monitor);

/* Producer: one corrected packet (laser_id, block, azimuth_cdeg, range_raw must be non-NULL);
 * time_s: its data time. Returns 1 if queued, 0 if dropped (queue full or no arrays).
 * Wait-free, no allocation, no system call. */
int bc_monitor_push(bc_monitor *monitor, const bc_points *points, double time_s);
/* Producer with the decimation: every packet of the point path is offered; the first
 * burst_packets of every burst_packets x decimation are pushed (bc_monitor_push), the others
 * skipped. Returns 1 if queued, 0 if skipped or dropped (full queue: counted). Same guarantees. */
int bc_monitor_offer(bc_monitor *monitor, const bc_points *points, double time_s);

/* Consumer: process up to max_items queued packets (0: all); returns how many. */
size_t bc_monitor_process(bc_monitor *monitor, size_t max_items);
/* Close the current window now (end of a capture). */
void bc_monitor_flush(bc_monitor *monitor);
/* The monitor's own consumer thread (polls the queue, sleeping 1 ms when empty). */
BC_MUST_USE bc_status bc_monitor_start(bc_monitor *monitor);
void bc_monitor_stop(bc_monitor *monitor);   /* joins; the queue is drained first */

BC_MUST_USE bc_status bc_monitor_get_summary(bc_monitor *monitor, bc_monitor_summary *summary);
BC_MUST_USE bc_status bc_monitor_get_laser(bc_monitor *monitor, int laser, bc_monitor_laser *out);
int bc_monitor_laser_count(const bc_monitor *monitor);

const char *bc_monitor_state_name(bc_monitor_state state);   /* "ok" "suspect" "stale" "no_data" */
const char *bc_monitor_parameter_name(int parameter);        /* "delta" "beta" "D" "s" */

/* The BEAMCAL_MONITOR frame of protocol/beamcal.dbc (generated constants in bc_can_ids.h). */
BC_MUST_USE bc_status bc_monitor_encode_can(const bc_monitor_summary *summary, uint8_t counter,
                                            bc_can_frame *frame);

/* Test hooks (tests/c/test_monitor*.c, tests/python/test_monitor*.py). Plane fit of points
 * (n x 3, row-major) as the monitor does it: normal[3], centroid[3], eigenvalues[3] ascending. */
BC_MUST_USE bc_status bc_monitor_fit_plane(const double *xyz, size_t n, double normal[3],
                                           double centroid[3], double eigenvalues[3]);
/* Weighted least squares x = (A^T W A)^-1 A^T W y with covariance, A n x k (row-major),
 * k <= 8, as the ground fit does it. */
BC_MUST_USE bc_status bc_monitor_solve_wls(const double *a, const double *y, const double *w,
                                           size_t n, size_t k, double *x, double *covariance);

#ifdef __cplusplus
}
#endif

#endif
