/* beamcal-bench pipeline's floor stand-in: the minimal forwarder the daemon is judged against.
 * It does what beamcald does with the network and nothing else: the same socket set-up (32 MiB
 * receive buffer, kernel timestamps, SO_RXQ_OVFL, 100 ms timeout), recvmmsg batches of 64 with
 * MSG_WAITFORONE, and for every sensor packet the same output bytes: 384 points × 16 B packed into
 * datagrams of --datagram-bytes with a valid stream header (sequence, table id, the packet's GPS
 * time, per-point time offsets, as the sink needs them), sent at the end of each batch with the
 * same UDP GSO grouping (≤ 64 segments, ≤ 65000 B per send) in one sendmmsg. No decoding, no
 * correction: the point bytes are copies of the packet bytes. Prints a final JSON line with the
 * keys the bench reads from beamcald. */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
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
    static uint8_t control[FLOOR_SLOTS][CMSG_SPACE(sizeof(uint16_t))];
    size_t nmsg = 0, i = 0;
    uint64_t dgrams = 0;
    while (i < o->done) {
        size_t j = i, bytes = 0;
        while (j < o->done && j - i < max_seg) {
            bytes += o->lengths[j++];
            if (o->lengths[j - 1] != o->datagram_bytes)
                break;
        }
        struct msghdr *h = &msgs[nmsg].msg_hdr;
        memset(h, 0, sizeof *h);
        iov[nmsg].iov_base = o->arena + i * o->datagram_bytes;
        iov[nmsg].iov_len = bytes;
        h->msg_iov = &iov[nmsg];
        h->msg_iovlen = 1;
        if (j - i > 1) {
            h->msg_control = control[nmsg];
            h->msg_controllen = CMSG_SPACE(sizeof(uint16_t));
            struct cmsghdr *cm = CMSG_FIRSTHDR(h);
            cm->cmsg_level = SOL_UDP;
            cm->cmsg_type = UDP_SEGMENT;
            cm->cmsg_len = CMSG_LEN(sizeof(uint16_t));
            uint16_t seg = (uint16_t)o->datagram_bytes;
            memcpy(CMSG_DATA(cm), &seg, sizeof seg);
        }
        dgrams += j - i;
        nmsg++;
        i = j;
    }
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
    /* pipeline --floor-forwarder LISTEN_PORT FORWARD_PORT DATAGRAM_BYTES TABLE_ID */
    if (argc != 5) {
        fprintf(stderr, "beamcal-bench pipeline --floor-forwarder: internal use (LISTEN_PORT FORWARD_PORT BYTES TABLE_ID)\n");
        return 2;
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
    static uint8_t bufs[FLOOR_BATCH][2048], control[FLOOR_BATCH][128];
    static struct mmsghdr msgs[FLOOR_BATCH];
    static struct iovec iov[FLOOR_BATCH];
    static uint64_t lat[FLOOR_LAT_BUCKETS + 1];
    uint64_t pending[FLOOR_BATCH];
    if (!o.arena || !o.max_points)
        return 1;
    int rx = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0), tx = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    int one = 1, rcvbuf = 32 << 20, sndbuf = 4 << 20;
    if (setsockopt(rx, SOL_SOCKET, SO_RCVBUFFORCE, &rcvbuf, sizeof rcvbuf) != 0)
        setsockopt(rx, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    setsockopt(rx, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    setsockopt(rx, SOL_SOCKET, SO_RXQ_OVFL, &one, sizeof one);
    struct timeval tv = {0, 100000};
    setsockopt(rx, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    if (setsockopt(tx, SOL_SOCKET, SO_SNDBUFFORCE, &sndbuf, sizeof sndbuf) != 0)
        setsockopt(tx, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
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
    uint64_t packets = 0, drops = 0, errors = 0, dgrams = 0, lat_n = 0;
    uint32_t last_ovfl = 0;
    while (!g_floor_stop) {
        for (unsigned i = 0; i < FLOOR_BATCH; i++) {
            iov[i].iov_base = bufs[i];
            iov[i].iov_len = sizeof bufs[i];
            memset(&msgs[i].msg_hdr, 0, sizeof msgs[i].msg_hdr);
            msgs[i].msg_hdr.msg_iov = &iov[i];
            msgs[i].msg_hdr.msg_iovlen = 1;
            msgs[i].msg_hdr.msg_control = control[i];
            msgs[i].msg_hdr.msg_controllen = sizeof control[i];
        }
        int n = recvmmsg(rx, msgs, FLOOR_BATCH, MSG_WAITFORONE, NULL);
        if (n <= 0)
            continue;
        for (int i = 0; i < n; i++) {
            uint64_t t = 0;
            struct msghdr *h = &msgs[i].msg_hdr;
            for (struct cmsghdr *cm = CMSG_FIRSTHDR(h); cm; cm = CMSG_NXTHDR(h, cm)) {
                if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
                    struct timespec ts;
                    memcpy(&ts, CMSG_DATA(cm), sizeof ts);
                    t = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
                } else if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SO_RXQ_OVFL) {
                    uint32_t v;
                    memcpy(&v, CMSG_DATA(cm), sizeof v);
                    drops += (uint32_t)(v - last_ovfl);
                    last_ovfl = v;
                }
            }
            pending[i] = t ? t : realtime_ns();
            if (msgs[i].msg_len != BC_PKT_PACKET_BYTES)
                continue;
            if (FLOOR_SLOTS - o.done < 8)
                dgrams += floor_send(tx, &o, max_seg, &errors);
            floor_add(&o, bufs[i], msgs[i].msg_len, pending[i]);
            packets++;
        }
        floor_close(&o);
        dgrams += floor_send(tx, &o, max_seg, &errors);
        uint64_t now = realtime_ns();
        for (int i = 0; i < n; i++) {
            uint64_t us = now > pending[i] ? (now - pending[i]) / 1000u : 0;
            lat[us < FLOOR_LAT_BUCKETS ? us : FLOOR_LAT_BUCKETS]++;
            lat_n++;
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
           "\"malformed_total\":0,\"datagrams_sent\":%llu,\"forward_send_errors\":%llu,"
           "\"latency_total_us\":{\"p50\":%.0f,\"p99\":%.0f,\"p999\":%.0f}}\n",
           (unsigned long long)packets, (unsigned long long)(packets * BC_PKT_POINTS_PER_PACKET),
           (unsigned long long)drops, (unsigned long long)dgrams, (unsigned long long)errors, val[0], val[1], val[2]);
    free(o.arena);
    close(rx);
    close(tx);
    return 0;
}
