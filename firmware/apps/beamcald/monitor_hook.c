/* beamcald's calibration health monitor hook (see monitor_hook.h). */
#define _GNU_SOURCE
#include "monitor_hook.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "beamcal/bc_protocol.h"
#include "notify.h"

#ifdef BEAMCALD_MONITOR
#include "beamcal/bc_monitor.h"
#include "beamcal/bc_table.h"

#define RAD2DEG (180.0 / 3.14159265358979323846)

static bc_monitor *create_monitor(const char *table_path, int sync, int decimation)
{
    FILE *f = fopen(table_path, "rb");
    if (!f) {
        bcd_log(LOG_ERR, "beamcald: monitor: %s: %s\n", table_path, strerror(errno));
        return NULL;
    }
    long size = fseek(f, 0, SEEK_END) == 0 ? ftell(f) : -1;
    uint8_t *buf = size > 0 && size < (1l << 24) ? malloc((size_t)size) : NULL;
    size_t n = buf && fseek(f, 0, SEEK_SET) == 0 ? fread(buf, 1, (size_t)size, f) : 0;
    fclose(f);
    static bc_table table;
    bc_table_diagnostic diag;
    bc_monitor *mon = NULL;
    const int parsed = n > 0 && bc_table_parse(buf, n, &table, &diag) == BC_OK;
    free(buf);
    bc_monitor_config cfg;
    bc_monitor_default_config(&cfg);
    if (decimation > 0)
        cfg.decimation = decimation;
    if (!parsed || bc_monitor_create(&table, &cfg, NULL, &mon) != BC_OK || (!sync && bc_monitor_start(mon) != BC_OK)) {
        bcd_log(LOG_ERR, "beamcald: monitor: cannot start on %s\n", table_path);
        bc_monitor_destroy(mon);
        return NULL;
    }
    return mon;
}

static void reset_states(bcd_monitor *m)
{
    memset(m->laser_state, BC_MONITOR_NO_DATA, sizeof m->laser_state);
    m->common_state = m->state = BC_MONITOR_NO_DATA;
    m->windows_seen = 0;
}

/* The monitor's settings: the options (--monitor, --monitor-decimation, --evidence-dir, or the
 * same keys in the --config file) where given, else the environment variables of the first
 * version, kept as aliases: BEAMCALD_MONITOR=1|sync|0, BEAMCALD_MONITOR_DECIMATION=N,
 * BEAMCALD_EVIDENCE_DIR=DIR. mode: -1 (unset), 0 off, 1 own thread, 2 sync. */
static int monitor_mode_of(int mode)
{
    if (mode >= 0)
        return mode;
    const char *on = getenv("BEAMCALD_MONITOR");
    if (!on || !on[0] || strcmp(on, "0") == 0 || strcmp(on, "off") == 0)
        return 0;
    return strcmp(on, "sync") == 0 ? 2 : 1;
}

int bcd_monitor_open(bcd_monitor *m, const char *table_path, uint32_t table_id, int mode, unsigned decimation,
                     const char *evidence_dir)
{
    memset(m, 0, sizeof *m);
    mode = monitor_mode_of(mode);
    m->enabled = mode != 0;
    if (!m->enabled)
        return 0;
    m->sync = mode == 2;
    const char *dec = getenv("BEAMCALD_MONITOR_DECIMATION");   /* 1: a capture decimated already */
    m->decimation = decimation ? (int)decimation : dec ? atoi(dec) : 0;
    const char *dir = evidence_dir ? evidence_dir : getenv("BEAMCALD_EVIDENCE_DIR");
    if (dir && strlen(dir) < sizeof m->evidence_dir)
        strcpy(m->evidence_dir, dir);
    m->ring = malloc((size_t)BCD_MONITOR_EVIDENCE_PACKETS * BC_PKT_PACKET_BYTES);
    m->ring_ns = calloc(BCD_MONITOR_EVIDENCE_PACKETS, sizeof *m->ring_ns);
    m->ring_len = calloc(BCD_MONITOR_EVIDENCE_PACKETS, sizeof *m->ring_len);
    if (!m->ring || !m->ring_ns || !m->ring_len) {
        bcd_log(LOG_ERR, "beamcald: monitor: out of memory\n");
        return -1;
    }
    m->mon = create_monitor(table_path, m->sync, m->decimation);
    if (!m->mon)
        return -1;
    m->table_id = table_id;
    reset_states(m);
    bcd_log(LOG_INFO, "beamcald: monitor on%s (table id %08x), evidence %s%s\n", m->sync ? ", in the point path (sync)" : "", table_id,
            m->evidence_dir[0] ? "in " : "off (no --evidence-dir)", m->evidence_dir);
    return 0;
}

void bcd_monitor_reload(bcd_monitor *m, const char *table_path, uint32_t table_id)
{
    if (!m->enabled)
        return;
    bc_monitor_destroy(m->mon);     /* joins its thread; its queue is drained first */
    m->mon = create_monitor(table_path, m->sync, m->decimation);
    m->table_id = table_id;
    reset_states(m);
    bcd_log(LOG_INFO, "beamcald: monitor restarted on the new table (id %08x)\n", table_id);
}

void bcd_monitor_packet(bcd_monitor *m, const uint8_t *raw, size_t length, const bc_points *pts, uint64_t rx_ns)
{
    if (!m->mon)
        return;
    if (length == BC_PKT_PACKET_BYTES) {
        memcpy(m->ring + m->ring_head * BC_PKT_PACKET_BYTES, raw, length);
        m->ring_ns[m->ring_head] = rx_ns;
        m->ring_len[m->ring_head] = (uint16_t)length;
        m->ring_head = (m->ring_head + 1) % BCD_MONITOR_EVIDENCE_PACKETS;
        if (m->ring_count < BCD_MONITOR_EVIDENCE_PACKETS)
            m->ring_count++;
    }
    (void)bc_monitor_offer(m->mon, pts, (double)rx_ns * 1e-9);
    if (m->sync)
        bc_monitor_process(m->mon, 0);
}

void bcd_monitor_finish(bcd_monitor *m)
{
    if (!m->mon)
        return;
    bc_monitor_stop(m->mon);         /* joins the thread (a no-op in sync mode) */
    bc_monitor_process(m->mon, 0);   /* this thread is the consumer now */
    bc_monitor_flush(m->mon);
    bcd_monitor_tick(m, 0, NULL, 0);
}

static void put16be(uint8_t *p, unsigned v) { p[0] = (uint8_t)(v >> 8); p[1] = (uint8_t)v; }

/* The ring as a pcap of UDP/IPv4 frames to port 2368 (what beamcal-monitor and the calibrator read). */
static int write_pcap(const bcd_monitor *m, const char *path)
{
    FILE *f = fopen(path, "wb");
    if (!f)
        return -1;
    const uint32_t header[6] = {0xa1b2c3d4u, 0x00040002u, 0, 0, 65535, 1};
    int ok = fwrite(header, sizeof header, 1, f) == 1;
    size_t first = (m->ring_head + BCD_MONITOR_EVIDENCE_PACKETS - m->ring_count) % BCD_MONITOR_EVIDENCE_PACKETS;
    for (size_t k = 0; k < m->ring_count && ok; k++) {
        const size_t i = (first + k) % BCD_MONITOR_EVIDENCE_PACKETS;
        const size_t len = m->ring_len[i];
        uint8_t frame[14 + 20 + 8];
        memset(frame, 0, sizeof frame);
        frame[12] = 0x08;                                   /* IPv4 */
        frame[14] = 0x45;
        put16be(frame + 16, (unsigned)(20 + 8 + len));
        frame[22] = 64;
        frame[23] = 17;                                     /* UDP */
        const uint8_t src[4] = {192, 168, 1, 201}, dst[4] = {255, 255, 255, 255};
        memcpy(frame + 26, src, 4);
        memcpy(frame + 30, dst, 4);
        uint32_t sum = 0;
        for (int j = 14; j < 34; j += 2)
            sum += (uint32_t)frame[j] << 8 | frame[j + 1];
        while (sum >> 16)
            sum = (sum & 0xffffu) + (sum >> 16);
        put16be(frame + 24, ~sum & 0xffffu);
        put16be(frame + 34, BC_PKT_DATA_PORT);
        put16be(frame + 36, BC_PKT_DATA_PORT);
        put16be(frame + 38, (unsigned)(8 + len));
        const uint32_t rec[4] = {(uint32_t)(m->ring_ns[i] / 1000000000u), (uint32_t)(m->ring_ns[i] % 1000000000u / 1000u),
                                 (uint32_t)(sizeof frame + len), (uint32_t)(sizeof frame + len)};
        ok = fwrite(rec, sizeof rec, 1, f) == 1 && fwrite(frame, sizeof frame, 1, f) == 1 &&
             fwrite(m->ring + i * BC_PKT_PACKET_BYTES, len, 1, f) == 1;
    }
    return fclose(f) == 0 && ok ? 0 : -1;
}

static void laser_json(FILE *f, const bc_monitor_laser *l)
{
    fprintf(f, "{\"laser\":%d,\"state\":\"%s\",\"statistic\":%.2f,\"worst_parameter\":\"%s\","
               "\"delta_deg\":%.5f,\"beta_deg\":%.5f,\"D_m\":%.5f,\"s\":%.6f}",
            l->laser, bc_monitor_state_name(l->state), l->statistic, bc_monitor_parameter_name(l->worst_parameter),
            l->estimate[0] * RAD2DEG, l->estimate[1] * RAD2DEG, l->estimate[2], l->estimate[3]);
}

/* the per-laser objects of a JSON array, comma-separated (the brackets are the caller's) */
static void lasers_json(FILE *f, bc_monitor *mon)
{
    const int n = bc_monitor_laser_count(mon);
    int written = 0;
    for (int l = 0; l < n; l++) {
        bc_monitor_laser out;
        if (bc_monitor_get_laser(mon, l, &out) != BC_OK)
            continue;
        if (written++)
            fputc(',', f);
        laser_json(f, &out);
    }
}

static int write_estimates(bcd_monitor *m, const char *path, const bc_monitor_summary *s, const char *why)
{
    FILE *f = fopen(path, "w");
    if (!f)
        return -1;
    fprintf(f, "{\"why\":\"%s\",\"table_id\":\"%08x\",\"state\":\"%s\",\"worst_laser\":%d,\"windows\":%llu,"
               "\"common\":{\"state\":\"%s\",\"delta_deg\":%.5f,\"sigma_deg\":%.5f,\"statistic\":%.2f},\"lasers\":[",
            why, m->table_id, bc_monitor_state_name(s->state), s->worst_laser, (unsigned long long)s->windows,
            bc_monitor_state_name(s->common_state), s->common_delta_rad * RAD2DEG, s->common_delta_sigma_rad * RAD2DEG,
            s->common_statistic);
    lasers_json(f, m->mon);
    fputs("]}\n", f);
    return fclose(f) == 0 ? 0 : -1;
}

static void evidence(bcd_monitor *m, const bc_monitor_summary *s, const char *who)
{
    if (!m->evidence_dir[0])
        return;
    char base[1200], path[1300];
    const uint64_t t = m->ring_count ? m->ring_ns[(m->ring_head + BCD_MONITOR_EVIDENCE_PACKETS - 1) %
                                                  BCD_MONITOR_EVIDENCE_PACKETS] : 0;
    snprintf(base, sizeof base, "%s/evidence-%llu-%s", m->evidence_dir, (unsigned long long)(t / 1000000u), who);
    snprintf(path, sizeof path, "%s.pcap", base);
    int rc = write_pcap(m, path);
    snprintf(path, sizeof path, "%s.json", base);
    rc |= write_estimates(m, path, s, who);
    if (rc == 0) {
        m->evidence_written++;
        bcd_log(LOG_NOTICE, "beamcald: monitor evidence %s.{pcap,json} (%zu packets)\n", base, m->ring_count);
    } else {
        m->evidence_failed++;
        bcd_log(LOG_ERR, "beamcald: monitor evidence %s: %s\n", base, strerror(errno));
    }
}

void bcd_monitor_tick(bcd_monitor *m, uint64_t now_ns, const bc_can_transport *can, uint64_t can_interval_ns)
{
    if (!m->mon)
        return;
    bc_monitor_summary s;
    if (bc_monitor_get_summary(m->mon, &s) != BC_OK)
        return;
    if (s.windows != m->windows_seen) {          /* a window closed: compare the states */
        m->windows_seen = s.windows;
        const int n = bc_monitor_laser_count(m->mon);
        for (int l = 0; l < n && l < 64; l++) {
            bc_monitor_laser out;
            if (bc_monitor_get_laser(m->mon, l, &out) != BC_OK || out.state == m->laser_state[l])
                continue;
            if (m->laser_state[l] == BC_MONITOR_NO_DATA && out.state == BC_MONITOR_OK) {
                m->laser_state[l] = BC_MONITOR_OK;      /* first judged and ok: no line */
                continue;
            }
            bcd_log(out.state == BC_MONITOR_STALE ? LOG_WARNING : LOG_NOTICE,
                    "beamcald: monitor laser %d %s -> %s (%s, statistic %.1f; delta %+.4f deg, beta %+.4f deg, "
                    "D %+.1f mm, s %+.3f %%)\n", l, bc_monitor_state_name((bc_monitor_state)m->laser_state[l]),
                    bc_monitor_state_name(out.state), bc_monitor_parameter_name(out.worst_parameter), out.statistic,
                    out.estimate[0] * RAD2DEG, out.estimate[1] * RAD2DEG, out.estimate[2] * 1e3, out.estimate[3] * 1e2);
            m->state_changes++;
            const int turned_stale = out.state == BC_MONITOR_STALE;
            m->laser_state[l] = (uint8_t)out.state;
            if (turned_stale) {
                char who[32];
                snprintf(who, sizeof who, "laser%d", l);
                evidence(m, &s, who);
            }
        }
        if (s.common_state != m->common_state) {
            bcd_log(s.common_state == BC_MONITOR_STALE ? LOG_WARNING : LOG_NOTICE,
                    "beamcald: monitor common mode %s -> %s (delta %+.4f deg +- %.4f, statistic %.1f)\n",
                    bc_monitor_state_name((bc_monitor_state)m->common_state), bc_monitor_state_name(s.common_state),
                    s.common_delta_rad * RAD2DEG, s.common_delta_sigma_rad * RAD2DEG, s.common_statistic);
            m->state_changes++;
            m->common_state = (uint8_t)s.common_state;
            if (s.common_state == BC_MONITOR_STALE)
                evidence(m, &s, "common");
        }
        m->state = (uint8_t)s.state;
    }
    if (can && can->send && now_ns - m->last_can_ns >= can_interval_ns) {
        m->last_can_ns = now_ns;
        bc_can_frame frame;
        if (bc_monitor_encode_can(&s, m->can_counter, &frame) == BC_OK) {
            m->can_counter = (uint8_t)((m->can_counter + 1u) & 0x0Fu);
            if (can->send(can->context, &frame) == BC_OK)
                m->can_frames_sent++;
            else
                m->can_send_errors++;
        }
    }
}

void bcd_monitor_stats_json(bcd_monitor *m, FILE *out)
{
    if (!m->mon)
        return;
    bc_monitor_summary s;
    if (bc_monitor_get_summary(m->mon, &s) != BC_OK)
        return;
    fprintf(out, ",\"monitor\":{\"state\":\"%s\",\"worst_laser\":%d,\"worst_parameter\":\"%s\",\"worst_statistic\":%.2f,"
                 "\"suspect_lasers\":%d,\"stale_lasers\":%d,\"windows\":%llu,\"packets_pushed\":%llu,"
                 "\"packets_dropped\":%llu,\"packets_processed\":%llu,\"state_changes\":%llu,\"evidence_written\":%llu,"
                 "\"evidence_failed\":%llu,\"can_frames_sent\":%llu,\"can_send_errors\":%llu,"
                 "\"common\":{\"state\":\"%s\",\"delta_deg\":%.5f,\"statistic\":%.2f},\"lasers\":[",
            bc_monitor_state_name(s.state), s.worst_laser, bc_monitor_parameter_name(s.worst_parameter),
            s.worst_statistic, s.suspect_lasers, s.stale_lasers, (unsigned long long)s.windows,
            (unsigned long long)s.packets_pushed, (unsigned long long)s.packets_dropped,
            (unsigned long long)s.packets_processed, (unsigned long long)m->state_changes,
            (unsigned long long)m->evidence_written, (unsigned long long)m->evidence_failed,
            (unsigned long long)m->can_frames_sent, (unsigned long long)m->can_send_errors,
            bc_monitor_state_name(s.common_state), s.common_delta_rad * RAD2DEG, s.common_statistic);
    lasers_json(out, m->mon);
    fputs("]}", out);
}

void bcd_monitor_close(bcd_monitor *m)
{
    bc_monitor_destroy(m->mon);
    m->mon = NULL;
    free(m->ring);
    free(m->ring_ns);
    free(m->ring_len);
    m->ring = NULL;
    m->ring_ns = NULL;
    m->ring_len = NULL;
}

#else  /* built without the monitor */

int bcd_monitor_open(bcd_monitor *m, const char *table_path, uint32_t table_id, int mode, unsigned decimation,
                     const char *evidence_dir)
{
    (void)table_path;
    (void)table_id;
    (void)decimation;
    (void)evidence_dir;
    memset(m, 0, sizeof *m);
    const char *on = getenv("BEAMCALD_MONITOR");
    if (mode > 0 || (mode < 0 && on && on[0] && strcmp(on, "0") != 0 && strcmp(on, "off") != 0))
        bcd_log(LOG_WARNING, "beamcald: the monitor was asked for, but this build has none (BEAMCAL_MONITOR off)\n");
    return 0;
}
void bcd_monitor_reload(bcd_monitor *m, const char *table_path, uint32_t table_id)
{
    (void)m; (void)table_path; (void)table_id;
}
void bcd_monitor_packet(bcd_monitor *m, const uint8_t *raw, size_t length, const bc_points *pts, uint64_t rx_ns)
{
    (void)m; (void)raw; (void)length; (void)pts; (void)rx_ns;
}
void bcd_monitor_tick(bcd_monitor *m, uint64_t now_ns, const bc_can_transport *can, uint64_t can_interval_ns)
{
    (void)m; (void)now_ns; (void)can; (void)can_interval_ns;
}
void bcd_monitor_stats_json(bcd_monitor *m, FILE *out)
{
    (void)m; (void)out;
}
void bcd_monitor_finish(bcd_monitor *m)
{
    (void)m;
}
void bcd_monitor_close(bcd_monitor *m)
{
    (void)m;
}

#endif
