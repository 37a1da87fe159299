/* beamcald accounting. */
#include "stats.h"

#include <string.h>

#define HOUR_US 3600000000u

void bcd_rotation_update(bcd_rotation *r, uint16_t rotation, uint32_t gps_us, bcd_counters *c)
{
    if (!r->have_prev) {
        r->have_prev = 1;
        r->prev = rotation;
        r->prev_gps_us = gps_us;
        return;
    }
    uint32_t step = ((uint32_t)rotation + BC_PKT_ROTATION_UNITS_PER_REV - r->prev) % BC_PKT_ROTATION_UNITS_PER_REV;
    const uint32_t gps_step = (uint32_t)(((uint64_t)gps_us + HOUR_US - r->prev_gps_us) % HOUR_US);
    r->prev = rotation;
    r->prev_gps_us = gps_us;
    /* rpm pairs rotation with sensor time; a jump of the clock (or a long gap) is left out */
    if (gps_step < 1000000u) {
        c->rotation_cdeg += step;
        c->sensor_time_us += gps_step;
    }
    if (step == 0)
        return;  /* stopped head or duplicate */
    if (r->samples >= 8 && step > 1.5 * r->step_avg + 2.0) {
        /* a gap: count it, estimate the missing packets, do not learn from it */
        c->rotation_gaps++;
        double missing = (double)step / r->step_avg - 1.0;
        c->missing_packets += missing > 0.5 ? (uint64_t)(missing + 0.5) : 1u;
        return;
    }
    r->step_avg = r->samples == 0 ? step : r->step_avg + ((double)step - r->step_avg) / 16.0;
    if (r->samples < 1000000u)
        r->samples++;
}

double bcd_rpm(const bcd_counters *now, const bcd_counters *before)
{
    const uint64_t us = now->sensor_time_us - before->sensor_time_us;
    if (us == 0)
        return 0.0;
    return (double)(now->rotation_cdeg - before->rotation_cdeg) / BC_PKT_ROTATION_UNITS_PER_REV /
           ((double)us * 1e-6) * 60.0;
}

void bcd_latency_add(bcd_latency *l, uint64_t ns)
{
    uint64_t us = ns / 1000u;
    l->bucket[us < BCD_LAT_BUCKETS ? us : BCD_LAT_BUCKETS]++;
    l->count++;
    if (ns > l->max_ns)
        l->max_ns = ns;
}

double bcd_latency_percentile(const bcd_latency *l, double p)
{
    if (l->count == 0)
        return 0.0;
    uint64_t rank = (uint64_t)(p * (double)l->count);
    if (rank >= l->count)
        rank = l->count - 1;
    uint64_t seen = 0;
    for (unsigned i = 0; i <= BCD_LAT_BUCKETS; i++) {
        seen += l->bucket[i];
        if (seen > rank) {
            /* the bucket's upper edge, but never above the largest sample seen */
            const double max_us = (double)l->max_ns / 1000.0;
            return i < BCD_LAT_BUCKETS && (double)(i + 1) < max_us ? (double)(i + 1) : max_us;
        }
    }
    return (double)l->max_ns / 1000.0;
}

void bcd_latency_merge(bcd_latency *into, const bcd_latency *from)
{
    for (unsigned i = 0; i <= BCD_LAT_BUCKETS; i++)
        into->bucket[i] += from->bucket[i];
    into->count += from->count;
    if (from->max_ns > into->max_ns)
        into->max_ns = from->max_ns;
}

void bcd_latency_clear(bcd_latency *l)
{
    memset(l, 0, sizeof *l);
}

static void json_string(FILE *out, const char *s)
{
    fputc('"', out);
    for (; s && *s; s++) {
        unsigned char ch = (unsigned char)*s;
        if (ch == '"' || ch == '\\')
            fprintf(out, "\\%c", ch);
        else if (ch < 0x20)
            fprintf(out, "\\u%04x", ch);
        else
            fputc(ch, out);
    }
    fputc('"', out);
}

void bcd_stats_print(FILE *out, const char *kind, double uptime_s, double interval_s,
                     const bcd_counters *c, const bcd_counters *p, const bcd_latency *il,
                     const bcd_latency *tl, uint32_t table_id, const char *table_path,
                     const char *kernel_path, const bcd_gps_time *g,
                     void (*extra)(void *context, FILE *out), void *extra_context)
{
    const uint64_t *m = c->correct.malformed;
    uint64_t malformed_total = 0;
    for (int i = 0; i < BC_STATUS_COUNT; i++)
        malformed_total += m[i];
    uint64_t other = malformed_total;
#define BCD_NOT_OTHER(id, name, status) other -= m[status];
    BC_PKT_REJECT_REASONS(BCD_NOT_OTHER)
#undef BCD_NOT_OTHER
    double dt = interval_s > 1e-9 ? interval_s : 1e-9;
    double pkt_rate = (double)(c->correct.packets - p->correct.packets) / dt;
    double rpm = bcd_rpm(c, p);
    fprintf(out, "{\"type\":\"%s\",\"uptime_s\":%.3f,\"interval_s\":%.3f", kind, uptime_s, interval_s);
    fprintf(out, ",\"datagrams_in\":%llu,\"bytes_in\":%llu,\"packets_in\":%llu,\"points_in\":%llu",
            (unsigned long long)c->datagrams_in, (unsigned long long)c->bytes_in,
            (unsigned long long)c->correct.packets, (unsigned long long)c->correct.points);
    fprintf(out, ",\"no_return\":%llu,\"disabled_laser\":%llu",
            (unsigned long long)c->correct.no_return, (unsigned long long)c->correct.disabled_laser);
    /* the reject-reason names of protocol/protocol.json (bc_protocol.h), as the Python reader's */
    fprintf(out, ",\"malformed\":{");
#define BCD_REASON(id, name, status) fprintf(out, "\"%s\":%llu,", name, (unsigned long long)m[status]);
    BC_PKT_REJECT_REASONS(BCD_REASON)
#undef BCD_REASON
    fprintf(out, "\"other\":%llu}", (unsigned long long)other);
    fprintf(out, ",\"dropped_at_exit\":%llu,\"source_mismatch\":%llu", (unsigned long long)c->dropped_at_exit,
            (unsigned long long)c->source_mismatch);
    fprintf(out, ",\"malformed_total\":%llu,\"kernel_drops\":%llu,\"rotation_gaps\":%llu,\"missing_packets\":%llu",
            (unsigned long long)malformed_total, (unsigned long long)c->kernel_drops,
            (unsigned long long)c->rotation_gaps, (unsigned long long)c->missing_packets);
    fprintf(out, ",\"datagrams_out\":%llu,\"points_out\":%llu,\"datagrams_sent\":%llu,\"points_sent\":%llu",
            (unsigned long long)c->datagrams_out, (unsigned long long)c->points_out,
            (unsigned long long)c->datagrams_sent, (unsigned long long)c->points_sent);
    fprintf(out, ",\"forward_send_errors\":%llu,\"forward_datagrams_dropped\":%llu,\"forward_points_dropped\":%llu",
            (unsigned long long)c->forward_send_errors, (unsigned long long)c->forward_datagrams_dropped,
            (unsigned long long)c->forward_points_dropped);
    fprintf(out, ",\"position_in\":%llu,\"position_forwarded\":%llu,\"position_dropped\":%llu",
            (unsigned long long)c->position_in, (unsigned long long)c->position_forwarded,
            (unsigned long long)c->position_dropped);
    fprintf(out, ",\"pcap_write_errors\":%llu", (unsigned long long)c->pcap_write_errors);
    fprintf(out, ",\"pcap_written\":%llu,\"pcap_in_frames\":%llu,\"pcap_in_skipped\":%llu,\"pcap_in_malformed\":%llu",
            (unsigned long long)c->pcap_written, (unsigned long long)c->pcap_in_frames,
            (unsigned long long)c->pcap_in_skipped, (unsigned long long)c->pcap_in_malformed);
    fprintf(out, ",\"packet_rate_hz\":%.1f,\"rpm\":%.1f,\"table_id\":\"%08x\",\"table_id_u32\":%u",
            pkt_rate, rpm, table_id, table_id);
    fprintf(out, ",\"table_reloads\":%llu,\"table_reload_failures\":%llu,\"table_path\":",
            (unsigned long long)c->table_reloads, (unsigned long long)c->table_reload_failures);
    json_string(out, table_path);
    fprintf(out, ",\"kernel_path\":");
    json_string(out, kernel_path);
    fprintf(out, ",\"receive_wakeups\":%llu,\"receive_gro\":%s", (unsigned long long)c->receive_wakeups,
            c->receive_gro ? "true" : "false");
    fprintf(out, ",\"can_frames_sent\":%llu,\"can_send_errors\":%llu", (unsigned long long)c->can_frames_sent,
            (unsigned long long)c->can_send_errors);
    /* sensor time: GPS status from the status bytes, the resolved time of the last packet and
     * how far it is from the reference clock (receive or capture time) */
    fprintf(out, ",\"gps_status\":\"%s\",\"gps_locked\":%s,\"gps_status_bytes\":%llu",
            bcd_gps_status_name(g->status), g->status == BCD_GPS_LOCKED ? "true" : "false",
            (unsigned long long)g->status_bytes);
    fprintf(out, ",\"time_jumps\":%llu,\"time_backward_steps\":%llu,\"hour_rollovers\":%llu",
            (unsigned long long)g->jumps, (unsigned long long)g->backward_steps,
            (unsigned long long)g->hour_rollovers);
    fprintf(out, ",\"sensor_time_first_ns\":%llu,\"sensor_time_last_ns\":%llu,\"sensor_minus_reference_ms\":%.3f",
            (unsigned long long)(g->have ? g->first_abs_ns : 0), (unsigned long long)(g->have ? g->last_abs_ns : 0),
            g->have ? (double)g->offset_ns * 1e-6 : 0.0);
    const bcd_latency *ls[2] = {il, tl};
    const char *names[2] = {"latency_us", "latency_total_us"};
    for (int k = 0; k < 2; k++) {
        const bcd_latency *l = ls[k];
        fprintf(out, ",\"%s\":{\"samples\":%llu,\"p50\":%.0f,\"p99\":%.0f,\"p999\":%.0f,\"max\":%.1f}",
                names[k], (unsigned long long)l->count, bcd_latency_percentile(l, 0.50),
                bcd_latency_percentile(l, 0.99), bcd_latency_percentile(l, 0.999), (double)l->max_ns / 1000.0);
    }
    if (extra)
        extra(extra_context, out);
    fputs("}\n", out);
    fflush(out);
}
