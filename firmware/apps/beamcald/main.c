/* beamcald: HDL-64E S2 data packets in (UDP or pcap), corrected-point stream out. Single thread:
 * receive a batch, correct and pack every packet, send the batch, account. */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_pcap_reader.h"
#include "beamcal/bc_stream.h"
#include "beamcal/bc_version.h"
#include "can_out.h"
#include "events.h"
#include "gps_time.h"
#include "monitor_hook.h"
#include "net.h"
#include "notify.h"
#include "options.h"
#include "pcap_out.h"
#include "reload.h"
#include "stats.h"

#define MAX_PENDING 16384u

static volatile sig_atomic_t g_stop, g_hup;

static void on_signal(int sig)
{
    if (sig == SIGHUP)
        g_hup = 1;
    else
        g_stop = sig;
}

typedef struct daemon_state {
    bcd_options opt;
    bcd_tables tables;
    bcd_counters c, c_prev;
    bcd_latency lat_interval, lat_total;
    bcd_rotation rotation;
    bcd_gps_time gps;                   /* sensor time resolution, GPS status, time jumps */
    bc_stream_encoder enc;
    bc_points pts;
    bcd_tx tx, tx_pos;
    bcd_rx rx, rx_pos;
    int have_pos;
    bcd_pcap_out *pcap_out;
    uint64_t pending_t0[MAX_PENDING];   /* latency start of packets not yet sent */
    size_t npending;
    uint64_t start_ns, last_stats_ns, last_watch_ns;
    int have_can;
    bcd_can can;                        /* --can status channel */
    bcd_notify notify;                  /* systemd: READY=1, WATCHDOG=1, RELOADING=1, STOPPING=1 */
    bcd_events events;                  /* event log lines: loss bursts, CAN down/up */
    bcd_monitor monitor;                /* calibration health monitor (monitor_hook.h) */
    bcd_rx_msg msgs[BCD_MAX_BATCH];
} daemon_state;

static daemon_state S;  /* large (histograms): static, not on the stack */

static uint64_t now_ns(clockid_t clock)
{
    struct timespec ts;
    clock_gettime(clock, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static uint16_t le16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static void flush(daemon_state *s)
{
    bc_stream_close(&s->enc);
    if (s->enc.done) {
        bcd_tx_send_stream(&s->tx, &s->enc, &s->c);
        if (s->pcap_out)
            bcd_pcap_out_write(s->pcap_out, &s->enc, &s->c);
    }
    s->c.datagrams_out = s->enc.datagrams_closed;
    s->c.points_out = s->enc.points_encoded;
    bc_stream_reset(&s->enc);
    if (s->npending) {
        uint64_t t = now_ns(CLOCK_REALTIME);
        for (size_t i = 0; i < s->npending; i++) {
            uint64_t d = t > s->pending_t0[i] ? t - s->pending_t0[i] : 0;
            bcd_latency_add(&s->lat_interval, d);
            if (s->have_can)
                bcd_latency_add(&s->can.lat, d);
        }
        s->npending = 0;
    }
}

/* One datagram from the data port. rx_ns goes into the stream header and is the reference clock
 * of the sensor time (kernel receive time, or the capture time in --pcap), t0_ns starts the latency. */
static void process(daemon_state *s, const uint8_t *data, size_t length, uint64_t rx_ns, uint64_t t0_ns)
{
    s->c.datagrams_in++;
    s->c.bytes_in += length;
    const bc_kernel *k = bcd_tables_active(&s->tables);
    s->pts.count = 0;
    if (bc_correct_packet(k, data, length, &s->pts, &s->c.correct) != BC_OK)
        return;
    bcd_monitor_packet(&s->monitor, data, length, &s->pts, rx_ns);  /* wait-free; full queue: counted */
    uint16_t rot0 = le16(data + 2);
    int dual = rot0 == le16(data + 2 * BC_PKT_BLOCK_BYTES + 2);
    uint32_t gps = le32(data + BC_PKT_GPS_TIMESTAMP_OFFSET);
    bcd_rotation_update(&s->rotation, rot0, gps, &s->c);
    const uint64_t jumps_before = s->gps.jumps;
    bc_stream_packet_info info;
    info.receive_time_ns = rx_ns;
    info.gps_timestamp_us = gps;
    info.sensor_time_ns = bcd_gps_time_update(&s->gps, gps, rx_ns);
    info.time_jump = s->gps.jumps != jumps_before;
    s->c.time_jumps = s->gps.jumps;
    bcd_gps_status_update(&s->gps, data[BC_PKT_STATUS_TYPE_OFFSET], data[BC_PKT_STATUS_VALUE_OFFSET]);
    info.gps_status = (uint8_t)s->gps.status;  /* bcd_gps_status codes are the stream's */
    info.dual_return = dual;
    if (bc_stream_free_slots(&s->enc) < bc_stream_slots_needed(&s->enc, s->pts.count) ||
        s->npending == MAX_PENDING)
        flush(s);
    /* cannot fail after the flush above (enough free slots); counted as dropped if it did */
    if (bc_stream_encode_packet_info(&s->enc, &s->pts, bc_kernel_table_id(k), &info) != BC_OK) {
        s->c.forward_points_dropped += s->pts.count;
        return;
    }
    s->pending_t0[s->npending++] = t0_ns;
}

static void monitor_stats(void *monitor, FILE *out) { bcd_monitor_stats_json(monitor, out); }

static void print_stats(daemon_state *s, const char *kind)
{
    uint64_t t = now_ns(CLOCK_MONOTONIC);
    s->c.datagrams_out = s->enc.datagrams_closed;
    s->c.points_out = s->enc.points_encoded;
    bcd_latency_merge(&s->lat_total, &s->lat_interval);
    double interval = (double)(t - s->last_stats_ns) * 1e-9;
    fputs(bcd_log_prefix(stdout, LOG_INFO), stdout);  /* "<6>" when stdout is the journal */
    bcd_stats_print(stdout, kind, (double)(t - s->start_ns) * 1e-9, interval, &s->c, &s->c_prev,
                    &s->lat_interval, &s->lat_total, bc_kernel_table_id(bcd_tables_active(&s->tables)),
                    s->opt.table_path, bc_kernel_path(bcd_tables_active(&s->tables)), &s->gps,
                    monitor_stats, &s->monitor);
    bcd_latency_clear(&s->lat_interval);
    s->c_prev = s->c;
    s->last_stats_ns = t;
}

static void notify_status(daemon_state *s, const char *state)
{
    char msg[256];
    snprintf(msg, sizeof msg, "%sSTATUS=%s, table %s id %08x", state, s->c.table_reload_failures &&
             s->can.reload_refused ? "running (last reload refused)" : "running", s->opt.table_path,
             bc_kernel_table_id(bcd_tables_active(&s->tables)));
    bcd_notify_send(&s->notify, msg);
}

static void reload(daemon_state *s, const char *why)
{
    char msg[96];
    snprintf(msg, sizeof msg, "RELOADING=1\nMONOTONIC_USEC=%llu", (unsigned long long)(now_ns(CLOCK_MONOTONIC) / 1000u));
    bcd_notify_send(&s->notify, msg);
    flush(s);  /* the old table's points leave before the swap */
    if (bcd_tables_load(&s->tables, why) == 0) {
        s->c.table_reloads++;
        s->can.reload_refused = 0;
        bcd_monitor_reload(&s->monitor, s->opt.table_path, bc_kernel_table_id(bcd_tables_active(&s->tables)));
    } else {
        s->c.table_reload_failures++;
        s->can.reload_refused = 1;
    }
    notify_status(s, "READY=1\n");
}

/* Signals, stats, file watch, time limit. Returns 1 to stop. */
static int housekeeping(daemon_state *s)
{
    if (g_hup) {
        g_hup = 0;
        reload(s, "SIGHUP");
    }
    uint64_t t = now_ns(CLOCK_MONOTONIC);
    if (s->opt.watch_table && t - s->last_watch_ns > 1000000000u) {
        s->last_watch_ns = t;
        if (bcd_tables_changed(&s->tables))
            reload(s, "file changed");
    }
    if (s->opt.stats_interval_s > 0 && (double)(t - s->last_stats_ns) * 1e-9 >= s->opt.stats_interval_s) {
        flush(s);
        print_stats(s, "stats");
    }
    if (s->have_can) {
        s->c.points_out = s->enc.points_encoded;
        bcd_can_tick(&s->can, &s->c, t, (uint64_t)(s->opt.can_interval_s * 1e9), (double)(t - s->start_ns) * 1e-9,
                     bc_kernel_table_id(bcd_tables_active(&s->tables)), (uint8_t)s->gps.status);
    }
    bcd_events_tick(&s->events, &s->c, t, s->have_can ? s->opt.can_iface : NULL);
    /* the watchdog is fed here and only here: a stalled loop stops feeding it */
    bcd_notify_watchdog(&s->notify, t);
    bcd_monitor_tick(&s->monitor, t, s->have_can ? &s->can.tx : NULL, (uint64_t)(s->opt.can_interval_s * 1e9));
    if (s->opt.max_seconds > 0 && (double)(t - s->start_ns) * 1e-9 >= s->opt.max_seconds)
        return 1;
    return g_stop != 0;
}

static void handle_batch(daemon_state *s, int n)
{
    for (int i = 0; i < n; i++) {
        const bcd_rx_msg *m = &s->msgs[i];
        if (m->segment && m->length > m->segment) {
            for (size_t off = 0; off < m->length; off += m->segment) {
                size_t len = m->length - off < m->segment ? m->length - off : m->segment;
                process(s, m->data + off, len, m->rx_ns, m->rx_ns);
            }
        } else {
            process(s, m->data, m->length, m->rx_ns, m->rx_ns);
        }
    }
    flush(s);
}

static void forward_position(daemon_state *s, int n)
{
    s->c.position_in += (uint64_t)n;
    uint64_t errors = 0;
    s->c.position_forwarded += bcd_tx_send_raw(&s->tx_pos, s->msgs, (size_t)n, &errors);
    s->c.position_dropped += errors;
}

static int run_network(daemon_state *s)
{
    const bcd_addr *source = s->opt.have_source ? &s->opt.source : NULL;
    if (bcd_rx_open(&s->rx, &s->opt.listen, s->opt.batch, s->opt.gro, s->opt.rcvbuf_bytes, 0.1, source,
                    s->opt.multicast_ifindex) != 0)
        return 1;
    s->c.receive_gro = (uint64_t)s->rx.gro;
    bcd_log(LOG_INFO, "beamcald: listening on %s%s%s (SO_RCVBUF %d bytes, batch %u%s)\n", s->opt.listen.text,
            source ? " from " : "", source ? source->text : "", s->rx.rcvbuf_bytes, s->rx.batch,
            s->rx.gro ? ", GRO" : ", no GRO");
    if (s->opt.forward_position) {
        bcd_addr pos_source;
        if (source) {
            pos_source = *source;
            bcd_set_port(&pos_source, 0);  /* the sensor's address; position packets have their own port */
        }
        if (bcd_rx_open(&s->rx_pos, &s->opt.position_listen, 32, 0, 1u << 20, 0.1, source ? &pos_source : NULL,
                        s->opt.multicast_ifindex) != 0)
            return 1;
        s->have_pos = 1;
        bcd_log(LOG_INFO, "beamcald: position packets from %s forwarded to port %u\n",
                s->opt.position_listen.text, s->opt.position_port);
    }
    notify_status(s, "READY=1\n");  /* socket bound, table loaded */
    for (;;) {
        if (housekeeping(s))
            break;
        if (!s->have_pos) {
            int n = bcd_rx_recv_batch(&s->rx, s->opt.max_wait_us, s->msgs, &s->c);
            if (n > 0)
                handle_batch(s, n);
            if (s->opt.hold_us && n > 0 && (unsigned)n < s->rx.batch) {
                struct timespec hold = {0, (long)s->opt.hold_us * 1000};
                nanosleep(&hold, NULL);  /* let packets queue up: one wake-up for several */
            }
            continue;
        }
        struct pollfd fds[2] = {{s->rx.fd, POLLIN, 0}, {s->rx_pos.fd, POLLIN, 0}};
        if (poll(fds, 2, 100) <= 0)
            continue;
        if (fds[1].revents & POLLIN) {
            int n = bcd_rx_recv(&s->rx_pos, MSG_DONTWAIT, s->msgs, &s->c);
            if (n > 0)
                forward_position(s, n);
        }
        if (fds[0].revents & POLLIN) {
            int n = bcd_rx_recv(&s->rx, MSG_DONTWAIT, s->msgs, &s->c);
            if (n > 0)
                handle_batch(s, n);
        }
    }
    /* what the kernel already queued is corrected and sent too, so that the final stats account
     * for it (bounded: 0.5 s, in case a sender keeps the queue full) */
    uint64_t drain_end = now_ns(CLOCK_MONOTONIC) + 500000000u;
    for (int guard = 0; guard < 100000 && now_ns(CLOCK_MONOTONIC) < drain_end; guard++) {
        int n = bcd_rx_recv(&s->rx, MSG_DONTWAIT, s->msgs, &s->c);
        if (n <= 0)
            break;
        handle_batch(s, n);
    }
    /* anything still queued after that is read and counted, not corrected */
    drain_end = now_ns(CLOCK_MONOTONIC) + 500000000u;
    for (int guard = 0; guard < 100000 && now_ns(CLOCK_MONOTONIC) < drain_end; guard++) {
        int n = bcd_rx_recv(&s->rx, MSG_DONTWAIT, s->msgs, &s->c);
        if (n <= 0)
            break;
        s->c.dropped_at_exit += (uint64_t)n;
    }
    flush(s);
    return 0;
}

static void sleep_until(uint64_t target_mono_ns)
{
    struct timespec ts = {(time_t)(target_mono_ns / 1000000000u), (long)(target_mono_ns % 1000000000u)};
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);  /* EINTR: housekeeping decides */
}

static int run_pcap(daemon_state *s)
{
    char err[BC_PCAP_ERRBUF_SIZE] = "";
    bc_pcap_reader *r = bc_pcap_open(s->opt.pcap_in, err);
    if (!r) {
        bcd_log(LOG_ERR, "beamcald: --pcap %s: %s\n", s->opt.pcap_in, err);
        return 1;
    }
    if (!s->opt.forward_position)
        bc_pcap_set_port_filter(r, BC_PKT_DATA_PORT);
    notify_status(s, "READY=1\n");  /* capture open, table loaded */
    int rc = 0, in_batch = 0;
    const bc_pcap_counters *pc = bc_pcap_get_counters(r);
    uint64_t first_ts = 0, start = now_ns(CLOCK_MONOTONIC);
    int have_first = 0;
    uint64_t other_port = 0;
    for (;;) {
        s->c.pcap_in_malformed = pc->malformed;
        if (housekeeping(s))
            break;
        const uint8_t *payload;
        size_t length;
        uint64_t ts;
        uint16_t port;
        int got = bc_pcap_next(r, &payload, &length, &ts, &port);
        if (got == 0)
            break;
        if (got < 0) {
            bcd_log(LOG_ERR, "beamcald: --pcap %s: %s\n", s->opt.pcap_in, bc_pcap_error(r));
            rc = 1;
            break;
        }
        if (!have_first) {
            have_first = 1;
            first_ts = ts;
        }
        if (s->opt.speed > 0 && ts > first_ts) {
            uint64_t target = start + (uint64_t)((double)(ts - first_ts) / s->opt.speed);
            if (target > now_ns(CLOCK_MONOTONIC) + 20000u) {
                flush(s);
                in_batch = 0;
                for (int guard = 0; guard < 1000 && !g_stop && now_ns(CLOCK_MONOTONIC) < target; guard++)
                    sleep_until(target);
            }
        }
        if (port == BC_PKT_POSITION_PORT && s->opt.forward_position) {
            bcd_rx_msg m = {payload, length, ts, 0};
            s->msgs[0] = m;
            forward_position(s, 1);
            continue;
        }
        if (port != BC_PKT_DATA_PORT) {
            other_port++;  /* the reader passes every port through when positions are forwarded */
            continue;
        }
        process(s, payload, length, ts, now_ns(CLOCK_REALTIME));
        if (++in_batch == 64) {
            flush(s);
            in_batch = 0;
        }
    }
    flush(s);
    s->c.pcap_in_frames = pc->frames;
    s->c.pcap_in_skipped = pc->skipped + other_port;
    s->c.pcap_in_malformed = pc->malformed;
    bc_pcap_close(r);
    return rc;
}

static int alloc_points(bc_points *p)
{
    size_t n = BC_PKT_POINTS_PER_PACKET;
    memset(p, 0, sizeof *p);
    p->x_m = aligned_alloc(64, n * sizeof(float));
    p->y_m = aligned_alloc(64, n * sizeof(float));
    p->z_m = aligned_alloc(64, n * sizeof(float));
    p->intensity = aligned_alloc(64, n);
    p->laser_id = aligned_alloc(64, n);
    p->time_offset_100ns = aligned_alloc(64, n * sizeof(uint16_t));
    p->capacity = n;
    return p->x_m && p->y_m && p->z_m && p->intensity && p->laser_id && p->time_offset_100ns ? 0 : -1;
}

/* what the monitor needs besides the points: block, encoder angle, raw range */
static int alloc_monitor_points(bc_points *p)
{
    size_t n = BC_PKT_POINTS_PER_PACKET;
    p->azimuth_cdeg = aligned_alloc(64, n * sizeof(uint16_t));
    p->range_raw = aligned_alloc(64, n * sizeof(uint16_t));
    p->block = aligned_alloc(64, 64 * ((n + 63) / 64));
    return p->azimuth_cdeg && p->range_raw && p->block ? 0 : -1;
}

int main(int argc, char **argv)
{
    daemon_state *s = &S;
    s->rx.fd = s->rx_pos.fd = -1;
    int prc = bcd_parse_options(argc, argv, &s->opt);
    if (prc)
        return prc == 1 ? 0 : prc == 3 ? 1 : 2;
    setvbuf(stdout, NULL, _IOLBF, 0);
    const int trc = bcd_tables_init(&s->tables, s->opt.table_path, s->opt.kernel_path);
    if (trc != 0) {
        if (trc == -1)
            bcd_log(LOG_ERR, "beamcald: out of memory\n");
        return 1;
    }
    s->tables.origin = s->opt.table_origin;
    if (bcd_tables_load(&s->tables, s->opt.check_config ? "check" : "start") != 0) {
        bcd_log(LOG_ERR, "beamcald: %s\n", s->opt.check_config ? "configuration refused: the table is not valid"
                                                                : "refusing to start without a valid table");
        bcd_tables_free(&s->tables);
        return 1;
    }
    if (s->opt.check_config) {
        printf("%sbeamcald: configuration OK%s%s: table %s (id %08x), %s %s%s%s, %zu forward destination(s)%s%s\n",
               bcd_log_prefix(stdout, LOG_INFO), s->opt.config_path ? " in " : "", s->opt.config_path ? s->opt.config_path : "", s->opt.table_path,
               bc_kernel_table_id(bcd_tables_active(&s->tables)), s->opt.pcap_in ? "pcap" : "listen",
               s->opt.pcap_in ? s->opt.pcap_in : s->opt.listen.text, s->opt.have_source ? " from " : "",
               s->opt.have_source ? s->opt.source.text : "", s->opt.forward_count,
               s->opt.can_iface ? ", CAN " : "", s->opt.can_iface ? s->opt.can_iface : "");
        bcd_tables_free(&s->tables);
        return 0;
    }
    bcd_notify_init(&s->notify);
    bcd_log(LOG_INFO, "beamcald %s: starting%s%s\n", BC_VERSION_STRING, s->opt.config_path ? " with --config " : "",
            s->opt.config_path ? s->opt.config_path : "");
    size_t max_points = bc_stream_points_per_datagram(s->opt.datagram_bytes);
    size_t slots = (s->opt.batch * BC_PKT_POINTS_PER_PACKET) / max_points + 8;
    if (slots > BCD_MAX_BATCH)
        slots = BCD_MAX_BATCH;
    uint8_t *arena = aligned_alloc(64, ((slots * s->opt.datagram_bytes + 63) / 64) * 64);
    uint32_t *lengths = calloc(slots, sizeof *lengths);
    if (!arena || !lengths || alloc_points(&s->pts) != 0 ||
        bc_stream_encoder_init(&s->enc, arena, lengths, slots, s->opt.datagram_bytes, 0) != BC_OK) {
        bcd_log(LOG_ERR, "beamcald: out of memory\n");
        return 1;
    }
    memset(arena, 0, slots * s->opt.datagram_bytes);
    if (bcd_tx_open(&s->tx, s->opt.forward, s->opt.forward_count, 0, s->opt.gso, s->opt.datagram_bytes,
                    s->opt.multicast_ttl, s->opt.multicast_ifindex) != 0)
        return 1;
    if (s->opt.forward_position &&
        bcd_tx_open(&s->tx_pos, s->opt.forward, s->opt.forward_count, s->opt.position_port, 0, 512,
                    s->opt.multicast_ttl, s->opt.multicast_ifindex) != 0)
        return 1;
    if (s->opt.pcap_out) {
        s->pcap_out = bcd_pcap_out_open(s->opt.pcap_out, s->opt.forward_count ? &s->opt.forward[0] : NULL);
        if (!s->pcap_out)
            return 1;
    }
    if (s->opt.can_iface) {
        char why[256] = "";
        if (bcd_can_open(&s->can, s->opt.can_iface, now_ns(CLOCK_MONOTONIC), why, sizeof why) != 0) {
            bcd_log(LOG_ERR, "beamcald: --can %s: %s\n", s->opt.can_iface, why);
            return 1;
        }
        s->have_can = 1;
        bcd_log(LOG_INFO, "beamcald: CAN status on %s every %g s\n", s->opt.can_iface, s->opt.can_interval_s);
    }
    for (size_t i = 0; i < s->opt.forward_count; i++)
        bcd_log(LOG_INFO, "beamcald: forwarding to %s (%zu-byte datagrams, %zu points%s)\n", s->opt.forward[i].text,
                s->opt.datagram_bytes, max_points, s->tx.max_segments > 1 ? ", UDP GSO" : "");

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;  /* no SA_RESTART: a blocked receive returns */
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGHUP, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    if (s->opt.realtime) {
        struct sched_param sp = {.sched_priority = (int)s->opt.realtime};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0)
            bcd_log(LOG_WARNING, "beamcald: --realtime %u: %s (normal scheduling)\n", s->opt.realtime, strerror(errno));
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0)
            bcd_log(LOG_WARNING, "beamcald: mlockall: %s\n", strerror(errno));
    }
    if (bcd_monitor_open(&s->monitor, s->opt.table_path, bc_kernel_table_id(bcd_tables_active(&s->tables)),
                         s->opt.monitor_mode, s->opt.monitor_decimation, s->opt.evidence_dir) != 0 ||
        (s->monitor.enabled && alloc_monitor_points(&s->pts) != 0)) {
        bcd_log(LOG_ERR, "beamcald: monitor: cannot start\n");
        return 1;
    }
    s->start_ns = s->last_stats_ns = s->last_watch_ns = now_ns(CLOCK_MONOTONIC);
    s->can.last_publish_ns = s->start_ns;
    int rc = s->opt.pcap_in ? run_pcap(s) : run_network(s);
    if (bcd_pcap_out_close(s->pcap_out, &s->c) != 0 && rc == 0)
        rc = 1;
    s->pcap_out = NULL;
    bcd_monitor_finish(&s->monitor);  /* the last window judged, its lines logged */
    print_stats(s, "final");
    bcd_monitor_close(&s->monitor);
    bcd_notify_send(&s->notify, "STOPPING=1");
    bcd_notify_close(&s->notify);
    if (g_stop)
        bcd_log(LOG_INFO, "beamcald: %s, exiting\n", g_stop == SIGINT ? "SIGINT" : "SIGTERM");
    bcd_tx_close(&s->tx);
    bcd_tx_close(&s->tx_pos);
    if (s->have_can)
        bcd_can_close(&s->can);
    bcd_rx_close(&s->rx);
    if (s->have_pos)
        bcd_rx_close(&s->rx_pos);
    bcd_tables_free(&s->tables);
    free(arena);
    free(lengths);
    free(s->pts.x_m); free(s->pts.y_m); free(s->pts.z_m);
    free(s->pts.intensity); free(s->pts.laser_id); free(s->pts.time_offset_100ns);
    free(s->pts.azimuth_cdeg); free(s->pts.range_raw); free(s->pts.block);
    return rc;
}
