/* beamcald CAN status channel: counter deltas -> bc_can_status -> bc_can_publish. */
#define _GNU_SOURCE
#include "can_out.h"

#include <errno.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

static int open_unix(bc_can_socketcan *sock, const char *path, char *msg, size_t cap)
{
    struct sockaddr_un a;
    memset(&a, 0, sizeof a);
    a.sun_family = AF_UNIX;
    if (!*path || strlen(path) >= sizeof a.sun_path) {
        snprintf(msg, cap, "Unix socket path '%s' is empty or longer than %zu bytes", path,
                 sizeof a.sun_path - 1);
        return -1;
    }
    memcpy(a.sun_path, path, strlen(path));
    int fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (fd < 0) {
        snprintf(msg, cap, "cannot open a Unix datagram socket: %s", strerror(errno));
        return -1;
    }
    if (connect(fd, (const struct sockaddr *)&a, sizeof a) != 0) {
        snprintf(msg, cap, "cannot connect to the Unix datagram socket '%s': %s (the receiver must "
                 "bind it first)", path, strerror(errno));
        close(fd);
        return -1;
    }
    bc_can_socketcan_attach(sock, fd);
    return 0;
}

int bcd_can_open(bcd_can *can, const char *spec, uint64_t now_ns, char *msg, size_t cap)
{
    memset(can, 0, sizeof *can);
    can->sock.fd = -1;
    size_t n = strlen(BCD_CAN_UNIX_PREFIX);
    if (strncmp(spec, BCD_CAN_UNIX_PREFIX, n) == 0) {
        if (open_unix(&can->sock, spec + n, msg, cap) != 0)
            return -1;
        snprintf(can->unix_path, sizeof can->unix_path, "%s", spec + n);
    } else if (bc_can_socketcan_open(&can->sock, spec, msg, cap) != BC_OK) {
        return -1;
    }
    can->tx = bc_can_socketcan_transport(&can->sock);
    can->last_publish_ns = now_ns;
    return 0;
}

static uint64_t malformed_total(const bcd_counters *c)
{
    uint64_t sum = c->pcap_in_malformed;
    for (int i = 0; i < BC_STATUS_COUNT; i++)
        sum += c->correct.malformed[i];
    return sum;
}

bc_can_state bcd_can_state(const bcd_can *can, const bcd_counters *c, uint64_t now_ns)
{
    const bcd_counters *p = &can->prev;
    if (!can->seen_input)
        return BC_CAN_STATE_STARTING;
    uint64_t dropped = c->forward_datagrams_dropped - p->forward_datagrams_dropped;
    if (now_ns - can->last_input_ns > BCD_CAN_INPUT_TIMEOUT_NS ||
        (dropped > 0 && c->datagrams_sent == p->datagrams_sent))
        return BC_CAN_STATE_ERROR;
    if (c->kernel_drops != p->kernel_drops || malformed_total(c) != malformed_total(p) ||
        c->rotation_gaps != p->rotation_gaps || dropped > 0 || can->reload_refused)
        return BC_CAN_STATE_DEGRADED;
    return BC_CAN_STATE_RUNNING;
}

static void publish(bcd_can *can, bcd_counters *c, uint64_t now_ns, double uptime_s, uint32_t table_id,
                    uint8_t gps_status)
{
    const bcd_counters *p = &can->prev;
    double dt = (double)(now_ns - can->last_publish_ns) * 1e-9;
    if (dt < 1e-6)
        dt = 1e-6;
    bc_can_status st;
    memset(&st, 0, sizeof st);
    st.state = bcd_can_state(can, c, now_ns);
    st.reload_refused = can->reload_refused != 0;
    st.table_id = table_id;
    st.uptime_s = uptime_s;
    uint64_t packets = c->correct.packets - p->correct.packets;
    st.packet_rate_hz = (double)packets / dt;
    st.points_rate_per_s = (double)(c->points_out - p->points_out) / dt;
    st.rpm = packets ? bcd_rpm(c, p) : 0.0;
    st.kernel_drops = c->kernel_drops - p->kernel_drops;
    st.malformed_packets = malformed_total(c) - malformed_total(p);
    st.rotation_gaps = c->rotation_gaps - p->rotation_gaps;
    st.send_errors = c->forward_datagrams_dropped - p->forward_datagrams_dropped;
    st.latency_p50_us = bcd_latency_percentile(&can->lat, 0.50);
    st.latency_p99_us = bcd_latency_percentile(&can->lat, 0.99);
    st.gps_status = gps_status;
    st.time_jumps = c->time_jumps - p->time_jumps;
    st.counter = can->counter;
    can->counter = (uint8_t)((can->counter + 1u) & 0x0Fu);
    size_t failed = bc_can_publish(&can->tx, &st);
    if (failed == BC_CAN_FRAME_COUNT && can->unix_path[0]) {
        /* the receiver went away (ECONNREFUSED): a connected datagram socket never reaches a new
         * one at the same path, so connect again for the next cycle (SocketCAN recovers alone) */
        char why[160];
        bc_can_socketcan_close(&can->sock);
        if (open_unix(&can->sock, can->unix_path, why, sizeof why) == 0)
            can->tx = bc_can_socketcan_transport(&can->sock);
    }
    c->can_send_errors += failed;
    c->can_frames_sent += BC_CAN_FRAME_COUNT - failed;
    bcd_latency_clear(&can->lat);
    can->prev = *c;
    can->last_publish_ns = now_ns;
}

void bcd_can_tick(bcd_can *can, bcd_counters *c, uint64_t now_ns, uint64_t interval_ns,
                  double uptime_s, uint32_t table_id, uint8_t gps_status)
{
    if (c->correct.packets != can->packets_seen) {
        can->packets_seen = c->correct.packets;
        can->last_input_ns = now_ns;
        can->seen_input = 1;
    }
    if (now_ns - can->last_publish_ns >= interval_ns)
        publish(can, c, now_ns, uptime_s, table_id, gps_status);
}

void bcd_can_close(bcd_can *can)
{
    bc_can_socketcan_close(&can->sock);
}
