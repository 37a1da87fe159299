/* The correction kernel: per-laser and encoder-grid tables precomputed at init, Eq. (1) or the
 * factory two-point model applied by angle addition over structure-of-arrays data.
 *
 * Layout: the inner loops run over the 64 lasers of one firing column (slot = 64*column +
 * laser, guaranteed by bc_packet_decode), so per-laser constants are contiguous loads. Both
 * models fold the angle addition into per-laser constants (cos(delta)cos(beta), H sin(beta),
 * ...), so no per-point cos/sin(eps - beta). The encoder-grid (cos, sin) of a column whose two
 * banks carry the same angles (every sane single-return column) comes, with AVX-512BW, from a
 * 32-unit window of the grid: four plain loads and register permutes (bc_cos_sin_window), the
 * six windows of a packet looked up before the six column loops so the chains overlap.
 * Otherwise (no AVX-512, banks differ, window wider than 32 units or at 360 deg) one 64-bit
 * gather (cos|sin interleaved) per angle, one per laser pair when the banks agree.
 *
 * beamcal-bench kernel, clang 14 -O3 -march=native, Zen 4, thread CPU time, median pass
 * (machine shared and noisy, 3+ runs each), Mpts/s:
 *                              factory d+c   factory corr   eq1 d+c   eq1 corr
 *   gathers, factory unfolded     1040-1090      1200-1300   1180-1520  1390-1930
 *   + folded factory              1040-1110      1250-1330   (same)     (same)
 *   + window lookup (per column)  1210-1280      1490-1560   1620-1790  2040-2400
 *   + six lookups first           1380-1480      1650-1840   1780-1860  2170-2430
 *   + firing times into output    1450-1540      1660-1850   1800-1920  2170-2430
 * The folded factory form is barely faster on its own (the gathers and their latency
 * dominated) but has fewer ops once the gathers are gone; its float32 error against float64 on
 * random packets is 0.037 mm (0.046 mm before). A per-column "no near-range return: run the
 * eq1 loop" switch was not added: with ~19 % near points (bench ranges 0.9-130.9 m) a column of
 * 64 has none with probability 0.81^64 ~ 1e-6 (a 16-lane vector 3 %), and real data has many
 * near points. A prefetch of the next column's window showed no measurable effect (kept: free).
 * clang -Rpass=loop-vectorize: the gather, _pair and _window loops of both models
 * "vectorized loop (vectorization width: 16)". gcc 12 -O2 -march=native: same code paths
 * (the window lookup is intrinsics), factory correct-only ~1.2-1.3 Gpts/s.
 * perf record -e cpu-clock: the time is spread over the column loops, the window lookups and
 * bc_packet_decode_core (~15 %).
 * Packets with zero ranges, dual duplicates or disabled lasers (real scans: sky, absorbers) take
 * the compaction path. With AVX-512 (F+BW; VBMI2 for 8/16-bit lanes, else widen to 32 bits) it
 * compresses each 16/32/64-slot chunk into a register and stores the full vector at the running
 * output position (bc_compact_*); the portable fallback is the scalar index list.
 * factory decode+correct, bench gap_mpts_per_s (2-3 runs each, noisy shared 2-core host):
 *                                 10 % no-return     30 % no-return
 *   scalar index list + copies    268-298 Mpts/s     244-263
 *   compress-to-register stores   650-970            434-687
 * best pass of a 1000-packet loop (slots/s): 270-350 -> 1060-1110 at 10 %, 390 -> 870 at
 * 30 %; clean packets 1480 either way. The kernel into scratch stays; fusing the compress into
 * the column loops was not tried.
 * Output bit-identical to the scalar path (random packets, 0-50 % zeros, dual, disabled lasers).
 * The encoder angle epsilon is NOT computed here (bc_packet.c owns it, bit-exact binary32). */
#include "beamcal/bc_correct.h"

/* The kernel's float32 arithmetic need not be bit-exact (tested to <= 0.1 mm against float64):
 * let clang fuse multiply-adds here, also across statements even though the project builds with -ffp-contract=off for
 * the encoder angle in bc_packet.c. gcc keeps them separate. */
#ifdef __clang__
#pragma clang fp contract(fast)
#endif

#include <math.h>
#include <string.h>

#include "bc_firing.h"
#include "bc_packet_internal.h"


#define BC_NSLOT BC_PKT_POINTS_PER_PACKET
#define BC_NLASER BC_PKT_LASER_COUNT
#define BC_NCOLUMN (BC_NSLOT / BC_NLASER)
#define BC_PI 3.14159265358979323846

#if defined(__GNUC__)
#define BC_NOINLINE __attribute__((noinline))
#else
#define BC_NOINLINE
#endif

#if defined(__clang__)
#define BC_VECTORIZE _Pragma("clang loop vectorize(enable) vectorize_width(16) interleave(enable)")
#elif defined(__GNUC__)
#define BC_VECTORIZE _Pragma("GCC ivdep")
#else
#define BC_VECTORIZE
#endif

struct bc_kernel {
    /* cos and sin of the encoder grid a * 0.01 deg, float32 (computed in double, rounded),
     * interleaved as the bits cos | sin << 32: one 64-bit gather fetches both, half the
     * gathered elements of two float tables (1.4-1.5 vs 0.9-1.0 Gpts/s for eq1 on Zen 4). */
    _Alignas(64) uint64_t cos_sin_eps[BC_PKT_ROTATION_UNITS_PER_REV];
    _Alignas(64) float cos_d[BC_NLASER];
    _Alignas(64) float sin_d[BC_NLASER];
    _Alignas(64) float cos_b[BC_NLASER];
    _Alignas(64) float sin_b[BC_NLASER];
    _Alignas(64) float cd_cb[BC_NLASER];       /* cos(delta) cos(beta) */
    _Alignas(64) float cd_sb[BC_NLASER];       /* cos(delta) sin(beta) */
    _Alignas(64) float h_sb[BC_NLASER];        /* H sin(beta) */
    _Alignas(64) float h_cb[BC_NLASER];        /* H cos(beta) */
    _Alignas(64) float range_scale[BC_NLASER]; /* s * 0.002 m */
    _Alignas(64) float dist_m[BC_NLASER];      /* D */
    _Alignas(64) float horiz_m[BC_NLASER];     /* H */
    _Alignas(64) float vert_m[BC_NLASER];      /* V */
    _Alignas(64) float dx_m[BC_NLASER];        /* Dx */
    _Alignas(64) float dy_m[BC_NLASER];        /* Dy */
    _Alignas(64) float tp_alpha_x[BC_NLASER];  /* Dx - D - 2.40 (D - Dx)/(25.04 - 2.40) */
    _Alignas(64) float tp_beta_x[BC_NLASER];   /* (D - Dx)/(25.04 - 2.40) */
    _Alignas(64) float tp_alpha_y[BC_NLASER];  /* Dy - D - 1.93 (D - Dy)/(25.04 - 1.93) */
    _Alignas(64) float tp_beta_y[BC_NLASER];   /* (D - Dy)/(25.04 - 1.93) */
    _Alignas(64) uint32_t near_raw[BC_NLASER]; /* two-point region: range_raw < near_raw */
    uint8_t enabled[BC_NLASER];
    int all_enabled;
    uint32_t table_id;
    uint8_t model_id;
};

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
    if (memory == NULL || table == NULL || kernel == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (((uintptr_t)memory & 63u) != 0)
        return BC_ERR_BUFFER_TOO_SMALL;
    if (table->laser_count == 0 || table->laser_count > BC_NLASER)
        return BC_ERR_TABLE_LASER_COUNT;
    if (table->model_id != BC_MODEL_EQ1 && table->model_id != BC_MODEL_FACTORY_TWO_POINT)
        return BC_ERR_TABLE_MODEL;
    bc_kernel *k = memory;
    memset(k, 0, sizeof *k);
    for (unsigned a = 0; a < BC_PKT_ROTATION_UNITS_PER_REV; a++) {
        const double rad = (double)a * (BC_PI / 18000.0);
        const float c = (float)cos(rad), sn = (float)sin(rad);
        uint32_t cb32, sb32;
        memcpy(&cb32, &c, 4);
        memcpy(&sb32, &sn, 4);
        k->cos_sin_eps[a] = (uint64_t)cb32 | ((uint64_t)sb32 << 32);
    }
    /* two-point region R < 25.04 m with R = raw * 0.002 in float64, as the reference does it */
    uint32_t near_raw = 0;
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
    *kernel = k;
    return BC_OK;
}

/* Eq. (1) for one point of laser l at encoder angle (ce, se) = (cos eps, sin eps).
 * With theta = eps - beta, P = cos(delta)cos(beta), R = cos(delta)sin(beta):
 *   x = r cos(delta) sin(theta) - H cos(theta) = sin(eps) A - cos(eps) B
 *   y = r cos(delta) cos(theta) + H sin(theta) = cos(eps) A + sin(eps) B
 * where A = r P - H sin(beta), B = r R + H cos(beta): the angle addition folded into
 * per-laser constants, 11 multiply-adds per point. */
static inline void bc_point_eq1(const bc_kernel *restrict k, unsigned l, float ce, float se,
                                uint16_t raw, float *restrict x, float *restrict y,
                                float *restrict z)
{
    const float r = (float)raw * k->range_scale[l] + k->dist_m[l];
    const float A = r * k->cd_cb[l] - k->h_sb[l];
    const float B = r * k->cd_sb[l] + k->h_cb[l];
    *x = se * A - ce * B;
    *y = ce * A + se * B;
    *z = r * k->sin_d[l] + k->vert_m[l];
}

/* The factory two-point model (velodyne-decoder 3.1) for one point, the angle addition folded
 * into per-laser constants as for Eq. (1): with u = cos(delta) sin(theta), v = cos(delta)
 * cos(theta), r = R + D and the near-region offsets ex = Dx' - D, ey = Dy' - D (0 when not near):
 *   x = (r + ex) u - H cos(theta),  y = (r + ey) v + H sin(theta),
 *   z = (r + (ex + ey)/2) sin(delta) + V,  ex = (Dx - D - 2.40 bx) + bx |r u|.
 * Every load is unconditional, so the selects are (zero-)masked ops, not masked loads. */
static inline void bc_point_factory(const bc_kernel *restrict k, unsigned l, float ce, float se,
                                    uint16_t raw, float *restrict x, float *restrict y,
                                    float *restrict z)
{
    const float cc = k->cd_cb[l], cs = k->cd_sb[l], hc = k->h_cb[l], hs = k->h_sb[l];
    const float u = se * cc - ce * cs;    /* cos(delta) sin(eps - beta) */
    const float v = ce * cc + se * cs;    /* cos(delta) cos(eps - beta) */
    const float hct = ce * hc + se * hs;  /* H cos(eps - beta) */
    const float hst = se * hc - ce * hs;  /* H sin(eps - beta) */
    const float r = (float)raw * (float)BC_PKT_DISTANCE_UNIT_M + k->dist_m[l];
    const float p = r * u, q = r * v;
    const int near = (uint32_t)raw < k->near_raw[l];
    const float ex = near ? k->tp_alpha_x[l] + fabsf(p) * k->tp_beta_x[l] : 0.0f;
    const float ey = near ? k->tp_alpha_y[l] + fabsf(q) * k->tp_beta_y[l] : 0.0f;
    *x = p + ex * u - hct;
    *y = q + ey * v + hst;
    *z = (r + 0.5f * (ex + ey)) * k->sin_d[l] + k->vert_m[l];
}

static inline float bc_f32_bits(uint32_t u)
{
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static inline void bc_cos_sin(const uint64_t *restrict cos_sin_eps, uint16_t azimuth, float *ce,
                              float *se)
{
    const uint64_t cs = cos_sin_eps[(int32_t)azimuth];
    *ce = bc_f32_bits((uint32_t)cs);
    *se = bc_f32_bits((uint32_t)(cs >> 32));
}

/* The loops over the 64 lasers of one firing column (slot 64c + l is laser l). Not inlined
 * on purpose: with the table as an opaque argument clang gathers with 32-bit indices
 * (vpgatherdq); inlined into the caller it saw the struct offsets and fell back to
 * 64-bit-index gathers of half the width. The gathers are what limits the kernel (perf), so
 * the _pair variants, used when both banks of the column carry the same epsilon (always for
 * a sane single-return packet: same block rotation, same firing times), fetch each angle once
 * for lasers j and j + 32. */
#define BC_DEFINE_LOOPS(model)                                                                 \
    BC_NOINLINE static void bc_kernel_loop_##model(                                            \
        const bc_kernel *restrict k, const uint64_t *restrict cos_sin_eps,                     \
        const uint16_t *restrict range_raw, const uint16_t *restrict azimuth,                  \
        float *restrict x, float *restrict y, float *restrict z)                               \
    {                                                                                          \
        BC_VECTORIZE                                                                           \
        for (unsigned l = 0; l < BC_NLASER; l++) {                                             \
            float ce, se;                                                                      \
            bc_cos_sin(cos_sin_eps, azimuth[l], &ce, &se);                                     \
            bc_point_##model(k, l, ce, se, range_raw[l], &x[l], &y[l], &z[l]);                 \
        }                                                                                      \
    }                                                                                          \
    BC_NOINLINE static void bc_kernel_loop_##model##_pair(                                     \
        const bc_kernel *restrict k, const uint64_t *restrict cos_sin_eps,                     \
        const uint16_t *restrict range_raw, const uint16_t *restrict azimuth,                  \
        float *restrict x, float *restrict y, float *restrict z)                               \
    {                                                                                          \
        const unsigned h = BC_NLASER / 2;                                                      \
        BC_VECTORIZE                                                                           \
        for (unsigned j = 0; j < h; j++) {                                                     \
            float ce, se;                                                                      \
            bc_cos_sin(cos_sin_eps, azimuth[j], &ce, &se);                                     \
            bc_point_##model(k, j, ce, se, range_raw[j], &x[j], &y[j], &z[j]);                 \
            bc_point_##model(k, j + h, ce, se, range_raw[j + h], &x[j + h], &y[j + h],         \
                             &z[j + h]);                                                       \
        }                                                                                      \
    }

BC_DEFINE_LOOPS(eq1)
BC_DEFINE_LOOPS(factory)

#if defined(__AVX512F__) && defined(__AVX512BW__)
#include <immintrin.h>

#define BC_WINDOW 32

/* For a column whose two banks carry the same angles (see the _pair loops): (cos, sin) of
 * the 32 angles az[0..31] without a gather, when they lie in one window [lo, lo + 32) of the
 * grid (a sane column spans ~17 units at 600 rpm, ~35 at 1200): four plain loads of the
 * interleaved table, two permutes each to split cos and sin, one two-register permute per
 * 16 angles and component. Returns 0 (caller falls back to the gathers) otherwise. */
static int bc_cos_sin_window(const uint64_t *restrict cos_sin_eps, const uint16_t *restrict az,
                             float *restrict ce, float *restrict se)
{
    const __m512i bank0 = _mm512_loadu_si512((const void *)az);
    if (_mm512_cmpneq_epi16_mask(bank0, _mm512_loadu_si512((const void *)(az + 32))))
        return 0;
    const __m256i m256 = _mm256_min_epu16(_mm512_castsi512_si256(bank0),
                                          _mm512_extracti64x4_epi64(bank0, 1));
    const __m128i m128 = _mm_min_epu16(_mm256_castsi256_si128(m256),
                                       _mm256_extracti128_si256(m256, 1));
    const unsigned lo = (unsigned)_mm_cvtsi128_si32(_mm_minpos_epu16(m128)) & 0xffffu;
    const __m512i d = _mm512_sub_epi16(bank0, _mm512_set1_epi16((short)lo));
    if (_mm512_test_epi16_mask(d, _mm512_set1_epi16(~(short)(BC_WINDOW - 1))) ||
        lo > BC_PKT_ROTATION_UNITS_PER_REV - BC_WINDOW)
        return 0;
    const float *w = (const float *)(const void *)(cos_sin_eps + lo);
    /* the next column's window, ~29 units on at 600 rpm */
    _mm_prefetch((const char *)(w + 64), _MM_HINT_T0);
    _mm_prefetch((const char *)(w + 96), _MM_HINT_T0);
    const __m512 q0 = _mm512_loadu_ps(w), q1 = _mm512_loadu_ps(w + 16);
    const __m512 q2 = _mm512_loadu_ps(w + 32), q3 = _mm512_loadu_ps(w + 48);
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
    const __m512 c_lo = _mm512_permutex2var_ps(q0, even, q1);
    const __m512 c_hi = _mm512_permutex2var_ps(q2, even, q3);
    const __m512 s_lo = _mm512_permutex2var_ps(q0, odd, q1);
    const __m512 s_hi = _mm512_permutex2var_ps(q2, odd, q3);
    const __m512i d0 = _mm512_cvtepu16_epi32(_mm512_castsi512_si256(d));
    const __m512i d1 = _mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(d, 1));
    _mm512_store_ps(ce, _mm512_permutex2var_ps(c_lo, d0, c_hi));
    _mm512_store_ps(ce + 16, _mm512_permutex2var_ps(c_lo, d1, c_hi));
    _mm512_store_ps(se, _mm512_permutex2var_ps(s_lo, d0, s_hi));
    _mm512_store_ps(se + 16, _mm512_permutex2var_ps(s_lo, d1, s_hi));
    return 1;
}

/* The _pair loops on angles already looked up (bc_cos_sin_window). */
#define BC_DEFINE_WINDOW_LOOP(model)                                                           \
    BC_NOINLINE static void bc_kernel_loop_##model##_window(                                   \
        const bc_kernel *restrict k, const float *restrict cev, const float *restrict sev,     \
        const uint16_t *restrict range_raw, float *restrict x, float *restrict y,              \
        float *restrict z)                                                                     \
    {                                                                                          \
        const unsigned h = BC_NLASER / 2;                                                      \
        BC_VECTORIZE                                                                           \
        for (unsigned j = 0; j < h; j++) {                                                     \
            bc_point_##model(k, j, cev[j], sev[j], range_raw[j], &x[j], &y[j], &z[j]);         \
            bc_point_##model(k, j + h, cev[j], sev[j], range_raw[j + h], &x[j + h],            \
                             &y[j + h], &z[j + h]);                                            \
        }                                                                                      \
    }

BC_DEFINE_WINDOW_LOOP(eq1)
BC_DEFINE_WINDOW_LOOP(factory)
#endif

/* laser_id[i] == i % 64 for every decoded packet (banks alternate upper, lower). */
static const uint8_t bc_slot_laser[BC_NSLOT] = {
#define BC_L8(n) (n), (n) + 1, (n) + 2, (n) + 3, (n) + 4, (n) + 5, (n) + 6, (n) + 7
#define BC_L64 BC_L8(0), BC_L8(8), BC_L8(16), BC_L8(24), BC_L8(32), BC_L8(40), BC_L8(48), BC_L8(56)
    BC_L64, BC_L64, BC_L64, BC_L64, BC_L64, BC_L64
#undef BC_L64
#undef BC_L8
};

static void bc_kernel_run(const bc_kernel *kernel, const uint16_t *range_raw,
                          const uint16_t *azimuth, float *x, float *y, float *z)
{
#if defined(__AVX512F__) && defined(__AVX512BW__)
    /* all six window lookups first: independent load-permute chains that overlap */
    _Alignas(64) float ce[BC_NCOLUMN][BC_WINDOW], se[BC_NCOLUMN][BC_WINDOW];
    int window[BC_NCOLUMN];
    for (unsigned c = 0; c < BC_NCOLUMN; c++)
        window[c] = bc_cos_sin_window(kernel->cos_sin_eps, azimuth + c * BC_NLASER, ce[c], se[c]);
#endif
    for (unsigned c = 0; c < BC_NCOLUMN; c++) {
        const unsigned o = c * BC_NLASER;
#if defined(__AVX512F__) && defined(__AVX512BW__)
        if (window[c]) {
            (kernel->model_id == BC_MODEL_EQ1 ? bc_kernel_loop_eq1_window
                                              : bc_kernel_loop_factory_window)(
                kernel, ce[c], se[c], range_raw + o, x + o, y + o, z + o);
            continue;
        }
#endif
        unsigned differ = 0;
        for (unsigned j = 0; j < BC_NLASER / 2; j++)
            differ |= (unsigned)(azimuth[o + j] ^ azimuth[o + j + BC_NLASER / 2]);
        const int pair = differ == 0;
        if (kernel->model_id == BC_MODEL_EQ1)
            (pair ? bc_kernel_loop_eq1_pair : bc_kernel_loop_eq1)(
                kernel, kernel->cos_sin_eps, range_raw + o, azimuth + o, x + o, y + o, z + o);
        else
            (pair ? bc_kernel_loop_factory_pair : bc_kernel_loop_factory)(
                kernel, kernel->cos_sin_eps, range_raw + o, azimuth + o, x + o, y + o, z + o);
    }
}

#if defined(__AVX512F__) && defined(__AVX512BW__)
/* block[i] == i / 32 */
static const uint8_t bc_slot_block[BC_NSLOT] = {
#define BC_B8(n) (n), (n), (n), (n), (n), (n), (n), (n)
#define BC_B32(n) BC_B8(n), BC_B8(n), BC_B8(n), BC_B8(n)
    BC_B32(0), BC_B32(1), BC_B32(2), BC_B32(3), BC_B32(4), BC_B32(5),
    BC_B32(6), BC_B32(7), BC_B32(8), BC_B32(9), BC_B32(10), BC_B32(11)
#undef BC_B32
#undef BC_B8
};
#if BC_NSLOT != 12 * 32 || BC_PKT_LASERS_PER_BLOCK != 32
#error "bc_slot_block assumes 12 blocks of 32 lasers"
#endif

#define BC_NCHUNK (BC_NSLOT / 16)

/* The compaction with compress-to-register and a full-width store at the running output
 * position: the store at pos[j] <= 16 j covers at most [16 j, 16 j + W) <= 384 <= capacity,
 * the lanes past the kept ones are overwritten by the next chunk or lie past count (allowed,
 * bc_correct.h); W = 16, 32 or 64 lanes from a chunk j that is a multiple of W / 16. Not the
 * compress-to-memory forms (reported microcoded, very slow on Zen 4; not measured here).
 * pos[j] is the output position of chunk j (16 slots), keep16[j] its keep mask. */
static void bc_compact_xyz(const float *restrict sx, const float *restrict sy,
                           const float *restrict sz, bc_points *out,
                           const uint16_t *restrict keep16, const uint16_t *restrict pos)
{
    float *restrict x = out->x_m, *restrict y = out->y_m, *restrict z = out->z_m;
    for (unsigned j = 0; j < BC_NCHUNK; j++) {
        const __mmask16 m = keep16[j];
        const unsigned p = pos[j];
        _mm512_storeu_ps(x + p, _mm512_maskz_compress_ps(m, _mm512_load_ps(sx + 16 * j)));
        _mm512_storeu_ps(y + p, _mm512_maskz_compress_ps(m, _mm512_load_ps(sy + 16 * j)));
        _mm512_storeu_ps(z + p, _mm512_maskz_compress_ps(m, _mm512_load_ps(sz + 16 * j)));
    }
}

static void bc_compact_u16(const uint16_t *restrict src, uint16_t *restrict dst,
                           const uint16_t *restrict keep16, const uint16_t *restrict pos)
{
#if defined(__AVX512VBMI2__)
    for (unsigned j = 0; j < BC_NCHUNK; j += 2) {
        const __mmask32 m = (__mmask32)keep16[j] | ((__mmask32)keep16[j + 1] << 16);
        _mm512_storeu_si512((void *)(dst + pos[j]),
                            _mm512_maskz_compress_epi16(
                                m, _mm512_loadu_si512((const void *)(src + 16 * j))));
    }
#else
    for (unsigned j = 0; j < BC_NCHUNK; j++) {
        const __m512i w = _mm512_cvtepu16_epi32(
            _mm256_loadu_si256((const __m256i *)(const void *)(src + 16 * j)));
        _mm256_storeu_si256((__m256i *)(void *)(dst + pos[j]),
                            _mm512_cvtepi32_epi16(_mm512_maskz_compress_epi32(keep16[j], w)));
    }
#endif
}

static void bc_compact_u8(const uint8_t *restrict src, uint8_t *restrict dst,
                          const uint16_t *restrict keep16, const uint16_t *restrict pos)
{
#if defined(__AVX512VBMI2__)
    for (unsigned j = 0; j < BC_NCHUNK; j += 4) {
        const __mmask64 m = (__mmask64)keep16[j] | ((__mmask64)keep16[j + 1] << 16) |
                            ((__mmask64)keep16[j + 2] << 32) | ((__mmask64)keep16[j + 3] << 48);
        _mm512_storeu_si512((void *)(dst + pos[j]),
                            _mm512_maskz_compress_epi8(
                                m, _mm512_loadu_si512((const void *)(src + 16 * j))));
    }
#else
    for (unsigned j = 0; j < BC_NCHUNK; j++) {
        const __m512i w = _mm512_cvtepu8_epi32(
            _mm_loadu_si128((const __m128i *)(const void *)(src + 16 * j)));
        _mm_storeu_si128((__m128i *)(void *)(dst + pos[j]),
                         _mm512_cvtepi32_epi8(_mm512_maskz_compress_epi32(keep16[j], w)));
    }
#endif
}
#endif

/* Corrects the 384 slots and writes the points in wire order. A clean packet (no zero range,
 * no duplicate, every laser enabled) is corrected straight into the output; otherwise into a
 * scratch copy, then compacted: with AVX-512 by compress stores (~1 Gpts/s at 10 % zeros),
 * else through a branch-free index list and plain copy loops (this beat a one-pass
 * branch-free copy and 32-bit gathers on Zen 4, ~0.3 Gpts/s at 10 % zeros).
 * time_offset == NULL: the single/dual-return firing-time table. */
static void bc_correct_slots(const bc_kernel *restrict kernel, const uint16_t *restrict range,
                             const uint16_t *restrict azimuth, const uint8_t *restrict intensity,
                             const uint16_t *time_offset, int dual,
                             const uint8_t *restrict emit, unsigned zero, unsigned dup,
                             bc_points *out, bc_correct_counters *counters)
{
    _Alignas(64) uint16_t toff_local[BC_NSLOT];
    const int clean = zero == 0 && dup == 0 && kernel->all_enabled;
    if (time_offset == NULL) {
        /* a clean packet gets the firing times straight into the output */
        uint16_t *t = clean && out->time_offset_100ns ? out->time_offset_100ns : toff_local;
        for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)
            memcpy(t + b * BC_PKT_LASERS_PER_BLOCK,
                   bc_firing_t_100ns_table[dual ? b / 4u : b / 2u],
                   sizeof bc_firing_t_100ns_table[0]);
        time_offset = t;
    }
    size_t n = BC_NSLOT;
    unsigned disabled = 0;
    if (clean) {
        bc_kernel_run(kernel, range, azimuth, out->x_m, out->y_m, out->z_m);
        if (out->intensity)
            memcpy(out->intensity, intensity, BC_NSLOT);
        if (out->laser_id)
            memcpy(out->laser_id, bc_slot_laser, BC_NSLOT);
        if (out->time_offset_100ns && time_offset != out->time_offset_100ns)
            memcpy(out->time_offset_100ns, time_offset, sizeof(uint16_t) * BC_NSLOT);
        if (out->azimuth_cdeg)
            memcpy(out->azimuth_cdeg, azimuth, sizeof(uint16_t) * BC_NSLOT);
        if (out->range_raw)
            memcpy(out->range_raw, range, sizeof(uint16_t) * BC_NSLOT);
        if (out->block)
            for (unsigned i = 0; i < BC_NSLOT; i++)
                out->block[i] = (uint8_t)(i / BC_PKT_LASERS_PER_BLOCK);
    } else {
        _Alignas(64) float sx[BC_NSLOT], sy[BC_NSLOT], sz[BC_NSLOT];
        bc_kernel_run(kernel, range, azimuth, sx, sy, sz);
#if defined(__AVX512F__) && defined(__AVX512BW__)
        /* keep = bit 0 of emit & enabled, as the scalar loop below computes it */
        _Alignas(64) uint16_t keep16[BC_NCHUNK], pos[BC_NCHUNK];
        const __m512i one = _mm512_set1_epi8(1);
        const __mmask64 en =
            _mm512_test_epi8_mask(_mm512_loadu_si512((const void *)kernel->enabled), one);
        n = 0;
        for (unsigned c = 0; c < BC_NCOLUMN; c++) {
            const __mmask64 e = _mm512_test_epi8_mask(
                _mm512_loadu_si512((const void *)(emit + c * BC_NLASER)), one);
            const uint64_t keep = (uint64_t)(e & en);
            disabled += (unsigned)__builtin_popcountll((uint64_t)(e & ~en));
            for (unsigned q = 0; q < 4; q++) {
                const uint16_t m = (uint16_t)(keep >> (16 * q));
                keep16[4 * c + q] = m;
                pos[4 * c + q] = (uint16_t)n;
                n += (size_t)__builtin_popcount(m);
            }
        }
        bc_compact_xyz(sx, sy, sz, out, keep16, pos);
        if (out->intensity)
            bc_compact_u8(intensity, out->intensity, keep16, pos);
        if (out->laser_id)
            bc_compact_u8(bc_slot_laser, out->laser_id, keep16, pos);
        if (out->time_offset_100ns)
            bc_compact_u16(time_offset, out->time_offset_100ns, keep16, pos);
        if (out->azimuth_cdeg)
            bc_compact_u16(azimuth, out->azimuth_cdeg, keep16, pos);
        if (out->range_raw)
            bc_compact_u16(range, out->range_raw, keep16, pos);
        if (out->block)
            bc_compact_u8(bc_slot_block, out->block, keep16, pos);
#else
        _Alignas(64) uint16_t idx[BC_NSLOT];
        n = 0;
        for (unsigned i = 0; i < BC_NSLOT; i++) {
            const unsigned keep = emit[i] & kernel->enabled[i % BC_NLASER];
            disabled += emit[i] & !keep;
            idx[n] = (uint16_t)i;
            n += keep;
        }
        float *restrict x = out->x_m, *restrict y = out->y_m, *restrict z = out->z_m;
        for (size_t m = 0; m < n; m++) {
            x[m] = sx[idx[m]];
            y[m] = sy[idx[m]];
            z[m] = sz[idx[m]];
        }
        if (out->intensity) {
            uint8_t *restrict o = out->intensity;
            for (size_t m = 0; m < n; m++)
                o[m] = intensity[idx[m]];
        }
        if (out->laser_id) {
            uint8_t *restrict o = out->laser_id;
            for (size_t m = 0; m < n; m++)
                o[m] = (uint8_t)(idx[m] % BC_NLASER);
        }
        if (out->time_offset_100ns) {
            uint16_t *restrict o = out->time_offset_100ns;
            for (size_t m = 0; m < n; m++)
                o[m] = time_offset[idx[m]];
        }
        if (out->azimuth_cdeg) {
            uint16_t *restrict o = out->azimuth_cdeg;
            for (size_t m = 0; m < n; m++)
                o[m] = azimuth[idx[m]];
        }
        if (out->range_raw) {
            uint16_t *restrict o = out->range_raw;
            for (size_t m = 0; m < n; m++)
                o[m] = range[idx[m]];
        }
        if (out->block) {
            uint8_t *restrict o = out->block;
            for (size_t m = 0; m < n; m++)
                o[m] = (uint8_t)(idx[m] / BC_PKT_LASERS_PER_BLOCK);
        }
#endif
    }
    out->count = n;
    if (counters) {
        counters->packets++;
        counters->points += n;
        counters->no_return += zero;
        counters->dual_duplicate += dup;
        counters->disabled_laser += disabled;
    }
}

bc_status bc_correct_decoded(const bc_kernel *kernel, const bc_decoded_packet *packet,
                             bc_points *out, bc_correct_counters *counters)
{
    if (kernel == NULL || packet == NULL || out == NULL || out->x_m == NULL ||
        out->y_m == NULL || out->z_m == NULL)
        return BC_ERR_NULL_ARGUMENT;
    out->count = 0;
    if (out->capacity < BC_NSLOT)
        return BC_ERR_BUFFER_TOO_SMALL;
    unsigned differ = 0;
    for (unsigned i = 0; i < BC_NSLOT; i++)
        differ |= (unsigned)(packet->laser_id[i] ^ bc_slot_laser[i]);
    if (differ || packet->dual_duplicate_count > packet->no_return_count)
        return BC_ERR_PACKET_BLOCK_ID;
    bc_correct_slots(kernel, packet->range_raw, packet->azimuth_cdeg, packet->intensity,
                     packet->time_offset_100ns, packet->dual_return, packet->emit,
                     (unsigned)(packet->no_return_count - packet->dual_duplicate_count),
                     packet->dual_duplicate_count, out, counters);
    return BC_OK;
}

/* Decode (range, epsilon, intensity only) and correct; the emit flags are computed only for
 * packets that are not clean. */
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
    _Alignas(64) uint16_t range[BC_NSLOT], azimuth[BC_NSLOT];
    _Alignas(64) uint8_t intensity[BC_NSLOT], emit[BC_NSLOT];
    unsigned zero = 0, dup = 0;
    int dual = 0;
    if (st == BC_OK)
        st = bc_packet_decode_core(bytes, length, range, azimuth, intensity, NULL, &zero, &dual);
    if (st != BC_OK) {
        if (counters && st < BC_STATUS_COUNT)
            counters->malformed[st]++;
        return st;
    }
    if (zero != 0 || dual || !kernel->all_enabled)
        dup = bc_packet_emit(range, dual, emit);
    bc_correct_slots(kernel, range, azimuth, intensity, NULL, dual, emit, zero, dup, out,
                     counters);
    return BC_OK;
}
