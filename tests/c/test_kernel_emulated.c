/* The avx512 and avx512vbmi2 kernel paths emulated: bc_kernel_path.c compiled for the build's
 * baseline target with SIMD Everywhere in place of <immintrin.h> (BC_KERNEL_EMULATE_X86,
 * tests/c/CMakeLists.txt), so that their code runs on a CPU without AVX-512 (this test's result
 * does not depend on the CPU). Neither object is in libbeamcal.a or the dispatch: a kernel is
 * initialised for the generic path and given the emulated function table.
 *
 * Checked as test_kernel_paths.c checks the real paths (bc_test_kernel_cmp.h): on the same
 * kinds of packets, through both entry points and with the five sets of optional arrays, the
 * same points in the same order, every integer array and the counters bit-identical with the
 * generic path, x, y, z within TOL_FMA_REL of it (docs/design.md: the avx512 paths may fuse
 * multiply-adds); and every point within 0.1 mm of the float64 reference (test_correct.c's).
 * Here every packet kind runs in both azimuth modes (test_kernel_paths ties the rounded mode
 * to its 60 %-empty packets). Also the intrinsics that SIMDe 0.7.4 lacks and
 * emulated/bc_simde_shim.h supplies, against their Intel definitions.
 *
 * Usage: test_kernel_emulated avx512|avx512vbmi2 (one ctest each). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_kernel_internal.h"
#include "bc_test_kernel_cmp.h"

#define SIMDE_ENABLE_NATIVE_ALIASES
#include <simde/x86/avx512.h>
#include "bc_simde_shim.h"

#define TOL_M 1e-4 /* to the float64 reference (test_correct.c) */

extern const bc_kernel_ops bc_kernel_ops_avx512_emulated;
extern const bc_kernel_ops bc_kernel_ops_avx512vbmi2_emulated;

static const struct {
    const char *arg, *name;
    const bc_kernel_ops *ops;
} bc_emulated[] = {
    {"avx512", "avx512-emulated", &bc_kernel_ops_avx512_emulated},
    {"avx512vbmi2", "avx512vbmi2-emulated", &bc_kernel_ops_avx512vbmi2_emulated},
};
static const bc_kernel_ops *emu_ops;
static const char *emu_name;

/* every kept point of got (all arrays asked for) against the float64 model at its slot's
 * angle; dec: the decoded packet */
static double check_float64(const bc_table *t, const bc_kernel *k, int rounded)
{
    double worst = 0;
    for (size_t m = 0; m < got.p.count; m++) {
        const unsigned l = got.laser[m], b = got.block[m];
        assert_true(l < 64 && b < 12 && (l >= 32) == (b % 2));
        const unsigned i = 32 * b + l % 32;
        assert_true(k->enabled[l]);
        assert_int_equal(got.range[m], dec.range_raw[i]);
        assert_int_equal(got.az[m], dec.azimuth_cdeg[i]);
        double r[3];
        t_ref_point(t, l, dec.range_raw[i],
                    dec.azimuth_cdeg[i] + (rounded ? 0.0 : (double)dec.azimuth_frac[i]), r);
        const double e[3] = {fabs(got.x[m] - r[0]), fabs(got.y[m] - r[1]), fabs(got.z[m] - r[2])};
        for (int a = 0; a < 3; a++) {
            if (!(e[a] <= TOL_M))
                fail_msg("%s: model %u laser %u raw %u az %u axis %d: %.9f, float64 %.9f",
                         emu_name, t->model_id, l, dec.range_raw[i], dec.azimuth_cdeg[i], a,
                         (double)(a == 0 ? got.x[m] : a == 1 ? got.y[m] : got.z[m]), r[a]);
            worst = e[a] > worst ? e[a] : worst;
        }
    }
    return worst;
}

static void check_emulated(const bc_table *t, unsigned packets, const char *what)
{
    const size_t size = (bc_kernel_size() + 63u) & ~(size_t)63u;
    void *mem_ref = aligned_alloc(64, size), *mem = aligned_alloc(64, size);
    assert_non_null(mem_ref);
    assert_non_null(mem);
    bc_kernel *kref = NULL, *k = NULL;
    assert_int_equal(bc_kernel_init_path(mem_ref, size, t, BC_KERNEL_PATH_GENERIC, &kref), BC_OK);
    assert_int_equal(bc_kernel_init_path(mem, size, t, BC_KERNEL_PATH_GENERIC, &k), BC_OK);
    k->ops = emu_ops; /* the tables are the same for every path (bc_kernel_init_path) */
    double worst = 0, worst64 = 0;
    unsigned exact = 1;
    for (unsigned n = 0; n < packets; n++) {
        make_packet(n);
        const int config = (int)(n % 5);
        for (int rounded = 0; rounded < 2; rounded++) {
            const bc_azimuth_mode mode = rounded ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED;
            bc_kernel_set_azimuth_mode(kref, mode);
            bc_kernel_set_azimuth_mode(k, mode);
            const double w = compare_packet(kref, k, config, what, emu_name, 0);
            worst = w > worst ? w : worst;
            exact &= memcmp(got.x, ref.x, 4 * ref.p.count) == 0 &&
                     memcmp(got.y, ref.y, 4 * ref.p.count) == 0 &&
                     memcmp(got.z, ref.z, 4 * ref.p.count) == 0;
            if (config == 0) {
                const double w64 = check_float64(t, k, rounded);
                worst64 = w64 > worst64 ? w64 : worst64;
            }
        }
    }
    print_message("%s: path %s agrees with generic on %u packets x 2 azimuth modes, max |dxyz| "
                  "%.3g m%s, to float64 %.3g m\n",
                  what, emu_name, packets, worst, exact ? " (bit-identical)" : "", worst64);
    free(mem);
    free(mem_ref);
}

/* As many packets as test_kernel_paths: every combination of the empty fraction (n % 4: 0, 10,
 * 2, 60 %) and the set of arrays (n % 5), each in both azimuth modes, many times over, with the
 * steps, dual returns and split banks of make_packet among them */
static void test_factory_fixed(void **state)
{
    (void)state;
    t_case_factory_fixed(check_emulated);
}

static void test_eq1_fixed(void **state)
{
    (void)state;
    t_case_eq1_fixed(check_emulated);
}

static void test_random_tables_disabled_lasers(void **state)
{
    (void)state;
    t_case_random_tables_disabled_lasers(check_emulated);
}

/* The shims (emulated/bc_simde_shim.h) against hand-made cases of the Intel definitions and
 * against the same operations composed of intrinsics SIMDe 0.7.4 has (a second, independent
 * implementation). The bc_shim_ functions are called by name, so they are tested even where a
 * newer SIMDe supplies the intrinsic itself. */
static void fill_random(void *p, size_t n)
{
    uint8_t *b = p;
    for (size_t i = 0; i < n; i++)
        b[i] = (uint8_t)t_rng();
}

static void test_simde_shims(void **state)
{
    (void)state;
    /* hand-made cases */
    {
        const uint32_t in[16] = {0x12345678u, 0xffffffffu, 0x00018000u, 70000u, 300u, 0xffffff7fu,
                                 0, 1, 0x7fffffffu, 0x80000000u, 0xabcdu, 0x10000u, 255u, 256u,
                                 0xfffe0001u, 42u};
        simde__m512i a;
        memcpy(&a, in, sizeof a);
        uint16_t w[16];
        uint8_t v[16];
        const simde__m256i r16 = bc_shim_mm512_cvtepi32_epi16(a);
        const simde__m128i r8 = bc_shim_mm512_cvtepi32_epi8(a);
        memcpy(w, &r16, sizeof w);
        memcpy(v, &r8, sizeof v);
        const uint16_t want16[16] = {0x5678, 0xffff, 0x8000, 4464, 300, 0xff7f, 0, 1, 0xffff,
                                     0, 0xabcd, 0, 255, 256, 0x0001, 42};
        const uint8_t want8[16] = {0x78, 0xff, 0x00, 0x70, 44, 0x7f, 0, 1, 0xff, 0, 0xcd, 0,
                                   255, 0, 1, 42};
        assert_memory_equal(w, want16, sizeof w);
        assert_memory_equal(v, want8, sizeof v);
        uint16_t x16[32];
        for (unsigned j = 0; j < 32; j++)
            x16[j] = (uint16_t)(0x100 + j);
        simde__m512i x;
        memcpy(&x, x16, sizeof x);
        uint16_t c[32];
        simde__m512i r = bc_shim_mm512_maskz_compress_epi16(0x80000005u, x);
        memcpy(c, &r, sizeof c);
        assert_int_equal(c[0], 0x100);
        assert_int_equal(c[1], 0x102);
        assert_int_equal(c[2], 0x11f);
        for (unsigned j = 3; j < 32; j++)
            assert_int_equal(c[j], 0);
        r = bc_shim_mm512_maskz_compress_epi16(0xffffffffu, x);
        assert_memory_equal(&r, x16, sizeof x16);
        r = bc_shim_mm512_maskz_compress_epi16(0, x);
        memcpy(c, &r, sizeof c);
        for (unsigned j = 0; j < 32; j++)
            assert_int_equal(c[j], 0);
        uint8_t x8[64], c8[64];
        for (unsigned j = 0; j < 64; j++)
            x8[j] = (uint8_t)(0x80 + j);
        memcpy(&x, x8, sizeof x);
        r = bc_shim_mm512_maskz_compress_epi8(0x8000000100000002ull, x);
        memcpy(c8, &r, sizeof c8);
        assert_int_equal(c8[0], 0x81);
        assert_int_equal(c8[1], 0xa0);
        assert_int_equal(c8[2], 0xbf);
        for (unsigned j = 3; j < 64; j++)
            assert_int_equal(c8[j], 0);
        assert_int_equal(bc_shim_mm512_cmpneq_epi16_mask(x, x), 0);
        assert_int_equal(bc_shim_mm512_test_epi16_mask(x, x), 0xffffffffu);
        x16[31] = 0x8000;
        x16[3] = 0;
        simde__m512i xm;
        memcpy(&xm, x16, sizeof xm);
        assert_int_equal(bc_shim_mm512_test_epi16_mask(xm, _mm512_set1_epi16((short)0x8000)),
                         0x80000000u);
        assert_int_equal(bc_shim_mm512_test_epi16_mask(xm, xm), 0xfffffff7u);
        assert_int_equal(bc_shim_mm512_cmpneq_epi32_mask(x, x), 0);
    }
    /* random inputs against SIMDe's own intrinsics */
    for (unsigned round = 0; round < 2000; round++) {
        simde__m512i a, b;
        fill_random(&a, sizeof a);
        memcpy(&b, &a, sizeof b);
        uint8_t *bb = (uint8_t *)(void *)&b;
        for (unsigned q = t_rng() % 8; q > 0; q--)
            bb[t_rng() % 64] ^= (uint8_t)(1u << (t_rng() % 8));
        const simde__m256i alo = _mm512_extracti64x4_epi64(a, 0), ahi = _mm512_extracti64x4_epi64(a, 1);
        const simde__m256i blo = _mm512_extracti64x4_epi64(b, 0), bhi = _mm512_extracti64x4_epi64(b, 1);
        /* compare: the two 256-bit halves */
        const uint32_t ne16 = (uint32_t)_mm256_cmpneq_epi16_mask(alo, blo) |
                              (uint32_t)_mm256_cmpneq_epi16_mask(ahi, bhi) << 16;
        assert_int_equal(bc_shim_mm512_cmpneq_epi16_mask(a, b), ne16);
        const unsigned ne32 = (unsigned)_mm256_cmpneq_epi32_mask(alo, blo) |
                              (unsigned)_mm256_cmpneq_epi32_mask(ahi, bhi) << 8;
        assert_int_equal(bc_shim_mm512_cmpneq_epi32_mask(a, b), ne32);
        assert_int_equal(bc_shim_mm512_cmpneq_epi32_mask(a, b),
                         (uint16_t)~_mm512_cmpeq_epi32_mask(a, b));
        const simde__m256i zero = _mm256_setzero_si256();
        const uint32_t t16 =
            (uint32_t)_mm256_cmpneq_epi16_mask(_mm256_and_si256(alo, blo), zero) |
            (uint32_t)_mm256_cmpneq_epi16_mask(_mm256_and_si256(ahi, bhi), zero) << 16;
        assert_int_equal(bc_shim_mm512_test_epi16_mask(a, b), t16);
        /* widening: the AVX2 forms on the halves */
        simde__m512i want = _mm512_inserti64x4(
            _mm512_castsi256_si512(_mm256_cvtepu16_epi32(_mm256_castsi256_si128(alo))),
            _mm256_cvtepu16_epi32(_mm256_extracti128_si256(alo, 1)), 1);
        simde__m512i have = bc_shim_mm512_cvtepu16_epi32(alo);
        assert_memory_equal(&have, &want, sizeof want);
        const simde__m128i a8 = _mm256_castsi256_si128(alo);
        want = _mm512_inserti64x4(_mm512_castsi256_si512(_mm256_cvtepu8_epi32(a8)),
                                  _mm256_cvtepu8_epi32(_mm_srli_si128(a8, 8)), 1);
        have = bc_shim_mm512_cvtepu8_epi32(a8);
        assert_memory_equal(&have, &want, sizeof want);
        /* narrowing: equal to the saturating forms on values in range */
        int32_t s16[16], s8[16];
        for (unsigned j = 0; j < 16; j++) {
            s16[j] = (int16_t)t_rng();
            s8[j] = (int8_t)t_rng();
        }
        simde__m512i v16, v8;
        memcpy(&v16, s16, sizeof v16);
        memcpy(&v8, s8, sizeof v8);
        const simde__m256i n16 = bc_shim_mm512_cvtepi32_epi16(v16), w16 = _mm512_cvtsepi32_epi16(v16);
        assert_memory_equal(&n16, &w16, sizeof n16);
        const simde__m128i n8 = bc_shim_mm512_cvtepi32_epi8(v8), w8 = _mm512_cvtsepi32_epi8(v8);
        assert_memory_equal(&n8, &w8, sizeof n8);
        /* compress: SIMDe's 32-bit compress of the widened lanes, 16 at a time */
        const uint64_t k64 = ((uint64_t)t_rng() << 44) ^ ((uint64_t)t_rng() << 22) ^ t_rng();
        const unsigned sparse = round % 4; /* also masks with few or many lanes set */
        const uint64_t k = sparse == 1 ? k64 & (k64 >> 7) : sparse == 2 ? k64 | (k64 >> 5) : k64;
        uint16_t x16[32], want16[32] = {0};
        uint8_t x8[64], want8[64] = {0};
        memcpy(x16, &a, sizeof x16);
        memcpy(x8, &a, sizeof x8);
        unsigned at16 = 0, at8 = 0;
        for (unsigned g = 0; g < 4; g++) {
            const uint16_t m = (uint16_t)(k >> (16 * g));
            uint32_t wide[16], packed[16];
            if (g < 2) {
                for (unsigned j = 0; j < 16; j++)
                    wide[j] = x16[16 * g + j];
                simde__m512i wv;
                memcpy(&wv, wide, sizeof wv);
                const simde__m512i pv = _mm512_maskz_compress_epi32(m, wv);
                memcpy(packed, &pv, sizeof packed);
                for (unsigned j = 0; j < (unsigned)__builtin_popcount(m); j++)
                    want16[at16++] = (uint16_t)packed[j];
            }
            for (unsigned j = 0; j < 16; j++)
                wide[j] = x8[16 * g + j];
            simde__m512i wv;
            memcpy(&wv, wide, sizeof wv);
            const simde__m512i pv = _mm512_maskz_compress_epi32(m, wv);
            memcpy(packed, &pv, sizeof packed);
            for (unsigned j = 0; j < (unsigned)__builtin_popcount(m); j++)
                want8[at8++] = (uint8_t)packed[j];
        }
        have = bc_shim_mm512_maskz_compress_epi16((uint32_t)k, a);
        assert_memory_equal(&have, want16, sizeof want16);
        have = bc_shim_mm512_maskz_compress_epi8(k, a);
        assert_memory_equal(&have, want8, sizeof want8);
    }
}

int main(int argc, char **argv)
{
    for (size_t i = 0; argc == 2 && i < sizeof bc_emulated / sizeof bc_emulated[0]; i++)
        if (strcmp(argv[1], bc_emulated[i].arg) == 0) {
            emu_ops = bc_emulated[i].ops;
            emu_name = bc_emulated[i].name;
        }
    if (emu_ops == NULL) {
        fprintf(stderr, "usage: %s avx512|avx512vbmi2\n", argv[0]);
        return 2;
    }
    print_message("kernel path %s (emulated with SIMDe %d.%d.%d)\n", emu_name, SIMDE_VERSION_MAJOR,
                  SIMDE_VERSION_MINOR, SIMDE_VERSION_MICRO);
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_simde_shims),
        cmocka_unit_test(test_factory_fixed),
        cmocka_unit_test(test_eq1_fixed),
        cmocka_unit_test(test_random_tables_disabled_lasers),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
