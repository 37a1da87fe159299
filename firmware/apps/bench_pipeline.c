/* beamcal-bench pipeline: generator thread -> real beamcald process -> sink thread, over loopback.
 * The generator sends synthetic HDL-64E S2 packets at N x 3472.17 packets/s; the sink checks the
 * corrected stream (sequence, counts, table id, every point of a sample of datagrams against the
 * library's own correction of the same packet) and measures end-to-end latency. */
#define _GNU_SOURCE
#include <errno.h>
#include <getopt.h>
#include <math.h>
#include <netinet/in.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_stream.h"
#include "beamcal/bc_table.h"
#include "bench.h"
#include "udp_addr.h"
#include "udp_offload.h"


#define TEMPLATES 16u
#define GPS_STEP_US 288u            /* synthetic sensor clock: one packet per 288 us */
#define ROT_STEP_CDEG 104u          /* ~600 rpm */
#define GEN_SEGMENTS 48u
#define SINK_BATCH 32u
#define SINK_BUF 65536u
#define LAT_BUCKETS 20000u          /* 1 us buckets */
#define SAMPLE_EVERY 32u            /* verify every point of one datagram in 32 */

typedef struct bench_config {
    double multiplier, seconds;
    size_t datagram_bytes;
    int find_max, daemon_gro, gen_gso, verbose, daemon_realtime, realtime;
    int repeat;                 /* --repeat N: N daemon/floor pairs, then a line of medians */
    int pin;                    /* --pin CPU: generator, daemon (or floor) and sink on that CPU (-1: no) */
    int refine;                 /* --find-max: bisection steps between the last lossless and first lossy step */
    int retries;                /* --find-max: runs again at a lossy multiplier before calling it lossy */
    int floor;                  /* this run: the floor stand-in (bench_floor.c) instead of beamcald */
    int no_floor;               /* --no-floor: the daemon only */
    int monitor;                /* this run: beamcald --monitor on (the health monitor's own thread) */
    int monitor_compare;        /* --monitor-compare: each repeat runs the daemon with the monitor off, then on */
    const char *daemon_hold_us;
    const char *daemon_max_wait_us;
    const char *daemon_path;
    const char *self_path;      /* this binary, to run the floor stand-in */
} bench_config;

typedef struct run_result {
    double multiplier, input_pps, target_pps, points_per_s, cpu_percent;
    uint64_t sent, daemon_in, daemon_points, kernel_drops, dropped_at_exit, daemon_malformed, received_dgrams, received_points;
    uint64_t seq_gaps, seq_reorder, table_errors, decode_errors, verified, mismatched;
    int64_t lost_packets, lost_points;
    double lat_p50, lat_p99, lat_p999, lat_max, d_p50, d_p99, d_p999;
    double fwd_p50, fwd_p99, fwd_p999, fwd_max;  /* kernel receive at the daemon -> at the sink */
    double steal_percent;       /* hypervisor steal time of all CPUs during the run (/proc/stat) */
    double wakeups_per_packet;  /* receive calls that returned data / packets in */
    double load_1m;             /* /proc/loadavg at the end of the run */
    int daemon_ok;
    int monitor;                /* -1: not asked (--monitor-compare not given), 0 off, 1 on */
    double mon_pushed, mon_dropped, mon_processed;   /* the daemon's final "monitor" object (-1: none) */
} run_result;

static uint8_t g_templates[TEMPLATES][BC_PKT_PACKET_BYTES];
static uint8_t g_table_file[8192];
static size_t g_table_len;
static bc_table g_table;
static bc_kernel *g_kernel;
static uint32_t g_table_id;

typedef struct shared {
    double rate;
    double seconds;
    int dport, gso;
    _Atomic uint64_t *sent_ns;      /* CLOCK_REALTIME send time per packet (generator -> sink) */
    uint64_t capacity;
    _Atomic uint64_t sent;
    _Atomic int gen_done, sink_stop;
    int sink_fd;
    uint64_t lat[LAT_BUCKETS + 1];
    uint64_t lat_count, lat_max_ns;
    /* forward latency: the sink's kernel receive time minus the daemon's kernel receive time of
     * the datagram's first packet (its stream header's receive_time_ns): the daemon's wake-up,
     * work and send, without the generator's own scheduling between its stamp and its send */
    uint64_t fwd[LAT_BUCKETS + 1];
    uint64_t fwd_count, fwd_max_ns;
    int pin;
    uint64_t dgrams, points, seq_gaps, reorder, table_errors, decode_errors, verified, mismatched;
    int verify;                     /* 0 for the floor stand-in: its points are copied bytes */
} shared;

static uint64_t now_ns(clockid_t c)
{
    struct timespec ts;
    clock_gettime(c, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static void put16(uint8_t *p, uint32_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) { for (int i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i)); }

static void make_table(void)
{
    memset(&g_table, 0, sizeof g_table);
    g_table.laser_count = 64;
    g_table.model_id = BC_MODEL_EQ1;
    g_table.sensor_model_id = BC_SENSOR_MODEL_HDL64E_S2;
    g_table.variance_factor = 1.0;
    snprintf(g_table.label, sizeof g_table.label, "beamcal-bench pipeline");
    for (int i = 0; i < 64; i++) {
        g_table.dist_scale[i] = 1.0 + 0.0005 * (double)((i % 5) - 2);
        g_table.dist_offset_m[i] = 1.2 + 0.004 * (double)i;
        g_table.vert_correction_rad[i] = (2.0 - 26.9 * (double)i / 63.0) * M_PI / 180.0;
        g_table.rot_correction_rad[i] = (-5.0 + 0.1 * (double)i) * M_PI / 180.0;
        g_table.horiz_offset_m[i] = (i % 2) ? 0.026 : -0.026;
        g_table.vert_offset_m[i] = i < 32 ? 0.2 : 0.13;
    }
}

static void make_templates(void)
{
    for (unsigned t = 0; t < TEMPLATES; t++) {
        uint8_t *p = g_templates[t];
        memset(p, 0, BC_PKT_PACKET_BYTES);
        for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
            put16(p + b * BC_PKT_BLOCK_BYTES, (b % 2) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER);
            for (unsigned j = 0; j < 32; j++) {
                uint8_t *s = p + b * BC_PKT_BLOCK_BYTES + 4 + 3 * j;
                put16(s, 450u + ((t * 7919u + b * 613u + j * 97u) * 37u) % 40000u);  /* 0.9 .. 81 m */
                s[2] = (uint8_t)(t * 13u + j);
            }
        }
        p[BC_PKT_STATUS_TYPE_OFFSET] = 'H';
    }
}

/* Packet k: template k % 16 with rotation and GPS time of packet k. */
static void make_packet(uint64_t k, uint8_t *out)
{
    memcpy(out, g_templates[k % TEMPLATES], BC_PKT_PACKET_BYTES);
    uint32_t rot = (uint32_t)((k * ROT_STEP_CDEG) % 36000u);
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)
        put16(out + b * BC_PKT_BLOCK_BYTES + 2, (rot + (b / 2) * 17u) % 36000u);
    put32(out + BC_PKT_GPS_TIMESTAMP_OFFSET, (uint32_t)((k * GPS_STEP_US) % 3600000000u));
}

static void *generator(void *arg)
{
    shared *sh = arg;
    int fd = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in dst = {.sin_family = AF_INET, .sin_port = htons((uint16_t)sh->dport),
                              .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    int sndbuf = 8 << 20;
    setsockopt(fd, SOL_SOCKET, SO_SNDBUFFORCE, &sndbuf, sizeof sndbuf);
    connect(fd, (struct sockaddr *)&dst, sizeof dst);
    static uint8_t buf[GEN_SEGMENTS * BC_PKT_PACKET_BYTES];
    static struct mmsghdr msgs[GEN_SEGMENTS];
    static struct iovec iov[GEN_SEGMENTS];
    uint8_t control[CMSG_SPACE(sizeof(uint16_t))];
    double burst = sh->rate * 100e-6;  /* at most ~100 us of packets per send */
    unsigned chunk_max = burst < 1 ? 1 : (burst > GEN_SEGMENTS ? GEN_SEGMENTS : (unsigned)burst);
    uint64_t t0 = now_ns(CLOCK_MONOTONIC), end = t0 + (uint64_t)(sh->seconds * 1e9);
    uint64_t k = 0;
    for (uint64_t guard = 0; guard < 100000000u; guard++) {
        uint64_t t = now_ns(CLOCK_MONOTONIC);
        if (t >= end || k >= sh->capacity)
            break;
        uint64_t due = (uint64_t)((double)(t - t0) * 1e-9 * sh->rate) + 1;
        if (due <= k) {
            /* never spin: sleep until a whole chunk is due (the daemon needs the CPU) */
            uint64_t next = t0 + (uint64_t)((double)(k + chunk_max - 1) / sh->rate * 1e9);
            if (next > end)
                next = end;
            struct timespec ts = {(time_t)(next / 1000000000u), (long)(next % 1000000000u)};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
            continue;
        }
        unsigned n = (unsigned)(due - k > chunk_max ? chunk_max : due - k);
        if (k + n > sh->capacity)
            n = (unsigned)(sh->capacity - k);
        for (unsigned i = 0; i < n; i++)
            make_packet(k + i, buf + i * BC_PKT_PACKET_BYTES);
        uint64_t stamp = now_ns(CLOCK_REALTIME);
        for (unsigned i = 0; i < n; i++)
            atomic_store_explicit(&sh->sent_ns[k + i], stamp, memory_order_relaxed);
        int ok;
        if (sh->gso && n > 1) {
            struct iovec v = {buf, n * BC_PKT_PACKET_BYTES};
            struct msghdr h = {.msg_iov = &v, .msg_iovlen = 1, .msg_control = control,
                               .msg_controllen = sizeof control};
            struct cmsghdr *cm = CMSG_FIRSTHDR(&h);
            cm->cmsg_level = SOL_UDP;
            cm->cmsg_type = UDP_SEGMENT;
            cm->cmsg_len = CMSG_LEN(sizeof(uint16_t));
            uint16_t seg = BC_PKT_PACKET_BYTES;
            memcpy(CMSG_DATA(cm), &seg, sizeof seg);
            ok = sendmsg(fd, &h, 0) == (ssize_t)v.iov_len;
        } else {
            for (unsigned i = 0; i < n; i++) {
                iov[i].iov_base = buf + i * BC_PKT_PACKET_BYTES;
                iov[i].iov_len = BC_PKT_PACKET_BYTES;
                memset(&msgs[i].msg_hdr, 0, sizeof msgs[i].msg_hdr);
                msgs[i].msg_hdr.msg_iov = &iov[i];
                msgs[i].msg_hdr.msg_iovlen = 1;
            }
            ok = sendmmsg(fd, msgs, n, 0) == (int)n;
        }
        if (!ok) {
            if (sh->gso) {
                sh->gso = 0;  /* no GSO here: fall back to sendmmsg and resend this chunk */
                continue;
            }
            break;
        }
        k += n;
        atomic_store(&sh->sent, k);
    }
    close(fd);
    atomic_store(&sh->gen_done, 1);
    return NULL;
}

/* Per-thread reference cache for the sampled checks. */
typedef struct reference {
    uint64_t k;
    int valid;
    float x[BC_PKT_POINTS_PER_PACKET], y[BC_PKT_POINTS_PER_PACKET], z[BC_PKT_POINTS_PER_PACKET];
    uint8_t intensity[BC_PKT_POINTS_PER_PACKET], laser[BC_PKT_POINTS_PER_PACKET];
    uint16_t toff[BC_PKT_POINTS_PER_PACKET];
    size_t count;
} reference;

static int reference_for(reference *r, uint64_t k)
{
    if (r->valid && r->k == k)
        return 0;
    uint8_t pkt[BC_PKT_PACKET_BYTES];
    make_packet(k, pkt);
    bc_points p = {.x_m = r->x, .y_m = r->y, .z_m = r->z, .intensity = r->intensity, .laser_id = r->laser,
                   .time_offset_100ns = r->toff, .capacity = BC_PKT_POINTS_PER_PACKET};
    bc_correct_counters c;
    memset(&c, 0, sizeof c);
    if (bc_correct_packet(g_kernel, pkt, sizeof pkt, &p, &c) != BC_OK || p.count != BC_PKT_POINTS_PER_PACKET)
        return -1;
    r->k = k;
    r->valid = 1;
    r->count = p.count;
    return 0;
}

static void sink_datagram(shared *sh, const uint8_t *d, size_t len, uint64_t rx_ns, uint32_t *expect_seq,
                          int *have_seq, reference *ref, bc_stream_point *pts)
{
    bc_stream_header h;
    if (bc_stream_decode_header(d, len, &h) != BC_OK) {
        sh->decode_errors++;
        return;
    }
    sh->dgrams++;
    sh->points += h.point_count;
    if (h.table_id != g_table_id)
        sh->table_errors++;
    if (*have_seq && h.sequence != *expect_seq) {
        uint32_t ahead = h.sequence - *expect_seq;
        if (ahead < 0x80000000u)
            sh->seq_gaps += ahead;
        else
            sh->reorder++;
    }
    *have_seq = 1;
    *expect_seq = h.sequence + 1;
    if (h.point_count == 0)
        return;
    uint64_t k0 = h.sensor_time_us / GPS_STEP_US;
    const uint8_t *last = d + h.header_bytes + (size_t)(h.point_count - 1) * h.point_bytes;
    uint64_t k_last = k0 + (uint16_t)(last[14] | last[15] << 8) / (GPS_STEP_US * 10u);
    uint64_t sent_at = k_last < sh->capacity ? atomic_load_explicit(&sh->sent_ns[k_last], memory_order_relaxed) : 0;
    if (sent_at && rx_ns > sent_at) {
        uint64_t l = rx_ns - sent_at;
        sh->lat[l / 1000u < LAT_BUCKETS ? l / 1000u : LAT_BUCKETS]++;
        sh->lat_count++;
        if (l > sh->lat_max_ns)
            sh->lat_max_ns = l;
    }
    if (h.receive_time_ns && rx_ns >= h.receive_time_ns) {
        uint64_t l = rx_ns - h.receive_time_ns;
        sh->fwd[l / 1000u < LAT_BUCKETS ? l / 1000u : LAT_BUCKETS]++;
        sh->fwd_count++;
        if (l > sh->fwd_max_ns)
            sh->fwd_max_ns = l;
    }
    if (!sh->verify || sh->dgrams % SAMPLE_EVERY != 1)
        return;
    if (bc_stream_decode(d, len, &h, pts, 4096) != BC_OK) {
        sh->decode_errors++;
        return;
    }
    for (size_t i = 0; i < h.point_count; i++) {
        const bc_stream_point *p = &pts[i];
        uint64_t k = k0 + p->time_offset_100ns / (GPS_STEP_US * 10u);
        unsigned t = p->time_offset_100ns % (GPS_STEP_US * 10u);
        unsigned column = t / 480u, bank = p->laser_id / 32u, j = p->laser_id % 32u;
        size_t slot = (2u * column + bank) * 32u + j;
        sh->verified++;
        if (column > 5 || reference_for(ref, k) != 0 || slot >= ref->count) {
            sh->mismatched++;
            continue;
        }
        if (fabsf(p->x_m - ref->x[slot]) > 1e-6f || fabsf(p->y_m - ref->y[slot]) > 1e-6f ||
            fabsf(p->z_m - ref->z[slot]) > 1e-6f || p->intensity != ref->intensity[slot] ||
            p->laser_id != ref->laser[slot] || t != ref->toff[slot])
            sh->mismatched++;
    }
}

static void *sink(void *arg)
{
    shared *sh = arg;
    static uint8_t bufs[SINK_BATCH][SINK_BUF];
    static uint8_t control[SINK_BATCH][128];
    static struct mmsghdr msgs[SINK_BATCH];
    static struct iovec iov[SINK_BATCH];
    static reference ref;
    static bc_stream_point pts[4096];
    uint32_t expect = 0;
    int have_seq = 0;
    uint64_t quiet_since = 0;
    for (uint64_t guard = 0; guard < 1000000000u; guard++) {
        bcd_udp_rx_prepare(msgs, iov, 0, SINK_BATCH, &bufs[0][0], SINK_BUF, &control[0][0], sizeof control[0], NULL);
        int n = recvmmsg(sh->sink_fd, msgs, SINK_BATCH, MSG_WAITFORONE, NULL);
        if (n <= 0) {
            if (atomic_load(&sh->sink_stop)) {
                uint64_t t = now_ns(CLOCK_MONOTONIC);
                if (!quiet_since)
                    quiet_since = t;
                if (t - quiet_since > 300000000u)
                    break;
            }
            continue;
        }
        quiet_since = 0;
        for (int m = 0; m < n; m++) {
            struct msghdr *h = &msgs[m].msg_hdr;
            uint64_t rx = 0;
            size_t seg = 0, len = msgs[m].msg_len;
            for (struct cmsghdr *cm = CMSG_FIRSTHDR(h); cm; cm = CMSG_NXTHDR(h, cm)) {
                if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
                    struct timespec ts;
                    memcpy(&ts, CMSG_DATA(cm), sizeof ts);
                    rx = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
                } else if (cm->cmsg_level == SOL_UDP && cm->cmsg_type == UDP_GRO) {
                    int s;
                    memcpy(&s, CMSG_DATA(cm), sizeof s);
                    seg = s > 0 ? (size_t)s : 0;
                }
            }
            if (!rx)
                rx = now_ns(CLOCK_REALTIME);
            if (!seg || seg >= len)
                seg = len;
            for (size_t off = 0; off < len; off += seg)
                sink_datagram(sh, bufs[m] + off, len - off < seg ? len - off : seg, rx, &expect, &have_seq, &ref, pts);
        }
    }
    return NULL;
}

static double histogram_percentile(const uint64_t *hist, uint64_t count, uint64_t max_ns, double p)
{
    if (!count)
        return 0;
    uint64_t rank = (uint64_t)(p * (double)count), seen = 0;
    if (rank >= count)
        rank = count - 1;
    for (unsigned i = 0; i <= LAT_BUCKETS; i++) {
        seen += hist[i];
        if (seen > rank)
            return i < LAT_BUCKETS ? (double)(i + 1) : (double)max_ns / 1000.0;
    }
    return (double)max_ns / 1000.0;
}

static double lat_percentile(const shared *sh, double p)
{
    return histogram_percentile(sh->lat, sh->lat_count, sh->lat_max_ns, p);
}

/* Steal and total time of all CPUs so far [ticks] (/proc/stat "cpu" line): a virtual machine's
 * vCPU that the host does not run stalls every thread on it, real-time or not. */
static void cpu_ticks(unsigned long long *steal, unsigned long long *total)
{
    unsigned long long v[8] = {0};
    *steal = *total = 0;
    FILE *f = fopen("/proc/stat", "r");
    if (!f)
        return;
    if (fscanf(f, "cpu %llu %llu %llu %llu %llu %llu %llu %llu", &v[0], &v[1], &v[2], &v[3], &v[4], &v[5],
               &v[6], &v[7]) == 8) {
        for (int i = 0; i < 8; i++)
            *total += v[i];
        *steal = v[7];
    }
    fclose(f);
}

static void pin_attr(pthread_attr_t *attr, int cpu)
{
    if (cpu < 0)
        return;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    pthread_attr_setaffinity_np(attr, sizeof set, &set);
}

static int free_udp_port(void)
{
    int fd = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    socklen_t l = sizeof a;
    bind(fd, (struct sockaddr *)&a, sizeof a);
    getsockname(fd, (struct sockaddr *)&a, &l);
    close(fd);
    return ntohs(a.sin_port);
}

/* CPU time of a process [ns]: /proc/PID/schedstat (exact scheduler accounting) if present,
 * else utime + stime of /proc/PID/stat (tick-sampled). */
static uint64_t proc_cpu_ns(pid_t pid)
{
    char path[64], line[2048];
    snprintf(path, sizeof path, "/proc/%d/schedstat", (int)pid);
    FILE *f = fopen(path, "r");
    unsigned long long run_ns = 0;
    if (f) {
        int ok = fscanf(f, "%llu", &run_ns) == 1;
        fclose(f);
        if (ok)
            return run_ns;
    }
    snprintf(path, sizeof path, "/proc/%d/stat", (int)pid);
    f = fopen(path, "r");
    if (!f)
        return 0;
    size_t n = fread(line, 1, sizeof line - 1, f);
    fclose(f);
    line[n] = 0;
    char *p = strrchr(line, ')');
    if (!p)
        return 0;
    unsigned long long ut = 0, st = 0;
    /* after ")": state(3) ... utime is field 14, stime 15 */
    if (sscanf(p + 2, "%*c %*d %*d %*d %*d %*d %*u %*u %*u %*u %*u %llu %llu", &ut, &st) != 2)
        return 0;
    return (ut + st) * (1000000000ull / (unsigned long long)sysconf(_SC_CLK_TCK));
}

static double json_number(const char *json, const char *key)
{
    char pat[96];
    snprintf(pat, sizeof pat, "\"%s\":", key);
    const char *p = strstr(json, pat);
    return p ? strtod(p + strlen(pat), NULL) : -1;
}

static double json_nested(const char *json, const char *object, const char *key)
{
    char pat[96];
    snprintf(pat, sizeof pat, "\"%s\":{", object);
    const char *p = strstr(json, pat);
    return p ? json_number(p, key) : -1;
}

/* The 1-minute load average (as uptime prints it): the figures of a loaded machine say so. */
static double load_average(void)
{
    double l = -1;
    FILE *f = fopen("/proc/loadavg", "r");
    if (f) {
        if (fscanf(f, "%lf", &l) != 1)
            l = -1;
        fclose(f);
    }
    return l;
}

static int run_once(const bench_config *cfg, double multiplier, run_result *r)
{
    static shared sh;
    memset(&sh, 0, sizeof sh);
    memset(r, 0, sizeof *r);
    r->multiplier = multiplier;
    r->monitor = cfg->monitor_compare || cfg->monitor ? cfg->monitor : -1;
    sh.rate = multiplier * BC_PKT_PACKETS_PER_SECOND;
    sh.seconds = cfg->seconds;
    sh.gso = cfg->gen_gso;
    sh.verify = !cfg->floor;
    sh.capacity = (uint64_t)(sh.rate * cfg->seconds * 1.05) + 1000u;
    sh.sent_ns = calloc(sh.capacity, sizeof *sh.sent_ns);
    if (!sh.sent_ns)
        return -1;
    sh.dport = free_udp_port();

    sh.sink_fd = socket(AF_INET, SOCK_DGRAM, 0);
    int one = 1, rcvbuf = 32 << 20;
    if (setsockopt(sh.sink_fd, SOL_SOCKET, SO_RCVBUFFORCE, &rcvbuf, sizeof rcvbuf) != 0)
        setsockopt(sh.sink_fd, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    setsockopt(sh.sink_fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    setsockopt(sh.sink_fd, SOL_UDP, UDP_GRO, &one, sizeof one);
    struct timeval tv = {0, 100000};
    setsockopt(sh.sink_fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    struct sockaddr_in sa = {.sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    socklen_t sl = sizeof sa;
    bind(sh.sink_fd, (struct sockaddr *)&sa, sizeof sa);
    getsockname(sh.sink_fd, (struct sockaddr *)&sa, &sl);

    char table_path[] = "/tmp/beamcal-bench-XXXXXX";
    int tfd = mkstemp(table_path);
    if (tfd < 0 || write(tfd, g_table_file, g_table_len) != (ssize_t)g_table_len) {
        fprintf(stderr, "beamcal-bench pipeline: cannot write the table\n");
        return -1;
    }
    close(tfd);
    char listen_arg[64], fwd_arg[64], dgram_arg[32];
    snprintf(listen_arg, sizeof listen_arg, "127.0.0.1:%d", sh.dport);
    snprintf(fwd_arg, sizeof fwd_arg, "127.0.0.1:%u", ntohs(sa.sin_port));
    snprintf(dgram_arg, sizeof dgram_arg, "%zu", cfg->datagram_bytes);
    char *args[24] = {(char *)cfg->daemon_path, "--table", table_path, "--listen", listen_arg, "--forward",
                      fwd_arg, "--datagram-bytes", dgram_arg, "--max-seconds", "3600", NULL};
    int ai = 11;
    char rt_arg[16];
    if (!cfg->daemon_gro)
        args[ai++] = "--no-gro";
    if (cfg->daemon_max_wait_us) {
        args[ai++] = "--max-wait-us";
        args[ai++] = (char *)cfg->daemon_max_wait_us;
    }
    if (cfg->daemon_hold_us) {
        args[ai++] = "--hold-us";
        args[ai++] = (char *)cfg->daemon_hold_us;
    }
    if (cfg->daemon_realtime) {
        snprintf(rt_arg, sizeof rt_arg, "%d", cfg->daemon_realtime);
        args[ai++] = "--realtime";
        args[ai++] = rt_arg;
    }
    /* the monitor as on the vehicle: its own thread, bursts of 32 of every 512 packets */
    args[ai++] = "--monitor";
    args[ai++] = cfg->monitor ? "on" : "off";
    args[ai] = NULL;
    char floor_listen[16], floor_fwd[16], floor_table[16], floor_prio[16];
    /* the floor gets the daemon's receive coalescing and scheduling */
    char *floor_args[] = {(char *)cfg->self_path, "pipeline", "--floor-forwarder", floor_listen, floor_fwd, dgram_arg,
                          floor_table, cfg->daemon_gro ? "1" : "0", floor_prio, NULL};
    snprintf(floor_prio, sizeof floor_prio, "%d", cfg->daemon_realtime);
    snprintf(floor_listen, sizeof floor_listen, "%d", sh.dport);
    snprintf(floor_fwd, sizeof floor_fwd, "%u", ntohs(sa.sin_port));
    snprintf(floor_table, sizeof floor_table, "%u", g_table_id);
    int pipefd[2];
    if (pipe(pipefd) != 0)
        return -1;
    pid_t pid = fork();
    if (pid == 0) {
        if (cfg->pin >= 0) {
            cpu_set_t set;
            CPU_ZERO(&set);
            CPU_SET(cfg->pin, &set);
            sched_setaffinity(0, sizeof set, &set);  /* inherited across exec */
        }
        dup2(pipefd[1], 1);
        close(pipefd[0]);
        if (!cfg->verbose) {
            FILE *null = freopen("/dev/null", "w", stderr);
            (void)null;
        }
        if (cfg->floor)
            execv(cfg->self_path, floor_args);
        else
            execv(cfg->daemon_path, args);
        _exit(127);
    }
    close(pipefd[1]);
    usleep(300000);
    if (waitpid(pid, NULL, WNOHANG) != 0) {
        fprintf(stderr, "beamcal-bench pipeline: %s did not start\n", cfg->floor ? "the floor stand-in" : cfg->daemon_path);
        unlink(table_path);
        return -1;
    }

    pthread_t gen, snk;
    /* with --realtime: daemon P, sink P-1, generator P-2 (SCHED_FIFO); a starved generator shows
     * as input below target, a starved sink as sequence gaps */
    pthread_attr_t attr_sink, attr_gen;
    pthread_attr_init(&attr_sink);
    pthread_attr_init(&attr_gen);
    if (cfg->realtime) {
        struct sched_param sp_sink = {.sched_priority = cfg->realtime - 1};
        struct sched_param sp_gen = {.sched_priority = cfg->realtime > 2 ? cfg->realtime - 2 : 1};
        pthread_attr_setinheritsched(&attr_sink, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr_sink, SCHED_FIFO);
        pthread_attr_setschedparam(&attr_sink, &sp_sink);
        pthread_attr_setinheritsched(&attr_gen, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr_gen, SCHED_FIFO);
        pthread_attr_setschedparam(&attr_gen, &sp_gen);
    }
    pin_attr(&attr_sink, cfg->pin);
    pin_attr(&attr_gen, cfg->pin);
    unsigned long long steal0, total0, steal1, total1;
    cpu_ticks(&steal0, &total0);
    if (pthread_create(&snk, &attr_sink, sink, &sh) != 0) {
        fprintf(stderr, "beamcal-bench pipeline: no real-time threads here; normal scheduling\n");
        pthread_create(&snk, NULL, sink, &sh);
    }
    uint64_t cpu0 = proc_cpu_ns(pid), w0 = now_ns(CLOCK_MONOTONIC);
    if (pthread_create(&gen, &attr_gen, generator, &sh) != 0)
        pthread_create(&gen, NULL, generator, &sh);
    pthread_attr_destroy(&attr_sink);
    pthread_attr_destroy(&attr_gen);
    pthread_join(gen, NULL);
    uint64_t w1 = now_ns(CLOCK_MONOTONIC);
    cpu_ticks(&steal1, &total1);
    r->steal_percent = total1 > total0 ? 100.0 * (double)(steal1 - steal0) / (double)(total1 - total0) : 0;
    usleep(200000);  /* let the daemon drain its queue */
    uint64_t cpu1 = proc_cpu_ns(pid), w2 = now_ns(CLOCK_MONOTONIC);
    kill(pid, SIGTERM);
    char out[65536];
    size_t used = 0;
    for (int guard = 0; guard < 10000; guard++) {
        ssize_t n = read(pipefd[0], out + used, sizeof out - 1 - used);
        if (n <= 0)
            break;
        used += (size_t)n;
    }
    out[used] = 0;
    close(pipefd[0]);
    int status = 0;
    waitpid(pid, &status, 0);
    atomic_store(&sh.sink_stop, 1);
    pthread_join(snk, NULL);
    close(sh.sink_fd);
    unlink(table_path);

    const char *fin = strstr(out, "{\"type\":\"final\"");
    r->daemon_ok = fin && WIFEXITED(status) && WEXITSTATUS(status) == 0;
    double wall = (double)(w1 - w0) * 1e-9;
    r->sent = atomic_load(&sh.sent);
    r->target_pps = sh.rate;
    r->input_pps = (double)r->sent / wall;
    r->received_dgrams = sh.dgrams;
    r->received_points = sh.points;
    r->points_per_s = (double)sh.points / wall;
    r->seq_gaps = sh.seq_gaps;
    r->seq_reorder = sh.reorder;
    r->table_errors = sh.table_errors;
    r->decode_errors = sh.decode_errors;
    r->verified = sh.verified;
    r->mismatched = sh.mismatched;
    r->cpu_percent = (double)(cpu1 - cpu0) / (double)(w2 - w0) * 100.0;
    if (fin) {
        r->daemon_in = (uint64_t)json_number(fin, "packets_in");
        r->daemon_points = (uint64_t)json_number(fin, "points_in");
        r->kernel_drops = (uint64_t)json_number(fin, "kernel_drops");
        r->dropped_at_exit = (uint64_t)json_number(fin, "dropped_at_exit");
        r->daemon_malformed = (uint64_t)json_number(fin, "malformed_total");
        r->d_p50 = json_nested(fin, "latency_total_us", "p50");
        r->d_p99 = json_nested(fin, "latency_total_us", "p99");
        r->d_p999 = json_nested(fin, "latency_total_us", "p999");
        r->mon_pushed = json_nested(fin, "monitor", "packets_pushed");
        r->mon_dropped = json_nested(fin, "monitor", "packets_dropped");
        r->mon_processed = json_nested(fin, "monitor", "packets_processed");
        double wakeups = json_number(fin, "receive_wakeups");
        r->wakeups_per_packet = wakeups >= 0 && r->daemon_in ? wakeups / (double)r->daemon_in : -1;
    }
    r->load_1m = load_average();
    r->lost_packets = (int64_t)r->sent - (int64_t)r->daemon_in;
    r->lost_points = (int64_t)(r->sent * BC_PKT_POINTS_PER_PACKET) - (int64_t)r->received_points;
    r->lat_p50 = lat_percentile(&sh, 0.5);
    r->lat_p99 = lat_percentile(&sh, 0.99);
    r->lat_p999 = lat_percentile(&sh, 0.999);
    r->lat_max = (double)sh.lat_max_ns / 1000.0;
    r->fwd_p50 = histogram_percentile(sh.fwd, sh.fwd_count, sh.fwd_max_ns, 0.5);
    r->fwd_p99 = histogram_percentile(sh.fwd, sh.fwd_count, sh.fwd_max_ns, 0.99);
    r->fwd_p999 = histogram_percentile(sh.fwd, sh.fwd_count, sh.fwd_max_ns, 0.999);
    r->fwd_max = (double)sh.fwd_max_ns / 1000.0;
    free((void *)sh.sent_ns);
    return 0;
}

/* The median of v[0..n) (sorts v). */
static double median(double *v, int n)
{
    for (int i = 1; i < n; i++)
        for (int j = i; j > 0 && v[j - 1] > v[j]; j--) {
            double t = v[j];
            v[j] = v[j - 1];
            v[j - 1] = t;
        }
    return n == 0 ? 0 : n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

static int lossless(const run_result *r)
{
    return r->daemon_ok && r->lost_packets == 0 && r->lost_points == 0 && r->kernel_drops == 0 &&
           r->seq_gaps == 0 && r->mismatched == 0 && r->table_errors == 0 && r->decode_errors == 0 &&
           r->input_pps >= 0.97 * r->target_pps;
}

static void print_human(const run_result *r, size_t dgram, int floor)
{
    printf("%s%s x%.0f: input %.0f pkt/s (target %.0f), %llu sent, daemon in %llu, kernel drops %llu, "
           "queued at exit %llu, lost packets %lld, lost points %lld\n",
           floor ? "floor stand-in" : "pipeline", floor || r->monitor < 0 ? "" : r->monitor ? " (monitor on)" : " (monitor off)",
           r->multiplier, r->input_pps, r->target_pps, (unsigned long long)r->sent,
           (unsigned long long)r->daemon_in, (unsigned long long)r->kernel_drops,
           (unsigned long long)r->dropped_at_exit, (long long)r->lost_packets, (long long)r->lost_points);
    printf("  output %.2f Mpts/s in %llu datagrams of <= %zu B, sequence gaps %llu, table-id errors %llu, "
           "verified %llu points, mismatched %llu\n",
           r->points_per_s / 1e6, (unsigned long long)r->received_dgrams, dgram, (unsigned long long)r->seq_gaps,
           (unsigned long long)r->table_errors, (unsigned long long)r->verified, (unsigned long long)r->mismatched);
    printf("  %s receive: %.2f wake-ups per packet; load average %.2f at the end of the run, steal %.1f %% of "
           "the CPUs' time\n", floor ? "floor" : "daemon", r->wakeups_per_packet, r->load_1m, r->steal_percent);
    printf("  forward latency (kernel receive at the %s -> kernel receive at the sink) p50/p99/p99.9 "
           "%.0f/%.0f/%.0f us (max %.0f)\n", floor ? "floor" : "daemon", r->fwd_p50, r->fwd_p99, r->fwd_p999,
           r->fwd_max);
    printf("  %s CPU %.1f %% of one core (single thread), rx->send latency p50/p99/p99.9 %.0f/%.0f/%.0f us, "
           "end-to-end p50/p99/p99.9 %.0f/%.0f/%.0f us (max %.0f)  %s\n",
           floor ? "floor" : "daemon", r->cpu_percent, r->d_p50, r->d_p99, r->d_p999, r->lat_p50, r->lat_p99, r->lat_p999, r->lat_max,
           lossless(r) ? "LOSSLESS" : "LOSS");
    if (!floor && r->monitor > 0)
        printf("  monitor: %.0f packets pushed to its queue, %.0f dropped (queue full), %.0f processed\n", r->mon_pushed,
               r->mon_dropped, r->mon_processed);
    fflush(stdout);
}

typedef struct floor_summary {
    int have;                   /* the floor was run */
    const run_result *same;     /* the floor's run at the daemon's reported multiplier (NULL: none) */
    int with_max;
    double max_lossless;
} floor_summary;

/* One --find-max step of the daemon (cfg) or the floor (is_floor) at multiplier m into *into:
 * lossless, *ok = m and *best = the run; else *fail = m. 1 lossless, 0 lossy, -1 not run.
 * A lossy run is repeated up to cfg->retries times and the step is lossy only if every run
 * loses: on a shared machine one burst of another job's work ends a search that is otherwise
 * well below the limit (the same rule for the daemon and the floor). */
static int find_max_step(const bench_config *cfg, int is_floor, double m, run_result *into,
                         double *ok, double *fail, run_result *best)
{
    for (int attempt = 0; attempt <= cfg->retries; attempt++) {
        if (run_once(cfg, m, into) != 0)
            return -1;
        print_human(into, cfg->datagram_bytes, is_floor);
        if (lossless(into)) {
            *ok = m;
            *best = *into;
            return 1;
        }
        if (attempt < cfg->retries)
            printf("  %s lost at x%.0f: running it again (--retries %d)\n", is_floor ? "floor" : "daemon", m,
                   cfg->retries);
    }
    *fail = m;
    return 0;
}

/* The bisection point between the last lossless and the first lossy multiplier, 0 when there
 * is none (no failure yet, or the two are adjacent) */
static double find_max_midpoint(double ok, double fail)
{
    const double m = floor((ok + fail) / 2);
    return fail > 0 && m > ok && m < fail ? m : 0;
}

static void print_json(const run_result *r, const bench_config *cfg, int with_max, double max_lossless,
                       const floor_summary *fl)
{
    printf("{\"mode\":\"pipeline\",\"multiplier\":%.1f,\"seconds\":%.1f,\"datagram_bytes\":%zu,"
           "\"target_rate_pps\":%.0f,\"input_rate_pps\":%.0f,\"packets_sent\":%llu,\"daemon_packets_in\":%llu,"
           "\"lost_packets\":%lld,\"lost_points\":%lld,\"kernel_drops\":%llu,\"daemon_dropped_at_exit\":%llu,\"datagrams_received\":%llu,"
           "\"sequence_gaps\":%llu,\"table_id_errors\":%llu,\"verified_points\":%llu,\"mismatched_points\":%llu,"
           "\"output_points_per_s\":%.0f,\"daemon_cpu_percent\":%.2f,"
           "\"daemon_latency_p50_us\":%.0f,\"daemon_latency_p99_us\":%.0f,\"daemon_latency_p999_us\":%.0f,"
           "\"latency_p50_us\":%.0f,\"latency_p99_us\":%.0f,\"latency_p999_us\":%.0f,\"lossless\":%s,"
           "\"daemon_gro\":%s,\"generator_gso\":%s,\"daemon_realtime\":%d,\"bench_realtime\":%d,"
           "\"daemon_max_wait_us\":%s,\"daemon_wakeups_per_packet\":%.3f,\"load_average_1m\":%.2f,"
           "\"forward_latency_p50_us\":%.0f,\"forward_latency_p99_us\":%.0f,\"forward_latency_p999_us\":%.0f,"
           "\"steal_percent\":%.2f,\"pinned_cpu\":%d,\"monitor\":%s,\"monitor_packets_pushed\":%.0f,"
           "\"monitor_packets_dropped\":%.0f,\"monitor_packets_processed\":%.0f",
           r->multiplier, cfg->seconds, cfg->datagram_bytes, r->target_pps, r->input_pps,
           (unsigned long long)r->sent, (unsigned long long)r->daemon_in, (long long)r->lost_packets,
           (long long)r->lost_points, (unsigned long long)r->kernel_drops, (unsigned long long)r->dropped_at_exit,
           (unsigned long long)r->received_dgrams,
           (unsigned long long)r->seq_gaps, (unsigned long long)r->table_errors, (unsigned long long)r->verified,
           (unsigned long long)r->mismatched, r->points_per_s, r->cpu_percent, r->d_p50, r->d_p99, r->d_p999,
           r->lat_p50, r->lat_p99, r->lat_p999, lossless(r) ? "true" : "false", cfg->daemon_gro ? "true" : "false",
           cfg->gen_gso ? "true" : "false", cfg->daemon_realtime, cfg->realtime,
           cfg->daemon_max_wait_us ? cfg->daemon_max_wait_us : "0", r->wakeups_per_packet, r->load_1m,
           r->fwd_p50, r->fwd_p99, r->fwd_p999, r->steal_percent, cfg->pin, r->monitor > 0 ? "true" : "false",
           r->mon_pushed, r->mon_dropped, r->mon_processed);
    if (with_max)
        printf(",\"max_lossless_multiplier\":%.1f,\"find_max_retries\":%d", max_lossless, cfg->retries);
    if (fl && fl->have) {
        /* the floor stand-in in the same invocation: the network stack's cost for the same bytes */
        if (fl->same) {
            const run_result *f = fl->same;
            printf(",\"floor_multiplier\":%.1f,\"floor_cpu_percent\":%.2f,\"floor_lossless\":%s,"
                   "\"floor_latency_p50_us\":%.0f,\"floor_latency_p99_us\":%.0f,\"floor_daemon_latency_p99_us\":%.0f,"
                   "\"floor_wakeups_per_packet\":%.3f,\"floor_load_average_1m\":%.2f,\"daemon_cpu_ratio_to_floor\":%.3f,"
                   "\"latency_p99_ratio_to_floor\":%.3f,\"floor_forward_latency_p99_us\":%.0f,\"floor_steal_percent\":%.2f",
                   f->multiplier, f->cpu_percent, lossless(f) ? "true" : "false", f->lat_p50, f->lat_p99, f->d_p99,
                   f->wakeups_per_packet, f->load_1m, f->cpu_percent > 0 ? r->cpu_percent / f->cpu_percent : 0.0,
                   f->lat_p99 > 0 ? r->lat_p99 / f->lat_p99 : 0.0, f->fwd_p99, f->steal_percent);
        }
        if (fl->with_max)
            printf(",\"floor_max_lossless_multiplier\":%.1f,\"max_multiplier_ratio_to_floor\":%.3f", fl->max_lossless,
                   fl->max_lossless > 0 ? max_lossless / fl->max_lossless : 0.0);
    }
    printf("}\n");
    fflush(stdout);
}

static const char USAGE[] =
    "usage: beamcal-bench pipeline [--multiplier N] [--seconds S] [--datagram-bytes B] [--find-max]\n"
    "                              [--daemon PATH] [--daemon-no-gro] [--daemon-realtime PRIO]\n"
    "                              [--realtime PRIO (daemon, floor, generator and sink SCHED_FIFO)]\n"
    "                              [--daemon-hold-us N] [--daemon-max-wait-us N] [--no-floor]\n"
    "                              [--repeat N (N daemon/floor pairs, then a JSON line of medians)]\n"
    "                              [--pin CPU (generator, daemon / floor and sink on that CPU)]\n"
    "                              [--no-generator-gso] [--verbose] [--monitor] [--monitor-compare]\n"
    "                              [--refine K] [--retries R]\n"
    "Generator -> beamcald -> sink over 127.0.0.1 at N x 3472.17 packets/s for S seconds.\n"
    "--find-max raises N (10, 20, 30, 50, 70, 100, ...) until loss, then bisects --refine times (default\n"
    "2) between the last lossless and the first lossy N, and prints the largest lossless N. A run that\n"
    "loses is run again up to --retries times (default 1, 0..3) and N counts as lossy only if each\n"
    "loses: one burst of another job on a shared machine does not end the search (daemon and floor alike).\n"
    "In the same invocation (unless --no-floor) the floor stand-in runs in the daemon's place with the\n"
    "same load: the same socket options (UDP_GRO unless --daemon-no-gro), receive batches, scheduling\n"
    "(--daemon-realtime), output bytes and GSO sends, no decoding or\n"
    "correction (bench_floor.c); the JSON line adds floor_cpu_percent, daemon_cpu_ratio_to_floor and,\n"
    "with --find-max, floor_max_lossless_multiplier and max_multiplier_ratio_to_floor.\n"
    "Latency: end-to-end = the generator's clock just before its send -> the sink's kernel receive\n"
    "time; forward = the daemon's kernel receive time (stream header) -> the sink's kernel receive time\n"
    "(the daemon's wake-up, work and send only). --pin puts the daemon on the CPU whose send wakes it,\n"
    "as a NIC's interrupt affinity would on the vehicle (no cross-CPU wake-up of an idle vCPU).\n"
    "--monitor: beamcald runs the calibration health monitor (--monitor on: its own thread, 1/16 of the\n"
    "packets). --monitor-compare: each repeat runs beamcald with the monitor off, then on (then the\n"
    "floor), both printed (loss, CPU, latency), and with --repeat a JSON line of the medians of both.\n";

int bc_bench_pipeline_main(int argc, char **argv)
{
    bench_config cfg = {.multiplier = 1, .seconds = 5, .datagram_bytes = BC_STREAM_DEFAULT_DATAGRAM_BYTES,
                        .gen_gso = 1, .daemon_gro = 1, .repeat = 1, .pin = -1, .refine = 2, .retries = 1};
    static char daemon_default[4096];
    if (argc > 1 && strcmp(argv[1], "--floor-forwarder") == 0)
        return bc_bench_floor_main(argc - 1, argv + 1);
    enum { O_MULT = 256, O_SEC, O_DGRAM, O_FIND, O_DAEMON, O_GRO, O_NOGSO, O_VERBOSE, O_RT, O_ALLRT, O_HOLD, O_NOFLOOR,
           O_NOGRO, O_MAXWAIT, O_REPEAT, O_PIN, O_REFINE, O_RETRIES, O_MONITOR, O_MONCMP, O_HELP };
    static const struct option longopts[] = {
        {"multiplier", required_argument, 0, O_MULT}, {"seconds", required_argument, 0, O_SEC},
        {"datagram-bytes", required_argument, 0, O_DGRAM}, {"find-max", no_argument, 0, O_FIND},
        {"daemon", required_argument, 0, O_DAEMON}, {"daemon-gro", no_argument, 0, O_GRO},
        {"no-generator-gso", no_argument, 0, O_NOGSO}, {"daemon-realtime", required_argument, 0, O_RT},
        {"realtime", required_argument, 0, O_ALLRT}, {"daemon-hold-us", required_argument, 0, O_HOLD}, {"verbose", no_argument, 0, O_VERBOSE},
        {"no-floor", no_argument, 0, O_NOFLOOR}, {"daemon-no-gro", no_argument, 0, O_NOGRO},
        {"daemon-max-wait-us", required_argument, 0, O_MAXWAIT}, {"repeat", required_argument, 0, O_REPEAT},
        {"pin", required_argument, 0, O_PIN}, {"refine", required_argument, 0, O_REFINE},
        {"retries", required_argument, 0, O_RETRIES},
        {"monitor", no_argument, 0, O_MONITOR}, {"monitor-compare", no_argument, 0, O_MONCMP},
        {"help", no_argument, 0, O_HELP}, {0, 0, 0, 0}};
    optind = 1;
    for (;;) {
        int c = getopt_long(argc, argv, "", longopts, NULL);
        if (c == -1)
            break;
        switch (c) {
        case O_MULT: cfg.multiplier = atof(optarg); break;
        case O_SEC: cfg.seconds = atof(optarg); break;
        case O_DGRAM: cfg.datagram_bytes = (size_t)atol(optarg); break;
        case O_FIND: cfg.find_max = 1; break;
        case O_DAEMON: cfg.daemon_path = optarg; break;
        case O_GRO: cfg.daemon_gro = 1; break;
        case O_NOGSO: cfg.gen_gso = 0; break;
        case O_VERBOSE: cfg.verbose = 1; break;
        case O_HOLD: cfg.daemon_hold_us = optarg; break;
        case O_NOFLOOR: cfg.no_floor = 1; break;
        case O_NOGRO: cfg.daemon_gro = 0; break;
        case O_MAXWAIT: cfg.daemon_max_wait_us = optarg; break;
        case O_REPEAT: cfg.repeat = atoi(optarg); break;
        case O_PIN: cfg.pin = atoi(optarg); break;
        case O_MONITOR: cfg.monitor = 1; break;
        case O_MONCMP: cfg.monitor_compare = 1; break;
        case O_RETRIES: cfg.retries = atoi(optarg) < 0 ? 0 : (atoi(optarg) > 3 ? 3 : atoi(optarg)); break;
        case O_REFINE: cfg.refine = atoi(optarg) < 0 ? 0 : (atoi(optarg) > 6 ? 6 : atoi(optarg)); break;
        case O_ALLRT:
            cfg.realtime = atoi(optarg) < 3 ? 3 : (atoi(optarg) > 99 ? 99 : atoi(optarg));
            cfg.daemon_realtime = cfg.realtime;
            break;
        case O_RT: cfg.daemon_realtime = atoi(optarg) < 0 ? 0 : (atoi(optarg) > 99 ? 99 : atoi(optarg)); break;
        case O_HELP: fputs(USAGE, stdout); return 0;
        default: fputs(USAGE, stderr); return 2;
        }
    }
    if (cfg.pin < -1 || cfg.pin >= sysconf(_SC_NPROCESSORS_ONLN)) {
        fprintf(stderr, "beamcal-bench pipeline: --pin %d: this machine has CPUs 0..%ld\n", cfg.pin,
                sysconf(_SC_NPROCESSORS_ONLN) - 1);
        return 2;
    }
    if (!(cfg.multiplier > 0 && cfg.multiplier <= 2000) || !(cfg.seconds > 0 && cfg.seconds <= 600) ||
        cfg.repeat < 1 || cfg.repeat > 20 ||
        bc_stream_points_per_datagram(cfg.datagram_bytes) == 0) {
        fprintf(stderr, "beamcal-bench pipeline: need 0 < multiplier <= 2000, 0 < seconds <= 600, 1 <= repeat <= 20, "
                        "48 <= datagram-bytes <= 65507\n");
        return 2;
    }
    if (!cfg.daemon_path) {
        ssize_t n = readlink("/proc/self/exe", daemon_default, sizeof daemon_default - 16);
        if (n <= 0)
            return 2;
        daemon_default[n] = 0;
        char *slash = strrchr(daemon_default, '/');
        strcpy(slash ? slash + 1 : daemon_default, "beamcald");
        cfg.daemon_path = daemon_default;
    }
    if (access(cfg.daemon_path, X_OK) != 0) {
        fprintf(stderr, "beamcal-bench pipeline: daemon %s not found (build it, or --daemon PATH)\n", cfg.daemon_path);
        return 2;
    }
    make_table();
    bc_status st = bc_table_serialize(&g_table, g_table_file, sizeof g_table_file, &g_table_len);
    void *mem = aligned_alloc(64, (bc_kernel_size() + 63) & ~(size_t)63);
    if (st != BC_OK || !mem || bc_kernel_init(mem, &g_table, &g_kernel) != BC_OK) {
        fprintf(stderr, "beamcal-bench pipeline: synthetic table: %s\n", bc_strerror(st));
        return 1;
    }
    g_table_id = bc_kernel_table_id(g_kernel);
    make_templates();
    signal(SIGPIPE, SIG_IGN);
    printf("beamcal-bench pipeline: generator -> %s -> sink on 127.0.0.1, %ld CPUs, table %08x, "
           "%zu-byte datagrams (%zu points)\n", cfg.daemon_path, sysconf(_SC_NPROCESSORS_ONLN), g_table_id,
           cfg.datagram_bytes, bc_stream_points_per_datagram(cfg.datagram_bytes));
    static char self_path[4096];
    ssize_t self_n = readlink("/proc/self/exe", self_path, sizeof self_path - 1);
    if (self_n <= 0)
        cfg.no_floor = 1;
    else
        self_path[self_n] = 0;
    cfg.self_path = self_path;
    if (cfg.monitor_compare && cfg.find_max) {
        fprintf(stderr, "beamcal-bench pipeline: --monitor-compare runs at one --multiplier (not with --find-max)\n");
        return 2;
    }
    bench_config fcfg = cfg;
    fcfg.floor = 1;
    fcfg.monitor = 0;
    bench_config mcfg = cfg;       /* --monitor-compare: the same daemon with the monitor on */
    mcfg.monitor = 1;
    if (cfg.monitor_compare)
        cfg.monitor = 0;
    run_result r, best, fr, fbest;
    memset(&best, 0, sizeof best);
    memset(&fbest, 0, sizeof fbest);
    floor_summary fl = {0, NULL, 0, 0};
    if (!cfg.find_max) {
        /* daemon and floor alternate, pair after pair: a loaded machine moves both */
        enum { MAX_REPEAT = 20 };
        static double d_cpu[MAX_REPEAT], f_cpu[MAX_REPEAT], ratio[MAX_REPEAT], d_p99[MAX_REPEAT], f_p99[MAX_REPEAT];
        static double d_wake[MAX_REPEAT], f_wake[MAX_REPEAT], load[MAX_REPEAT];
        static double d_fwd[MAX_REPEAT], f_fwd[MAX_REPEAT], steal[MAX_REPEAT];
        int n = 0, all_lossless = 1, floor_lossless = 1;
        int pass_e2e = 0, pass_fwd = 0, floor_pass_e2e = 0, floor_pass_fwd = 0;  /* p99 <= 100 us */
        static double m_cpu[MAX_REPEAT], m_p99[MAX_REPEAT], m_fwd[MAX_REPEAT], m_dp99[MAX_REPEAT], d_dp99[MAX_REPEAT];
        static double m_lost[MAX_REPEAT], d_lost[MAX_REPEAT];
        int mon_lossless = 1;
        for (int k = 0; k < cfg.repeat; k++) {
            if (run_once(&cfg, cfg.multiplier, &r) != 0)
                return 1;
            print_human(&r, cfg.datagram_bytes, 0);
            d_dp99[n] = r.d_p99;
            d_lost[n] = (double)r.lost_packets;
            if (cfg.monitor_compare) {
                run_result mr;
                if (run_once(&mcfg, cfg.multiplier, &mr) != 0)
                    return 1;
                print_human(&mr, cfg.datagram_bytes, 0);
                print_json(&mr, &mcfg, 0, 0, NULL);
                mon_lossless &= lossless(&mr);
                m_cpu[n] = mr.cpu_percent;
                m_p99[n] = mr.lat_p99;
                m_fwd[n] = mr.fwd_p99;
                m_dp99[n] = mr.d_p99;
                m_lost[n] = (double)mr.lost_packets;
            }
            fl.have = 0;
            fl.same = NULL;
            if (!cfg.no_floor && run_once(&fcfg, cfg.multiplier, &fr) == 0) {
                print_human(&fr, cfg.datagram_bytes, 1);
                fl.have = 1;
                fl.same = &fr;
            }
            print_json(&r, &cfg, 0, 0, &fl);
            all_lossless &= lossless(&r);
            d_cpu[n] = r.cpu_percent;
            d_p99[n] = r.lat_p99;
            d_wake[n] = r.wakeups_per_packet;
            load[n] = r.load_1m;
            d_fwd[n] = r.fwd_p99;
            steal[n] = r.steal_percent;
            f_fwd[n] = fl.same ? fr.fwd_p99 : 0;
            pass_e2e += r.lat_p99 <= 100;
            pass_fwd += r.fwd_p99 <= 100;
            floor_pass_e2e += fl.same && fr.lat_p99 <= 100;
            floor_pass_fwd += fl.same && fr.fwd_p99 <= 100;
            f_cpu[n] = fl.same ? fr.cpu_percent : 0;
            f_p99[n] = fl.same ? fr.lat_p99 : 0;
            f_wake[n] = fl.same ? fr.wakeups_per_packet : 0;
            ratio[n] = fl.same && fr.cpu_percent > 0 ? r.cpu_percent / fr.cpu_percent : 0;
            floor_lossless &= fl.same && lossless(&fr);
            n++;
        }
        if (cfg.monitor_compare) {
            /* medians before the floor's medians below sort their arrays */
            double dc[MAX_REPEAT], dp[MAX_REPEAT], df[MAX_REPEAT];
            memcpy(dc, d_cpu, sizeof dc);
            memcpy(dp, d_p99, sizeof dp);
            memcpy(df, d_fwd, sizeof df);
            printf("{\"mode\":\"pipeline-monitor\",\"pairs\":%d,\"multiplier\":%.1f,\"datagram_bytes\":%zu,"
                   "\"monitor_off_all_lossless\":%s,\"monitor_on_all_lossless\":%s,"
                   "\"monitor_off_lost_packets_median\":%.0f,\"monitor_on_lost_packets_median\":%.0f,"
                   "\"monitor_off_cpu_percent\":%.2f,\"monitor_on_cpu_percent\":%.2f,"
                   "\"monitor_off_latency_p99_us\":%.0f,\"monitor_on_latency_p99_us\":%.0f,"
                   "\"monitor_off_daemon_latency_p99_us\":%.0f,\"monitor_on_daemon_latency_p99_us\":%.0f,"
                   "\"monitor_off_forward_latency_p99_us\":%.0f,\"monitor_on_forward_latency_p99_us\":%.0f}\n",
                   n, cfg.multiplier, cfg.datagram_bytes, all_lossless ? "true" : "false", mon_lossless ? "true" : "false",
                   median(d_lost, n), median(m_lost, n), median(dc, n), median(m_cpu, n), median(dp, n), median(m_p99, n),
                   median(d_dp99, n), median(m_dp99, n), median(df, n), median(m_fwd, n));
        }
        if (cfg.repeat > 1) {
            double lo = load[0], hi = load[0];
            for (int k = 1; k < n; k++) {
                lo = load[k] < lo ? load[k] : lo;
                hi = load[k] > hi ? load[k] : hi;
            }
            printf("{\"mode\":\"pipeline-medians\",\"pairs\":%d,\"multiplier\":%.1f,\"datagram_bytes\":%zu,"
                   "\"all_lossless\":%s,\"floor_all_lossless\":%s,\"daemon_cpu_percent\":%.2f,\"floor_cpu_percent\":%.2f,"
                   "\"daemon_cpu_ratio_to_floor\":%.3f,\"latency_p99_us\":%.0f,\"floor_latency_p99_us\":%.0f,"
                   "\"daemon_wakeups_per_packet\":%.3f,\"floor_wakeups_per_packet\":%.3f,"
                   "\"load_average_1m_min\":%.2f,\"load_average_1m_max\":%.2f,"
                   "\"forward_latency_p99_us\":%.0f,\"floor_forward_latency_p99_us\":%.0f,"
                   "\"runs_latency_p99_le_100us\":%d,\"runs_forward_latency_p99_le_100us\":%d,"
                   "\"floor_runs_latency_p99_le_100us\":%d,\"floor_runs_forward_latency_p99_le_100us\":%d,"
                   "\"steal_percent_median\":%.2f,\"pinned_cpu\":%d,\"realtime\":%d}\n",
                   n, cfg.multiplier, cfg.datagram_bytes, all_lossless ? "true" : "false",
                   floor_lossless ? "true" : "false", median(d_cpu, n), median(f_cpu, n), median(ratio, n),
                   median(d_p99, n), median(f_p99, n), median(d_wake, n), median(f_wake, n), lo, hi,
                   median(d_fwd, n), median(f_fwd, n), pass_e2e, pass_fwd, floor_pass_e2e, floor_pass_fwd,
                   median(steal, n), cfg.pin, cfg.daemon_realtime);
        }
        free(mem);
        return 0;
    }
    /* daemon and floor alternate at each step (the same machine state for both), each until it loses */
    static const double steps[] = {10, 20, 30, 50, 70, 100, 130, 160, 200, 250, 300, 400, 500};
    static run_result floor_at[sizeof steps / sizeof steps[0]];
    int floor_ran[sizeof steps / sizeof steps[0]] = {0};
    double max_ok = 0, floor_max = 0, daemon_fail = 0, floor_fail = 0;
    int daemon_done = 0, floor_done = cfg.no_floor;
    size_t best_i = 0;
    int best_refined = 0;
    for (size_t i = 0; i < sizeof steps / sizeof steps[0] && !(daemon_done && floor_done); i++) {
        if (!daemon_done) {
            const int step = find_max_step(&cfg, 0, steps[i], &r, &max_ok, &daemon_fail, &best);
            if (step < 0)
                return 1;
            if (step)
                best_i = i;
            else
                daemon_done = 1;
        }
        if (!floor_done) {
            const int step = find_max_step(&fcfg, 1, steps[i], &floor_at[i], &floor_max,
                                           &floor_fail, &fbest);
            if (step < 0)
                return 1;
            floor_ran[i] = 1;
            floor_done = step == 0;
        }
    }
    /* the coarse steps are 30-43 % apart near the limit: bisect between the last lossless and
     * the first lossy multiplier, daemon and floor alternating again */
    static run_result floor_refined;
    for (int b = 0; b < cfg.refine; b++) {
        double m = find_max_midpoint(max_ok, daemon_fail);
        if (m > 0) {
            const int step = find_max_step(&cfg, 0, m, &r, &max_ok, &daemon_fail, &best);
            if (step < 0)
                return 1;
            if (step)
                best_refined = 1;
        }
        m = cfg.no_floor ? 0 : find_max_midpoint(floor_max, floor_fail);
        if (m > 0) {
            run_result fr2;
            if (find_max_step(&fcfg, 1, m, &fr2, &floor_max, &floor_fail, &fbest) < 0)
                return 1;
        }
    }
    if (!cfg.no_floor) {
        fl.have = 1;
        fl.with_max = 1;
        fl.max_lossless = floor_max;
        fl.same = max_ok > 0 && !best_refined && floor_ran[best_i] ? &floor_at[best_i] : NULL;
        if (max_ok > 0 && fl.same == NULL) {
            /* the CPU comparison needs the floor at the daemon's own maximum */
            if (run_once(&fcfg, max_ok, &floor_refined) != 0)
                return 1;
            print_human(&floor_refined, cfg.datagram_bytes, 1);
            fl.same = &floor_refined;
        }
    }
    (void)fbest;
    print_json(max_ok > 0 ? &best : &r, &cfg, 1, max_ok, &fl);
    free(mem);
    return 0;
}
