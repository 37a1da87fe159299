/* Private: validation, the encoder angle rule and the decoding core of HDL-64E S2 datagrams
 * (protocol/sensor-packet.md), as static inline functions so that bc_packet.c and every kernel
 * path (kernel/bc_kernel_path.c, compiled once per target) get their own copy, vectorised for
 * that target. The encoder angle must be bit-exact binary32 without contraction into FMA:
 * every file including this one is compiled with -ffp-contract=off and clang additionally
 * gets `#pragma STDC FP_CONTRACT OFF` (which must precede the include). */
#ifndef BC_PACKET_CORE_H
#define BC_PACKET_CORE_H

#include <string.h>

#include "bc_firing.h"
#include "bc_le.h"
#include "beamcal/bc_packet.h"

#define BC_REV BC_PKT_ROTATION_UNITS_PER_REV

/* lround(a + 36000.0f) mod 36000. a >= 0 here (rotation >= 0, rate >= 0, dt >= 0) and
 * a < 36000 + 3.8e8 * 46e-6 < 2^17, so x = a + 36000 lies in [2^15, 2^18): there 0.5 is a
 * multiple of the ulp, x + 0.5f is exact, and truncation equals lround (half away from zero).
 * The truncation goes through int32 (exact below 2^31): x86 before AVX-512 has no vector
 * float -> uint32 conversion, only float -> int32.
 * *frac (may be NULL): the interpolated angle's fraction phi = step - n [0.01 deg], with
 * n = (unwrapped epsilon) - rotation, an integer >= 0 within 1/2 + 2^-7 of step, so the binary32
 * subtraction is exact (Sterbenz) and |phi| <= 1/2 + 2^-7: the angle without the rounding is
 * epsilon + phi (protocol/sensor-packet.md). */
static inline uint16_t bc_encoder_angle_frac(uint16_t rotation, float rate, float dt, float *frac)
{
    const float step = rate * dt;
    const float a = (float)rotation + step;
    const float x = a + 36000.0f;
    const float xh = x + 0.5f;
    uint32_t v = (uint32_t)(int32_t)xh;
    if (frac)
        *frac = step - (float)((int32_t)v - (int32_t)BC_REV - (int32_t)rotation);
    v -= (v >= 2u * BC_REV) ? 2u * BC_REV : 0u;
    v -= (v >= BC_REV) ? BC_REV : 0u;
    return (uint16_t)v;
}

static inline uint16_t bc_encoder_angle(uint16_t rotation, float rate, float dt)
{
    return bc_encoder_angle_frac(rotation, rate, dt, NULL);
}

/* The first-order correction of a grid entry (c, s) = (cos, sin)(epsilon) to the angle
 * epsilon + phi: d = phi * scale (scale = pi/18000 rad, or 0 for the rounded mode, which gives
 * (c, s) exactly), c' = c - d s, s' = s + d c; the error is (d^2)/2 <= 3.9e-9 (|phi| <= 1/2).
 * Plain binary32 operations in this order (generic and neon bit-identical). */
static inline void bc_angle_refine(float phi, float scale, float *c, float *s)
{
    const float d = phi * scale;
    const float c0 = *c, s0 = *s;
    const float ds = d * s0, dc = d * c0;
    *c = c0 - ds;
    *s = s0 + dc;
}

/* Branch-free over the blocks (one branch per packet); a wrong block id is reported before a
 * bad rotation, as the checks are listed in protocol/sensor-packet.md. */
static inline bc_status bc_packet_validate_inline(const uint8_t *bytes, size_t length)
{
    if (bytes == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (length != BC_PKT_PACKET_BYTES)
        return BC_ERR_PACKET_LENGTH;
    unsigned bad_id = 0, bad_rotation = 0;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const uint8_t *block = bytes + b * BC_PKT_BLOCK_BYTES;
        bad_id |= bc_le_u16(block) ^ ((b & 1u) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER);
        bad_rotation |= bc_le_u16(block + 2) >= BC_REV;
    }
    if (bad_id)
        return BC_ERR_PACKET_BLOCK_ID;
    return bad_rotation ? BC_ERR_PACKET_ROTATION : BC_OK;
}

/* The rotation from the first to the last block, in [0, 36000) (both rotations < 36000). */
static inline uint32_t bc_rotation_diff(uint16_t first, uint16_t last)
{
    const uint32_t d = (uint32_t)last + BC_REV - first;
    return d >= BC_REV ? d - BC_REV : d;
}

/* What every decoder needs first: the block rotations, the return mode and the packet's
 * rotation rate [0.01 deg/s] (steps 1-3 of the epsilon rule). */
typedef struct bc_packet_head {
    uint16_t rot[BC_PKT_BLOCK_COUNT];
    int dual;
    float rate;
} bc_packet_head;

/* Validates and fills the head (the start of every decoder). */
static inline bc_status bc_decode_head(const uint8_t *bytes, size_t length, bc_packet_head *h)
{
    const bc_status st = bc_packet_validate_inline(bytes, length);
    if (st != BC_OK)
        return st;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)
        h->rot[b] = bc_le_u16(bytes + b * BC_PKT_BLOCK_BYTES + 2);
    h->dual = h->rot[0] == h->rot[2];
    const uint32_t diff = bc_rotation_diff(h->rot[0], h->rot[11]);
    const float duration = h->dual ? bc_firing_t_s[2][0] - bc_firing_t_s[0][0]
                                   : bc_firing_t_s[5][0] - bc_firing_t_s[0][0];
    h->rate = (float)diff / duration;
    return BC_OK;
}

/* Validates; fills range, epsilon, its fraction phi, intensity (arrays of
 * BC_PKT_POINTS_PER_PACKET); block_rotation (12) may be NULL; counts zero ranges. */
static inline bc_status bc_decode_core(const uint8_t *bytes, size_t length,
                                       uint16_t *range_raw, uint16_t *azimuth_cdeg,
                                       float *azimuth_frac, uint8_t *intensity_out,
                                       uint16_t *block_rotation, unsigned *zero_count,
                                       int *dual_return)
{
    bc_packet_head h;
    const bc_status st = bc_decode_head(bytes, length, &h);
    if (st != BC_OK)
        return st;
    if (block_rotation)
        memcpy(block_rotation, h.rot, sizeof h.rot);

    /* Simple per-block loops over restrict pointers, so that clang and gcc vectorise them. */
    unsigned nonzero = 0;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const unsigned column = h.dual ? b / 4u : b / 2u;
        /* dual: blocks 4q+2, 4q+3 (last) use the rotation of 4q, 4q+1 (strongest) */
        const uint16_t rb = h.dual ? h.rot[(b / 4u) * 4u + (b & 1u)] : h.rot[b];
        const float *restrict dt = bc_firing_dt_s[column];
        const uint8_t *restrict p = bytes + b * BC_PKT_BLOCK_BYTES + 4;
        const unsigned base = b * BC_PKT_LASERS_PER_BLOCK;
        uint16_t *restrict range = range_raw + base;
        uint8_t *restrict intensity = intensity_out + base;
        uint16_t *restrict azimuth = azimuth_cdeg + base;
        float *restrict frac = azimuth_frac + base;
        for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++) {
            range[j] = (uint16_t)(p[3u * j] | (p[3u * j + 1u] << 8));
            intensity[j] = p[3u * j + 2u];
        }
        if (!h.dual && (b & 1u) && rb == h.rot[b - 1]) { /* same column, rotation and firing times */
            memcpy(azimuth, azimuth - BC_PKT_LASERS_PER_BLOCK,
                   sizeof(uint16_t) * BC_PKT_LASERS_PER_BLOCK);
            memcpy(frac, frac - BC_PKT_LASERS_PER_BLOCK, sizeof(float) * BC_PKT_LASERS_PER_BLOCK);
        } else {
            for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++)
                azimuth[j] = bc_encoder_angle_frac(rb, h.rate, dt[j], &frac[j]);
        }
        unsigned nz = 0;
        for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j++)
            nz += range[j] != 0;
        nonzero += nz;
    }
    *zero_count = BC_PKT_POINTS_PER_PACKET - nonzero;
    *dual_return = h.dual;
    return BC_OK;
}

/* emit[i] = range != 0, minus the dual-return duplicates; returns the number of duplicates. */
static inline unsigned bc_emit_inline(const uint16_t *range_raw, int dual, uint8_t *emit)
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
            const unsigned same =
                emit[i] & (range_raw[i] == range_raw[i - 2u * BC_PKT_LASERS_PER_BLOCK]);
            dup += same;
            emit[i] = (uint8_t)(emit[i] & !same);
        }
    }
    return dup;
}

#endif
