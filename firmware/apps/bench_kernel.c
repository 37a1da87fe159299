/* beamcal-bench kernel: correction throughput per core on valid synthetic HDL-64E S2 packets,
 * decode + correct and correct-on-decoded, for both models, and velodyne-decoder on the same
 * packets (tools/bench_velodyne_decoder.py --serve, a subprocess that runs one pass per request,
 * interleaved round by round with passes of our factory decode+correct). Last line: one JSON
 * object. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <signal.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "beamcal/bc_correct.h"
#include "bench.h"
#include "cpu_model.h"

#ifndef BEAMCAL_SOURCE_DIR
#define BEAMCAL_SOURCE_DIR "."
#endif
#ifndef BEAMCAL_C_COMPILER
#define BEAMCAL_C_COMPILER "unknown"
#endif
#ifndef BEAMCAL_C_FLAGS
#define BEAMCAL_C_FLAGS ""
#endif

#define NPTS BC_PKT_POINTS_PER_PACKET

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* CPU time of this thread: "per core" throughput stays meaningful on a loaded machine. */
static double cpu_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static uint64_t rng_state = 0x9E3779B97F4A7C15u;
static uint32_t rng(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

/* A plausible HDL-64E S2 table (magnitudes of ../shared/notes/formats.md). */
static void make_table(bc_table *t, uint8_t model)
{
    memset(t, 0, sizeof *t);
    t->laser_count = 64;
    t->model_id = model;
    t->sensor_model_id = BC_SENSOR_MODEL_HDL64E_S2;
    snprintf(t->label, sizeof t->label, "beamcal-bench synthetic");
    const double deg = 3.14159265358979323846 / 180.0;
    for (int l = 0; l < 64; l++) {
        t->dist_scale[l] = model == BC_MODEL_EQ1 ? 1.0 + 0.001 * ((l % 7) - 3) : 1.0;
        t->dist_offset_m[l] = 1.2 + 0.005 * (l % 11);
        t->vert_correction_rad[l] = (2.0 - 26.9 * l / 63.0) * deg;
        t->rot_correction_rad[l] = (-7.0 + 9.0 * ((l * 37) % 64) / 63.0) * deg;
        t->horiz_offset_m[l] = (l % 2) ? -0.026 : 0.026;
        t->vert_offset_m[l] = l < 32 ? 0.20 : 0.13;
        t->dist_correction_x_m[l] = t->dist_offset_m[l] + 0.03;
        t->dist_correction_y_m[l] = t->dist_offset_m[l] + 0.02;
        t->flags[l] = BC_TABLE_RECORD_FLAG_TWO_POINT;
    }
}

static void put16(uint8_t *p, unsigned v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

/* Valid single-return packets at 600 rpm; every return non-zero (zero_permille of them 0). */
static void make_packets(uint8_t *buf, size_t count, unsigned zero_permille)
{
    double rot = 0.0;
    const double per_column = 36000.0 * 10.0 * 48e-6; /* 600 rpm */
    for (size_t k = 0; k < count; k++) {
        uint8_t *p = buf + k * BC_PKT_PACKET_BYTES;
        for (unsigned b = 0; b < 12; b++) {
            uint8_t *blk = p + 100 * b;
            put16(blk, (b & 1) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER);
            put16(blk + 2, (unsigned)lround(fmod(rot + per_column * (b / 2), 36000.0)) % 36000u);
            for (unsigned j = 0; j < 32; j++) {
                unsigned range = 450u + rng() % 65000u; /* 0.9 .. 130.9 m */
                if (zero_permille && rng() % 1000u < zero_permille)
                    range = 0;
                put16(blk + 4 + 3 * j, range);
                blk[6 + 3 * j] = (uint8_t)rng();
            }
        }
        const uint32_t gps = (uint32_t)(k * 288u);
        for (int i = 0; i < 4; i++)
            p[1200 + i] = (uint8_t)(gps >> (8 * i));
        p[1204] = 'T';
        p[1205] = 40;
        rot = fmod(rot + 6 * per_column, 36000.0);
    }
}

/* Rates in Mpts/s: median over passes (robust against other load), best pass, overall mean. */
typedef struct result {
    double decode_correct_mpts, correct_mpts;
    double decode_correct_best, correct_best;
    double decode_correct_mean, correct_mean;
    double checksum;
} result;

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static volatile double sink;
static bc_kernel_path_id kernel_path = BC_KERNEL_PATH_AUTO;

/* Per-pass rates of one measurement (several calls may add to it: interleaved runs). */
typedef struct series {
    double rates[20000];
    size_t n;
    uint64_t points;
    double cpu_s;
} series;

static void summarize(series *s, double *median, double *best, double *mean)
{
    qsort(s->rates, s->n, sizeof s->rates[0], cmp_double);
    *median = s->n ? s->rates[s->n / 2] : 0;
    *best = s->n ? s->rates[s->n - 1] : 0;
    *mean = s->cpu_s > 0 ? (double)s->points / s->cpu_s / 1e6 : 0;
}

/* decode + correct into dc, correct-only on decoded packets into corr (skipped when NULL), for
 * `seconds` each; rate = points / thread CPU time of one pass over the working set. With alt
 * (another packet set of the same count), each decode + correct pass is followed by one over
 * alt into alt_dc, and ratio gets alt's rate over the pass before it: the two sets measured
 * under the same load (the empty-return set against the clean one on a shared machine). */
static int run_model_alt(const bc_table *table, const uint8_t *packets, size_t count,
                         double seconds, series *dc, series *corr, const uint8_t *alt,
                         series *alt_dc, series *ratio)
{
    void *mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    bc_decoded_packet *dec = malloc(count * sizeof *dec);
    bc_kernel *k = NULL;
    if (mem == NULL || dec == NULL || bc_kernel_init_path(mem, bc_kernel_size(), table, kernel_path, &k) != BC_OK) {
        free(mem);
        free(dec);
        return -1;
    }
    _Alignas(64) static float x[NPTS], y[NPTS], z[NPTS];
    static uint8_t in[NPTS], id[NPTS];
    static uint16_t to[NPTS];
    bc_points out = {x, y, z, in, id, to, NULL, NULL, NULL, NPTS, 0};
    bc_correct_counters cnt;
    for (size_t i = 0; i < count; i++)
        if (bc_packet_decode(packets + i * BC_PKT_PACKET_BYTES, BC_PKT_PACKET_BYTES, &dec[i]))
            return -1;
    double acc = 0.0;
    for (int mode = 0; mode < 2; mode++) {
        series *s = mode == 0 ? dc : corr;
        if (s == NULL)
            continue;
        const double t0 = now_s();
        const size_t cap = sizeof s->rates / sizeof s->rates[0];
        /* with alt: as long again, so that each set gets `seconds` */
        const double duration = mode == 0 && alt ? 2 * seconds : seconds;
        while (now_s() - t0 < duration && s->n < cap && (!alt || alt_dc->n < cap)) {
            const int with_alt = mode == 0 && alt != NULL;
            double rate = 0;
            for (int set = 0; set <= with_alt; set++) {
                series *into = set ? alt_dc : s;
                const uint8_t *pk = set ? alt : packets;
                memset(&cnt, 0, sizeof cnt);
                const double c0 = cpu_s();
                unsigned failed = 0; /* every synthetic packet is valid: a failure is a bug */
                for (size_t i = 0; i < count; i++) {
                    const bc_status st =
                        mode == 0 ? bc_correct_packet(k, pk + i * BC_PKT_PACKET_BYTES,
                                                      BC_PKT_PACKET_BYTES, &out, &cnt)
                                  : bc_correct_decoded(k, &dec[i], &out, &cnt);
                    failed += st != BC_OK;
                    acc += (double)x[i % NPTS];
                }
                if (failed) {
                    fprintf(stderr, "beamcal-bench kernel: %u packets refused\n", failed);
                    free(mem);
                    free(dec);
                    return -1;
                }
                const double dt = cpu_s() - c0;
                const double r = dt > 0 ? (double)cnt.points / dt / 1e6 : 0;
                if (dt > 0)
                    into->rates[into->n++] = r;
                into->points += cnt.points;
                into->cpu_s += dt;
                if (set && rate > 0 && r > 0 && ratio->n < cap)
                    ratio->rates[ratio->n++] = r / rate;
                rate = r;
            }
        }
    }
    sink = acc;
    free(mem);
    free(dec);
    return 0;
}

static int run_model(const bc_table *table, const uint8_t *packets, size_t count,
                     double seconds, series *dc, series *corr)
{
    return run_model_alt(table, packets, count, seconds, dc, corr, NULL, NULL, NULL);
}

static int write_yaml(const char *path, const bc_table *t)
{
    FILE *f = fopen(path, "w");
    if (f == NULL)
        return -1;
    fprintf(f, "distance_resolution: 0.002\nnum_lasers: %u\nlasers:\n", t->laser_count);
    for (int l = 0; l < t->laser_count; l++)
        fprintf(f,
                "- {laser_id: %d, dist_correction: %.17g, dist_correction_x: %.17g, "
                "dist_correction_y: %.17g, focal_distance: 0.0, focal_slope: 0.0, "
                "horiz_offset_correction: %.17g, max_intensity: 255, min_intensity: 0, "
                "rot_correction: %.17g, two_pt_correction_available: %s, "
                "vert_correction: %.17g, vert_offset_correction: %.17g}\n",
                l, t->dist_offset_m[l], t->dist_correction_x_m[l], t->dist_correction_y_m[l],
                t->horiz_offset_m[l], t->rot_correction_rad[l],
                (t->flags[l] & BC_TABLE_RECORD_FLAG_TWO_POINT) ? "true" : "false",
                t->vert_correction_rad[l], t->vert_offset_m[l]);
    return fclose(f);
}

/* velodyne-decoder as a server: tools/bench_velodyne_decoder.py --serve, one pass per "pass"
 * line, its rate (process CPU time) as one JSON line back. */
typedef struct vd_server {
    pid_t pid;
    FILE *to, *from;
    char last[4096]; /* the last line it wrote that was not JSON (its error) */
} vd_server;

/* the next JSON line of the server, or NULL at its end */
static const char *vd_read(vd_server *s, char *line, size_t len)
{
    while (fgets(line, (int)len, s->from)) {
        line[strcspn(line, "\r\n")] = '\0';
        if (line[0] == '{')
            return line;
        if (line[0])
            snprintf(s->last, sizeof s->last, "%s", line);
    }
    return NULL;
}

static void vd_reason(const vd_server *s, const char *what, char *reason, size_t reason_len)
{
    snprintf(reason, reason_len, "bench_velodyne_decoder.py %s: %.300s", what, s->last);
    for (char *c = reason; *c; c++)
        if (*c == '"' || *c == '\\')
            *c = '\'';
}

static void vd_stop(vd_server *s)
{
    if (s->to) {
        fputs("quit\n", s->to);
        fclose(s->to);
        s->to = NULL;
    }
    if (s->from) {
        char line[4096];
        while (vd_read(s, line, sizeof line))
            ;
        fclose(s->from);
        s->from = NULL;
    }
    if (s->pid > 0) {
        int status;
        waitpid(s->pid, &status, 0);
        s->pid = 0;
    }
}

/* Starts the server on the packets and table in bin, yaml; 0 when it is ready. */
static int vd_start(vd_server *s, const char *bin, const char *yaml, char *reason,
                    size_t reason_len)
{
    memset(s, 0, sizeof *s);
    const char *py = getenv("BEAMCAL_PYTHON");
    char script[1024], pybuf[1024];
    const char *override = getenv("BEAMCAL_VD_SCRIPT"); /* for testing the plumbing */
    if (override && override[0])
        snprintf(script, sizeof script, "%.1000s", override);
    else
        snprintf(script, sizeof script, "%s/tools/bench_velodyne_decoder.py", BEAMCAL_SOURCE_DIR);
    if (py == NULL || py[0] == '\0') {
        snprintf(pybuf, sizeof pybuf, "%s/.venv/bin/python", BEAMCAL_SOURCE_DIR);
        py = pybuf;
    }
    if (access(script, R_OK) != 0) {
        snprintf(reason, reason_len, "%.400s not found", script);
        return -1;
    }
    int in[2], outp[2];
    if (pipe(in) != 0 || pipe(outp) != 0) {
        snprintf(reason, reason_len, "pipe: %s", strerror(errno));
        return -1;
    }
    fflush(stdout);
    const pid_t pid = fork();
    if (pid < 0) {
        snprintf(reason, reason_len, "fork: %s", strerror(errno));
        return -1;
    }
    if (pid == 0) {
        dup2(in[0], 0);
        dup2(outp[1], 1);
        dup2(outp[1], 2);
        close(in[0]);
        close(in[1]);
        close(outp[0]);
        close(outp[1]);
        execl(py, py, script, "--packets", bin, "--calibration", yaml, "--serve", (char *)NULL);
        fprintf(stderr, "cannot start %s: %s\n", py, strerror(errno));
        _exit(127);
    }
    close(in[0]);
    close(outp[1]);
    s->pid = pid;
    s->to = fdopen(in[1], "w");
    s->from = fdopen(outp[0], "r");
    if (s->to == NULL || s->from == NULL) {
        snprintf(reason, reason_len, "fdopen: %s", strerror(errno));
        vd_stop(s);
        return -1;
    }
    char line[4096];
    if (vd_read(s, line, sizeof line) == NULL || strstr(line, "\"ready\"") == NULL) {
        vd_stop(s);
        vd_reason(s, "failed", reason, reason_len);
        return -1;
    }
    return 0;
}

/* One pass of the server: points/s, or -1 */
static double vd_pass(vd_server *s)
{
    char line[4096];
    if (fputs("pass\n", s->to) < 0 || fflush(s->to) != 0 || vd_read(s, line, sizeof line) == NULL)
        return -1;
    const char *key = strstr(line, "\"rate\"");
    double v = -1;
    if (key == NULL || sscanf(strchr(key, ':') + 1, "%lf", &v) != 1 || !(v > 0))
        return -1;
    return v;
}

/* One pass of factory decode+correct over the packets: per packet into out (the daemon's use:
 * one datagram's points at a time), or with cloud into one array per field for the whole pass
 * (what velodyne-decoder's ScanDecoder.decode returns: every point of the pass in memory, the
 * output pointers moved on by each packet's count). Mpts/s in thread CPU time, or -1. */
static double dc_pass(const bc_kernel *k, const uint8_t *packets, size_t count, bc_points *out,
                      const bc_points *cloud, uint64_t *points, double *cpu, double *acc)
{
    bc_correct_counters cnt;
    memset(&cnt, 0, sizeof cnt);
    size_t at = 0;
    const double c0 = cpu_s();
    for (size_t i = 0; i < count; i++) {
        if (cloud) {
            out->x_m = cloud->x_m + at;
            out->y_m = cloud->y_m + at;
            out->z_m = cloud->z_m + at;
            out->intensity = cloud->intensity + at;
            out->laser_id = cloud->laser_id + at;
            out->time_offset_100ns = cloud->time_offset_100ns + at;
        }
        if (bc_correct_packet(k, packets + i * BC_PKT_PACKET_BYTES, BC_PKT_PACKET_BYTES, out,
                              &cnt) != BC_OK)
            return -1;
        *acc += (double)out->x_m[i % out->count];
        at += out->count;
    }
    const double dt = cpu_s() - c0;
    *points += cnt.points;
    *cpu += dt;
    return dt > 0 ? (double)cnt.points / dt / 1e6 : 0;
}

/* Our factory decode+correct and velodyne-decoder on the same packets, round by round for
 * `seconds`: each round OURS_PER_ROUND passes of ours (into dc as well), as many into one
 * cloud (cloud_dc), and one pass of velodyne-decoder's; ratio and cloud_ratio get our round's
 * median over its pass, vd its rates. */
#define OURS_PER_ROUND 15
#define MIN_ROUNDS 40
static int run_vd_rounds(const bc_table *table, const uint8_t *packets, size_t count,
                         double seconds, vd_server *server, series *dc, series *cloud_dc,
                         series *vd, series *ratio, series *cloud_ratio, char *reason,
                         size_t reason_len)
{
    void *mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    const size_t np = count * NPTS;
    /* 64-byte aligned like the per-packet arrays (np is a multiple of 16) */
    float *cx = aligned_alloc(64, np * sizeof(float) * 3);
    uint8_t *c8 = aligned_alloc(64, np * 4);
    bc_kernel *k = NULL;
    if (mem == NULL || cx == NULL || c8 == NULL ||
        bc_kernel_init_path(mem, bc_kernel_size(), table, kernel_path, &k) != BC_OK) {
        free(mem);
        free(cx);
        free(c8);
        snprintf(reason, reason_len, "kernel set-up failed");
        return -1;
    }
    const bc_points cloud = {cx, cx + np, cx + 2 * np, c8, c8 + np, (uint16_t *)(void *)(c8 + 2 * np),
                             NULL, NULL, NULL, NPTS, 0};
    _Alignas(64) static float x[NPTS], y[NPTS], z[NPTS];
    static uint8_t in[NPTS], id[NPTS];
    static uint16_t to[NPTS];
    const bc_points per_packet = {x, y, z, in, id, to, NULL, NULL, NULL, NPTS, 0};
    const size_t cap = sizeof dc->rates / sizeof dc->rates[0];
    double acc = 0, mine[OURS_PER_ROUND], in_cloud[OURS_PER_ROUND], cloud_cpu = 0;
    uint64_t cloud_points = 0;
    int rc = 0;
    bc_points out = cloud;
    /* the cloud's pages touched once before the rounds (so are velodyne-decoder's: warm-up) */
    if (dc_pass(k, packets, count, &out, &cloud, &cloud_points, &cloud_cpu, &acc) < 0)
        rc = -1;
    cloud_points = 0;
    cloud_cpu = 0;
    const double t0 = now_s();
    /* at least MIN_ROUNDS (a loaded machine gave 7 rounds in 2 s of wall time), at most 10 times
     * the time asked for */
    while (rc == 0 && (now_s() - t0 < seconds || ratio->n < MIN_ROUNDS) &&
           now_s() - t0 < 10 * seconds && dc->n + OURS_PER_ROUND < cap &&
           cloud_dc->n + OURS_PER_ROUND < cap && vd->n < cap) {
        for (int p = 0; p < OURS_PER_ROUND && rc == 0; p++) {
            out = per_packet;
            mine[p] = dc_pass(k, packets, count, &out, NULL, &dc->points, &dc->cpu_s, &acc);
            out = cloud;
            in_cloud[p] = dc_pass(k, packets, count, &out, &cloud, &cloud_dc->points,
                                  &cloud_dc->cpu_s, &acc);
            rc = mine[p] < 0 || in_cloud[p] < 0 ? -1 : 0;
            dc->rates[dc->n++] = mine[p];
            cloud_dc->rates[cloud_dc->n++] = in_cloud[p];
        }
        if (rc != 0) {
            snprintf(reason, reason_len, "a synthetic packet was refused");
            break;
        }
        const double v = vd_pass(server);
        if (!(v > 0)) {
            vd_reason(server, "stopped", reason, reason_len);
            rc = -1;
            break;
        }
        vd->rates[vd->n++] = v / 1e6;
        qsort(mine, OURS_PER_ROUND, sizeof mine[0], cmp_double);
        qsort(in_cloud, OURS_PER_ROUND, sizeof in_cloud[0], cmp_double);
        ratio->rates[ratio->n++] = mine[OURS_PER_ROUND / 2] * 1e6 / v;
        cloud_ratio->rates[cloud_ratio->n++] = in_cloud[OURS_PER_ROUND / 2] * 1e6 / v;
    }
    sink = acc;
    free(mem);
    free(cx);
    free(c8);
    return rc;
}

static void usage(FILE *f)
{
    fprintf(f, "usage: beamcal-bench kernel [--packets N] [--seconds S] [--zero-permille Z]\n"
               "                            [--kernel-path P] [--no-velodyne-decoder] [--keep DIR]\n"
               "  --kernel-path P    generic, avx2, avx512, avx512vbmi2 or neon (default: the best\n"
               "                     this CPU runs, or BEAMCAL_KERNEL_PATH)\n"
               "  --packets N        synthetic packets in the working set (default 1000)\n"
               "  --seconds S        per measurement (default 2)\n"
               "  --zero-permille Z  fraction of no-return slots, per mille (default 0)\n"
               "  --gap-permille G   no-return fraction of the second, realistic set (default 100;\n"
               "                     real scans have sky and absorbers: the compaction path)\n"
               "  --keep DIR         write packets.bin and calibration.yaml there and keep them\n");
}

int bc_bench_kernel_main(int argc, char **argv)
{
    size_t count = 1000;
    double seconds = 2.0;
    unsigned zero_permille = 0, gap_permille = 100;
    int run_vd = 1;
    const char *keep = NULL;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--packets") == 0 && i + 1 < argc)
            count = strtoul(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--seconds") == 0 && i + 1 < argc)
            seconds = atof(argv[++i]);
        else if (strcmp(argv[i], "--zero-permille") == 0 && i + 1 < argc)
            zero_permille = (unsigned)strtoul(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--gap-permille") == 0 && i + 1 < argc)
            gap_permille = (unsigned)strtoul(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--kernel-path") == 0 && i + 1 < argc) {
            kernel_path = bc_kernel_path_from_name(argv[++i]);
            if (kernel_path == BC_KERNEL_PATH_COUNT) {
                fprintf(stderr, "beamcal-bench kernel: --kernel-path %s: %s\n", argv[i],
                        bc_strerror(BC_ERR_KERNEL_PATH_UNKNOWN));
                return 2;
            }
        } else if (strcmp(argv[i], "--no-velodyne-decoder") == 0)
            run_vd = 0;
        else if (strcmp(argv[i], "--keep") == 0 && i + 1 < argc)
            keep = argv[++i];
        else if (strcmp(argv[i], "--help") == 0) {
            usage(stdout);
            return 0;
        } else {
            fprintf(stderr, "beamcal-bench kernel: unknown option '%s'\n", argv[i]);
            usage(stderr);
            return 2;
        }
    }
    if (count == 0 || count > 1000000 || !(seconds > 0) || zero_permille > 1000 || gap_permille > 1000) {
        fprintf(stderr, "beamcal-bench kernel: bad --packets/--seconds/--zero-permille\n");
        return 2;
    }
    /* the path every measurement uses; a forced path this CPU cannot run is refused here */
    bc_status path_st = BC_OK;
    if (kernel_path == BC_KERNEL_PATH_AUTO)
        path_st = bc_kernel_path_default(&kernel_path);
    else if (!bc_kernel_path_supported(kernel_path))
        path_st = BC_ERR_KERNEL_PATH_UNSUPPORTED;
    if (path_st != BC_OK) {
        fprintf(stderr, "beamcal-bench kernel: kernel path %s: %s (best here: %s)\n",
                kernel_path == BC_KERNEL_PATH_COUNT ? getenv("BEAMCAL_KERNEL_PATH")
                                                    : bc_kernel_path_name(kernel_path),
                bc_strerror(path_st), bc_kernel_path_name(bc_kernel_path_best()));
        return 1;
    }
    char cpu[256];
    bc_app_cpu_model(cpu, sizeof cpu);
    for (char *c = cpu; *c; c++)
        if (*c == '"' || *c == '\\')
            *c = '\'';
    uint8_t *packets = malloc(count * BC_PKT_PACKET_BYTES);
    if (packets == NULL)
        return 1;
    make_packets(packets, count, zero_permille);

    bc_table factory, eq1;
    make_table(&factory, BC_MODEL_FACTORY_TWO_POINT);
    make_table(&eq1, BC_MODEL_EQ1);
    uint8_t *gapped = malloc(count * BC_PKT_PACKET_BYTES);
    if (gapped == NULL)
        return 1;
    make_packets(gapped, count, gap_permille);
    /* factory decode+correct is measured in two halves around velodyne-decoder (below), so
     * that the ratio compares runs under the same load on a shared machine; the set with empty
     * returns pass by pass interleaved with it (in both halves) */
    static series f_dc, f_corr, e_dc, e_corr, g_dc, g_ratio;
    if (run_model_alt(&factory, packets, count, run_vd ? seconds / 2 : seconds, &f_dc, &f_corr,
                      gapped, &g_dc, &g_ratio) ||
        run_model(&eq1, packets, count, seconds, &e_dc, &e_corr)) {
        fprintf(stderr, "beamcal-bench kernel: setup failed\n");
        return 1;
    }

    /* velodyne-decoder on the same packets with the same (factory) table, between the two
     * halves of the factory measurement, its passes interleaved with ours round by round */
    static series vd_rates, vd_ratio, cloud_dc, cloud_ratio;
    char dir[512], bin[600], yaml[600], reason[700] = "";
    int vd_ok = 0;
    if (run_vd) {
        if (keep)
            snprintf(dir, sizeof dir, "%s", keep);
        else {
            snprintf(dir, sizeof dir, "/tmp/beamcal-bench-XXXXXX");
            if (mkdtemp(dir) == NULL) {
                snprintf(reason, sizeof reason, "mkdtemp: %s", strerror(errno));
                dir[0] = '\0';
            }
        }
        if (dir[0]) {
            snprintf(bin, sizeof bin, "%s/packets.bin", dir);
            snprintf(yaml, sizeof yaml, "%s/calibration.yaml", dir);
            FILE *f = fopen(bin, "wb");
            const int ok = f && fwrite(packets, BC_PKT_PACKET_BYTES, count, f) == count;
            if (f)
                fclose(f);
            vd_server server;
            if (!ok || write_yaml(yaml, &factory) != 0)
                snprintf(reason, sizeof reason, "cannot write %s", dir);
            else if (vd_start(&server, bin, yaml, reason, sizeof reason) == 0) {
                vd_ok = run_vd_rounds(&factory, packets, count, seconds, &server, &f_dc,
                                      &cloud_dc, &vd_rates, &vd_ratio, &cloud_ratio, reason,
                                      sizeof reason) == 0 &&
                        vd_ratio.n > 0;
                vd_stop(&server);
            }
            if (!keep) {
                unlink(bin);
                unlink(yaml);
                rmdir(dir);
            }
        }
    } else {
        snprintf(reason, sizeof reason, "--no-velodyne-decoder");
    }
    if (run_vd && run_model_alt(&factory, packets, count, seconds / 2, &f_dc, NULL, gapped,
                                &g_dc, &g_ratio)) {
        fprintf(stderr, "beamcal-bench kernel: setup failed\n");
        return 1;
    }
    double vd = -1, vd_x = 0, vd_best = 0, vd_mean = 0, x_best = 0, x_mean = 0;
    double cloud = 0, cloud_best = 0, cloud_mean = 0, cloud_x = 0;
    if (vd_ok) {
        summarize(&vd_rates, &vd, &vd_best, &vd_mean);
        vd *= 1e6; /* points/s */
        vd_ratio.cpu_s = cloud_ratio.cpu_s = 0;
        summarize(&vd_ratio, &vd_x, &x_best, &x_mean);
        summarize(&cloud_dc, &cloud, &cloud_best, &cloud_mean);
        summarize(&cloud_ratio, &cloud_x, &x_best, &x_mean);
    }
    free(gapped);
    result rf, re, rg;
    memset(&rg, 0, sizeof rg);
    summarize(&f_dc, &rf.decode_correct_mpts, &rf.decode_correct_best, &rf.decode_correct_mean);
    summarize(&f_corr, &rf.correct_mpts, &rf.correct_best, &rf.correct_mean);
    summarize(&e_dc, &re.decode_correct_mpts, &re.decode_correct_best, &re.decode_correct_mean);
    summarize(&e_corr, &re.correct_mpts, &re.correct_best, &re.correct_mean);
    summarize(&g_dc, &rg.decode_correct_mpts, &rg.decode_correct_best, &rg.decode_correct_mean);
    double gap_ratio, gap_ratio_best, gap_ratio_unused;
    g_ratio.cpu_s = 0;
    summarize(&g_ratio, &gap_ratio, &gap_ratio_best, &gap_ratio_unused);
    const double sensor = BC_PKT_POINTS_PER_SECOND;
    printf("beamcal-bench kernel: %zu packets (%zu points, %u/1000 no-return), %.1f s each, 1 core\n",
           count, count * NPTS, zero_permille, seconds);
    printf("  kernel path %s (best on this CPU: %s), CPU %s\n", bc_kernel_path_name(kernel_path),
           bc_kernel_path_name(bc_kernel_path_best()), cpu);
    printf("  Mpts/s per core (median of passes over the working set; best pass; mean)\n");
    printf("  factory_two_point  decode+correct %7.1f (best %7.1f, mean %7.1f) = %5.0f x sensor"
           "   correct only %7.1f (best %7.1f)\n",
           rf.decode_correct_mpts, rf.decode_correct_best, rf.decode_correct_mean,
           rf.decode_correct_mpts * 1e6 / sensor, rf.correct_mpts, rf.correct_best);
    printf("  eq1                decode+correct %7.1f (best %7.1f, mean %7.1f) = %5.0f x sensor"
           "   correct only %7.1f (best %7.1f)\n",
           re.decode_correct_mpts, re.decode_correct_best, re.decode_correct_mean,
           re.decode_correct_mpts * 1e6 / sensor, re.correct_mpts, re.correct_best);

    printf("  factory_two_point  decode+correct %7.1f with %u/1000 no-return slots = %5.0f x sensor"
           "   (compaction of the surviving points; passes interleaved with the clean set:"
           " median ratio %.3f)\n",
           rg.decode_correct_mpts, gap_permille, rg.decode_correct_mpts * 1e6 / sensor, gap_ratio);
    const double headline = rf.decode_correct_mpts;
    if (vd > 0)
        printf("  velodyne-decoder   %8.1f Mpts/s on the same packets and table -> beamcal factory "
               "decode+correct is %.1f x faster (median of %zu rounds, each %d passes of ours, %d "
               "into one cloud and one of velodyne-decoder's; ratio of the medians %.1f)\n"
               "  factory_two_point  decode+correct %7.1f into one cloud of the whole pass (as "
               "velodyne-decoder returns its points) = %.1f x velodyne-decoder\n",
               vd / 1e6, vd_x, vd_ratio.n, OURS_PER_ROUND, OURS_PER_ROUND, headline * 1e6 / vd,
               cloud, cloud_x);
    else
        printf("  velodyne-decoder   not measured: %s\n", reason);
    printf("{\"mode\": \"kernel\", \"path\": \"%s\", \"cpu\": \"%s\", \"mpts_per_s\": %.1f, "
           "\"model\": \"factory_two_point\", "
           "\"measure\": \"decode+correct, median pass, thread CPU time\", "
           "\"best_pass_mpts_per_s\": %.1f, \"correct_only_mpts_per_s\": %.1f, "
           "\"correct_only_best_mpts_per_s\": %.1f, "
           "\"eq1_mpts_per_s\": %.1f, \"eq1_correct_only_mpts_per_s\": %.1f, "
           "\"x_sensor_rate\": %.1f, ",
           bc_kernel_path_name(kernel_path), cpu, headline, rf.decode_correct_best,
           rf.correct_mpts, rf.correct_best,
           re.decode_correct_mpts, re.correct_mpts,
           headline * 1e6 / sensor);
    if (vd > 0)
        printf("\"velodyne_decoder_mpts_per_s\": %.2f, \"x_velodyne_decoder\": %.1f, "
               "\"x_velodyne_decoder_rounds\": %zu, \"x_velodyne_decoder_of_medians\": %.1f, "
               "\"cloud_mpts_per_s\": %.1f, \"x_velodyne_decoder_cloud\": %.1f, ",
               vd / 1e6, vd_x, vd_ratio.n, headline * 1e6 / vd, cloud, cloud_x);
    else
        printf("\"velodyne_decoder_mpts_per_s\": null, \"x_velodyne_decoder\": null, "
               "\"velodyne_decoder_error\": \"%s\", ", reason);
    printf("\"gap_permille\": %u, \"gap_mpts_per_s\": %.1f, \"gap_x_sensor_rate\": %.1f, "
           "\"gap_over_clean\": %.3f, ",
           gap_permille, rg.decode_correct_mpts, rg.decode_correct_mpts * 1e6 / sensor, gap_ratio);
    printf("\"packets\": %zu, \"zero_permille\": %u, \"seconds\": %g, \"threads\": 1, "
           "\"compiler\": \"%s\", \"flags\": \"%s\"}\n",
           count, zero_permille, seconds, BEAMCAL_C_COMPILER, BEAMCAL_C_FLAGS);
    free(packets);
    return 0;
}
