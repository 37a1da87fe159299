/* The correction kernel's set-up and dispatch: per-laser and encoder-grid tables precomputed at
 * init (float64 -> float32), the CPU's best kernel path chosen by feature detection, and the
 * public entry points, which check their arguments and call the path's functions.
 * The kernel itself (and its measurements) is kernel/bc_kernel_path.c, compiled once per path.
 * This file is compiled for the baseline target: it must run on every CPU. */
#include "beamcal/bc_correct.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "bc_firing.h"
#include "bc_kernel_internal.h"

#define BC_PI 3.14159265358979323846

/* BC_HAVE_PATH_* come from firmware/CMakeLists.txt: the paths compiled into this library. */
static const bc_kernel_ops *bc_path_ops(bc_kernel_path_id path)
{
    switch (path) {
    case BC_KERNEL_PATH_GENERIC: return &bc_kernel_ops_generic;
#ifdef BC_HAVE_PATH_AVX2
    case BC_KERNEL_PATH_AVX2: return &bc_kernel_ops_avx2;
#endif
#ifdef BC_HAVE_PATH_AVX512
    case BC_KERNEL_PATH_AVX512: return &bc_kernel_ops_avx512;
#endif
#ifdef BC_HAVE_PATH_AVX512VBMI2
    case BC_KERNEL_PATH_AVX512_VBMI2: return &bc_kernel_ops_avx512vbmi2;
#endif
#ifdef BC_HAVE_PATH_NEON
    case BC_KERNEL_PATH_NEON: return &bc_kernel_ops_neon;
#endif
    default: return NULL;
    }
}

/* What the CPU (and the operating system, for the wider register state) can execute. The
 * compiler's feature tests check XGETBV for the AVX and AVX-512 state. */
static int bc_cpu_runs(bc_kernel_path_id path)
{
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
    __builtin_cpu_init();
    const int v3 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                   __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2") &&
                   __builtin_cpu_supports("popcnt");
    const int v4 = v3 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                   __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq") &&
                   __builtin_cpu_supports("avx512cd");
    switch (path) {
    case BC_KERNEL_PATH_GENERIC: return 1;
    case BC_KERNEL_PATH_AVX2: return v3;
    case BC_KERNEL_PATH_AVX512: return v4;
    case BC_KERNEL_PATH_AVX512_VBMI2: return v4 && __builtin_cpu_supports("avx512vbmi2");
    default: return 0;
    }
#elif defined(__aarch64__)
    /* Advanced SIMD is part of every AArch64 application processor (Armv8-A) */
    return path == BC_KERNEL_PATH_GENERIC || path == BC_KERNEL_PATH_NEON;
#else
    return path == BC_KERNEL_PATH_GENERIC;
#endif
}

static const char *const bc_path_names[BC_KERNEL_PATH_COUNT] = {
    "auto", "generic", "avx2", "avx512", "avx512vbmi2", "neon",
};

const char *bc_kernel_path_name(bc_kernel_path_id path)
{
    return (unsigned)path < BC_KERNEL_PATH_COUNT ? bc_path_names[path] : "invalid";
}

bc_kernel_path_id bc_kernel_path_from_name(const char *name)
{
    for (unsigned p = 0; name && p < BC_KERNEL_PATH_COUNT; p++)
        if (strcmp(name, bc_path_names[p]) == 0)
            return (bc_kernel_path_id)p;
    return BC_KERNEL_PATH_COUNT;
}

int bc_kernel_path_built(bc_kernel_path_id path)
{
    return bc_path_ops(path) != NULL;
}

int bc_kernel_path_supported(bc_kernel_path_id path)
{
    if (path == BC_KERNEL_PATH_AUTO)
        return 1;
    return bc_path_ops(path) != NULL && bc_cpu_runs(path);
}

bc_kernel_path_id bc_kernel_path_best(void)
{
    static const bc_kernel_path_id order[] = {BC_KERNEL_PATH_AVX512_VBMI2, BC_KERNEL_PATH_AVX512,
                                              BC_KERNEL_PATH_AVX2, BC_KERNEL_PATH_NEON};
    for (unsigned i = 0; i < sizeof order / sizeof order[0]; i++)
        if (bc_kernel_path_supported(order[i]))
            return order[i];
    return BC_KERNEL_PATH_GENERIC;
}

bc_status bc_kernel_path_default(bc_kernel_path_id *path)
{
    if (path == NULL)
        return BC_ERR_NULL_ARGUMENT;
    const char *env = getenv("BEAMCAL_KERNEL_PATH");
    bc_kernel_path_id p = BC_KERNEL_PATH_AUTO;
    if (env != NULL && env[0] != '\0')
        p = bc_kernel_path_from_name(env);
    if (p == BC_KERNEL_PATH_COUNT) {
        *path = p;
        return BC_ERR_KERNEL_PATH_UNKNOWN;
    }
    if (p == BC_KERNEL_PATH_AUTO)
        p = bc_kernel_path_best();
    *path = p;
    return bc_kernel_path_supported(p) ? BC_OK : BC_ERR_KERNEL_PATH_UNSUPPORTED;
}

const char *bc_kernel_path(const bc_kernel *kernel)
{
    if (kernel)
        return bc_kernel_path_name(kernel->ops->path);
    bc_kernel_path_id p;
    return bc_kernel_path_default(&p) == BC_OK ? bc_kernel_path_name(p) : "unsupported";
}

size_t bc_kernel_size(void)
{
    return sizeof(bc_kernel);
}

uint32_t bc_kernel_table_id(const bc_kernel *kernel)
{
    return kernel ? kernel->table_id : 0;
}

bc_status bc_kernel_init(void *memory, const bc_table *table, bc_kernel **kernel)
{
    return bc_kernel_init_path(memory, sizeof(bc_kernel), table, BC_KERNEL_PATH_AUTO, kernel);
}

bc_status bc_kernel_init_path(void *memory, size_t size, const bc_table *table,
                              bc_kernel_path_id path, bc_kernel **kernel)
{
    if (memory == NULL || table == NULL || kernel == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (((uintptr_t)memory & 63u) != 0)
        return BC_ERR_ALIGNMENT;
    if (size < sizeof(bc_kernel))
        return BC_ERR_BUFFER_TOO_SMALL;
    if (table->laser_count == 0 || table->laser_count > BC_NLASER)
        return BC_ERR_TABLE_LASER_COUNT;
    if (table->model_id != BC_MODEL_EQ1 && table->model_id != BC_MODEL_FACTORY_TWO_POINT)
        return BC_ERR_TABLE_MODEL;
    if (path == BC_KERNEL_PATH_AUTO) {
        const bc_status st = bc_kernel_path_default(&path);
        if (st != BC_OK)
            return st;
    } else if ((unsigned)path >= BC_KERNEL_PATH_COUNT) {
        return BC_ERR_KERNEL_PATH_UNKNOWN;
    } else if (!bc_kernel_path_supported(path)) {
        return BC_ERR_KERNEL_PATH_UNSUPPORTED;
    }
    bc_kernel *k = memory;
    memset(k, 0, sizeof *k);
    k->ops = bc_path_ops(path);
    for (unsigned a = 0; a < BC_PKT_ROTATION_UNITS_PER_REV; a++) {
        const double rad = (double)a * (BC_PI / 18000.0);
        const float c = (float)cos(rad), sn = (float)sin(rad);
        uint32_t cb32, sb32;
        memcpy(&cb32, &c, 4);
        memcpy(&sb32, &sn, 4);
        k->cos_sin_eps[a] = (uint64_t)cb32 | ((uint64_t)sb32 << 32);
        k->cos_eps[a] = c;
        k->sin_eps[a] = sn;
    }
    for (unsigned a = 0; a < BC_EPS_PAD; a++) {
        k->cos_eps[BC_PKT_ROTATION_UNITS_PER_REV + a] = k->cos_eps[a];
        k->sin_eps[BC_PKT_ROTATION_UNITS_PER_REV + a] = k->sin_eps[a];
    }
    for (unsigned dual = 0; dual < 2; dual++)
        for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)
            memcpy(k->toff_slot[dual] + b * BC_PKT_LASERS_PER_BLOCK,
                   bc_firing_t_100ns_table[dual ? b / 4u : b / 2u],
                   sizeof bc_firing_t_100ns_table[0]);
    for (unsigned m = 0; m < 256; m++) {
        unsigned n = 0;
        for (unsigned b = 0; b < 8; b++)
            if (m & (1u << b))
                k->lpack8[m][n++] = (uint8_t)b;
        for (unsigned i = 0; i < 8; i++) {
            k->lpk[m].idx32[i] = k->lpack8[m][i];
            k->lpk[m].idx8[i] = k->lpack8[m][i];
            k->lpk[m].time[i] = (uint16_t)(k->toff_slot[0][k->lpack8[m][i]] - k->toff_slot[0][0]);
            k->lpack16[m][2 * i] = (uint8_t)(2 * k->lpack8[m][i]);
            k->lpack16[m][2 * i + 1] = (uint8_t)(2 * k->lpack8[m][i] + 1);
        }
    }
    for (unsigned l = 0; l < BC_NLASER; l++)
        k->chunk_laser[l] = (uint8_t)(l & ~7u);
    k->toff_pattern = 1;
    for (unsigned dual = 0; dual < 2; dual++)
        for (unsigned i = 0; i < BC_NSLOT; i++) {
            const uint16_t t0 = k->toff_slot[dual][i & ~7u];
            k->tchunk[dual][i] = t0;
            if (k->toff_slot[dual][i] != (uint16_t)(t0 + k->lpk[255].time[i % 8u]))
                k->toff_pattern = 0;
        }
    /* two-point region R < 25.04 m with R = raw * 0.002 in float64, as the reference does it */
    int32_t near_raw = 0;
    while ((double)near_raw * BC_PKT_DISTANCE_UNIT_M < BC_TABLE_TWO_POINT_FAR_M)
        near_raw++;
    k->all_enabled = 1;
    for (unsigned l = 0; l < BC_NLASER; l++) {
        const int present = l < table->laser_count;
        const int disabled = !present || (table->flags[l] & BC_TABLE_RECORD_FLAG_DISABLED);
        const double s = table->model_id == BC_MODEL_EQ1 ? table->dist_scale[l] : 1.0;
        k->enabled[l] = (uint8_t)!disabled;
        k->all_enabled &= !disabled;
        k->cos_d[l] = (float)cos(table->vert_correction_rad[l]);
        k->sin_d[l] = (float)sin(table->vert_correction_rad[l]);
        k->cos_b[l] = (float)cos(table->rot_correction_rad[l]);
        k->sin_b[l] = (float)sin(table->rot_correction_rad[l]);
        const double cd = cos(table->vert_correction_rad[l]);
        const double cb = cos(table->rot_correction_rad[l]), sb = sin(table->rot_correction_rad[l]);
        k->cd_cb[l] = (float)(cd * cb);
        k->cd_sb[l] = (float)(cd * sb);
        k->h_sb[l] = (float)(table->horiz_offset_m[l] * sb);
        k->h_cb[l] = (float)(table->horiz_offset_m[l] * cb);
        k->h_over_cd[l] = (float)(table->horiz_offset_m[l] / cd);
        k->range_scale[l] = (float)(s * BC_PKT_DISTANCE_UNIT_M);
        k->dist_m[l] = (float)table->dist_offset_m[l];
        k->horiz_m[l] = (float)table->horiz_offset_m[l];
        k->vert_m[l] = (float)table->vert_offset_m[l];
        k->dx_m[l] = (float)table->dist_correction_x_m[l];
        k->dy_m[l] = (float)table->dist_correction_y_m[l];
        const double bx = (table->dist_offset_m[l] - table->dist_correction_x_m[l]) /
                          (BC_TABLE_TWO_POINT_FAR_M - BC_TABLE_TWO_POINT_NEAR_X_M);
        const double by = (table->dist_offset_m[l] - table->dist_correction_y_m[l]) /
                          (BC_TABLE_TWO_POINT_FAR_M - BC_TABLE_TWO_POINT_NEAR_Y_M);
        k->tp_beta_x[l] = (float)bx;
        k->tp_beta_y[l] = (float)by;
        k->tp_alpha_x[l] = (float)(table->dist_correction_x_m[l] - table->dist_offset_m[l] -
                                   BC_TABLE_TWO_POINT_NEAR_X_M * bx);
        k->tp_alpha_y[l] = (float)(table->dist_correction_y_m[l] - table->dist_offset_m[l] -
                                   BC_TABLE_TWO_POINT_NEAR_Y_M * by);
        const int two_point = present && (table->flags[l] & BC_TABLE_RECORD_FLAG_TWO_POINT);
        k->near_raw[l] = (table->model_id == BC_MODEL_FACTORY_TWO_POINT && two_point) ? near_raw : 0;
    }
    k->table_id = table->table_id;
    k->model_id = table->model_id;
    bc_kernel_set_azimuth_mode(k, BC_AZIMUTH_INTERPOLATED);
    *kernel = k;
    return BC_OK;
}

void bc_kernel_set_azimuth_mode(bc_kernel *kernel, bc_azimuth_mode mode)
{
    if (kernel)
        kernel->frac_scale = mode == BC_AZIMUTH_ROUNDED ? 0.0f : (float)(BC_PI / 18000.0);
}

bc_azimuth_mode bc_kernel_azimuth_mode(const bc_kernel *kernel)
{
    return kernel && kernel->frac_scale == 0.0f ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED;
}

/* The checks of a decoded packet (bc_correct_decoded): laser_id[i] == i % 64 (banks alternate
 * upper, lower) and every epsilon < 36000 (the grid index). With SSE2 (the x86-64 baseline) 16
 * bytes or 8 angles per step: the compiler widened the plain loops to 32-bit lanes, and they
 * were most of bc_correct_decoded's time in the correct-only benchmark. */
#if defined(__SSE2__)
#include <emmintrin.h>
static int bc_slots_in_order(const uint8_t *laser_id)
{
    static const uint8_t order[BC_NLASER] = {
        0,  1,  2,  3,  4,  5,  6,  7,  8,  9,  10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21,
        22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43,
        44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63};
    __m128i differ = _mm_setzero_si128();
    for (unsigned i = 0; i < BC_NSLOT; i += 16) {
        const __m128i got = _mm_loadu_si128((const __m128i *)(const void *)(laser_id + i));
        const __m128i want =
            _mm_loadu_si128((const __m128i *)(const void *)(order + i % BC_NLASER));
        differ = _mm_or_si128(differ, _mm_xor_si128(got, want));
    }
    return _mm_movemask_epi8(_mm_cmpeq_epi8(differ, _mm_setzero_si128())) == 0xffff;
}

static int bc_azimuth_in_range(const uint16_t *azimuth)
{
    /* a - (36000 - 1), saturated, is non-zero exactly for a >= 36000 */
    const __m128i last = _mm_set1_epi16((short)(BC_PKT_ROTATION_UNITS_PER_REV - 1));
    __m128i over = _mm_setzero_si128();
    for (unsigned i = 0; i < BC_NSLOT; i += 8)
        over = _mm_or_si128(
            over, _mm_subs_epu16(_mm_loadu_si128((const __m128i *)(const void *)(azimuth + i)),
                                 last));
    return _mm_movemask_epi8(_mm_cmpeq_epi8(over, _mm_setzero_si128())) == 0xffff;
}
#else
static int bc_slots_in_order(const uint8_t *laser_id)
{
    unsigned differ = 0;
    for (unsigned i = 0; i < BC_NSLOT; i++)
        differ |= (unsigned)(laser_id[i] ^ (i % BC_NLASER));
    return differ == 0;
}

static int bc_azimuth_in_range(const uint16_t *azimuth)
{
    unsigned az_max = 0;
    for (unsigned i = 0; i < BC_NSLOT; i++)
        az_max = azimuth[i] > az_max ? azimuth[i] : az_max;
    return az_max < BC_PKT_ROTATION_UNITS_PER_REV;
}
#endif

bc_status bc_correct_decoded(const bc_kernel *kernel, const bc_decoded_packet *packet,
                             bc_points *out, bc_correct_counters *counters)
{
    if (kernel == NULL || packet == NULL || out == NULL || out->x_m == NULL ||
        out->y_m == NULL || out->z_m == NULL)
        return BC_ERR_NULL_ARGUMENT;
    out->count = 0;
    if (out->capacity < BC_NSLOT)
        return BC_ERR_BUFFER_TOO_SMALL;
    if (!bc_slots_in_order(packet->laser_id) ||
        packet->dual_duplicate_count > packet->no_return_count)
        return BC_ERR_PACKET_BLOCK_ID;
    /* the encoder grid has 36000 entries: a hand-made packet must not index past it */
    if (!bc_azimuth_in_range(packet->azimuth_cdeg))
        return BC_ERR_PACKET_ROTATION;
    kernel->ops->correct_decoded(kernel, packet, out, counters);
    return BC_OK;
}

bc_status bc_correct_packet(const bc_kernel *kernel, const uint8_t *bytes, size_t length,
                            bc_points *out, bc_correct_counters *counters)
{
    if (out)
        out->count = 0;
    bc_status st = BC_OK;
    if (kernel == NULL || out == NULL || out->x_m == NULL || out->y_m == NULL ||
        out->z_m == NULL)
        st = BC_ERR_NULL_ARGUMENT;
    else if (out->capacity < BC_NSLOT)
        st = BC_ERR_BUFFER_TOO_SMALL;
    if (st != BC_OK) {
        if (counters)
            counters->malformed[st]++;
        return st;
    }
    return kernel->ops->correct_packet(kernel, bytes, length, out, counters);
}
