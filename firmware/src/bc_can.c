/* CAN status frames exactly as protocol/beamcal.dbc says; every bit position, width and scale
 * comes from the generated bc_can_ids.h. */
#include "beamcal/bc_can.h"

_Static_assert(BC_CAN_FRAME_BYTES == 8u, "beamcal CAN frames are 8 bytes");
_Static_assert(BC_CAN_CRC_START == 56u && BC_CAN_CRC_BITS == 8u, "CRC must be byte 7");
_Static_assert(BC_CAN_COUNTER_START == 52u && BC_CAN_COUNTER_BITS == 4u,
               "rolling counter must be byte 6 bits 4-7");
_Static_assert(BC_CAN_FRAME_COUNT == 4u, "bc_can_encode_status writes four frames");

/* floor(value / scale + 0.5) clamped to 0..raw_max; NaN and negatives give 0. Written without
 * libm so that Python's reference (beamcal.can_status) performs the identical double operations. */
static uint64_t bc_can_raw(double value, double scale, uint64_t raw_max)
{
    if (!(value > 0.0)) {
        return 0;
    }
    const double scaled = value / scale + 0.5;
    if (!(scaled < (double)raw_max + 1.0)) {
        return raw_max;
    }
    const uint64_t raw = (uint64_t)scaled;
    return raw > raw_max ? raw_max : raw;
}

static uint64_t bc_can_saturate(uint64_t value, uint64_t raw_max)
{
    return value > raw_max ? raw_max : value;
}

static uint64_t bc_can_field(uint64_t raw, unsigned start, unsigned bits)
{
    const uint64_t mask = bits >= 64u ? ~(uint64_t)0 : (((uint64_t)1 << bits) - 1u);
    return (raw & mask) << start;
}

#define BC_CAN_PUT(word, prefix, raw) \
    ((word) |= bc_can_field((raw), prefix##_START, prefix##_BITS))
#define BC_CAN_SCALED(prefix, value) bc_can_raw((value), prefix##_SCALE, prefix##_RAW_MAX)
#define BC_CAN_COUNT(prefix, value) bc_can_saturate((value), prefix##_RAW_MAX)

uint8_t bc_can_crc8(const uint8_t *bytes, size_t size)
{
    uint8_t crc = 0xFFu;
    for (size_t i = 0; i < size; ++i) {
        crc ^= bytes[i];
        for (int bit = 0; bit < 8; ++bit) {
            const unsigned shifted = (unsigned)crc << 1;
            crc = (uint8_t)((crc & 0x80u) ? (shifted ^ 0x1Du) : shifted);
        }
    }
    return (uint8_t)(crc ^ 0xFFu);
}

uint8_t bc_can_frame_crc(uint32_t id, const uint8_t data[8])
{
    uint8_t bytes[9];
    bytes[0] = (uint8_t)(id & 0xFFu);
    bytes[1] = (uint8_t)((id >> 8) & 0xFFu);
    for (size_t i = 0; i < 7; ++i) {
        bytes[2 + i] = data[i];
    }
    return bc_can_crc8(bytes, sizeof bytes);
}

static void bc_can_finish(bc_can_frame *frame, uint32_t id, uint64_t word, uint8_t counter)
{
    word |= bc_can_field(counter, BC_CAN_COUNTER_START, BC_CAN_COUNTER_BITS);
    frame->id = id;
    frame->dlc = (uint8_t)BC_CAN_FRAME_BYTES;
    for (unsigned i = 0; i < 7u; ++i) {
        frame->data[i] = (uint8_t)((word >> (8u * i)) & 0xFFu);
    }
    frame->data[7] = bc_can_frame_crc(id, frame->data);
}

static uint64_t bc_can_state_raw(bc_can_state state)
{
    switch (state) {
    case BC_CAN_STATE_STARTING:
    case BC_CAN_STATE_RUNNING:
    case BC_CAN_STATE_DEGRADED:
    case BC_CAN_STATE_ERROR:
        return (uint64_t)state;
    }
    return BC_CAN_STATE_ERROR;
}

bc_status bc_can_encode_status(const bc_can_status *status, bc_can_frame frames[], size_t capacity,
                               size_t *count)
{
    if (count) {
        *count = 0;
    }
    if (!status || !frames || !count) {
        return BC_ERR_NULL_ARGUMENT;
    }
    if (capacity < BC_CAN_FRAME_COUNT) {
        return BC_ERR_BUFFER_TOO_SMALL;
    }
    const uint8_t counter = status->counter;

    uint64_t word = 0;
    BC_CAN_PUT(word, BC_CAN_STATUS_TABLE_ID, status->table_id);
    BC_CAN_PUT(word, BC_CAN_STATUS_STATE, bc_can_state_raw(status->state));
    BC_CAN_PUT(word, BC_CAN_STATUS_RELOAD_REFUSED, status->reload_refused ? 1u : 0u);
    BC_CAN_PUT(word, BC_CAN_STATUS_UPTIME, BC_CAN_SCALED(BC_CAN_STATUS_UPTIME, status->uptime_s));
    bc_can_finish(&frames[0], BC_CAN_STATUS_ID, word, counter);

    word = 0;
    BC_CAN_PUT(word, BC_CAN_RATES_PACKET_RATE,
               BC_CAN_SCALED(BC_CAN_RATES_PACKET_RATE, status->packet_rate_hz));
    BC_CAN_PUT(word, BC_CAN_RATES_POINTS_RATE,
               BC_CAN_SCALED(BC_CAN_RATES_POINTS_RATE, status->points_rate_per_s / 1000.0));
    BC_CAN_PUT(word, BC_CAN_RATES_RPM, BC_CAN_SCALED(BC_CAN_RATES_RPM, status->rpm));
    bc_can_finish(&frames[1], BC_CAN_RATES_ID, word, counter);

    word = 0;
    BC_CAN_PUT(word, BC_CAN_LOSS_KERNEL_DROPS,
               BC_CAN_COUNT(BC_CAN_LOSS_KERNEL_DROPS, status->kernel_drops));
    BC_CAN_PUT(word, BC_CAN_LOSS_MALFORMED_PACKETS,
               BC_CAN_COUNT(BC_CAN_LOSS_MALFORMED_PACKETS, status->malformed_packets));
    BC_CAN_PUT(word, BC_CAN_LOSS_ROTATION_GAPS,
               BC_CAN_COUNT(BC_CAN_LOSS_ROTATION_GAPS, status->rotation_gaps));
    BC_CAN_PUT(word, BC_CAN_LOSS_SEND_ERRORS,
               BC_CAN_COUNT(BC_CAN_LOSS_SEND_ERRORS, status->send_errors));
    bc_can_finish(&frames[2], BC_CAN_LOSS_ID, word, counter);

    word = 0;
    BC_CAN_PUT(word, BC_CAN_LATENCY_LATENCY_P50,
               BC_CAN_SCALED(BC_CAN_LATENCY_LATENCY_P50, status->latency_p50_us));
    BC_CAN_PUT(word, BC_CAN_LATENCY_LATENCY_P99,
               BC_CAN_SCALED(BC_CAN_LATENCY_LATENCY_P99, status->latency_p99_us));
    BC_CAN_PUT(word, BC_CAN_LATENCY_GPS_STATUS,
               status->gps_status <= BC_CAN_LATENCY_GPS_STATUS_VALUE_INVALID ? status->gps_status
                                                                         : BC_CAN_LATENCY_GPS_STATUS_VALUE_INVALID);
    BC_CAN_PUT(word, BC_CAN_LATENCY_TIME_JUMPS, BC_CAN_COUNT(BC_CAN_LATENCY_TIME_JUMPS, status->time_jumps));
    bc_can_finish(&frames[3], BC_CAN_LATENCY_ID, word, counter);

    *count = BC_CAN_FRAME_COUNT;
    return BC_OK;
}

size_t bc_can_publish(const bc_can_transport *transport, const bc_can_status *status)
{
    if (!transport || !transport->send || !status) {
        return BC_CAN_FRAME_COUNT;
    }
    bc_can_frame frames[BC_CAN_FRAME_COUNT];
    size_t count = 0;
    if (bc_can_encode_status(status, frames, BC_CAN_FRAME_COUNT, &count) != BC_OK) {
        return BC_CAN_FRAME_COUNT;
    }
    size_t failures = 0;
    for (size_t i = 0; i < count; ++i) {
        if (transport->send(transport->context, &frames[i]) != BC_OK) {
            ++failures;
        }
    }
    return failures;
}
