/* beamcal-bench pipeline's floor stand-in: the minimal forwarder the daemon is judged against.
 * It does what beamcald does with the network and nothing else: the same socket set-up (udp_addr.c's
 * bcd_udp_rx_options, as beamcald's: 32 MiB receive buffer, kernel timestamps, SO_RXQ_OVFL, 100 ms
 * timeout, UDP_GRO when the daemon has it), recvmmsg batches of 64 with MSG_WAITFORONE, the daemon's
 * scheduling (SCHED_FIFO with --realtime), and for every sensor packet the same output bytes: 384 points × 16 B packed into
 * datagrams of --datagram-bytes with a valid stream header (sequence, table id, the packet's GPS
 * time, per-point time offsets, as the sink needs them), sent at the end of each batch with the
 * same UDP GSO grouping (≤ 64 segments, ≤ 65000 B per send) in one sendmmsg. No decoding, no
 * correction: the point bytes are copies of the packet bytes. Prints a final JSON line with the
 * keys the bench reads from beamcald. */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

#include "beamcal/bc_protocol.h"
#include "beamcal/bc_stream.h"
#include "bench.h"
#include "udp_addr.h"
#include "udp_offload.h"

#define FLOOR_BATCH 64u
#define FLOOR_SLOTS 512u
#define FLOOR_LAT_BUCKETS 100000u

static volatile sig_atomic_t g_floor_stop;
static void floor_on_signal(int sig) { (void)sig; g_floor_stop = 1; }

static uint64_t realtime_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

typedef struct floor_out {
    uint8_t *arena;
    uint32_t lengths[FLOOR_SLOTS];
    size_t datagram_bytes, max_points, done, open_points;
    uint32_t sequence, table_id, open_gps;
    uint64_t open_rx;
} floor_out;

static void floor_close(floor_out *o)
{
    if (!o->open_points)
        return;
    bc_stream_header h = {.version_major = BC_STREAM_VERSION_MAJOR, .version_minor = BC_STREAM_VERSION_MINOR,
                          .header_bytes = BC_STREAM_HEADER_BYTES, .sequence = o->sequence++,
                          .table_id = o->table_id, .receive_time_ns = o->open_rx, .sensor_time_us = o->open_gps,
                          .point_count = (uint16_t)o->open_points, .point_bytes = BC_STREAM_POINT_BYTES};
    bc_stream_write_header(&h, o->arena + o->done * o->datagram_bytes);
    o->lengths[o->done++] = (uint32_t)(BC_STREAM_HEADER_BYTES + o->open_points * BC_STREAM_POINT_BYTES);
    o->open_points = 0;
}

/* The packet's 384 points as 16-byte copies of its bytes, time offset = packet after the
 * datagram's first packet (what the sink reads from the last point). */
static void floor_add(floor_out *o, const uint8_t *pkt, size_t len, uint64_t rx)
{
    uint32_t gps = 0;
    memcpy(&gps, pkt + BC_PKT_GPS_TIMESTAMP_OFFSET, 4);
    size_t left = BC_PKT_POINTS_PER_PACKET, src = 0;
    while (left) {
        if (o->open_points == 0) {
            o->open_gps = gps;
            o->open_rx = rx;
        }
        uint64_t base = ((uint64_t)gps + 3600000000u - o->open_gps) % 3600000000u * 10u;
        if (base > 60000u) {
            floor_close(o);
            continue;
        }
        size_t room = o->max_points - o->open_points, n = left < room ? left : room;
        uint8_t *p = o->arena + o->done * o->datagram_bytes + BC_STREAM_HEADER_BYTES + o->open_points * 16u;
        for (size_t i = 0; i < n; i++, p += 16) {
            memcpy(p, pkt + (src % (len / 16u)) * 16u, 14);
            p[13] = (uint8_t)(src % 64u);
            uint16_t t = (uint16_t)base;
            memcpy(p + 14, &t, 2);
            src++;
        }
        o->open_points += n;
        left -= n;
        if (o->open_points == o->max_points)
            floor_close(o);
    }
}

static uint64_t floor_send(int fd, floor_out *o, size_t max_seg, uint64_t *errors)
{
    static struct mmsghdr msgs[FLOOR_SLOTS];
    static struct iovec iov[FLOOR_SLOTS];
    static uint8_t control[FLOOR_SLOTS][BCD_GSO_CONTROL_BYTES];
    static uint32_t dgrams_of[FLOOR_SLOTS];
    size_t nmsg = bcd_udp_gso_messages(o->arena, o->datagram_bytes, o->lengths, o->done, max_seg, msgs, iov,
                                       control, dgrams_of, FLOOR_SLOTS);
    uint64_t dgrams = 0;
    for (size_t m = 0; m < nmsg; m++)
        dgrams += dgrams_of[m];
    size_t next = 0;
    for (int guard = 0; next < nmsg && guard < 1000; guard++) {
        int n = sendmmsg(fd, msgs + next, (unsigned)(nmsg - next), 0);
        if (n > 0)
            next += (size_t)n;
        else if (errno != EINTR)
            (*errors)++, next++;
    }
    o->done = 0;
    return dgrams;
}

int bc_bench_floor_main(int argc, char **argv)
{
    /* pipeline --floor-forwarder LISTEN_PORT FORWARD_PORT DATAGRAM_BYTES TABLE_ID GRO REALTIME_PRIO */
    if (argc != 7) {
        fprintf(stderr, "beamcal-bench pipeline --floor-forwarder: internal use (LISTEN_PORT FORWARD_PORT BYTES "
                "TABLE_ID GRO PRIO)\n");
        return 2;
    }
    const int gro = atoi(argv[5]), prio = atoi(argv[6]);
    if (prio > 0) {  /* as beamcald --realtime */
        struct sched_param sp = {.sched_priority = prio};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0)
            fprintf(stderr, "floor forwarder: SCHED_FIFO %d: %s\n", prio, strerror(errno));
    }
    signal(SIGTERM, floor_on_signal);
    signal(SIGINT, floor_on_signal);
    setvbuf(stdout, NULL, _IOLBF, 0);
    floor_out o;
    memset(&o, 0, sizeof o);
    o.datagram_bytes = (size_t)atol(argv[3]);
    o.max_points = bc_stream_points_per_datagram(o.datagram_bytes);
    o.table_id = (uint32_t)strtoul(argv[4], NULL, 10);
    o.arena = calloc(FLOOR_SLOTS, o.datagram_bytes);
    static uint8_t bufs[FLOOR_BATCH][65536], control[FLOOR_BATCH][128];
    static struct mmsghdr msgs[FLOOR_BATCH];
    static struct iovec iov[FLOOR_BATCH];
    static uint64_t lat[FLOOR_LAT_BUCKETS + 1];
    uint64_t pending[FLOOR_BATCH];
    if (!o.arena || !o.max_points)
        return 1;
    int rx = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0), tx = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    bcd_rx_setup setup;
    bcd_udp_rx_options(rx, 32u << 20, 0.1, gro, &setup);
    bcd_udp_tx_options(tx, 4 << 20);
    const size_t buf_bytes = setup.gro ? sizeof bufs[0] : 2048u;
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    a.sin_port = htons((uint16_t)atoi(argv[1]));
    if (bind(rx, (struct sockaddr *)&a, sizeof a) != 0) {
        perror("floor forwarder: bind");
        return 1;
    }
    a.sin_port = htons((uint16_t)atoi(argv[2]));
    if (connect(tx, (struct sockaddr *)&a, sizeof a) != 0) {
        perror("floor forwarder: connect");
        return 1;
    }
    size_t max_seg = 65000u / o.datagram_bytes;
    if (max_seg > 64)
        max_seg = 64;
    if (max_seg < 1)
        max_seg = 1;
    uint64_t packets = 0, drops = 0, errors = 0, dgrams = 0, lat_n = 0, wakeups = 0;
    uint32_t last_ovfl = 0;
    while (!g_floor_stop) {
        bcd_udp_rx_prepare(msgs, iov, 0, FLOOR_BATCH, &bufs[0][0], buf_bytes, &control[0][0], sizeof control[0], NULL);
        int n = recvmmsg(rx, msgs, FLOOR_BATCH, MSG_WAITFORONE, NULL);
        if (n <= 0)
            continue;
        wakeups++;
        uint64_t pkts_in_msg[FLOOR_BATCH] = {0};
        for (int i = 0; i < n; i++) {
            bcd_rx_meta meta;
            bcd_udp_rx_meta(&msgs[i].msg_hdr, &meta);
            if (meta.have_ovfl) {
                drops += (uint32_t)(meta.ovfl - last_ovfl);
                last_ovfl = meta.ovfl;
            }
            pending[i] = meta.rx_ns ? meta.rx_ns : realtime_ns();
            size_t len = msgs[i].msg_len, seg = meta.segment && meta.segment < len ? meta.segment : len;
            for (size_t off = 0; off < len; off += seg) {
                size_t l = len - off < seg ? len - off : seg;
                if (l != BC_PKT_PACKET_BYTES)
                    continue;
                if (FLOOR_SLOTS - o.done < 8)
                    dgrams += floor_send(tx, &o, max_seg, &errors);
                floor_add(&o, (const uint8_t *)iov[i].iov_base + off, l, pending[i]);
                packets++;
                pkts_in_msg[i]++;
            }
        }
        floor_close(&o);
        dgrams += floor_send(tx, &o, max_seg, &errors);
        uint64_t now = realtime_ns();
        for (int i = 0; i < n; i++) {  /* per packet, as the daemon counts */
            uint64_t us = now > pending[i] ? (now - pending[i]) / 1000u : 0;
            lat[us < FLOOR_LAT_BUCKETS ? us : FLOOR_LAT_BUCKETS] += pkts_in_msg[i];
            lat_n += pkts_in_msg[i];
        }
    }
    double pct[3] = {0.5, 0.99, 0.999}, val[3] = {0, 0, 0};
    for (int k = 0; k < 3 && lat_n; k++) {
        uint64_t rank = (uint64_t)(pct[k] * (double)lat_n), seen = 0;
        for (unsigned b = 0; b <= FLOOR_LAT_BUCKETS; b++) {
            seen += lat[b];
            if (seen > rank) {
                val[k] = b + 1;
                break;
            }
        }
    }
    printf("{\"type\":\"final\",\"packets_in\":%llu,\"points_in\":%llu,\"kernel_drops\":%llu,\"dropped_at_exit\":0,"
           "\"malformed_total\":0,\"datagrams_sent\":%llu,\"forward_send_errors\":%llu,\"receive_wakeups\":%llu,"
           "\"receive_gro\":%s,"
           "\"latency_total_us\":{\"p50\":%.0f,\"p99\":%.0f,\"p999\":%.0f}}\n",
           (unsigned long long)packets, (unsigned long long)(packets * BC_PKT_POINTS_PER_PACKET),
           (unsigned long long)drops, (unsigned long long)dgrams, (unsigned long long)errors,
           (unsigned long long)wakeups, setup.gro ? "true" : "false", val[0], val[1], val[2]);
    free(o.arena);
    close(rx);
    close(tx);
    return 0;
}
