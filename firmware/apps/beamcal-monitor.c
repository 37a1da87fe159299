/* beamcal-monitor DRIVE.pcap --table T.bcal [--json OUT.json] [--history OUT.csv]
 * Runs the calibration health monitor (firmware/monitor) over a capture, the same library and
 * queue as on the vehicle (every packet is queued and drained at once, so none is dropped), and
 * prints the per-laser table. Works on drives and static captures alike. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_monitor.h"
#include "beamcal/bc_pcap_reader.h"

#define BC_MAX_TABLE_BYTES (1u << 24)
#define RAD2DEG (180.0 / 3.14159265358979323846)

static void usage(FILE *f)
{
    fprintf(f,
            "usage: beamcal-monitor DRIVE.pcap --table T.bcal [--json OUT.json] [--history OUT.csv]\n"
            "  --table T.bcal      the office calibration (its covariance: --office-sigma)\n"
            "  --json OUT.json     {\"lasers\": [{laser, state, estimates ...}], \"common\": {...}, ...}\n"
            "  --history OUT.csv   one row per window and laser (laser -1: common mode):\n"
            "                      time_s,laser,state,statistic,delta_deg,beta_deg,D_m,s,\n"
            "                      window_delta_deg,window_beta_deg,window_D_m,window_s,\n"
            "                      window_delta_sigma_deg,window_beta_sigma_deg,window_D_sigma_m,window_s_sigma\n"
            "                      (tools/plot_monitor.py; window values nan where not measured)\n"
            "  --window S          window of one estimate and CUSUM step (default 1 s)\n"
            "  --office-sigma d,b,D,s   office sigma of delta [deg], beta [deg], D [m], s [1]\n"
            "                      (default 0.0075,0.0125,0.005,0.0005: the table carries none)\n"
            "  --h-stale H, --h-suspect H   CUSUM thresholds (default 18, 12)\n"
            "  --neighbour-ranks N, --neighbour-columns N   the local surface's lasers either side in\n"
            "                      elevation order (6) and columns either side of the aligned one (2)\n"
            "  --neighbour-beta DEG  only neighbours whose beta is within DEG of the laser's (4; 0: any)\n"
            "  --centre-stride K   comparison centres on every K-th firing column of a burst (3)\n"
            "  --block-windows K   beta, where one window does not resolve it, sums up to K windows (8)\n"
            "  --steep-centres 0|1 next to a steep patch every column is a centre, for beta (1)\n"
            "  --patch-outlier-sigma K  a local surface only if every neighbour is within K of\n"
            "                      its noise sigmas of the plane (4; 1e9: off)\n"
            "  --port N            sensor data port (default %u)\n"
            "  --quiet             no table on stdout\n"
            "  --bench N           the monitor's cost: the capture corrected into memory first, then N\n"
            "                      fresh monitors over it, each timed in thread CPU time (push and\n"
            "                      process, not the reading and correction); prints the median, min\n"
            "                      and max as %% of one core over the capture's data time (a capture\n"
            "                      of the monitor's decimated bursts, as the simulator writes: the\n"
            "                      cost at 1x sensor rate). Exit 0.\n"
            "Exit 0 (whatever the health), 1 bad input, 2 usage.\n", BC_PKT_DATA_PORT);
}

/* The option's value as a finite number in [lo, hi] (the whole text), else 0 with the option,
 * the value and the range named on stderr (the caller exits 2). */
static int number_arg(const char *option, const char *text, double lo, double hi, double *out)
{
    char *end = NULL;
    errno = 0;
    const double v = strtod(text, &end);
    if (end == text || *end != '\0' || errno == ERANGE || !isfinite(v) || v < lo || v > hi) {
        fprintf(stderr, "beamcal-monitor: %s '%s': expected a number in [%g, %g]\n", option, text, lo, hi);
        return 0;
    }
    *out = v;
    return 1;
}

static int int_arg(const char *option, const char *text, long lo, long hi, int *out)
{
    char *end = NULL;
    errno = 0;
    const long v = strtol(text, &end, 10);
    if (end == text || *end != '\0' || errno == ERANGE || v < lo || v > hi) {
        fprintf(stderr, "beamcal-monitor: %s '%s': expected an integer in [%ld, %ld]\n", option, text, lo, hi);
        return 0;
    }
    *out = (int)v;
    return 1;
}

static uint8_t *read_file(const char *path, size_t *size)
{
    FILE *f = fopen(path, "rb");
    if (f == NULL) {
        return NULL;
    }
    uint8_t *buf = malloc(BC_MAX_TABLE_BYTES + 1u);
    size_t n = buf ? fread(buf, 1, BC_MAX_TABLE_BYTES + 1u, f) : 0;
    const int bad = ferror(f) || n > BC_MAX_TABLE_BYTES;
    fclose(f);
    if (buf == NULL || bad) {
        free(buf);
        return NULL;
    }
    *size = n;
    return buf;
}

static void json_number(FILE *f, double v)
{
    if (isfinite(v)) {
        fprintf(f, "%.9g", v);
    } else {
        fputs("null", f);
    }
}

static void write_laser_json(FILE *f, const bc_monitor_laser *l)
{
    static const char *keys[4] = {"delta", "beta", "D", "s"};
    static const double scale[4] = {RAD2DEG, RAD2DEG, 1.0, 1.0};
    static const char *units[4] = {"_deg", "_deg", "_m", ""};
    fprintf(f, "{\"laser\": %d, \"state\": \"%s\", \"statistic\": ", l->laser,
            bc_monitor_state_name(l->state));
    json_number(f, l->statistic);
    fprintf(f, ", \"worst_parameter\": \"%s\", \"worst_sign\": %d, \"observations\": %llu",
            bc_monitor_parameter_name(l->worst_parameter), l->worst_sign,
            (unsigned long long)l->observations);
    for (int p = 0; p < 4; ++p) {
        fprintf(f, ", \"%s%s\": ", keys[p], units[p]);
        json_number(f, l->estimate[p] * scale[p]);
        fprintf(f, ", \"%s_sigma%s\": ", keys[p], units[p]);
        json_number(f, l->sigma[p] * scale[p]);
        fprintf(f, ", \"window_%s_sigma%s\": ", keys[p], units[p]);
        json_number(f, l->window_sigma[p] * scale[p]);
    }
    fputs("}", f);
}

static void history_rows(FILE *h, bc_monitor *m)
{
    bc_monitor_summary s;
    if (bc_monitor_get_summary(m, &s) != BC_OK) {
        return;
    }
    for (int laser = 0; laser < bc_monitor_laser_count(m); ++laser) {
        bc_monitor_laser l;
        if (bc_monitor_get_laser(m, laser, &l) != BC_OK) {
            continue;
        }
        fprintf(h, "%.3f,%d,%s,%.4g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g\n", s.time_s,
                laser, bc_monitor_state_name(l.state), l.statistic, l.estimate[0] * RAD2DEG,
                l.estimate[1] * RAD2DEG, l.estimate[2], l.estimate[3], l.window_estimate[0] * RAD2DEG,
                l.window_estimate[1] * RAD2DEG, l.window_estimate[2], l.window_estimate[3],
                l.window_sigma[0] * RAD2DEG, l.window_sigma[1] * RAD2DEG, l.window_sigma[2], l.window_sigma[3]);
    }
    fprintf(h, "%.3f,-1,%s,%.4g,%.6g,nan,nan,nan,%.6g,nan,nan,nan,%.6g,nan,nan,nan\n", s.time_s,
            bc_monitor_state_name(s.common_state), s.common_statistic, s.common_delta_rad * RAD2DEG,
            s.common_window_delta_rad * RAD2DEG, s.common_window_sigma_rad * RAD2DEG);
}

/* One packet's corrected points, every column (caller-owned, reused for each packet). */
typedef struct {
    float x[BC_PKT_POINTS_PER_PACKET], y[BC_PKT_POINTS_PER_PACKET], z[BC_PKT_POINTS_PER_PACKET];
    uint8_t intensity[BC_PKT_POINTS_PER_PACKET], laser[BC_PKT_POINTS_PER_PACKET], block[BC_PKT_POINTS_PER_PACKET];
    uint16_t time_offset[BC_PKT_POINTS_PER_PACKET], azimuth[BC_PKT_POINTS_PER_PACKET],
        range[BC_PKT_POINTS_PER_PACKET];
} packet_columns;

static bc_points packet_points(packet_columns *c)
{
    bc_points pts = {c->x, c->y, c->z, c->intensity, c->laser, c->time_offset, c->azimuth, c->range, c->block,
                     BC_PKT_POINTS_PER_PACKET, 0};
    return pts;
}

/* The capture's packets one at a time, decoded and corrected into one packet's columns. */
typedef struct {
    packet_columns columns;
    bc_points points;
    bc_correct_counters counters;   /* of every packet read, the refused ones included */
    double time_s;                  /* capture time of the packet in points */
} corrected_packet;

static void corrected_packet_init(corrected_packet *p)
{
    memset(p, 0, sizeof *p);
    p->points = packet_points(&p->columns);
}

/* 1: the next packet the kernel accepts is in *p; 0: end of the capture; < 0: a read error
 * (bc_pcap_error). Packets the kernel refuses are skipped (and counted in p->counters). */
static int next_corrected(bc_pcap_reader *reader, bc_kernel *kernel, corrected_packet *p)
{
    const uint8_t *payload;
    size_t length;
    uint64_t ts_ns = 0;
    int rc;
    while ((rc = bc_pcap_next(reader, &payload, &length, &ts_ns, NULL)) == 1) {
        if (bc_correct_packet(kernel, payload, length, &p->points, &p->counters) == BC_OK) {
            p->time_s = (double)ts_ns * 1e-9;
            return 1;
        }
    }
    return rc;
}

static double thread_cpu_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* --bench N: the capture's corrected packets in memory, then N monitors over them, each timed in
 * thread CPU time around bc_monitor_push + bc_monitor_process (what the monitor costs: the point
 * path's reading and correction excluded) */
static int run_bench(bc_pcap_reader *reader, bc_kernel *kernel, const bc_table *table,
                     const bc_monitor_config *cfg, int rounds)
{
    enum { P = BC_PKT_POINTS_PER_PACKET };
    size_t cap = 1024, n = 0;
    float *xyz = malloc(cap * P * 3 * sizeof(float));
    uint8_t *lb = malloc(cap * P * 2);
    uint16_t *ar = malloc(cap * P * 2 * sizeof(uint16_t));
    double *t = malloc(cap * sizeof(double));
    uint32_t *count = malloc(cap * sizeof(uint32_t));
    static corrected_packet packet;
    corrected_packet_init(&packet);
    packet_columns *columns = &packet.columns;
    int ok = xyz && lb && ar && t && count;
    while (ok && next_corrected(reader, kernel, &packet) == 1) {
        if (n == cap) {
            cap *= 2;
            float *a = realloc(xyz, cap * P * 3 * sizeof(float));
            xyz = a ? a : xyz;
            uint8_t *b = realloc(lb, cap * P * 2);
            lb = b ? b : lb;
            uint16_t *c = realloc(ar, cap * P * 2 * sizeof(uint16_t));
            ar = c ? c : ar;
            double *d = realloc(t, cap * sizeof(double));
            t = d ? d : t;
            uint32_t *e = realloc(count, cap * sizeof(uint32_t));
            count = e ? e : count;
            if (!a || !b || !c || !d || !e) {
                ok = 0;
                break;
            }
        }
        memcpy(xyz + n * P * 3, columns->x, sizeof columns->x);
        memcpy(xyz + n * P * 3 + P, columns->y, sizeof columns->y);
        memcpy(xyz + n * P * 3 + 2 * P, columns->z, sizeof columns->z);
        memcpy(lb + n * P * 2, columns->laser, sizeof columns->laser);
        memcpy(lb + n * P * 2 + P, columns->block, sizeof columns->block);
        memcpy(ar + n * P * 2, columns->azimuth, sizeof columns->azimuth);
        memcpy(ar + n * P * 2 + P, columns->range, sizeof columns->range);
        t[n] = packet.time_s;
        count[n] = (uint32_t)packet.points.count;
        n += 1;
    }
    double *cpu = malloc((size_t)rounds * sizeof(double));
    if (!ok || n < 2 || cpu == NULL) {
        fprintf(stderr, "beamcal-monitor: --bench: %s\n", n < 2 ? "fewer than 2 packets" : "out of memory");
        free(xyz), free(lb), free(ar), free(t), free(count), free(cpu);
        return 1;
    }
    const double span_s = t[n - 1] - t[0];
    uint64_t dropped = 0, processed = 0;
    for (int r = 0; r < rounds; ++r) {
        bc_monitor *m = NULL;
        if (bc_monitor_create(table, cfg, NULL, &m) != BC_OK) {
            free(xyz), free(lb), free(ar), free(t), free(count), free(cpu);
            return 1;
        }
        const double c0 = thread_cpu_s();
        for (size_t k = 0; k < n; ++k) {
            bc_points q = {xyz + k * P * 3, xyz + k * P * 3 + P, xyz + k * P * 3 + 2 * P, columns->intensity,
                           lb + k * P * 2, columns->time_offset, ar + k * P * 2, ar + k * P * 2 + P, lb + k * P * 2 + P,
                           P, count[k]};
            (void)bc_monitor_push(m, &q, t[k]);
            bc_monitor_process(m, 0);
        }
        bc_monitor_flush(m);
        cpu[r] = thread_cpu_s() - c0;
        bc_monitor_summary s;
        if (bc_monitor_get_summary(m, &s) == BC_OK) {
            dropped = s.packets_dropped;
            processed = s.packets_processed;
        }
        bc_monitor_destroy(m);
    }
    qsort(cpu, (size_t)rounds, sizeof(double), cmp_double);
    printf("monitor cost: %zu packets over %.2f s of data, %d rounds: thread CPU median %.3f s "
           "(min %.3f, max %.3f) = %.2f %% of one core (min %.2f, max %.2f); processed %llu, dropped %llu\n",
           n, span_s, rounds, cpu[rounds / 2], cpu[0], cpu[rounds - 1], 100.0 * cpu[rounds / 2] / span_s,
           100.0 * cpu[0] / span_s, 100.0 * cpu[rounds - 1] / span_s, (unsigned long long)processed,
           (unsigned long long)dropped);
    free(xyz), free(lb), free(ar), free(t), free(count), free(cpu);
    return 0;
}

int main(int argc, char **argv)
{
    const char *pcap_path = NULL, *table_path = NULL, *json_path = NULL, *history_path = NULL;
    int quiet = 0, bench = 0;
    unsigned port = BC_PKT_DATA_PORT;
    bc_monitor_config cfg;
    bc_monitor_default_config(&cfg);
    for (int i = 1; i < argc; ++i) {
        const char *a = argv[i];
        const int has = i + 1 < argc;
        if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            usage(stdout);
            return 0;
        } else if (strcmp(a, "--table") == 0 && has) {
            table_path = argv[++i];
        } else if (strcmp(a, "--json") == 0 && has) {
            json_path = argv[++i];
        } else if (strcmp(a, "--history") == 0 && has) {
            history_path = argv[++i];
        } else if (strcmp(a, "--window") == 0 && has) {
            if (!number_arg("--window", argv[++i], 0.05, 3600, &cfg.window_s))
                return 2;
        } else if (strcmp(a, "--h-stale") == 0 && has) {
            if (!number_arg("--h-stale", argv[++i], 0.1, 1e6, &cfg.h_stale))
                return 2;
        } else if (strcmp(a, "--h-suspect") == 0 && has) {
            if (!number_arg("--h-suspect", argv[++i], 0.1, 1e6, &cfg.h_suspect))
                return 2;
        } else if (strcmp(a, "--port") == 0 && has) {
            int p = 0;
            if (!int_arg("--port", argv[++i], 1, 65535, &p))
                return 2;
            port = (unsigned)p;
        } else if (strcmp(a, "--office-sigma") == 0 && has) {
            double v[4];
            char tail = 0;
            if (sscanf(argv[++i], "%lf,%lf,%lf,%lf%c", &v[0], &v[1], &v[2], &v[3], &tail) != 4 ||
                !(v[0] > 0 && v[1] > 0 && v[2] > 0 && v[3] > 0) || !isfinite(v[0] + v[1] + v[2] + v[3])) {
                fprintf(stderr, "beamcal-monitor: --office-sigma '%s': expected four positive numbers "
                        "DELTA_DEG,BETA_DEG,D_M,S\n", argv[i]);
                return 2;
            }
            cfg.office_sigma[0] = v[0] / RAD2DEG;
            cfg.office_sigma[1] = v[1] / RAD2DEG;
            cfg.office_sigma[2] = v[2];
            cfg.office_sigma[3] = v[3];
        } else if (strcmp(a, "--neighbour-ranks") == 0 && has) {
            if (!int_arg("--neighbour-ranks", argv[++i], 1, 63, &cfg.neighbour_ranks))
                return 2;
        } else if (strcmp(a, "--neighbour-columns") == 0 && has) {
            if (!int_arg("--neighbour-columns", argv[++i], 0, 32, &cfg.neighbour_columns))
                return 2;
        } else if (strcmp(a, "--patch-outlier-sigma") == 0 && has) {
            if (!number_arg("--patch-outlier-sigma", argv[++i], 0.5, 100, &cfg.patch_outlier_sigma))
                return 2;
        } else if (strcmp(a, "--centre-stride") == 0 && has) {
            if (!int_arg("--centre-stride", argv[++i], 1, 64, &cfg.centre_stride))
                return 2;
        } else if (strcmp(a, "--block-windows") == 0 && has) {
            if (!int_arg("--block-windows", argv[++i], 1, 1000, &cfg.block_windows))
                return 2;
        } else if (strcmp(a, "--steep-centres") == 0 && has) {
            if (!int_arg("--steep-centres", argv[++i], 0, 1, &cfg.steep_centres))
                return 2;
        } else if (strcmp(a, "--decimation") == 0 && has) {
            if (!int_arg("--decimation", argv[++i], 1, 1000000, &cfg.decimation))
                return 2;
        } else if (strcmp(a, "--neighbour-beta") == 0 && has) {
            double deg = 0.0;
            if (!number_arg("--neighbour-beta", argv[++i], 0.0, 180.0, &deg))
                return 2;
            cfg.neighbour_beta_rad = deg / RAD2DEG;
        } else if (strcmp(a, "--bench") == 0 && has) {
            if (!int_arg("--bench", argv[++i], 1, 1000, &bench))
                return 2;
        } else if (strcmp(a, "--quiet") == 0) {
            quiet = 1;
        } else if (a[0] != '-' && pcap_path == NULL) {
            pcap_path = a;
        } else {
            usage(stderr);
            return 2;
        }
    }
    if (pcap_path == NULL || table_path == NULL) {
        usage(stderr);
        return 2;
    }
    if (cfg.h_suspect > cfg.h_stale) {
        fprintf(stderr, "beamcal-monitor: --h-suspect %g is above --h-stale %g\n", cfg.h_suspect, cfg.h_stale);
        return 2;
    }
    size_t table_size = 0;
    uint8_t *table_bytes = read_file(table_path, &table_size);
    if (table_bytes == NULL) {
        fprintf(stderr, "beamcal-monitor: %s: cannot read\n", table_path);
        return 1;
    }
    static bc_table table;
    bc_table_diagnostic diag;
    bc_status st = bc_table_parse(table_bytes, table_size, &table, &diag);
    free(table_bytes);
    if (st != BC_OK) {
        char where[96];
        fprintf(stderr, "beamcal-monitor: %s: %s%s\n", table_path, bc_strerror(st),
                bc_table_diagnostic_text(&diag, where, sizeof where));
        return 1;
    }
    void *kmem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    bc_kernel *kernel = NULL;
    if (kmem == NULL || (st = bc_kernel_init(kmem, &table, &kernel)) != BC_OK) {
        fprintf(stderr, "beamcal-monitor: kernel: %s\n", kmem ? bc_strerror(st) : "out of memory");
        free(kmem);
        return 1;
    }
    bc_monitor *mon = NULL;
    if ((st = bc_monitor_create(&table, &cfg, NULL, &mon)) != BC_OK) {
        fprintf(stderr, "beamcal-monitor: monitor: %s\n", bc_strerror(st));
        free(kmem);
        return 1;
    }
    char err[BC_PCAP_ERRBUF_SIZE];
    bc_pcap_reader *reader = bc_pcap_open(pcap_path, err);
    if (reader == NULL) {
        fprintf(stderr, "beamcal-monitor: %s: %s\n", pcap_path, err);
        bc_monitor_destroy(mon);
        free(kmem);
        return 1;
    }
    bc_pcap_set_port_filter(reader, (uint16_t)port);
    FILE *hist = NULL;
    if (history_path && (hist = fopen(history_path, "w")) == NULL) {
        fprintf(stderr, "beamcal-monitor: %s: %s\n", history_path, strerror(errno));
        return 1;
    }
    if (hist) {
        fputs("time_s,laser,state,statistic,delta_deg,beta_deg,D_m,s,window_delta_deg,"
              "window_beta_deg,window_D_m,window_s,window_delta_sigma_deg,window_beta_sigma_deg,"
              "window_D_sigma_m,window_s_sigma\n", hist);
    }
    static corrected_packet packet;
    corrected_packet_init(&packet);
    int rc;
    uint64_t windows = 0, packets = 0;
    if (bench > 0) {
        rc = run_bench(reader, kernel, &table, &cfg, bench);
        bc_pcap_close(reader);
        bc_monitor_destroy(mon);
        free(kmem);
        return rc;
    }
    while ((rc = next_corrected(reader, kernel, &packet)) == 1) {
        packets += 1;
        (void)bc_monitor_push(mon, &packet.points, packet.time_s);
        bc_monitor_process(mon, 0);
        bc_monitor_summary s;
        if (hist && bc_monitor_get_summary(mon, &s) == BC_OK && s.windows != windows) {
            windows = s.windows;
            history_rows(hist, mon);
        }
    }
    if (rc < 0) {
        fprintf(stderr, "beamcal-monitor: %s: %s\n", pcap_path, bc_pcap_error(reader));
    }
    /* nothing read is lost uncounted: frames that gave no datagram, datagrams the kernel refused */
    const bc_pcap_counters pc = *bc_pcap_get_counters(reader);
    uint64_t refused = 0;
    for (int r = 0; r < BC_STATUS_COUNT; ++r)
        refused += packet.counters.malformed[r];
    if (pc.skipped + pc.malformed + refused > 0) {
        fprintf(stderr, "beamcal-monitor: %s: %llu frames, %llu sensor packets used; %llu frames skipped, "
                "%llu malformed, %llu datagrams refused by the decoder", pcap_path,
                (unsigned long long)pc.frames, (unsigned long long)packets, (unsigned long long)pc.skipped,
                (unsigned long long)pc.malformed, (unsigned long long)refused);
        for (int r = 0; r < BC_STATUS_COUNT; ++r)
            if (packet.counters.malformed[r])
                fprintf(stderr, "; %s: %llu", bc_strerror((bc_status)r),
                        (unsigned long long)packet.counters.malformed[r]);
        fputc('\n', stderr);
    }
    bc_pcap_close(reader);
    bc_monitor_flush(mon);
    if (hist) {
        history_rows(hist, mon);
        fclose(hist);
    }
    bc_monitor_summary s;
    if (bc_monitor_get_summary(mon, &s) != BC_OK) {
        return 1;
    }
    const int n = bc_monitor_laser_count(mon);
    if (!quiet) {
        printf("laser state    stat   delta[deg]        beta[deg]          D[mm]          s[%%]        obs\n");
        for (int i = 0; i < n; ++i) {
            bc_monitor_laser l;
            if (bc_monitor_get_laser(mon, i, &l) != BC_OK) {
                continue;
            }
            printf("%5d %-7s %6.1f %+8.4f±%.4f  %+8.4f±%.4f  %+7.2f±%.2f  %+7.3f±%.3f %8llu\n", i,
                   bc_monitor_state_name(l.state), l.statistic, l.estimate[0] * RAD2DEG,
                   l.sigma[0] * RAD2DEG, l.estimate[1] * RAD2DEG, l.sigma[1] * RAD2DEG,
                   l.estimate[2] * 1e3, l.sigma[2] * 1e3, l.estimate[3] * 100, l.sigma[3] * 100,
                   (unsigned long long)l.observations);
        }
        printf("common: %s stat %.1f delta %+.4f±%.4f deg; ground slope x %.3f y %.3f deg\n",
               bc_monitor_state_name(s.common_state), s.common_statistic, s.common_delta_rad * RAD2DEG,
               s.common_delta_sigma_rad * RAD2DEG, s.tilt_roll_rad * RAD2DEG, s.tilt_pitch_rad * RAD2DEG);
        printf("overall: %s, worst laser %d (%s, statistic %.1f); %llu windows, %llu packets, %llu dropped\n",
               bc_monitor_state_name(s.state), s.worst_laser, bc_monitor_parameter_name(s.worst_parameter),
               s.worst_statistic, (unsigned long long)s.windows, (unsigned long long)s.packets_processed,
               (unsigned long long)s.packets_dropped);
    }
    if (json_path) {
        FILE *f = strcmp(json_path, "-") == 0 ? stdout : fopen(json_path, "w");
        if (f == NULL) {
            fprintf(stderr, "beamcal-monitor: %s: %s\n", json_path, strerror(errno));
            return 1;
        }
        fprintf(f, "{\"pcap\": \"%s\", \"table_id\": \"%08x\", \"state\": \"%s\", \"worst_laser\": %d, "
                   "\"worst_parameter\": \"%s\", \"worst_statistic\": ",
                pcap_path, table.table_id, bc_monitor_state_name(s.state), s.worst_laser,
                bc_monitor_parameter_name(s.worst_parameter));
        json_number(f, s.worst_statistic);
        fprintf(f, ",\n \"windows\": %llu, \"packets\": %llu, \"packets_dropped\": %llu, "
                   "\"observations\": %llu, \"frames\": %llu, \"frames_skipped\": %llu, "
                   "\"frames_malformed\": %llu, \"datagrams_refused\": %llu, \"time_s\": ",
                (unsigned long long)s.windows, (unsigned long long)packets,
                (unsigned long long)s.packets_dropped, (unsigned long long)s.observations,
                (unsigned long long)pc.frames, (unsigned long long)pc.skipped, (unsigned long long)pc.malformed,
                (unsigned long long)refused);
        json_number(f, s.time_s);
        fprintf(f, ",\n \"thresholds\": {\"h_suspect\": %g, \"h_stale\": %g, \"m0_sigma\": %g, \"m1_sigma\": %g},",
                cfg.h_suspect, cfg.h_stale, cfg.m0_sigma, cfg.m1_sigma);
        fprintf(f, "\n \"common\": {\"state\": \"%s\", \"statistic\": ", bc_monitor_state_name(s.common_state));
        json_number(f, s.common_statistic);
        fputs(", \"delta_deg\": ", f);
        json_number(f, s.common_delta_rad * RAD2DEG);
        fputs(", \"delta_sigma_deg\": ", f);
        json_number(f, s.common_delta_sigma_rad * RAD2DEG);
        fputs(", \"ground_slope_x_deg\": ", f);
        json_number(f, s.tilt_roll_rad * RAD2DEG);
        fputs(", \"ground_slope_y_deg\": ", f);
        json_number(f, s.tilt_pitch_rad * RAD2DEG);
        fputs("},\n \"lasers\": [\n", f);
        for (int i = 0; i < n; ++i) {
            bc_monitor_laser l;
            if (bc_monitor_get_laser(mon, i, &l) != BC_OK) {
                continue;
            }
            fputs("  ", f);
            write_laser_json(f, &l);
            fputs(i + 1 < n ? ",\n" : "\n", f);
        }
        fputs(" ]}\n", f);
        if (f != stdout) {
            fclose(f);
        }
    }
    bc_monitor_destroy(mon);
    free(kmem);
    return 0;
}
