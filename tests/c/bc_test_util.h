/* Shared helpers of the C tests: synthetic tables and packets, and a straightforward float64
 * reference of the two models and of velodyne-decoder's encoder angle rule, written
 * independently of the library (no precomputed tables, no angle addition). */
#ifndef BC_TEST_UTIL_H
#define BC_TEST_UTIL_H

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "beamcal/bc_correct.h"

#define T_PI 3.14159265358979323846

static uint64_t t_rng_state = 0x243F6A8885A308D3u;
static inline uint32_t t_rng(void)
{
    t_rng_state ^= t_rng_state << 13;
    t_rng_state ^= t_rng_state >> 7;
    t_rng_state ^= t_rng_state << 17;
    return (uint32_t)(t_rng_state >> 20);
}
static inline double t_uniform(double lo, double hi)
{
    return lo + (hi - lo) * (double)(t_rng() % 1000001u) / 1000000.0;
}

static inline void t_put16(uint8_t *p, unsigned v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline unsigned t_get16(const uint8_t *p)
{
    return (unsigned)p[0] | ((unsigned)p[1] << 8);
}

/* A realistic HDL-64E S2-like table; random within the limits when `randomize`. */
static inline void t_make_table(bc_table *t, uint8_t model, int randomize)
{
    memset(t, 0, sizeof *t);
    t->laser_count = 64;
    t->model_id = model;
    t->sensor_model_id = BC_SENSOR_MODEL_HDL64E_S2;
    snprintf(t->label, sizeof t->label, "test table");
    const double deg = T_PI / 180.0;
    for (int l = 0; l < 64; l++) {
        if (randomize) {
            t->dist_scale[l] = model == BC_MODEL_EQ1 ? t_uniform(0.9, 1.1) : 1.0;
            t->dist_offset_m[l] = t_uniform(-5, 5);
            t->vert_correction_rad[l] = t_uniform(-0.7, 0.7);
            t->rot_correction_rad[l] = t_uniform(-0.35, 0.35);
            t->horiz_offset_m[l] = t_uniform(-0.5, 0.5);
            t->vert_offset_m[l] = t_uniform(-0.5, 0.5);
            t->dist_correction_x_m[l] = t_uniform(-5, 5);
            t->dist_correction_y_m[l] = t_uniform(-5, 5);
            t->flags[l] = (t_rng() & 3u) ? BC_TABLE_RECORD_FLAG_TWO_POINT : 0u;
        } else {
            t->dist_scale[l] = model == BC_MODEL_EQ1 ? 1.0 + 0.001 * ((l % 7) - 3) : 1.0;
            t->dist_offset_m[l] = 1.2 + 0.005 * (l % 11);
            t->vert_correction_rad[l] = (2.0 - 26.9 * l / 63.0) * deg;
            t->rot_correction_rad[l] = (-7.0 + 9.0 * ((l * 37) % 64) / 63.0) * deg;
            t->horiz_offset_m[l] = (l % 2) ? -0.026 : 0.026;
            t->vert_offset_m[l] = l < 32 ? 0.20 : 0.13;
            t->dist_correction_x_m[l] = t->dist_offset_m[l] + 0.03;
            t->dist_correction_y_m[l] = t->dist_offset_m[l] - 0.02;
            t->flags[l] = BC_TABLE_RECORD_FLAG_TWO_POINT;
        }
    }
}

/* A valid single-return packet: block rotations rot0 + step*column (mod 36000), random ranges
 * in [range_lo, range_hi] raw units, zero with probability zero_percent. */
static inline void t_make_packet(uint8_t *p, unsigned rot0, unsigned step, unsigned range_lo,
                                 unsigned range_hi, unsigned zero_percent)
{
    memset(p, 0, BC_PKT_PACKET_BYTES);
    for (unsigned b = 0; b < 12; b++) {
        uint8_t *blk = p + 100 * b;
        t_put16(blk, (b & 1) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER);
        t_put16(blk + 2, (rot0 + step * (b / 2)) % 36000u);
        for (unsigned j = 0; j < 32; j++) {
            unsigned r = range_lo + t_rng() % (range_hi - range_lo + 1u);
            if (zero_percent && t_rng() % 100u < zero_percent)
                r = 0;
            t_put16(blk + 4 + 3 * j, r);
            blk[6 + 3 * j] = (uint8_t)t_rng();
        }
    }
    p[1200] = 0x78;
    p[1201] = 0x56;
    p[1202] = 0x34;
    p[1203] = 0x12;
    p[1204] = 'T';
    p[1205] = 41;
}

/* velodyne-decoder 3.1's encoder angle, literally: timing table in double then float. */
static inline unsigned t_ref_azimuth(const uint8_t *p, unsigned b, unsigned j)
{
    static const double pattern[4] = {0., 1.26, 2.46, 3.66};
    static float timing[12][32];
    static int ready;
    for (unsigned bi = 0; bi < 12 && !ready; bi++)
        for (unsigned li = 0; li < 32; li++) {
            double offset = 48.0 * (bi / 2) + 6.0 * (li / 4) + pattern[li % 4];
            offset *= 1e-6;
            timing[bi][li] = (float)offset;
        }
    ready = 1;
    const unsigned r0 = t_get16(p + 2), r2 = t_get16(p + 202), r11 = t_get16(p + 1102);
    const int dual = r0 == r2;
    const unsigned diff = (unsigned)(((int)r11 - (int)r0 + 36000) % 36000);
    const volatile float duration = timing[11 / (dual ? 2 : 1)][0] - timing[0][0];
    const volatile float rate = (float)diff / duration;
    unsigned sb = b, tb = b; /* block carrying the rotation, block index into timing */
    float t0;
    if (!dual) {
        t0 = timing[b / 2 * 2][0];
    } else {
        sb = (b / 4) * 4 + (b % 2);
        tb = b / 4 * 2 + b % 2;
        t0 = timing[b / 4 * 2][0];
    }
    const volatile float dt = timing[tb][j] - t0;
    const volatile float m = rate * dt;
    const volatile float az = (float)t_get16(p + 100 * sb + 2) + m;
    const volatile float az2 = az + 36000;
    return (unsigned)(lround(az2) % 36000);
}

/* float64 reference of both models (protocol/calibration-table.md); az: the firing angle in
 * 0.01 deg (epsilon + phi, or the rounded epsilon). */
static inline void t_ref_point(const bc_table *t, unsigned l, unsigned raw, double az,
                               double out[3])
{
    const double R = raw * 0.002, eps = az * (T_PI / 18000.0);
    const double th = eps - t->rot_correction_rad[l];
    const double cd = cos(t->vert_correction_rad[l]), sd = sin(t->vert_correction_rad[l]);
    const double D = t->dist_offset_m[l], H = t->horiz_offset_m[l], V = t->vert_offset_m[l];
    double rx, ry, rz;
    if (t->model_id == BC_MODEL_EQ1) {
        rx = ry = rz = t->dist_scale[l] * R + D;
    } else {
        double dx = D, dy = D, dz = D;
        if ((t->flags[l] & BC_TABLE_RECORD_FLAG_TWO_POINT) && R < 25.04) {
            const double xx = fabs((R + D) * cd * sin(th)), yy = fabs((R + D) * cd * cos(th));
            const double kx = (xx - 2.40) / (25.04 - 2.40), ky = (yy - 1.93) / (25.04 - 1.93);
            dx = kx * D + (1 - kx) * t->dist_correction_x_m[l];
            dy = ky * D + (1 - ky) * t->dist_correction_y_m[l];
            dz = (dx + dy) / 2;
        }
        rx = R + dx;
        ry = R + dy;
        rz = R + dz;
    }
    out[0] = rx * cd * sin(th) - H * cos(th);
    out[1] = ry * cd * cos(th) + H * sin(th);
    out[2] = rz * sd + V;
}

/* Kernel memory, 64-byte aligned, freed by the caller. */
static inline bc_kernel *t_kernel(const bc_table *t, void **mem)
{
    *mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    bc_kernel *k = NULL;
    if (*mem == NULL || bc_kernel_init(*mem, t, &k) != BC_OK)
        return NULL;
    return k;
}

typedef struct t_points {
    float x[BC_PKT_POINTS_PER_PACKET], y[BC_PKT_POINTS_PER_PACKET], z[BC_PKT_POINTS_PER_PACKET];
    uint8_t intensity[BC_PKT_POINTS_PER_PACKET], laser[BC_PKT_POINTS_PER_PACKET],
        block[BC_PKT_POINTS_PER_PACKET];
    uint16_t toff[BC_PKT_POINTS_PER_PACKET], az[BC_PKT_POINTS_PER_PACKET],
        range[BC_PKT_POINTS_PER_PACKET];
    bc_points p;
} t_points;

static inline void t_points_init(t_points *tp)
{
    memset(tp, 0, sizeof *tp);
    tp->p = (bc_points){tp->x, tp->y, tp->z, tp->intensity, tp->laser, tp->toff, tp->az,
                        tp->range, tp->block, BC_PKT_POINTS_PER_PACKET, 0};
}

static inline uint8_t *t_read_file(const char *path, size_t *size)
{
    *size = 0;
    FILE *f = fopen(path, "rb");
    if (f == NULL)
        return NULL;
    fseek(f, 0, SEEK_END);
    const long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    uint8_t *buf = malloc(n > 0 ? (size_t)n : 1u);
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *size = (size_t)n;
    return buf;
}

#endif
