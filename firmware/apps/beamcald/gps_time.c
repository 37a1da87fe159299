/* Sensor time resolution and GPS status (see gps_time.h). */
#include "gps_time.h"

static uint64_t absdiff(uint64_t a, uint64_t b) { return a > b ? a - b : b - a; }

uint64_t bcd_gps_resolve_closest(uint32_t gps_us, uint64_t ref_ns)
{
    const uint64_t hour = ref_ns - ref_ns % BCD_HOUR_NS;
    const uint64_t past = (uint64_t)gps_us * 1000u;
    uint64_t best = hour + past;
    if (hour >= BCD_HOUR_NS && absdiff(hour - BCD_HOUR_NS + past, ref_ns) < absdiff(best, ref_ns))
        best = hour - BCD_HOUR_NS + past;
    if (absdiff(hour + BCD_HOUR_NS + past, ref_ns) < absdiff(best, ref_ns))
        best = hour + BCD_HOUR_NS + past;
    return best;
}

uint64_t bcd_gps_time_update(bcd_gps_time *g, uint32_t gps_us, uint64_t ref_ns)
{
    const uint64_t hour_us = BCD_HOUR_NS / 1000u;
    if (gps_us >= hour_us)
        gps_us %= (uint32_t)hour_us;  /* out of range from the sensor: still a time of the hour */
    uint64_t abs_ns;
    if (!g->have) {
        abs_ns = bcd_gps_resolve_closest(gps_us, ref_ns);
        g->first_abs_ns = abs_ns;
    } else {
        /* signed step of the sensor clock, the short way round the hour */
        uint64_t fwd = ((uint64_t)gps_us + hour_us - g->last_us) % hour_us;
        int64_t step_ns = fwd < hour_us / 2 ? (int64_t)(fwd * 1000u) : -(int64_t)((hour_us - fwd) * 1000u);
        int64_t ref_step = (int64_t)(ref_ns - g->last_ref_ns);
        int64_t disagree = step_ns - ref_step;
        if (disagree < 0)
            disagree = -disagree;
        if ((uint64_t)disagree > BCD_TIME_JUMP_NS) {
            g->jumps++;
            abs_ns = bcd_gps_resolve_closest(gps_us, ref_ns);
        } else {
            abs_ns = (uint64_t)((int64_t)g->last_abs_ns + step_ns);
            if (step_ns < 0)
                g->backward_steps++;
            else if (gps_us < g->last_us)
                g->hour_rollovers++;
        }
    }
    g->have = 1;
    g->last_us = gps_us;
    g->last_ref_ns = ref_ns;
    g->last_abs_ns = abs_ns;
    g->offset_ns = (int64_t)(abs_ns - ref_ns);
    return abs_ns;
}

void bcd_gps_status_update(bcd_gps_time *g, uint8_t status_type, uint8_t status_value)
{
    if (status_type != 'G')
        return;
    g->status_bytes++;
    switch (status_value) {
    case 0: g->status = BCD_GPS_NONE; break;
    case 'P': g->status = BCD_GPS_PPS; break;
    case 'V': g->status = BCD_GPS_NMEA; break;
    case 'A': g->status = BCD_GPS_LOCKED; break;
    default: g->status = BCD_GPS_INVALID; break;
    }
}

const char *bcd_gps_status_name(bcd_gps_status s)
{
    switch (s) {
    case BCD_GPS_NONE: return "none";
    case BCD_GPS_PPS: return "pps";
    case BCD_GPS_NMEA: return "nmea";
    case BCD_GPS_LOCKED: return "locked";
    case BCD_GPS_INVALID: return "invalid";
    default: return "unknown";
    }
}
