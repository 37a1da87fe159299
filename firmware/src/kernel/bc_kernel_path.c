/* The correction kernel, compiled once per path (firmware/CMakeLists.txt): BC_PATH_SUFFIX names
 * the path (generic, avx2, avx512, avx512vbmi2, neon) and the object gets that target's flags;
 * the only external symbol is bc_kernel_ops_<suffix>, which bc_kernel_init (bc_correct.c)
 * selects by CPU feature detection. Eq. (1) or the factory two-point model applied by angle
 * addition over structure-of-arrays data with the tables bc_kernel_init precomputed.
 *
 * Layout: the inner loops run over the 64 lasers of one firing column (slot = 64*column +
 * laser, guaranteed by bc_packet_decode), so per-laser constants are contiguous loads. Both
 * models fold the angle addition into per-laser constants (cos(delta)cos(beta), H sin(beta),
 * ...), so no per-point cos/sin(eps - beta).
 *
 * Every path computes the same float32 operations in the same order and nothing is contracted
 * into fused multiply-adds (-ffp-contract=off, and no FMA intrinsics), so every path, every
 * compiler and every CPU gives bit-identical points: a table corrects the same everywhere and
 * the paths are tested against the generic one bit for bit (tests/c/test_kernel_paths.c).
 * (Until the dispatch, clang was allowed to fuse here; the AVX2 rate without fusion is below.)
 *
 * Encoder-grid lookup, per path. The (cos, sin) of a column whose two banks carry the same
 * angles (every sane single-return column) is looked up once for lasers j and j + 32.
 *  - generic: one 64-bit load (cos|sin interleaved) per angle, a gather where the target has
 *    one (the _pair loops);
 *  - avx512: the 32 angles of a column from a 32-unit window of the grid, four plain loads and
 *    register permutes (bc_cos_sin_window), the six windows of a packet looked up before the
 *    six column loops so the chains overlap; otherwise 64-bit gathers;
 *  - avx2, the default interpolated angle at a sane spin (<= 4130 rpm): no per-slot lookups at
 *    all: the angle of slot j of block b is rotation(b) + rate dt(j), so (cos, sin) by angle
 *    addition from the grid entry of the block rotation and cos, sin of rate dt(j) (short
 *    polynomials, once per packet), the per-laser cos(delta)cos(beta), cos(delta)sin(beta)
 *    folded into them once per packet too (bc_angles.pc, qc): two products and two fused
 *    multiply-adds per 8 slots in the point loop give u = cos(delta) sin(eps - beta) and
 *    v = cos(delta) cos(eps - beta) directly, 15 multiplies/FMAs per 8 factory points instead
 *    of 19 (bc_angles.rotate; factory d+c ~900 -> ~1060 Mpts/s on Zen 3, then x1.12-1.15 in
 *    one process against the kernel before, 10 % empty x1.03-1.07);
 *  - avx2 otherwise (rounded mode, faster spins, decoded packets): no gathers (slow on AMD):
 *    the firing angles rise with the laser index, so 8 consecutive lasers of a column span at
 *    most ~5 units at 600 rpm (~10 at 1200): an 8- or 16-entry window of the split cos and sin
 *    grids, one or two permutes (and a blend) per 8 angles (bc_grid8); a group that does not
 *    fit (wrap at 36000, odd packets) takes an 8-lane gather;
 *  - every path: the grid entry of epsilon is refined to the unrounded angle epsilon + phi to
 *    first order (bc_angle_refine), unless the kernel is set to the rounded mode;
 *  - neon: the same idea with 4 lasers and an 8-entry window, a two-register table lookup
 *    (vqtbl2q_u8) per 4 angles.
 *
 * Packets with zero ranges, dual duplicates or disabled lasers (real scans: sky, absorbers) take
 * the compaction path: the kept slots packed in wire order.
 *  - generic: corrected into scratch, a branch-free index list and copy loops;
 *  - avx512: corrected into scratch, compress-to-register of each 16/32/64-slot chunk and a
 *    full-width store at the running output position (VBMI2 for 8/16-bit lanes, else widened
 *    to 32 bits);
 *  - neon: corrected into scratch, then a left-pack table (bc_kernel.lpack8, the lane indices
 *    of the kept slots of every 8-bit mask): per 8 slots one vqtbl of each loaded chunk and
 *    one full-width store at the running position;
 *  - avx2: no scratch: in the point loop each chunk's coordinates are left-packed in registers
 *    (one vpermps each, the index from lpk[m].idx32) and stored at the running position, a
 *    popcount of the chunk's mask byte (no arrays of masks and positions); intensity (pshufb,
 *    in place), laser id (a byte add) and time (a 16-bit add of the chunk's base time and the
 *    packed firing pattern, lpk[m].time) in the same loop when all three are asked for; the
 *    other arrays after it, one loop each (bc_pack_rest).
 * The stores at pos[j] <= 8 j cover at most [8 j, 8 j + 8) <= 384 <= capacity: lanes past the
 * kept ones are overwritten by the next chunk or lie past count (allowed, bc_correct.h).
 * On Zen 3 (AVX2, 10 % empty) the compaction is limited by memory operations and the one
 * cross-lane shuffle pipe, not by the multiply-adds: without the three vpermps per chunk
 * (wrong output, measured only) the packed loop ran at the clean loop's rate per slot
 * (gap/clean 0.89, 10 % fewer points), with them 0.70 on the points alone; vpermilps (in-lane,
 * 0.5 cycle against ~1.3 for vpermps in a throughput loop here) and two 128-bit stores per
 * coordinate were no faster (twice the stores), nor was correcting into scratch and packing
 * in a second loop (0.50 against 0.54). The loop is short of general registers: the six output
 * pointers, the kernel and three indices; every extra pointer was a reload from the stack per
 * chunk (up to 9 per chunk of ~60 instructions). Hence every table the chunk reads is addressed
 * from the kernel (one 64-byte entry per mask, the chunk laser ids, the time bases at a fixed
 * offset per return mode: the rest variants BC_REST_*), the mask is read as a byte, the
 * intensities are packed in place, and the packed path is inlined into the packet path (its
 * ranges, angles and masks on that frame's stack, rsp-relative); with the other arrays in the
 * loop, the two blocks of a column per iteration (constant laser indices). Side by side (static
 * builds of the kernel before and after, alternated, load 8-9): 10 % empty 630-725 -> 824-868
 * Mpts/s, gap/clean 0.46-0.53 -> 0.59-0.61 (docs/design.md).
 * Earlier: packing intensity, laser and time as one 32-bit lane with one vpermd and splitting
 * them after (8 shuffles per chunk) was no faster than three loops; the running popcounts
 * instead of the mask/position arrays gave x1.10-1.15, the packing inside the point loop
 * x1.20-1.33 over the kernel before both (side by side in one process, old and new function
 * tables on the same packets), a single merged loop for the arrays after the points none.
 *
 * Measurements before the dispatch (one AVX-512 object), beamcal-bench kernel, clang 14 -O3
 * -march=native, Zen 4, thread CPU time, median pass (machine shared and noisy, 3+ runs each),
 * Mpts/s:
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
 * factory decode+correct, bench gap_mpts_per_s (2-3 runs each, noisy shared 2-core host):
 *                                 10 % no-return     30 % no-return
 *   scalar index list + copies    268-298 Mpts/s     244-263
 *   compress-to-register stores   650-970            434-687
 * The encoder angle epsilon is computed by the decoding core (bc_packet_core.h, bit-exact
 * binary32), which each path compiles for its own target. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#endif

#include <math.h>
#include <string.h>

#include "bc_kernel_internal.h"
#include "bc_packet_core.h"

#define BC_NCHUNK8 (BC_NSLOT / 8)
/* 8-slot chunks of the left-pack compaction */

#define BC_PATH_IS_GENERIC 1
#define BC_PATH_IS_AVX2 2
#define BC_PATH_IS_AVX512 3
#define BC_PATH_IS_NEON 4
#if !defined(BC_PATH_SUFFIX) || !defined(BC_PATH_KIND)
#error "compile with -DBC_PATH_SUFFIX=<name> -DBC_PATH_KIND=<1..4> (firmware/CMakeLists.txt)"
#endif
#define BC_KIND_GENERIC (BC_PATH_KIND == BC_PATH_IS_GENERIC)
#define BC_KIND_AVX2 (BC_PATH_KIND == BC_PATH_IS_AVX2)
#define BC_KIND_AVX512 (BC_PATH_KIND == BC_PATH_IS_AVX512)
#define BC_KIND_NEON (BC_PATH_KIND == BC_PATH_IS_NEON)

#if defined(BC_KERNEL_EMULATE_X86)
/* Test only (tests/c/CMakeLists.txt, test_kernel_emulated.c): the avx512 paths compiled for any
 * CPU with SIMD Everywhere's portable implementations of the x86 intrinsics (libsimde-dev) in
 * place of <immintrin.h>, so that their code runs where AVX-512 does not (never in the library
 * or the dispatch); bc_simde_shim.h adds the few intrinsics SIMDe 0.7.4 lacks.
 * BC_KERNEL_EMULATE_VBMI2 selects the avx512vbmi2 variant. */
#if !BC_KIND_AVX512
#error "BC_KERNEL_EMULATE_X86 is for the avx512 paths (BC_PATH_KIND 3)"
#endif
#define SIMDE_ENABLE_NATIVE_ALIASES
#include <simde/x86/avx512.h>
#include "bc_simde_shim.h"
#else
#if BC_KIND_AVX2 || BC_KIND_AVX512
#if !defined(__AVX2__) || !defined(__BMI2__)
#error "the avx2 and avx512 paths need -mavx2 -mbmi2 (firmware/CMakeLists.txt)"
#endif
#include <immintrin.h>
#endif
#if BC_KIND_AVX512 && !(defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__))
#error "the avx512 path needs -mavx512f -mavx512bw -mavx512vl"
#endif
#endif
/* the avx512vbmi2 path's 8- and 16-bit compress */
#if defined(__AVX512VBMI2__) || (defined(BC_KERNEL_EMULATE_X86) && defined(BC_KERNEL_EMULATE_VBMI2))
#define BC_AVX512_VBMI2 1
#else
#define BC_AVX512_VBMI2 0
#endif
#if BC_KIND_NEON
#if !defined(__aarch64__) || !defined(__ARM_NEON) || !defined(__ORDER_LITTLE_ENDIAN__) || \
    __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the neon path is for little-endian aarch64"
#endif
#include <arm_neon.h>
#endif

#define BC_CAT2(a, b) a##_##b
#define BC_CAT(a, b) BC_CAT2(a, b)
#define BC_PATH_OPS BC_CAT(bc_kernel_ops, BC_PATH_SUFFIX)
#define BC_PATH_ID BC_CAT(BC_KERNEL_PATH, BC_PATH_ENUM)

#if defined(__GNUC__)
#define BC_NOINLINE __attribute__((noinline))
#define BC_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define BC_NOINLINE
#define BC_ALWAYS_INLINE inline
#endif

/* The AVX-512 path keeps what it was measured with (firmware/README.md): clang may fuse the
 * point arithmetic into FMA there (scoped to the point functions: the encoder angle of the
 * decoding core in this file must not be contracted). The avx2 path uses FMA intrinsics; the
 * generic and neon paths compute without contraction, bit-identically to each other. */
#if BC_KIND_AVX512 && defined(__clang__)
#define BC_POINT_CONTRACT _Pragma("clang fp contract(fast)")
#else
#define BC_POINT_CONTRACT
#endif

/* bc_correct_slots (and through it the packed path) inlined into the packet path with clang
 * (its ranges, angles and masks then on that frame's stack, rsp-relative in the point loop:
 * x1.06 with 10 % empty); gcc 12 decides itself (forced, its 10 % empty set was slower:
 * gap/clean 0.52-0.56 against 0.64-0.67, clean the same) */
#if defined(__clang__)
#define BC_SLOTS_INLINE BC_ALWAYS_INLINE
#else
#define BC_SLOTS_INLINE inline
#endif

#if defined(__clang__)
#define BC_NO_UNROLL _Pragma("clang loop unroll(disable)")
#elif defined(__GNUC__)
#define BC_NO_UNROLL _Pragma("GCC unroll 1")
#else
#define BC_NO_UNROLL
#endif

#if defined(__clang__)
#define BC_VECTORIZE _Pragma("clang loop vectorize(enable) vectorize_width(16) interleave(enable)")
#elif defined(__GNUC__)
#define BC_VECTORIZE _Pragma("GCC ivdep")
#else
#define BC_VECTORIZE
#endif

#if !BC_KIND_AVX2 /* the AVX2 path has these in intrinsics (bc_eq1_8, bc_factory_8) */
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
    BC_POINT_CONTRACT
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
 *   x = (r + ex) u - H cos(theta),  y = (r + ey) v + H sin(theta),  H cos(theta) = g v,
 *   H sin(theta) = g u with g = H / cos(delta),
 *   z = (r + (ex + ey)/2) sin(delta) + V,  ex = (Dx - D - 2.40 bx) + bx |r u|.
 * Every load is unconditional, so the selects are blends or (zero-)masked ops, not masked loads. */
static inline void bc_point_factory(const bc_kernel *restrict k, unsigned l, float ce, float se,
                                    uint16_t raw, float *restrict x, float *restrict y,
                                    float *restrict z)
{
    BC_POINT_CONTRACT
    const float cc = k->cd_cb[l], cs = k->cd_sb[l], g = k->h_over_cd[l];
    const float u = se * cc - ce * cs;    /* cos(delta) sin(eps - beta) */
    const float v = ce * cc + se * cs;    /* cos(delta) cos(eps - beta) */
    const float r = (float)raw * (float)BC_PKT_DISTANCE_UNIT_M + k->dist_m[l];
    const float p = r * u, q = r * v;
    const int near = (int32_t)raw < k->near_raw[l];
    /* loaded unconditionally, so that the selects are blends and not masked loads (which
     * clang emitted for `near ? k->tp_alpha_x[l] + ... : 0`; vmaskmovps is slow on AMD) */
    const float ax = k->tp_alpha_x[l], bx = k->tp_beta_x[l];
    const float ay = k->tp_alpha_y[l], by = k->tp_beta_y[l];
    const float ex = near ? ax + fabsf(p) * bx : 0.0f;
    const float ey = near ? ay + fabsf(q) * by : 0.0f;
    /* H cos(eps - beta) = (H / cos delta) v, H sin(eps - beta) = (H / cos delta) u */
    *x = p + ex * u - g * v;
    *y = q + ey * v + g * u;
    *z = (r + 0.5f * (ex + ey)) * k->sin_d[l] + k->vert_m[l];
}

#endif

#if BC_KIND_GENERIC || BC_KIND_AVX512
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

#endif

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
        const float *restrict frac, float *restrict x, float *restrict y, float *restrict z)   \
    {                                                                                          \
        const float scale = k->frac_scale;                                                     \
        BC_VECTORIZE                                                                           \
        for (unsigned l = 0; l < BC_NLASER; l++) {                                             \
            float ce, se;                                                                      \
            bc_cos_sin(cos_sin_eps, azimuth[l], &ce, &se);                                     \
            bc_angle_refine(frac[l], scale, &ce, &se);                                         \
            bc_point_##model(k, l, ce, se, range_raw[l], &x[l], &y[l], &z[l]);                 \
        }                                                                                      \
    }                                                                                          \
    BC_NOINLINE static void bc_kernel_loop_##model##_pair(                                     \
        const bc_kernel *restrict k, const uint64_t *restrict cos_sin_eps,                     \
        const uint16_t *restrict range_raw, const uint16_t *restrict azimuth,                  \
        const float *restrict frac, float *restrict x, float *restrict y, float *restrict z)   \
    {                                                                                          \
        const unsigned h = BC_NLASER / 2;                                                      \
        const float scale = k->frac_scale;                                                     \
        BC_VECTORIZE                                                                           \
        for (unsigned j = 0; j < h; j++) {                                                     \
            float ce, se;                                                                      \
            bc_cos_sin(cos_sin_eps, azimuth[j], &ce, &se);                                     \
            bc_angle_refine(frac[j], scale, &ce, &se);                                         \
            bc_point_##model(k, j, ce, se, range_raw[j], &x[j], &y[j], &z[j]);                 \
            bc_point_##model(k, j + h, ce, se, range_raw[j + h], &x[j + h], &y[j + h],         \
                             &z[j + h]);                                                       \
        }                                                                                      \
    }

#if BC_KIND_GENERIC || BC_KIND_AVX512
BC_DEFINE_LOOPS(eq1)
BC_DEFINE_LOOPS(factory)
#endif
#if BC_KIND_AVX512

#define BC_WINDOW 32

/* For a column whose two banks carry the same angles (see the _pair loops): (cos, sin) of
 * the 32 angles az[0..31] without a gather, when they lie in one window [lo, lo + 32) of the
 * grid (a sane column spans ~17 units at 600 rpm, ~35 at 1200): four plain loads of the
 * interleaved table, two permutes each to split cos and sin, one two-register permute per
 * 16 angles and component. Returns 0 (caller falls back to the gathers) otherwise. */
static int bc_cos_sin_window(const uint64_t *restrict cos_sin_eps, const uint16_t *restrict az,
                             const float *restrict frac, float scale, float *restrict ce,
                             float *restrict se)
{
    const __m512i bank0 = _mm512_loadu_si512((const void *)az);
    if (_mm512_cmpneq_epi16_mask(bank0, _mm512_loadu_si512((const void *)(az + 32))))
        return 0;
    const __m512i f0 = _mm512_loadu_si512((const void *)frac);
    const __m512i f1 = _mm512_loadu_si512((const void *)(frac + 16));
    if (_mm512_cmpneq_epi32_mask(f0, _mm512_loadu_si512((const void *)(frac + 32))) |
        _mm512_cmpneq_epi32_mask(f1, _mm512_loadu_si512((const void *)(frac + 48))))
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
    /* the fraction: c - d s, s + d c with d = phi * scale (bc_angle_refine) */
    const __m512 vs = _mm512_set1_ps(scale);
    const __m512 dd0 = _mm512_mul_ps(_mm512_castsi512_ps(f0), vs);
    const __m512 dd1 = _mm512_mul_ps(_mm512_castsi512_ps(f1), vs);
    const __m512 c0 = _mm512_permutex2var_ps(c_lo, d0, c_hi);
    const __m512 c1 = _mm512_permutex2var_ps(c_lo, d1, c_hi);
    const __m512 s0 = _mm512_permutex2var_ps(s_lo, d0, s_hi);
    const __m512 s1 = _mm512_permutex2var_ps(s_lo, d1, s_hi);
    _mm512_store_ps(ce, _mm512_sub_ps(c0, _mm512_mul_ps(dd0, s0)));
    _mm512_store_ps(ce + 16, _mm512_sub_ps(c1, _mm512_mul_ps(dd1, s1)));
    _mm512_store_ps(se, _mm512_add_ps(s0, _mm512_mul_ps(dd0, c0)));
    _mm512_store_ps(se + 16, _mm512_add_ps(s1, _mm512_mul_ps(dd1, c1)));
    return 1;
}

#endif

#if BC_KIND_AVX512 || BC_KIND_NEON
/* The _pair loops on angles already looked up (bc_cos_sin_window, bc_lookup_column). */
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

#if BC_KIND_NEON
/* Every laser with its own looked-up angle (the banks of the column differ). */
#define BC_DEFINE_ANGLES_LOOP(model)                                                           \
    BC_NOINLINE static void bc_kernel_loop_##model##_angles(                                   \
        const bc_kernel *restrict k, const float *restrict cev, const float *restrict sev,     \
        const uint16_t *restrict range_raw, float *restrict x, float *restrict y,              \
        float *restrict z)                                                                     \
    {                                                                                          \
        BC_VECTORIZE                                                                           \
        for (unsigned l = 0; l < BC_NLASER; l++)                                               \
            bc_point_##model(k, l, cev[l], sev[l], range_raw[l], &x[l], &y[l], &z[l]);         \
    }
BC_DEFINE_ANGLES_LOOP(eq1)
BC_DEFINE_ANGLES_LOOP(factory)
#endif

#if !BC_KIND_AVX2
typedef struct bc_angles bc_angles; /* only the AVX2 path looks the angles up in its decoder */
typedef struct bc_keep bc_keep;     /* ... and computes the kept slots from the ranges */
#endif

#if BC_KIND_AVX2
/* The encoder-grid (cos, sin) of every slot of a packet, per block of 32 (filled by the decoder
 * while the angles are still in registers, or from an azimuth array): block b uses
 * c[src[b]], s[src[b]] (blocks with the same angles share one lookup). */
typedef struct bc_angles {
    _Alignas(32) float c[BC_PKT_BLOCK_COUNT][BC_PKT_LASERS_PER_BLOCK];
    _Alignas(32) float s[BC_PKT_BLOCK_COUNT][BC_PKT_LASERS_PER_BLOCK];
    uint8_t src[BC_PKT_BLOCK_COUNT];
    /* rotate (interpolated mode, rate <= BC_ROTATE_MAX_RATE): no per-slot lookups; the angle of
     * slot j of block b is rotation(b) + d(j), d(j) = rate dt(0, j), by angle addition from
     * c0[b], s0[b] = cos, sin of the grid entry of rotation(b) */
    int rotate;
    float c0[BC_PKT_BLOCK_COUNT], s0[BC_PKT_BLOCK_COUNT];
    /* and the laser's own angles folded in, once per packet (d = rate dt(j), j = l % 32):
     * P = cos(delta) cos(d - beta), Q = cos(delta) sin(d - beta), so that
     * u = cos(delta) sin(eps - beta) = s0 P + c0 Q and v = cos(delta) cos(eps - beta) = c0 P - s0 Q:
     * two products and two fused multiply-adds per 8 slots give both (the angle addition and
     * then the laser's beta took eight) */
    _Alignas(32) float pc[BC_NLASER], qc[BC_NLASER];
} bc_angles;

/* The angle addition is used up to this rate [0.01 deg/s] (4130 rpm; the sensor spins at
 * 300-1200 rpm): then d = rate dt Delta <= 0.020 rad over a column (45.7 us) and the
 * polynomials cos d = 1 - d^2/2 + d^4/24, sin d = d - d^3/6 are within 3e-11. */
#define BC_ROTATE_MAX_RATE 2.48e6f

/* (cos, sin) of 8 angles (< 36000, 32-bit lanes) from the 16 grid entries starting at the
 * first one: the angles of consecutive lasers rise, 8 of them span at most ~5 units at 600 rpm
 * (~7 at 1200): one register of 8 entries and a permute, else 16 entries where
 * permutevar8x32 uses bits 0-2 of the offset d and bit 3 picks the second register
 * (blendv on the sign bit). lo + 15 < 36000 + BC_EPS_PAD keeps both loads in the padded grids,
 * and every entry used is the angle itself. Scalar loads when an offset is outside [0, 16). */
static inline void bc_grid8(const bc_kernel *restrict k, __m256i a, __m256 *vc, __m256 *vs)
{
    const unsigned lo = (unsigned)_mm256_cvtsi256_si32(a);
    const __m256i d = _mm256_sub_epi32(a, _mm256_set1_epi32((int)lo));
    const float *c = k->cos_eps + lo, *s = k->sin_eps + lo;
    if (_mm256_testz_si256(d, _mm256_set1_epi32(~7))) { /* one register: up to ~1400 rpm */
        *vc = _mm256_permutevar8x32_ps(_mm256_loadu_ps(c), d);
        *vs = _mm256_permutevar8x32_ps(_mm256_loadu_ps(s), d);
        return;
    }
    if (_mm256_testz_si256(d, _mm256_set1_epi32(~15))) {
        const __m256 upper = _mm256_castsi256_ps(_mm256_slli_epi32(d, 28));
        *vc = _mm256_blendv_ps(_mm256_permutevar8x32_ps(_mm256_loadu_ps(c), d),
                               _mm256_permutevar8x32_ps(_mm256_loadu_ps(c + 8), d), upper);
        *vs = _mm256_blendv_ps(_mm256_permutevar8x32_ps(_mm256_loadu_ps(s), d),
                               _mm256_permutevar8x32_ps(_mm256_loadu_ps(s + 8), d), upper);
        return;
    }
    const __m256i rev = _mm256_set1_epi32(BC_REV - 1);
    a = _mm256_min_epu32(a, rev); /* the angles are < 36000; the clamp only keeps the index safe */
    *vc = _mm256_i32gather_ps(k->cos_eps, a, 4);
    *vs = _mm256_i32gather_ps(k->sin_eps, a, 4);
}

/* The grid entries of 8 angles refined by their fractions phi (bc_angle_refine, fused):
 * c - d s, s + d c with d = phi * scale. */
static inline void bc_lookup8(const bc_kernel *restrict k, __m256i a, __m256 phi,
                              float *restrict ce, float *restrict se)
{
    __m256 c, s;
    bc_grid8(k, a, &c, &s);
    const __m256 d = _mm256_mul_ps(phi, _mm256_set1_ps(k->frac_scale));
    _mm256_store_ps(ce, _mm256_fnmadd_ps(d, s, c));
    _mm256_store_ps(se, _mm256_fmadd_ps(d, c, s));
}

/* The lookups from a decoded packet's azimuth array (bc_correct_decoded). */
static void bc_angles_from_azimuth(const bc_kernel *restrict k, const uint16_t *restrict azimuth,
                                   const float *restrict frac, bc_angles *restrict ang)
{
    ang->rotate = 0;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        const uint16_t *az = azimuth + b * BC_PKT_LASERS_PER_BLOCK;
        const float *fr = frac + b * BC_PKT_LASERS_PER_BLOCK;
        if (b > 0 && memcmp(az, az - BC_PKT_LASERS_PER_BLOCK, 2 * BC_PKT_LASERS_PER_BLOCK) == 0 &&
            memcmp(fr, fr - BC_PKT_LASERS_PER_BLOCK, 4 * BC_PKT_LASERS_PER_BLOCK) == 0) {
            ang->src[b] = ang->src[b - 1];
            continue;
        }
        ang->src[b] = (uint8_t)b;
        for (unsigned q = 0; q < 4; q++)
            bc_lookup8(k,
                       _mm256_cvtepu16_epi32(
                           _mm_loadu_si128((const __m128i *)(const void *)(az + 8 * q))),
                       _mm256_loadu_ps(fr + 8 * q), ang->c[b] + 8 * q, ang->s[b] + 8 * q);
    }
}
#endif

#if BC_KIND_NEON
#define BC_GROUP 4
/* (cos, sin) of the 4 angles az[0..3] from the 8 grid entries starting at az[0] by one
 * two-register byte lookup each; 0 if one lies outside (az[j] - az[0] not in [0, 8)). */
static inline int bc_window8(const bc_kernel *restrict k, const uint16_t *restrict az,
                             const float *restrict frac, float *restrict ce, float *restrict se)
{
    const unsigned lo = az[0];
    const uint16x4_t d = vsub_u16(vld1_u16(az), vdup_n_u16((uint16_t)lo));
    if (vmaxv_u16(d) >= 8)
        return 0;
    /* byte indices 4 d + (0, 1, 2, 3) of each float lane (little-endian) */
    const uint32x4_t b = vmlaq_n_u32(vdupq_n_u32(0x03020100u), vmovl_u16(d), 0x04040404u);
    const uint8x16_t idx = vreinterpretq_u8_u32(b);
    const float *c = k->cos_eps + lo, *s = k->sin_eps + lo;
    const uint8x16x2_t tc = {{vreinterpretq_u8_f32(vld1q_f32(c)),
                              vreinterpretq_u8_f32(vld1q_f32(c + 4))}};
    const uint8x16x2_t ts = {{vreinterpretq_u8_f32(vld1q_f32(s)),
                              vreinterpretq_u8_f32(vld1q_f32(s + 4))}};
    const float32x4_t c0 = vreinterpretq_f32_u8(vqtbl2q_u8(tc, idx));
    const float32x4_t s0 = vreinterpretq_f32_u8(vqtbl2q_u8(ts, idx));
    /* bc_angle_refine: the same binary32 operations, not fused */
    const float32x4_t dr = vmulq_n_f32(vld1q_f32(frac), k->frac_scale);
    vst1q_f32(ce, vsubq_f32(c0, vmulq_f32(dr, s0)));
    vst1q_f32(se, vaddq_f32(s0, vmulq_f32(dr, c0)));
    return 1;
}

static inline int bc_banks_equal(const uint16_t *restrict az, const float *restrict frac)
{
    uint16x8_t x = vdupq_n_u16(0);
    for (unsigned j = 0; j < BC_NLASER / 2; j += 8)
        x = vorrq_u16(x, veorq_u16(vld1q_u16(az + j), vld1q_u16(az + j + BC_NLASER / 2)));
    uint32x4_t f = vdupq_n_u32(0);
    for (unsigned j = 0; j < BC_NLASER / 2; j += 4)
        f = vorrq_u32(f, veorq_u32(vreinterpretq_u32_f32(vld1q_f32(frac + j)),
                                   vreinterpretq_u32_f32(vld1q_f32(frac + j + BC_NLASER / 2))));
    return vmaxvq_u16(x) == 0 && vmaxvq_u32(f) == 0;
}
#endif

#if BC_KIND_NEON
/* ce, se [64]: the angles of lasers 0..31 (and 32..63 when the banks differ); returns 1 when
 * the banks agree (only 0..31 filled). Groups that do not fit a window take scalar loads. */
static int bc_lookup_column(const bc_kernel *restrict k, const uint16_t *restrict az,
                            const float *restrict frac, float *restrict ce, float *restrict se)
{
    const int pair = bc_banks_equal(az, frac);
    const unsigned n = pair ? BC_NLASER / 2 : BC_NLASER;
    for (unsigned g = 0; g < n; g += BC_GROUP)
        if (!bc_window8(k, az + g, frac + g, ce + g, se + g))
            for (unsigned j = g; j < g + BC_GROUP; j++) {
                ce[j] = k->cos_eps[az[j]];
                se[j] = k->sin_eps[az[j]];
                bc_angle_refine(frac[j], k->frac_scale, &ce[j], &se[j]);
            }
    return pair;
}
#endif

/* laser_id[i] == i % 64 for every decoded packet (banks alternate upper, lower). */
static const uint8_t bc_slot_laser[BC_NSLOT] = {
#define BC_L8(n) (n), (n) + 1, (n) + 2, (n) + 3, (n) + 4, (n) + 5, (n) + 6, (n) + 7
#define BC_L64 BC_L8(0), BC_L8(8), BC_L8(16), BC_L8(24), BC_L8(32), BC_L8(40), BC_L8(48), BC_L8(56)
    BC_L64, BC_L64, BC_L64, BC_L64, BC_L64, BC_L64
#undef BC_L64
#undef BC_L8
};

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

#if BC_KIND_GENERIC || BC_KIND_AVX512
/* One column by the gather loops: the _pair loop when both banks carry the same angles. */
static void bc_run_column_gather(const bc_kernel *kernel, const uint16_t *range_raw,
                                 const uint16_t *azimuth, const float *frac, float *x, float *y,
                                 float *z)
{
    unsigned differ = 0;
    uint32_t fr[BC_NLASER];
    memcpy(fr, frac, sizeof fr);
    for (unsigned j = 0; j < BC_NLASER / 2; j++)
        differ |= (unsigned)(azimuth[j] ^ azimuth[j + BC_NLASER / 2]) | (fr[j] ^ fr[j + BC_NLASER / 2]);
    const int pair = differ == 0;
    if (kernel->model_id == BC_MODEL_EQ1)
        (pair ? bc_kernel_loop_eq1_pair : bc_kernel_loop_eq1)(kernel, kernel->cos_sin_eps,
                                                              range_raw, azimuth, frac, x, y, z);
    else
        (pair ? bc_kernel_loop_factory_pair : bc_kernel_loop_factory)(
            kernel, kernel->cos_sin_eps, range_raw, azimuth, frac, x, y, z);
}
#endif

#if BC_KIND_AVX512 || BC_KIND_NEON
/* One column on angles already looked up: ce, se [64] hold lasers 0..31 (pair: both banks) or
 * 0..63. The NEON path has the per-laser loop; avx512 never calls it with pair == 0. */
static void bc_run_column_looked_up(const bc_kernel *kernel, int pair, const float *ce,
                                    const float *se, const uint16_t *range_raw, float *x,
                                    float *y, float *z)
{
    const int eq1 = kernel->model_id == BC_MODEL_EQ1;
#if BC_KIND_NEON
    if (!pair) {
        (eq1 ? bc_kernel_loop_eq1_angles : bc_kernel_loop_factory_angles)(kernel, ce, se,
                                                                          range_raw, x, y, z);
        return;
    }
#else
    (void)pair;
#endif
    (eq1 ? bc_kernel_loop_eq1_window : bc_kernel_loop_factory_window)(kernel, ce, se, range_raw,
                                                                      x, y, z);
}
#endif

#if BC_KIND_GENERIC
static void bc_kernel_run(const bc_kernel *kernel, const uint16_t *range_raw,
                          const uint16_t *azimuth, const float *frac, const bc_angles *angles,
                          float *x, float *y, float *z)
{
    (void)angles;
    for (unsigned c = 0; c < BC_NCOLUMN; c++) {
        const unsigned o = c * BC_NLASER;
        bc_run_column_gather(kernel, range_raw + o, azimuth + o, frac + o, x + o, y + o, z + o);
    }
}
#endif

#if BC_KIND_NEON
static void bc_kernel_run(const bc_kernel *kernel, const uint16_t *range_raw,
                          const uint16_t *azimuth, const float *frac, const bc_angles *angles,
                          float *x, float *y, float *z)
{
    (void)angles;
    /* all six lookups first: independent load-permute chains that overlap */
    _Alignas(64) float ce[BC_NCOLUMN][BC_NLASER], se[BC_NCOLUMN][BC_NLASER];
    int pair[BC_NCOLUMN];
    for (unsigned c = 0; c < BC_NCOLUMN; c++)
        pair[c] = bc_lookup_column(kernel, azimuth + c * BC_NLASER, frac + c * BC_NLASER, ce[c],
                                   se[c]);
    for (unsigned c = 0; c < BC_NCOLUMN; c++) {
        const unsigned o = c * BC_NLASER;
        bc_run_column_looked_up(kernel, pair[c], ce[c], se[c], range_raw + o, x + o, y + o, z + o);
    }
}
#endif

#if BC_KIND_AVX2
/* The two models for the 8 lasers l .. l + 7 in intrinsics, from u = cos(delta) sin(theta) and
 * v = cos(delta) cos(theta), theta = eps - beta (the caller's angle addition): the factory
 * model as bc_point_factory, Eq. (1) as x = r u - g v, y = r v + g u with g = H / cos(delta)
 * (H cos(theta) = g v, H sin(theta) = g u), each multiply-add fused (x86-64-v3 has FMA).
 * Written out because clang's vectorisation of the C loops spilled registers and turned the
 * two-point selects into vmaskmovps loads. */
static inline void bc_eq1_8(const bc_kernel *restrict k, unsigned l, __m256 u, __m256 v,
                            const uint32_t *restrict raw, __m256 *x, __m256 *y, __m256 *z)
{
    const __m256 rf =
        _mm256_cvtepi32_ps(_mm256_load_si256((const __m256i *)(const void *)raw));
    const __m256 r = _mm256_fmadd_ps(rf, _mm256_load_ps(k->range_scale + l),
                                     _mm256_load_ps(k->dist_m + l));
    /* x = r u - H cos(theta), y = r v + H sin(theta) with H cos(theta) = g v, H sin = g u */
    const __m256 g = _mm256_load_ps(k->h_over_cd + l);
    *x = _mm256_fmsub_ps(r, u, _mm256_mul_ps(g, v));
    *y = _mm256_fmadd_ps(r, v, _mm256_mul_ps(g, u));
    *z = _mm256_fmadd_ps(r, _mm256_load_ps(k->sin_d + l), _mm256_load_ps(k->vert_m + l));
}

static inline void bc_factory_8(const bc_kernel *restrict k, unsigned l, __m256 u, __m256 v,
                                const uint32_t *restrict raw, __m256 *x, __m256 *y, __m256 *z)
{
    const __m256 g = _mm256_load_ps(k->h_over_cd + l);
    const __m256i ri = _mm256_load_si256((const __m256i *)(const void *)raw);
    const __m256 r = _mm256_fmadd_ps(_mm256_cvtepi32_ps(ri),
                                     _mm256_set1_ps((float)BC_PKT_DISTANCE_UNIT_M),
                                     _mm256_load_ps(k->dist_m + l));
    const __m256 p = _mm256_mul_ps(r, u), q = _mm256_mul_ps(r, v);
    const __m256 near = _mm256_castsi256_ps(_mm256_cmpgt_epi32(
        _mm256_load_si256((const __m256i *)(const void *)(k->near_raw + l)), ri));
    const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 ex = _mm256_and_ps(near, _mm256_fmadd_ps(_mm256_and_ps(p, abs_mask),
                                                          _mm256_load_ps(k->tp_beta_x + l),
                                                          _mm256_load_ps(k->tp_alpha_x + l)));
    const __m256 ey = _mm256_and_ps(near, _mm256_fmadd_ps(_mm256_and_ps(q, abs_mask),
                                                          _mm256_load_ps(k->tp_beta_y + l),
                                                          _mm256_load_ps(k->tp_alpha_y + l)));
    *x = (_mm256_fnmadd_ps(g, v, _mm256_fmadd_ps(ex, u, p)));
    *y = (_mm256_fmadd_ps(g, u, _mm256_fmadd_ps(ey, v, q)));
    const __m256 rz = _mm256_fmadd_ps(_mm256_set1_ps(0.5f), _mm256_add_ps(ex, ey), r);
    *z = (_mm256_fmadd_ps(rz, _mm256_load_ps(k->sin_d + l),
                                        _mm256_load_ps(k->vert_m + l)));
}

/* bc_decode_core (bc_packet_core.h) for AVX2, the same results bit for bit, plus what the
 * points need: the 3-byte records of a block split into ranges (zero-extended to 32 bits,
 * range32: the point loop converts them without a widening shuffle; the 16-bit array is
 * made by the caller only when asked for) and intensities by in-lane byte shuffles, the
 * return masks from the registers,
 * and either the angle-addition terms (bc_angles.rotate: interpolated mode at a sane spin) or the
 * encoder angle rule 8 lanes at a time (the same binary32 operations; truncation through int32
 * as in bc_encoder_angle) with each block's (cos, sin) looked up from the angles still in
 * registers (reading them back from the just-stored azimuth array cost ~20 % of the rate: the
 * loads waited for the stores). epsilon itself only when want_azimuth or for the lookups. */
static bc_status bc_decode_avx2(const bc_kernel *restrict k, const uint8_t *bytes, size_t length,
                                uint32_t *restrict range32, uint16_t *restrict azimuth_cdeg,
                                uint8_t *restrict intensity_out, bc_angles *restrict ang,
                                int want_azimuth, uint32_t *restrict returns,
                                unsigned *zero_count, int *dual_return)
{
    /* the rate first: its chain (integer, conversion, division) overlaps the record split */
    bc_packet_head h;
    const bc_status st = bc_decode_head(bytes, length, &h);
    if (st != BC_OK)
        return st;
    const uint16_t *rot = h.rot;
    const int dual = h.dual;
    const float rate = h.rate;

    /* one 32-byte load per 8 records, from 4 bytes before the first: lane 0 holds records
     * 0-3 of the eight at bytes 4-15, lane 1 records 4-7 at bytes 0-11, so one in-lane byte
     * shuffle zero-extends the 8 ranges into the 32-bit lanes the point loop converts, and
     * another puts the 4 intensities of each lane into dword q of that lane (or-ed over the
     * 4 loads of a block, then one dword permute): 9 shuffles per block instead of 23 */
    const __m256i rsplit = _mm256_setr_epi8(4, 5, -1, -1, 7, 8, -1, -1, 10, 11, -1, -1, 13, 14,
                                            -1, -1, 0, 1, -1, -1, 3, 4, -1, -1, 6, 7, -1, -1, 9,
                                            10, -1, -1);
    /* isplit[q]: the intensities of lane 0 (bytes 6, 9, 12, 15) and lane 1 (2, 5, 8, 11) to
     * bytes 4q .. 4q + 3 of the lane, zero elsewhere */
#define Z -1
    _Alignas(32) static const int8_t isplit[4][32] = {
        {6, 9, 12, 15, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z,
         2, 5, 8, 11, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z},
        {Z, Z, Z, Z, 6, 9, 12, 15, Z, Z, Z, Z, Z, Z, Z, Z,
         Z, Z, Z, Z, 2, 5, 8, 11, Z, Z, Z, Z, Z, Z, Z, Z},
        {Z, Z, Z, Z, Z, Z, Z, Z, 6, 9, 12, 15, Z, Z, Z, Z,
         Z, Z, Z, Z, Z, Z, Z, Z, 2, 5, 8, 11, Z, Z, Z, Z},
        {Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, 6, 9, 12, 15,
         Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, 2, 5, 8, 11},
    };
#undef Z
    const __m256i iorder = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    unsigned nonzero = 0;
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
        /* records 8q .. 8q + 7 of the block; the last load ends at byte 1100 + 72 + 32 <= 1206 */
        const uint8_t *p = bytes + b * BC_PKT_BLOCK_BYTES;
        uint32_t *range = range32 + b * BC_PKT_LASERS_PER_BLOCK;
        __m256i in = _mm256_setzero_si256();
        uint32_t zero_mask = 0;
        for (unsigned q = 0; q < 4; q++) {
            const __m256i raw = _mm256_loadu_si256((const __m256i *)(const void *)(p + 24 * q));
            const __m256i r = _mm256_shuffle_epi8(raw, rsplit);
            _mm256_store_si256((__m256i *)(void *)(range + 8 * q), r);
            in = _mm256_or_si256(in, _mm256_shuffle_epi8(raw, _mm256_load_si256(
                                                  (const __m256i *)(const void *)isplit[q])));
            /* returns[b]: bit j set if slot 32 b + j has a range (the emit rule before the dual
             * duplicates, bc_keep_from_returns), from the registers */
            zero_mask |= (uint32_t)_mm256_movemask_ps(
                             _mm256_castsi256_ps(_mm256_cmpeq_epi32(r, _mm256_setzero_si256())))
                         << (8 * q);
        }
        _mm256_storeu_si256((__m256i *)(void *)(intensity_out + b * BC_PKT_LASERS_PER_BLOCK),
                           _mm256_permutevar8x32_epi32(in, iorder));
        returns[b] = ~zero_mask;
        nonzero += (unsigned)__builtin_popcount(returns[b]);
    }

    const __m256 vrate = _mm256_set1_ps(rate);
    /* the interpolated angle by angle addition (bc_angles.rotate): per slot two products and
     * two fused multiply-adds in the point loop, no grid lookups; epsilon only if asked for */
    ang->rotate = k->frac_scale != 0.0f && rate <= BC_ROTATE_MAX_RATE;
    if (ang->rotate) {
        const __m256 to_rad = _mm256_set1_ps(k->frac_scale);
        for (unsigned q = 0; q < 4; q++) {
            const __m256 step = _mm256_mul_ps(vrate, _mm256_loadu_ps(bc_firing_dt_s[0] + 8 * q));
            const __m256 d = _mm256_mul_ps(step, to_rad);
            const __m256 d2 = _mm256_mul_ps(d, d);
            /* sin d = d (1 - d^2/6), cos d = 1 - d^2/2 (1 - d^2/12) */
            const __m256 one = _mm256_set1_ps(1.0f);
            const __m256 sd =
                _mm256_mul_ps(d, _mm256_fnmadd_ps(d2, _mm256_set1_ps(1.0f / 6.0f), one));
            const __m256 cd =
                _mm256_fnmadd_ps(_mm256_mul_ps(d2, _mm256_set1_ps(0.5f)),
                                 _mm256_fnmadd_ps(d2, _mm256_set1_ps(1.0f / 12.0f), one), one);
            /* P = cd cos(d) cos(b) + cd sin(d) sin(b), Q = cd sin(d) cos(b) - cd cos(d) sin(b) */
            for (unsigned bank = 0; bank < BC_NLASER; bank += BC_PKT_LASERS_PER_BLOCK) {
                const __m256 cc = _mm256_load_ps(k->cd_cb + bank + 8 * q);
                const __m256 cs = _mm256_load_ps(k->cd_sb + bank + 8 * q);
                _mm256_store_ps(ang->pc + bank + 8 * q, _mm256_fmadd_ps(cd, cc, _mm256_mul_ps(sd, cs)));
                _mm256_store_ps(ang->qc + bank + 8 * q, _mm256_fmsub_ps(sd, cc, _mm256_mul_ps(cd, cs)));
            }
        }
        for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++) {
            const uint16_t rb = dual ? rot[(b / 4u) * 4u + (b & 1u)] : rot[b];
            ang->c0[b] = k->cos_eps[rb];
            ang->s0[b] = k->sin_eps[rb];
        }
    }
    for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT && (want_azimuth || !ang->rotate); b++) {
        const unsigned column = dual ? b / 4u : b / 2u;
        const uint16_t rb = dual ? rot[(b / 4u) * 4u + (b & 1u)] : rot[b];
        uint16_t *azimuth = azimuth_cdeg + b * BC_PKT_LASERS_PER_BLOCK;
        /* the same angles as an earlier block: same column, rotation and firing times (single
         * return: the lower bank of a column; dual: the last returns of a firing) */
        const unsigned same = !dual ? ((b & 1u) && rb == rot[b - 1] ? b - 1 : b)
                                    : (b % 4u >= 2u ? b - 2 : b);
        if (same != b) {
            memcpy(azimuth, azimuth_cdeg + same * BC_PKT_LASERS_PER_BLOCK,
                   sizeof(uint16_t) * BC_PKT_LASERS_PER_BLOCK);
            ang->src[b] = ang->src[same];
            continue;
        }
        ang->src[b] = (uint8_t)b;
        const float *dt = bc_firing_dt_s[column];
        const __m256 vrot = _mm256_set1_ps((float)rb);
        const __m256i vbase = _mm256_set1_epi32((int)BC_REV + (int)rb);
        __m256i v[4];
        for (unsigned q = 0; q < 4; q++) {
            const __m256 step = _mm256_mul_ps(vrate, _mm256_loadu_ps(dt + 8 * q));
            const __m256 a = _mm256_add_ps(vrot, step);
            const __m256 x = _mm256_add_ps(a, _mm256_set1_ps(36000.0f));
            const __m256 xh = _mm256_add_ps(x, _mm256_set1_ps(0.5f));
            __m256i w = _mm256_cvttps_epi32(xh);
            /* phi = step - (w - 36000 - rotation), exact (bc_encoder_angle_frac) */
            const __m256 phi = _mm256_sub_ps(
                step, _mm256_cvtepi32_ps(_mm256_sub_epi32(w, vbase)));
            /* v -= v >= c ? c : 0 as min(v, v - c) unsigned (v - c wraps when v < c) */
            w = _mm256_min_epu32(w, _mm256_sub_epi32(w, _mm256_set1_epi32(2 * BC_REV)));
            w = _mm256_min_epu32(w, _mm256_sub_epi32(w, _mm256_set1_epi32(BC_REV)));
            v[q] = w;
            if (!ang->rotate)
                bc_lookup8(k, w, phi, ang->c[b] + 8 * q, ang->s[b] + 8 * q);
        }
        _mm256_store_si256((__m256i *)(void *)azimuth,
                           _mm256_permute4x64_epi64(_mm256_packus_epi32(v[0], v[1]), 0xd8));
        _mm256_store_si256((__m256i *)(void *)(azimuth + 16),
                           _mm256_permute4x64_epi64(_mm256_packus_epi32(v[2], v[3]), 0xd8));
    }
    *zero_count = BC_NSLOT - nonzero;
    *dual_return = dual;
    return BC_OK;
}
#define BC_DECODE(bytes, length, range, azimuth, intensity, zero, dual)                        \
    bc_decode_avx2(kernel, bytes, length, range32, azimuth, intensity_dst, &angles,            \
                   out->azimuth_cdeg != NULL, returns, zero, dual)

/* The other arrays of a packed (not clean) packet after its points, one loop per array (or
 * intensity, laser and time in the point loop, bc_pack_chunk_ilt): chunk j = slots 8 j ..
 * 8 j + 7 with mask m (byte j % 4 of keep32[j / 4]) to the running position. Each array takes
 * at most one byte shuffle per chunk, the shuffles being what limits this on Zen 3:
 *  - intensity: lane k <- lane lpack8[m][k] (pshufb);
 *  - laser id: lpack8[m][k] + 8 (j % 8), eight bytes added in a general register, no shuffle;
 *  - block: j / 4 in every byte, a 64-bit store;
 *  - firing time, epsilon, range: bytes 2k, 2k+1 <- lpack16[m] (pshufb), the time from the
 *    per-slot table of the return mode or from the caller's array.
 * The stores overlap the next chunk's and run in chunk order. A NULL dst is skipped. */
typedef struct bc_pack_arrays {
    const uint8_t *intensity;
    uint8_t *dst_intensity, *dst_laser, *dst_block;
    const uint16_t *src16[3];
    uint16_t *dst16[3];
    /* src16[0] is the kernel's time table of the return mode and has the chunk pattern: its
     * chunk bases (bc_kernel.tchunk), the packed times by an add instead of a shuffle */
    const uint16_t *tchunk;
} bc_pack_arrays;

/* The packed firing times of chunk j (mask m): the chunk's base time plus the packed pattern
 * (bc_kernel.tchunk, lpk[m].time: a 16-bit add, no shuffle), or the byte shuffle of the
 * caller's times */
static BC_ALWAYS_INLINE __m128i bc_pack_time(const bc_kernel *restrict k,
                                             const bc_pack_arrays *restrict pa, unsigned j,
                                             unsigned m)
{
    if (pa->tchunk)
        return _mm_add_epi16(_mm_load_si128((const __m128i *)(const void *)(pa->tchunk + 8 * j)),
                             _mm_load_si128((const __m128i *)(const void *)k->lpk[m].time));
    return _mm_shuffle_epi8(_mm_loadu_si128((const __m128i *)(const void *)(pa->src16[0] + 8 * j)),
                            _mm_load_si128((const __m128i *)(const void *)k->lpack16[m]));
}

/* for chunk j = 4 b + q (slots 8 j .. 8 j + 7): its mask m and output position at */
#define BC_FOR_CHUNKS(keep32, body)                                                            \
    do {                                                                                       \
        unsigned at_next = 0;                                                                  \
        for (unsigned b = 0; b < BC_PKT_BLOCK_COUNT; b++)                                      \
            for (unsigned q = 0; q < 4; q++) {                                                 \
                const unsigned j = 4 * b + q, m = ((keep32)[b] >> (8 * q)) & 0xffu;            \
                const unsigned at = at_next;                                                   \
                at_next += (unsigned)__builtin_popcount(m);                                    \
                body                                                                           \
            }                                                                                  \
    } while (0)

static void bc_pack_rest(const bc_kernel *restrict k, const bc_pack_arrays *pa,
                         const uint32_t *restrict keep32)
{
    if (pa->dst_intensity) {
        const uint8_t *src = pa->intensity;
        uint8_t *dst = pa->dst_intensity;
        BC_FOR_CHUNKS(keep32, {
            _mm_storel_epi64(
                (__m128i *)(void *)(dst + at),
                _mm_shuffle_epi8(_mm_loadl_epi64((const __m128i *)(const void *)(src + 8 * j)),
                                 _mm_loadl_epi64((const __m128i *)(const void *)k->lpack8[m])));
        });
    }
    if (pa->dst_laser) {
        uint8_t *dst = pa->dst_laser;
        BC_FOR_CHUNKS(keep32, {
            uint64_t e;
            memcpy(&e, k->lpack8[m], sizeof e);
            e += 0x0808080808080808u * (j % 8u);
            memcpy(dst + at, &e, sizeof e);
        });
    }
    if (pa->dst_block) {
        uint8_t *dst = pa->dst_block;
        BC_FOR_CHUNKS(keep32, {
            (void)m;
            const uint64_t e = 0x0101010101010101u * (j / 4u);
            memcpy(dst + at, &e, sizeof e);
        });
    }
    if (pa->dst16[0]) {
        uint16_t *dst = pa->dst16[0];
        BC_FOR_CHUNKS(keep32, {
            _mm_storeu_si128((__m128i *)(void *)(dst + at), bc_pack_time(k, pa, j, m));
        });
    }
    for (unsigned a = 1; a < 3; a++) {
        if (!pa->dst16[a])
            continue;
        const uint16_t *src = pa->src16[a];
        uint16_t *dst = pa->dst16[a];
        BC_FOR_CHUNKS(keep32, {
            _mm_storeu_si128(
                (__m128i *)(void *)(dst + at),
                _mm_shuffle_epi8(_mm_loadu_si128((const __m128i *)(const void *)(src + 8 * j)),
                                 _mm_load_si128((const __m128i *)(const void *)k->lpack16[m])));
        });
    }
}

/* the firing times of the packed chunks in the point loop (bc_pack_chunk_ilt): the kernel's
 * single- or dual-return table by the add of bc_pack_time at a fixed offset from the kernel
 * (one register fewer in the loop), or the caller's times by the byte shuffle */
#define BC_REST_NONE 0
#define BC_REST_SINGLE 1
#define BC_REST_DUAL 2
#define BC_REST_CALLER 3

/* Intensity, laser id and firing time of chunk j (mask m) to position at, inside the point
 * loop (bc_run_*_packed when the caller asks for all three). Every operand is addressed from
 * the kernel, the chunk index or the three output arrays (the loop runs short of general
 * registers: each extra pointer was a reload per chunk): the intensities are packed in place
 * (pa->intensity == pa->dst_intensity: chunk j is read before the stores at positions <= 8 j,
 * which end at or before its own start), the laser ids are lpack8[m] plus the chunk's first id
 * (a byte add, no general-register arithmetic), the times by bc_pack_time. */
static BC_ALWAYS_INLINE void bc_pack_chunk_ilt(const bc_kernel *restrict k,
                                               const bc_pack_arrays *restrict pa, unsigned j,
                                               unsigned m, unsigned at, const int rest)
{
    const __m128i l8 = _mm_loadl_epi64((const __m128i *)(const void *)k->lpk[m].idx8);
    uint8_t *const in = pa->dst_intensity;
    const __m128i i8 = _mm_loadl_epi64((const __m128i *)(const void *)(in + 8 * j));
    _mm_storel_epi64((__m128i *)(void *)(in + at), _mm_shuffle_epi8(i8, l8));
    _mm_storel_epi64(
        (__m128i *)(void *)(pa->dst_laser + at),
        _mm_add_epi8(l8, _mm_loadl_epi64((const __m128i *)(const void *)(k->chunk_laser +
                                                                        8 * (j % 8u)))));
    __m128i t;
    if (rest == BC_REST_CALLER)
        t = _mm_shuffle_epi8(
            _mm_loadu_si128((const __m128i *)(const void *)(pa->src16[0] + 8 * j)),
            _mm_load_si128((const __m128i *)(const void *)k->lpack16[m]));
    else
        t = _mm_add_epi16(_mm_load_si128((const __m128i *)(const void *)(
                              k->tchunk[rest == BC_REST_DUAL] + 8 * j)),
                          _mm_load_si128((const __m128i *)(const void *)k->lpk[m].time));
    _mm_storeu_si128((__m128i *)(void *)(pa->dst16[0] + at), t);
}

/* One pass over the six columns, each bank with the angles of its block. With keep32 (a packet
 * that is not clean) each 8-slot chunk is left-packed in registers (bc_kernel.lpk, one
 * vpermps per coordinate) and stored at its output position, the running popcount of the
 * masks: no scratch arrays; with pa (rest) intensity, laser and time go along (bc_pack_chunk_ilt).
 * A store at pos <= 8 chunk covers at most [8 chunk, 8 chunk + 8) <= 384 <= capacity; the lanes
 * past the kept ones are overwritten by the next chunk or lie past count (bc_correct.h). */
/* One chunk of the point loop (in bc_run_*_impl: its variables) */
#define BC_RUN_AVX2_CHUNK(model)                                                               \
    {                                                                                          \
        __m256 X, Y, Z, U, V;                                                                  \
        if (rotate) { /* u = s0 P + c0 Q, v = c0 P - s0 Q (bc_angles.pc, qc) */               \
            const __m256 P = _mm256_load_ps(ang->pc + l0 + j);                                 \
            const __m256 Q = _mm256_load_ps(ang->qc + l0 + j);                                 \
            U = _mm256_fmadd_ps(s0, P, _mm256_mul_ps(c0, Q));                                  \
            V = _mm256_fmsub_ps(c0, P, _mm256_mul_ps(s0, Q));                                  \
        } else { /* u = S cos(d)cos(b) - C cos(d)sin(b), v = C cos(d)cos(b) + S cos(d)sin(b) */ \
            const __m256 C = _mm256_load_ps(c + j), S = _mm256_load_ps(s + j);                 \
            const __m256 cc = _mm256_load_ps(k->cd_cb + l0 + j);                               \
            const __m256 cs = _mm256_load_ps(k->cd_sb + l0 + j);                               \
            U = _mm256_fmsub_ps(S, cc, _mm256_mul_ps(C, cs));                                  \
            V = _mm256_fmadd_ps(C, cc, _mm256_mul_ps(S, cs));                                  \
        }                                                                                      \
        bc_##model##_8(k, l0 + j, U, V, range32 + o + j, &X, &Y, &Z);                        \
        unsigned at = o + j;                                                                   \
        if (packed) {                                                                          \
            const unsigned m = keep8[(o + j) / 8];                                             \
            const __m256i idx =                                                                \
                _mm256_load_si256((const __m256i *)(const void *)k->lpk[m].idx32);             \
            X = _mm256_permutevar8x32_ps(X, idx);                                              \
            Y = _mm256_permutevar8x32_ps(Y, idx);                                              \
            Z = _mm256_permutevar8x32_ps(Z, idx);                                              \
            at = n;                                                                            \
            n += (unsigned)__builtin_popcount(m);                                              \
            if (rest)                                                                          \
                bc_pack_chunk_ilt(k, pa, (o + j) / 8, m, at, rest);                            \
        }                                                                                      \
        _mm256_storeu_ps(x + at, X);                                                           \
        _mm256_storeu_ps(y + at, Y);                                                           \
        _mm256_storeu_ps(z + at, Z);                                                           \
    }

/* Block bb of the point loop, its lasers from l0bb (BC_RUN_AVX2_CHUNK's variables) */
#define BC_RUN_AVX2_BLOCK(model, bb, l0bb, loop_pragma)                                         \
    {                                                                                          \
        const unsigned b = (bb), o = b * BC_PKT_LASERS_PER_BLOCK, l0 = (l0bb);                 \
        const float *c = ang->c[rotate ? 0 : ang->src[b]];                                     \
        const float *s = ang->s[rotate ? 0 : ang->src[b]];                                     \
        const __m256 c0 = _mm256_broadcast_ss(ang->c0 + b);                                    \
        const __m256 s0 = _mm256_broadcast_ss(ang->s0 + b);                                    \
        loop_pragma for (unsigned j = 0; j < BC_PKT_LASERS_PER_BLOCK; j += 8)                  \
            BC_RUN_AVX2_CHUNK(model)                                                           \
    }

#define BC_DEFINE_RUN_AVX2(model, clean_loop)                                                  \
    static BC_ALWAYS_INLINE void bc_run_##model##_impl(                                        \
        const bc_kernel *restrict k, const uint32_t *restrict range32,                         \
        const bc_angles *restrict ang, float *restrict x, float *restrict y, float *restrict z, \
        const uint32_t *restrict keep32, const bc_pack_arrays *restrict pa, const int packed,  \
        const int rotate, const int rest)                                                      \
    {                                                                                          \
        unsigned n = 0; /* points stored so far */                                             \
        /* the mask of chunk j (byte j % 4 of keep32[j / 4]) read as a byte: no register */     \
        const uint8_t *keep8 = (const uint8_t *)(const void *)keep32;                          \
        /* the 4 chunks of a block unrolled (clang; clean_loop may keep a variant rolled:      \
         * the clean factory loop was ~6-8 % faster rolled before u, v came from bc_angles     \
         * P, Q, and is now ~4 % faster unrolled; packed rolled was ~10 % slower). Packed: the \
         * two blocks of a column (upper, lower bank) in one iteration, so that the laser      \
         * index of every chunk is a constant (the per-laser tables at fixed offsets from the  \
         * kernel and the angles, one general register fewer in that loop). Only with the     \
         * other arrays in the loop: the points alone (x1.00 -> x0.93) and the clean loop      \
         * (x0.7: clang then kept the per-laser constants in stack slots) were slower so */    \
        if (packed && rest != BC_REST_NONE)                                                    \
            for (unsigned b2 = 0; b2 < BC_PKT_BLOCK_COUNT; b2 += 2) {                          \
                BC_RUN_AVX2_BLOCK(model, b2, 0, )                                              \
                BC_RUN_AVX2_BLOCK(model, b2 + 1, BC_PKT_LASERS_PER_BLOCK, )                    \
            }                                                                                  \
        else                                                                                   \
            for (unsigned bi = 0; bi < BC_PKT_BLOCK_COUNT; bi++) {                             \
                BC_RUN_AVX2_BLOCK(model, bi, bi * BC_PKT_LASERS_PER_BLOCK % BC_NLASER, clean_loop) \
            }                                                                                  \
    }                                                                                          \
    static void bc_run_##model(const bc_kernel *restrict k, const uint32_t *restrict range32,  \
                               const bc_angles *restrict ang, float *restrict x,               \
                               float *restrict y, float *restrict z)                           \
    {                                                                                          \
        if (ang->rotate)                                                                       \
            bc_run_##model##_impl(k, range32, ang, x, y, z, NULL, NULL, 0, 1, 0);              \
        else                                                                                   \
            bc_run_##model##_impl(k, range32, ang, x, y, z, NULL, NULL, 0, 0, 0);              \
    }                                                                                          \
    static BC_ALWAYS_INLINE void bc_run_##model##_packed(                                      \
        const bc_kernel *restrict k, const uint32_t *restrict range32,                         \
        const bc_angles *restrict ang, float *restrict x, float *restrict y, float *restrict z, \
        const uint32_t *restrict keep32, const bc_pack_arrays *restrict pa)                    \
    {                                                                                          \
        /* rest: BC_REST_* (the variants the daemon and the binding use: rotate, single) */    \
        const int rest = pa == NULL ? BC_REST_NONE                                             \
                         : pa->tchunk == k->tchunk[0] ? BC_REST_SINGLE                         \
                         : pa->tchunk == k->tchunk[1] ? BC_REST_DUAL                           \
                                                      : BC_REST_CALLER;                        \
        if (ang->rotate && rest == BC_REST_SINGLE)                                             \
            bc_run_##model##_impl(k, range32, ang, x, y, z, keep32, pa, 1, 1, BC_REST_SINGLE); \
        else if (ang->rotate && rest == BC_REST_NONE)                                          \
            bc_run_##model##_impl(k, range32, ang, x, y, z, keep32, pa, 1, 1, BC_REST_NONE);   \
        else if (ang->rotate)                                                                  \
            bc_run_##model##_impl(k, range32, ang, x, y, z, keep32, pa, 1, 1, rest);           \
        else if (rest == BC_REST_NONE)                                                         \
            bc_run_##model##_impl(k, range32, ang, x, y, z, keep32, pa, 1, 0, BC_REST_NONE);   \
        else                                                                                   \
            bc_run_##model##_impl(k, range32, ang, x, y, z, keep32, pa, 1, 0, rest);           \
    }
BC_DEFINE_RUN_AVX2(eq1, )
BC_DEFINE_RUN_AVX2(factory, )

/* range32: the ranges zero-extended to 32 bits (the decoder's split, or widened from a decoded
 * packet's) */
static void bc_kernel_run32(const bc_kernel *kernel, const uint32_t *range32,
                            const bc_angles *angles, float *x, float *y, float *z)
{
    (kernel->model_id == BC_MODEL_EQ1 ? bc_run_eq1 : bc_run_factory)(kernel, range32, angles, x,
                                                                     y, z);
}

/* n bytes (a multiple of 32) from src to dst: the fixed-size copies of a clean packet's other
 * arrays inline (the library memcpy calls were ~5 % of the factory rate). clang turns such a
 * loop back into a memcpy call unless the function that holds it says no (BC_NO_MEMCPY on
 * bc_correct_slots). */
#if defined(__clang__)
#define BC_NO_MEMCPY __attribute__((no_builtin("memcpy")))
#else
#define BC_NO_MEMCPY
#endif
BC_NO_MEMCPY static BC_ALWAYS_INLINE void bc_copy32(void *restrict dst, const void *restrict src,
                                                    size_t n)
{
    for (size_t i = 0; i < n; i += 32)
        _mm256_storeu_si256((__m256i *)(void *)((uint8_t *)dst + i),
                            _mm256_loadu_si256((const __m256i *)(const void *)((const uint8_t *)src + i)));
}
#define BC_COPY(dst, src, n) bc_copy32(dst, src, n)
#endif

#if BC_KIND_AVX512
static void bc_kernel_run(const bc_kernel *kernel, const uint16_t *range_raw,
                          const uint16_t *azimuth, const float *frac, const bc_angles *angles,
                          float *x, float *y, float *z)
{
    (void)angles;
    /* all six window lookups first: independent load-permute chains that overlap */
    _Alignas(64) float ce[BC_NCOLUMN][BC_WINDOW], se[BC_NCOLUMN][BC_WINDOW];
    int window[BC_NCOLUMN];
    for (unsigned c = 0; c < BC_NCOLUMN; c++)
        window[c] = bc_cos_sin_window(kernel->cos_sin_eps, azimuth + c * BC_NLASER,
                                      frac + c * BC_NLASER, kernel->frac_scale, ce[c], se[c]);
    for (unsigned c = 0; c < BC_NCOLUMN; c++) {
        const unsigned o = c * BC_NLASER;
        if (window[c])
            bc_run_column_looked_up(kernel, 1, ce[c], se[c], range_raw + o, x + o, y + o, z + o);
        else
            bc_run_column_gather(kernel, range_raw + o, azimuth + o, frac + o, x + o, y + o,
                                 z + o);
    }
}
#endif

/* The kept slots of a packet that is not clean: keep = bit 0 of emit & enabled. Each path
 * defines bc_compact(), which writes the kept slots of every array of out in wire order and
 * returns their number; *disabled counts the returns of disabled lasers. */
typedef struct bc_slot_arrays {
    const float *x, *y, *z; /* the corrected scratch arrays */
    const uint16_t *range, *azimuth, *time_offset;
    const uint8_t *intensity, *emit;
} bc_slot_arrays;

#if BC_KIND_GENERIC
/* a branch-free index list and plain copy loops (this beat a one-pass branch-free copy and
 * 32-bit gathers on Zen 4, ~0.3 Gpts/s at 10 % zeros) */
static size_t bc_compact(const bc_kernel *restrict kernel, const bc_slot_arrays *s,
                         bc_points *out, unsigned *disabled)
{
    _Alignas(64) uint16_t idx[BC_NSLOT];
    size_t n = 0;
    unsigned dis = 0;
    for (unsigned i = 0; i < BC_NSLOT; i++) {
        const unsigned keep = s->emit[i] & kernel->enabled[i % BC_NLASER];
        dis += s->emit[i] & !keep;
        idx[n] = (uint16_t)i;
        n += keep;
    }
    *disabled = dis;
    float *restrict x = out->x_m, *restrict y = out->y_m, *restrict z = out->z_m;
    for (size_t m = 0; m < n; m++) {
        x[m] = s->x[idx[m]];
        y[m] = s->y[idx[m]];
        z[m] = s->z[idx[m]];
    }
    if (out->intensity) {
        uint8_t *restrict o = out->intensity;
        for (size_t m = 0; m < n; m++)
            o[m] = s->intensity[idx[m]];
    }
    if (out->laser_id) {
        uint8_t *restrict o = out->laser_id;
        for (size_t m = 0; m < n; m++)
            o[m] = bc_slot_laser[idx[m]];
    }
    if (out->time_offset_100ns) {
        uint16_t *restrict o = out->time_offset_100ns;
        for (size_t m = 0; m < n; m++)
            o[m] = s->time_offset[idx[m]];
    }
    if (out->azimuth_cdeg) {
        uint16_t *restrict o = out->azimuth_cdeg;
        for (size_t m = 0; m < n; m++)
            o[m] = s->azimuth[idx[m]];
    }
    if (out->range_raw) {
        uint16_t *restrict o = out->range_raw;
        for (size_t m = 0; m < n; m++)
            o[m] = s->range[idx[m]];
    }
    if (out->block) {
        uint8_t *restrict o = out->block;
        for (size_t m = 0; m < n; m++)
            o[m] = bc_slot_block[idx[m]];
    }
    return n;
}
#endif

#if BC_KIND_AVX2 || BC_KIND_NEON

#if BC_KIND_AVX2
/* The kept slots of a packet that is not clean: keep32[b], bit j set if slot 32 b + j is kept
 * (so chunk 4 b + q, slots 8 (4 b + q) .. + 7, has the mask byte q); the output positions are
 * the running popcounts, counted again by each loop that stores (scalar work, free next to the
 * shuffles and multiply-adds; an array of positions and masks cost a loop here and the loads
 * there); n kept; returns of disabled lasers. */
typedef struct bc_keep {
    uint32_t keep32[BC_PKT_BLOCK_COUNT];
    size_t n;
    unsigned disabled;
} bc_keep;

/* em[b]: bit j set if slot 32 b + j is a return (emit), minus the bits of dup (NULL: none) */
static void bc_keep_finish(const bc_kernel *restrict kernel, const uint32_t *em,
                           const uint32_t *dup, bc_keep *restrict kp)
{
    /* bit 0 of each byte into the sign bit (the bytes are 0/1 in practice; bit 0 is the rule) */
    const __m256i *en = (const __m256i *)(const void *)kernel->enabled;
    const uint32_t en0 = (uint32_t)_mm256_movemask_epi8(_mm256_slli_epi16(_mm256_loadu_si256(en), 7));
    const uint32_t en1 =
        (uint32_t)_mm256_movemask_epi8(_mm256_slli_epi16(_mm256_loadu_si256(en + 1), 7));
    unsigned n = 0, dis = 0;
    for (unsigned q = 0; q < BC_PKT_BLOCK_COUNT; q++) {
        const uint32_t enm = (q & 1u) ? en1 : en0;
        const uint32_t e = dup ? em[q] & ~dup[q] : em[q];
        const uint32_t keep = e & enm;
        kp->keep32[q] = keep;
        n += (unsigned)__builtin_popcount(keep);
        dis += (unsigned)__builtin_popcount(e & ~enm);
    }
    kp->n = n;
    kp->disabled = dis;
}

/* From the emit flags of a decoded packet (bit 0 of each byte). */
static void bc_keep_from_emit(const bc_kernel *restrict kernel, const uint8_t *restrict emit,
                              bc_keep *restrict kp)
{
    uint32_t em[BC_PKT_BLOCK_COUNT];
    for (unsigned q = 0; q < BC_PKT_BLOCK_COUNT; q++)
        em[q] = (uint32_t)_mm256_movemask_epi8(_mm256_slli_epi16(
            _mm256_loadu_si256((const __m256i *)(const void *)(emit + 32 * q)), 7));
    bc_keep_finish(kernel, em, NULL, kp);
}

/* The emit rule of bc_emit_inline (range != 0, minus the last returns equal to the strongest)
 * on bit masks: returns[b] from the decoder's registers (read as stored, 32 bits each: a wider
 * copy of them waited for the stores, no forwarding); the ranges are read again only for the
 * dual duplicates. Returns the number of dual duplicates. */
static unsigned bc_keep_from_returns(const bc_kernel *restrict kernel,
                                     const uint32_t *restrict range32, const uint32_t *returns,
                                     int dual, bc_keep *restrict kp)
{
    uint32_t dupm[BC_PKT_BLOCK_COUNT] = {0};
    unsigned dup = 0;
    if (dual)
        for (unsigned q = 2; q < BC_PKT_BLOCK_COUNT; q += (q % 4u == 3u) ? 3u : 1u) {
            const __m256i *r = (const __m256i *)(const void *)(range32 + 32 * q);
            const __m256i *t = (const __m256i *)(const void *)(range32 + 32 * (q - 2));
            uint32_t same = 0;
            for (unsigned c = 0; c < 4; c++)
                same |= (uint32_t)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpeq_epi32(
                            _mm256_load_si256(r + c), _mm256_load_si256(t + c))))
                        << (8 * c);
            const uint32_t d = returns[q] & same;
            dup += (unsigned)__builtin_popcount(d);
            dupm[q] = d;
        }
    bc_keep_finish(kernel, returns, dual ? dupm : NULL, kp);
    return dup;
}

/* The packet that is not clean: the points computed, left-packed and stored (bc_run_*_packed),
 * then every other array packed (bc_pack_rest); time_offset: the firing time of each slot. */
static BC_ALWAYS_INLINE void bc_correct_packed(const bc_kernel *restrict kernel,
                                               const uint16_t *restrict range,
                                               const uint32_t *restrict range32,
                                               const uint16_t *restrict azimuth,
                                               const bc_angles *ang, const uint8_t *intensity,
                                               const uint16_t *restrict time_offset,
                                               const bc_keep *restrict kp, bc_points *out)
{
    const int own_time =
        time_offset == kernel->toff_slot[0] || time_offset == kernel->toff_slot[1];
    const uint16_t *tchunk = own_time && kernel->toff_pattern
                                 ? kernel->tchunk[time_offset == kernel->toff_slot[1]]
                                 : NULL;
    /* intensity, laser id and time in the point loop when all three are asked for */
    const int in_loop = out->intensity && out->laser_id && out->time_offset_100ns;
    /* ... the intensities packed in place there (bc_pack_chunk_ilt): a decoded packet's copied
     * first (the packet decoder wrote them into out->intensity already) */
    if (in_loop && intensity != out->intensity) {
        BC_COPY(out->intensity, intensity, BC_NSLOT);
        intensity = out->intensity;
    }
    const bc_pack_arrays pa = {
        intensity, out->intensity, out->laser_id, out->block,
        {time_offset, azimuth, range},
        {out->time_offset_100ns, out->azimuth_cdeg, out->range_raw},
        tchunk,
    };
    const bc_pack_arrays rest = {
        intensity, in_loop ? NULL : out->intensity, in_loop ? NULL : out->laser_id, out->block,
        {time_offset, azimuth, range},
        {in_loop ? NULL : out->time_offset_100ns, out->azimuth_cdeg, out->range_raw},
        tchunk,
    };
    if (kernel->model_id == BC_MODEL_EQ1)
        bc_run_eq1_packed(kernel, range32, ang, out->x_m, out->y_m, out->z_m, kp->keep32,
                          in_loop ? &pa : NULL);
    else
        bc_run_factory_packed(kernel, range32, ang, out->x_m, out->y_m, out->z_m, kp->keep32,
                              in_loop ? &pa : NULL);
    bc_pack_rest(kernel, &rest, kp->keep32);
}
#endif /* AVX2 */

#if BC_KIND_NEON
static size_t bc_keep_masks(const bc_kernel *restrict kernel, const uint8_t *restrict emit,
                            uint8_t *restrict keep8, uint16_t *restrict pos, unsigned *disabled)
{
    /* per 8 slots: bit b of the mask from bit 0 of byte b (AND with 1 << b, add across) */
    static const uint8_t bit[8] = {1, 2, 4, 8, 16, 32, 64, 128};
    const uint8x8_t bits = vld1_u8(bit), one = vdup_n_u8(1);
    size_t n = 0;
    unsigned dis = 0;
    for (unsigned j = 0; j < BC_NCHUNK8; j++) {
        const uint8x8_t e = vand_u8(vld1_u8(emit + 8 * j), one);
        const uint8x8_t en = vld1_u8(kernel->enabled + (8 * j) % BC_NLASER);
        const uint8x8_t keep = vand_u8(e, en);
        const unsigned m = vaddv_u8(vmul_u8(keep, bits));
        dis += vaddv_u8(vbic_u8(e, en));
        keep8[j] = (uint8_t)m;
        pos[j] = (uint16_t)n;
        n += (size_t)__builtin_popcount(m);
    }
    *disabled = dis;
    return n;
}

static size_t bc_compact(const bc_kernel *restrict kernel, const bc_slot_arrays *s,
                         bc_points *out, unsigned *disabled)
{
    _Alignas(64) uint8_t keep8[BC_NCHUNK8];
    _Alignas(64) uint16_t pos[BC_NCHUNK8];
    const size_t n = bc_keep_masks(kernel, s->emit, keep8, pos, disabled);
    for (unsigned j = 0; j < BC_NCHUNK8; j++) {
        const uint8x8_t e = vld1_u8(kernel->lpack8[keep8[j]]);
        /* float lanes: byte indices 4 e[k] + (0..3) into the two registers of the chunk */
        const uint16x8_t e16 = vmovl_u8(e);
        const uint8x16_t lo = vreinterpretq_u8_u32(
            vmlaq_n_u32(vdupq_n_u32(0x03020100u), vmovl_u16(vget_low_u16(e16)), 0x04040404u));
        const uint8x16_t hi = vreinterpretq_u8_u32(
            vmlaq_n_u32(vdupq_n_u32(0x03020100u), vmovl_u16(vget_high_u16(e16)), 0x04040404u));
        const float *src[3] = {s->x + 8 * j, s->y + 8 * j, s->z + 8 * j};
        float *dst[3] = {out->x_m + pos[j], out->y_m + pos[j], out->z_m + pos[j]};
        for (unsigned a = 0; a < 3; a++) {
            const uint8x16x2_t t = {{vreinterpretq_u8_f32(vld1q_f32(src[a])),
                                     vreinterpretq_u8_f32(vld1q_f32(src[a] + 4))}};
            vst1q_f32(dst[a], vreinterpretq_f32_u8(vqtbl2q_u8(t, lo)));
            vst1q_f32(dst[a] + 4, vreinterpretq_f32_u8(vqtbl2q_u8(t, hi)));
        }
        /* u16 lanes: byte indices 2 e[k] + (0, 1) */
        const uint8x16_t i16 = vreinterpretq_u8_u16(vmlaq_n_u16(vdupq_n_u16(0x0100u), e16, 0x0202u));
        const uint16_t *src16[3] = {s->time_offset, s->azimuth, s->range};
        uint16_t *dst16[3] = {out->time_offset_100ns, out->azimuth_cdeg, out->range_raw};
        for (unsigned a = 0; a < 3; a++)
            if (dst16[a])
                vst1q_u16(dst16[a] + pos[j],
                          vreinterpretq_u16_u8(vqtbl1q_u8(
                              vreinterpretq_u8_u16(vld1q_u16(src16[a] + 8 * j)), i16)));
        const uint8_t *src8[3] = {s->intensity, bc_slot_laser, bc_slot_block};
        uint8_t *dst8[3] = {out->intensity, out->laser_id, out->block};
        for (unsigned a = 0; a < 3; a++)
            if (dst8[a])
                vst1_u8(dst8[a] + pos[j], vtbl1_u8(vld1_u8(src8[a] + 8 * j), e));
    }
    return n;
}
#endif /* NEON */
#endif /* AVX2 || NEON */
#if BC_KIND_AVX512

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
#if BC_AVX512_VBMI2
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
#if BC_AVX512_VBMI2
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

static size_t bc_compact(const bc_kernel *restrict kernel, const bc_slot_arrays *s,
                         bc_points *out, unsigned *disabled)
{
    _Alignas(64) uint16_t keep16[BC_NCHUNK], pos[BC_NCHUNK];
    const __m512i one = _mm512_set1_epi8(1);
    const __mmask64 en =
        _mm512_test_epi8_mask(_mm512_loadu_si512((const void *)kernel->enabled), one);
    size_t n = 0;
    unsigned dis = 0;
    for (unsigned c = 0; c < BC_NCOLUMN; c++) {
        const __mmask64 e = _mm512_test_epi8_mask(
            _mm512_loadu_si512((const void *)(s->emit + c * BC_NLASER)), one);
        const uint64_t keep = (uint64_t)(e & en);
        dis += (unsigned)__builtin_popcountll((uint64_t)(e & ~en));
        for (unsigned q = 0; q < 4; q++) {
            const uint16_t m = (uint16_t)(keep >> (16 * q));
            keep16[4 * c + q] = m;
            pos[4 * c + q] = (uint16_t)n;
            n += (size_t)__builtin_popcount(m);
        }
    }
    *disabled = dis;
    bc_compact_xyz(s->x, s->y, s->z, out, keep16, pos);
    if (out->intensity)
        bc_compact_u8(s->intensity, out->intensity, keep16, pos);
    if (out->laser_id)
        bc_compact_u8(bc_slot_laser, out->laser_id, keep16, pos);
    if (out->time_offset_100ns)
        bc_compact_u16(s->time_offset, out->time_offset_100ns, keep16, pos);
    if (out->azimuth_cdeg)
        bc_compact_u16(s->azimuth, out->azimuth_cdeg, keep16, pos);
    if (out->range_raw)
        bc_compact_u16(s->range, out->range_raw, keep16, pos);
    if (out->block)
        bc_compact_u8(bc_slot_block, out->block, keep16, pos);
    return n;
}
#endif /* AVX-512 */

#ifndef BC_COPY
#define BC_COPY(dst, src, n) memcpy(dst, src, n)
#endif
#ifndef BC_NO_MEMCPY
#define BC_NO_MEMCPY
#endif

/* Corrects the 384 slots and writes the points in wire order. A clean packet (no zero range,
 * no duplicate, every laser enabled) is corrected straight into the output; otherwise into a
 * scratch copy, then compacted (bc_compact). time_offset == NULL: the single/dual-return
 * firing-time table. */
BC_NO_MEMCPY static BC_SLOTS_INLINE void bc_correct_slots(const bc_kernel *restrict kernel,
                                          const uint16_t *restrict range,
                             const uint32_t *restrict range32,
                             const uint16_t *restrict azimuth, const float *restrict frac,
                             const bc_angles *angles,
                             const uint8_t *intensity,
                             const uint16_t *time_offset, int dual,
                             const uint8_t *restrict emit, const bc_keep *keep, unsigned zero,
                             unsigned dup, bc_points *out, bc_correct_counters *counters)
{
    const int clean = zero == 0 && dup == 0 && kernel->all_enabled;
    if (time_offset == NULL) /* the firing-time table of the return mode, per slot */
        time_offset = kernel->toff_slot[dual != 0];
    size_t n = BC_NSLOT;
    unsigned disabled = 0;
    if (clean) {
#if BC_KIND_AVX2
        (void)frac; /* the angles come in bc_angles */
        bc_kernel_run32(kernel, range32, angles, out->x_m, out->y_m, out->z_m);
#else
        (void)range32;
        bc_kernel_run(kernel, range, azimuth, frac, angles, out->x_m, out->y_m, out->z_m);
#endif
        /* the intensities may have been decoded into out already (the avx2 decoder) */
        if (out->intensity && out->intensity != intensity)
            BC_COPY(out->intensity, intensity, BC_NSLOT);
        if (out->laser_id)
            BC_COPY(out->laser_id, bc_slot_laser, BC_NSLOT);
        if (out->time_offset_100ns && time_offset != out->time_offset_100ns)
            BC_COPY(out->time_offset_100ns, time_offset, sizeof(uint16_t) * BC_NSLOT);
        if (out->azimuth_cdeg)
            BC_COPY(out->azimuth_cdeg, azimuth, sizeof(uint16_t) * BC_NSLOT);
        if (out->range_raw)
            BC_COPY(out->range_raw, range, sizeof(uint16_t) * BC_NSLOT);
        if (out->block)
            BC_COPY(out->block, bc_slot_block, BC_NSLOT);
    } else {
#if BC_KIND_AVX2
        bc_keep from_emit;
        if (keep == NULL) {
            bc_keep_from_emit(kernel, emit, &from_emit);
            keep = &from_emit;
        }
        bc_correct_packed(kernel, range, range32, azimuth, angles, intensity, time_offset, keep,
                          out);
        n = keep->n;
        disabled = keep->disabled;
#else
        (void)keep;
        _Alignas(64) float sx[BC_NSLOT], sy[BC_NSLOT], sz[BC_NSLOT];
        bc_kernel_run(kernel, range, azimuth, frac, angles, sx, sy, sz);
        const bc_slot_arrays s = {sx, sy, sz, range, azimuth, time_offset, intensity, emit};
        n = bc_compact(kernel, &s, out, &disabled);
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

BC_NO_MEMCPY static void bc_correct_decoded_path(const bc_kernel *kernel,
                                                 const bc_decoded_packet *packet,
                                                 bc_points *out, bc_correct_counters *counters)
{
#if BC_KIND_AVX2
    bc_angles angles_local;
    bc_angles_from_azimuth(kernel, packet->azimuth_cdeg, packet->azimuth_frac, &angles_local);
    const bc_angles *angles = &angles_local;
    _Alignas(64) uint32_t range32[BC_NSLOT];
    for (unsigned i = 0; i < BC_NSLOT; i += 8)
        _mm256_store_si256((__m256i *)(void *)(range32 + i),
                           _mm256_cvtepu16_epi32(_mm_loadu_si128(
                               (const __m128i *)(const void *)(packet->range_raw + i))));
#else
    const bc_angles *angles = NULL;
    const uint32_t *range32 = NULL;
#endif
    bc_correct_slots(kernel, packet->range_raw, range32, packet->azimuth_cdeg,
                     packet->azimuth_frac, angles,
                     packet->intensity,
                     packet->time_offset_100ns, packet->dual_return, packet->emit, NULL,
                     (unsigned)(packet->no_return_count - packet->dual_duplicate_count),
                     packet->dual_duplicate_count, out, counters);
}

/* Decode (range, epsilon, intensity only) and correct; the emit flags are computed only for
 * packets that are not clean. The arguments are checked by bc_correct_packet (bc_correct.c). */
/* (bc_correct_slots and the packed path inlined here: the decoder's ranges, angles and masks
 * on this frame's stack, addressed from the stack pointer in the point loop) */
BC_NO_MEMCPY static bc_status bc_correct_packet_path(const bc_kernel *kernel,
                                                     const uint8_t *bytes, size_t length,
                                                     bc_points *out,
                                                     bc_correct_counters *counters)
{
    _Alignas(64) uint16_t range[BC_NSLOT], azimuth[BC_NSLOT];
    _Alignas(64) uint8_t intensity[BC_NSLOT];
#if BC_KIND_AVX2
    bc_angles angles;
    const bc_angles *ang = &angles;
    const uint8_t *emit = NULL; /* the kept slots come as bit masks (bc_keep_from_returns) */
    const float *frac = NULL;   /* applied by the decoder's lookups (bc_lookup8) */
    uint32_t returns[BC_PKT_BLOCK_COUNT]; /* bit masks of the slots with a range */
    _Alignas(64) uint32_t range32[BC_NSLOT]; /* the ranges as the point loop converts them */
    /* the intensities straight into the caller's array when it has one: a clean packet needs no
     * copy, and the compaction packs them in place (chunk j is read before the stores at
     * positions <= 8 j, which end at or before its own end) */
    uint8_t *const intensity_dst = out->intensity ? out->intensity : intensity;
#else
    const uint32_t *range32 = NULL;
    const bc_angles *ang = NULL;
    _Alignas(64) uint8_t emit[BC_NSLOT];
    _Alignas(64) float frac[BC_NSLOT];
#endif
    unsigned zero = 0, dup = 0;
    int dual = 0;
#ifndef BC_DECODE
#define BC_DECODE(bytes, length, range, azimuth, intensity, zero, dual)                        \
    bc_decode_core(bytes, length, range, azimuth, frac, intensity, NULL, zero, dual)
#endif
    const bc_status st = BC_DECODE(bytes, length, range, azimuth, intensity, &zero, &dual);
    if (st != BC_OK) {
        if (counters && st < BC_STATUS_COUNT)
            counters->malformed[st]++;
        return st;
    }
#if BC_KIND_AVX2
    const uint8_t *const intensity_src = intensity_dst;
    if (out->range_raw) /* the 16-bit ranges only when asked for */
        for (unsigned i = 0; i < BC_NSLOT; i += 16)
            _mm256_store_si256((__m256i *)(void *)(range + i),
                               _mm256_permute4x64_epi64(
                                   _mm256_packus_epi32(
                                       _mm256_load_si256((const __m256i *)(const void *)(range32 + i)),
                                       _mm256_load_si256(
                                           (const __m256i *)(const void *)(range32 + i + 8))),
                                   0xd8));
    bc_keep keep;
    const bc_keep *kp = NULL;
    if (zero != 0 || dual || !kernel->all_enabled) {
        dup = bc_keep_from_returns(kernel, range32, returns, dual, &keep);
        kp = &keep;
    }
#else
    const uint8_t *const intensity_src = intensity;
    const bc_keep *kp = NULL;
    if (zero != 0 || dual || !kernel->all_enabled)
        dup = bc_emit_inline(range, dual, emit);
#endif
    bc_correct_slots(kernel, range, range32, azimuth, frac, ang, intensity_src, NULL, dual, emit,
                     kp, zero, dup, out, counters);
    return BC_OK;
}

#if defined(BC_KERNEL_EMULATE_X86) /* declared by the test that links it, not by the library */
extern const bc_kernel_ops BC_PATH_OPS;
#endif
const bc_kernel_ops BC_PATH_OPS = {BC_PATH_ID, bc_correct_packet_path, bc_correct_decoded_path};
