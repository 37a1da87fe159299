/* HDL-64E S2 datagram validation and decoding, and the encoder angle rule.
 * The rule and the decoding core are in bc_packet_core.h (shared with the kernel paths); the
 * encoder angle must be bit-exact binary32 without contraction into FMA: the project builds
 * with -ffp-contract=off, and clang additionally gets the pragma. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif

#include "beamcal/bc_packet.h"

#include <string.h>

#include "bc_packet_core.h"

static const uint8_t bc_bank_lasers[2][BC_PKT_LASERS_PER_BLOCK] = {
    {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15,
     16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31},
    {32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47,
     48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63},
};

uint16_t bc_packet_encoder_angle(uint16_t rotation, float rate, float dt_s)
{
    return bc_encoder_angle(rotation, rate, dt_s);
}

uint16_t bc_packet_encoder_angle_frac(uint16_t rotation, float rate, float dt_s, float *frac)
{
    return bc_encoder_angle_frac(rotation, rate, dt_s, frac);
}

bc_status bc_packet_validate(const uint8_t *bytes, size_t length)
{
    return bc_packet_validate_inline(bytes, length);
}

bc_status bc_packet_decode(const uint8_t *bytes, size_t length, bc_decoded_packet *out)
{
    if (out == NULL)
        return BC_ERR_NULL_ARGUMENT;
    unsigned zero = 0, dup = 0;
    int dual = 0;
    const bc_status st = bc_decode_core(bytes, length, out->range_raw, out->azimuth_cdeg,
                                               out->azimuth_frac, out->intensity, out->block_rotation, &zero,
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
    dup = bc_emit_inline(out->range_raw, dual, out->emit);
    out->gps_timestamp_us = bc_le_u32(bytes + BC_PKT_GPS_TIMESTAMP_OFFSET);
    out->status_type = bytes[BC_PKT_STATUS_TYPE_OFFSET];
    out->status_value = bytes[BC_PKT_STATUS_VALUE_OFFSET];
    out->no_return_count = (uint16_t)(zero + dup);
    out->dual_duplicate_count = (uint16_t)dup;
    return BC_OK;
}
