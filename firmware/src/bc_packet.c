/* HDL-64E S2 datagram validation and decoding, and the encoder angle rule.
 * The encoder angle must be bit-exact binary32 without contraction into FMA: the project builds
 * with -ffp-contract=off, and clang additionally gets the pragma. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif

#include "beamcal/bc_packet.h"

#include <string.h>

#include "bc_firing.h"
#include "bc_le.h"
#include "bc_packet_internal.h"

#define BC_REV BC_PKT_ROTATION_UNITS_PER_REV

static const uint8_t bc_bank_lasers[2][BC_PKT_LASERS_PER_BLOCK] = {
    {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15,
     16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31},
    {32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47,
     48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63},
};

/* lround(a + 36000.0f) mod 36000. a >= 0 here (rotation >= 0, rate >= 0, dt >= 0) and
 * a < 36000 + 3.8e8 * 46e-6 < 2^17, so x = a + 36000 lies in [2^15, 2^18): there 0.5 is a
 * multiple of the ulp, x + 0.5f is exact, and truncation equals lround (half away from zero). */
static inline uint16_t bc_encoder_angle(uint16_t rotation, float rate, float dt)
{
    const float step = rate * dt;
    const float a = (float)rotation + step;
    const float x = a + 36000.0f;
    const float xh = x + 0.5f;
    uint32_t v = (uint32_t)xh;
    v -= (v >= 2u * BC_REV) ? 2u * BC_REV : 0u;
    v -= (v >= BC_REV) ? BC_REV : 0u;
    return (uint16_t)v;
}

uint16_t bc_packet_encoder_angle(uint16_t rotation, float rate, float dt_s)
{
    return bc_encoder_angle(rotation, rate, dt_s);
}

bc_status bc_packet_validate(const uint8_t *bytes, size_t length)
{
    if (bytes == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (length != BC_PKT_PACKET_BYTES)
        return BC_ERR_PACKET_LENGTH;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const uint16_t id = bc_le_u16(bytes + b * BC_PKT_BLOCK_BYTES);
        if (id != ((b & 1u) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER))
            return BC_ERR_PACKET_BLOCK_ID;
    }
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        if (bc_le_u16(bytes + b * BC_PKT_BLOCK_BYTES + 2) >= BC_REV)
            return BC_ERR_PACKET_ROTATION;
    }
    return BC_OK;
}

bc_status bc_packet_decode_core(const uint8_t *bytes, size_t length, uint16_t *range_raw,
                                uint16_t *azimuth_cdeg, uint8_t *intensity_out,
                                uint16_t *block_rotation, unsigned *zero_count, int *dual_return)
{
    const bc_status st = bc_packet_validate(bytes, length);
    if (st != BC_OK)
        return st;
    uint16_t rot[BC_PKT_BLOCK_COUNT];
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)
        rot[b] = bc_le_u16(bytes + b * BC_PKT_BLOCK_BYTES + 2);
    if (block_rotation)
        memcpy(block_rotation, rot, sizeof rot);
    const int dual = rot[0] == rot[2];

    const uint32_t diff = ((uint32_t)rot[11] + BC_REV - rot[0]) % BC_REV;
    const float duration = dual ? bc_firing_t_s[2][0] - bc_firing_t_s[0][0]
                                : bc_firing_t_s[5][0] - bc_firing_t_s[0][0];
    const float rate = (float)diff / duration;

    /* Simple per-block loops over restrict pointers, so that clang and gcc vectorise them. */
    unsigned nonzero = 0;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const unsigned column = dual ? b / 4u : b / 2u;
        /* dual: blocks 4q+2, 4q+3 (last) use the rotation of 4q, 4q+1 (strongest) */
        const uint16_t rb = dual ? rot[(b / 4u) * 4u + (b & 1u)] : rot[b];
        const float *restrict dt = bc_firing_dt_s[column];
        const uint8_t *restrict p = bytes + b * BC_PKT_BLOCK_BYTES + 4;
        const unsigned base = b * BC_PKT_LASERS_PER_BLOCK;
        uint16_t *restrict range = range_raw + base;
        uint8_t *restrict intensity = intensity_out + base;
        uint16_t *restrict azimuth = azimuth_cdeg + base;
        for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++) {
            range[j] = (uint16_t)(p[3u * j] | (p[3u * j + 1u] << 8));
            intensity[j] = p[3u * j + 2u];
        }
        if (!dual && (b & 1u) && rb == rot[b - 1]) /* same column, rotation and firing times */
            memcpy(azimuth, azimuth - BC_PKT_LASERS_PER_BLOCK,
                   sizeof(uint16_t) * BC_PKT_LASERS_PER_BLOCK);
        else
            for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++)
                azimuth[j] = bc_encoder_angle(rb, rate, dt[j]);
        unsigned nz = 0;
        for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++)
            nz += range[j] != 0;
        nonzero += nz;
    }
    *zero_count = BC_PKT_POINTS_PER_PACKET - nonzero;
    *dual_return = dual;
    return BC_OK;
}

unsigned bc_packet_emit(const uint16_t *range_raw, int dual, uint8_t *emit)
{
    for (unsigned i = 0; i < BC_PKT_POINTS_PER_PACKET; i++)
        emit[i] = (uint8_t)(range_raw[i] != 0);
    unsigned dup = 0;
    if (!dual)
        return 0;
    /* last returns (blocks 4q+2, 4q+3) equal to the strongest (4q, 4q+1) are not points */
    for (unsigned b = 2; b < BC_PKT_BLOCK_COUNT; b += (b % 4u == 3u) ? 3u : 1u) {
        const unsigned base = b * BC_PKT_LASERS_PER_BLOCK;
        for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++) {
            const unsigned i = base + j;
            const unsigned same = emit[i] & (range_raw[i] == range_raw[i - 2u * BC_PKT_LASERS_PER_BLOCK]);
            dup += same;
            emit[i] = (uint8_t)(emit[i] & !same);
        }
    }
    return dup;
}

bc_status bc_packet_decode(const uint8_t *bytes, size_t length, bc_decoded_packet *out)
{
    if (out == NULL)
        return BC_ERR_NULL_ARGUMENT;
    unsigned zero = 0, dup = 0;
    int dual = 0;
    const bc_status st = bc_packet_decode_core(bytes, length, out->range_raw, out->azimuth_cdeg,
                                               out->intensity, out->block_rotation, &zero,
                                               &dual);
    if (st != BC_OK)
        return st;
    out->dual_return = (uint8_t)dual;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const unsigned column = dual ? b / 4u : b / 2u;
        const unsigned base = b * BC_PKT_LASERS_PER_BLOCK;
        memcpy(out->time_offset_100ns + base, bc_firing_t_100ns_table[column],
               sizeof bc_firing_t_100ns_table[0]);
        memcpy(out->laser_id + base, bc_bank_lasers[b & 1u], BC_PKT_LASERS_PER_BLOCK);
    }
    dup = bc_packet_emit(out->range_raw, dual, out->emit);
    out->gps_timestamp_us = bc_le_u32(bytes + BC_PKT_GPS_TIMESTAMP_OFFSET);
    out->status_type = bytes[BC_PKT_STATUS_TYPE_OFFSET];
    out->status_value = bytes[BC_PKT_STATUS_VALUE_OFFSET];
    out->no_return_count = (uint16_t)(zero + dup);
    out->dual_duplicate_count = (uint16_t)dup;
    return BC_OK;
}
