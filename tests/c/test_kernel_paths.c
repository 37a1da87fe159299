/* Every kernel path this library and CPU can run against the generic path, in one process
 * (bc_kernel_init_path), on the same packets and tables: the same number of points in the same
 * order, every integer field (epsilon, range, intensity, laser, block, firing time) and the
 * counters bit-identical; x, y, z bit-identical on the paths without fused multiply-adds
 * (generic, neon) and within TOL_FMA_REL of the point's size on those with them (avx2, and
 * avx512 with clang).
 * Packets: sane single and dual return at 300-1200 rpm, zero ranges 0-60 %, banks at different
 * rotations, wild rotation steps and the wrap at 36000 (the window lookups' fallbacks), both
 * entry points (bc_correct_packet, bc_correct_decoded) and five sets of the optional arrays
 * (all, none, the daemon's, and two partial ones: the avx2 compaction packs intensity, laser
 * and time in its point loop only when all three are asked for). Paths the CPU lacks are listed as not run (their ctest copies are skipped). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_util.h"

/* ~5 float32 ulps (2^-23 = 1.2e-7) of the size of the terms (|x| + |y| + |z| + 8 m): fused
 * and unfused roundings of the same terms (measured up to 4.6e-5 m beyond 128 m) */
#define TOL_FMA_REL 6e-7

static uint8_t pkt[BC_PKT_PACKET_BYTES];
static bc_decoded_packet dec;
static t_points ref, got;

static int exact_path(bc_kernel_path_id p)
{
    return p == BC_KERNEL_PATH_GENERIC || p == BC_KERNEL_PATH_NEON;
}

/* a packet of the kind n (deterministic sequence) */
static void make_packet(unsigned n)
{
    static const unsigned steps[] = {9, 17, 26, 35, 0, 1, 300, 4000}; /* 300..1200 rpm, odd */
    const unsigned step = steps[n % 8];
    const unsigned rot0 = (n % 5 == 0) ? 35990u + t_rng() % 10u : t_rng() % 36000u; /* wrap */
    const unsigned zero = (n % 4 == 0) ? 0u : (n % 4 == 1) ? 10u : (n % 4 == 2) ? 2u : 60u;
    t_make_packet(pkt, rot0, step, 1, 65535, zero);
    if (n % 7 == 3)
        t_put16(pkt + 202, t_get16(pkt + 2)); /* dual return */
    if (n % 7 == 5) {                          /* dual with last == strongest in many slots */
        t_put16(pkt + 202, t_get16(pkt + 2));
        for (unsigned b = 2; b < 12; b += (b % 4 == 3) ? 3 : 1)
            for (unsigned j = 0; j < 32; j += 2)
                memcpy(pkt + 100 * b + 4 + 3 * j, pkt + 100 * (b - 2) + 4 + 3 * j, 2);
    }
    if (n % 11 == 6) /* banks of a column at different rotations */
        for (unsigned b = 1; b < 12; b += 2)
            t_put16(pkt + 100 * b + 2, (t_get16(pkt + 100 * b + 2) + 3 + b) % 36000u);
}

static void set_arrays(t_points *tp, int config)
{
    t_points_init(tp);
    if (config == 1) { /* only the required arrays */
        tp->p.intensity = tp->p.laser_id = tp->p.block = NULL;
        tp->p.time_offset_100ns = tp->p.azimuth_cdeg = tp->p.range_raw = NULL;
    } else if (config == 2) { /* what the benchmark and the daemon ask for */
        tp->p.block = NULL;
        tp->p.azimuth_cdeg = tp->p.range_raw = NULL;
    } else if (config == 3) { /* part of it (the avx2 path packs these in separate loops) */
        tp->p.laser_id = NULL;
        tp->p.azimuth_cdeg = tp->p.range_raw = NULL;
    } else if (config == 4) {
        tp->p.intensity = tp->p.block = NULL;
        tp->p.time_offset_100ns = NULL;
    }
}

/* compares got with ref (the generic path); returns the largest |dx|, |dy|, |dz| */
static double compare(const char *what, bc_kernel_path_id path)
{
    assert_int_equal(got.p.count, ref.p.count);
    const size_t n = ref.p.count;
    /* every array the configuration asks for (set_arrays) */
    if (ref.p.intensity)
        assert_memory_equal(got.intensity, ref.intensity, n);
    if (ref.p.laser_id)
        assert_memory_equal(got.laser, ref.laser, n);
    if (ref.p.time_offset_100ns)
        assert_memory_equal(got.toff, ref.toff, 2 * n);
    if (ref.p.block)
        assert_memory_equal(got.block, ref.block, n);
    if (ref.p.azimuth_cdeg)
        assert_memory_equal(got.az, ref.az, 2 * n);
    if (ref.p.range_raw)
        assert_memory_equal(got.range, ref.range, 2 * n);
    double worst = 0;
    const float *g[3] = {got.x, got.y, got.z}, *r[3] = {ref.x, ref.y, ref.z};
    for (int a = 0; a < 3; a++)
        for (size_t i = 0; i < n; i++) {
            const double d = fabs((double)g[a][i] - (double)r[a][i]);
            /* the terms that cancel are as large as the range plus the offsets (|D| <= 5 m) */
            const double size = 8.0 + fabs((double)ref.x[i]) + fabs((double)ref.y[i]) +
                                fabs((double)ref.z[i]);
            if (exact_path(path) ? memcmp(&g[a][i], &r[a][i], sizeof(float)) != 0
                                 : !(d <= TOL_FMA_REL * size))
                fail_msg("%s, path %s, point %zu axis %d: %.9g vs generic %.9g", what,
                         bc_kernel_path_name(path), i, a, (double)g[a][i], (double)r[a][i]);
            if (d > worst)
                worst = d;
        }
    return worst;
}

static void check_paths(const bc_table *t, unsigned packets, const char *what)
{
    void *mem_ref = NULL, *mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    mem_ref = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    assert_non_null(mem);
    assert_non_null(mem_ref);
    bc_kernel *kref = NULL;
    assert_int_equal(bc_kernel_init_path(mem_ref, bc_kernel_size(), t, BC_KERNEL_PATH_GENERIC, &kref), BC_OK);
    assert_string_equal(bc_kernel_path(kref), "generic");
    for (int p = BC_KERNEL_PATH_GENERIC + 1; p < BC_KERNEL_PATH_COUNT; p++) {
        const bc_kernel_path_id path = (bc_kernel_path_id)p;
        bc_kernel *k = NULL;
        if (!bc_kernel_path_supported(path)) {
            assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size(), t, path, &k), BC_ERR_KERNEL_PATH_UNSUPPORTED);
            print_message("%s: path %s not run (%s)\n", what, bc_kernel_path_name(path),
                          bc_kernel_path_built(path) ? "not supported by this CPU"
                                                     : "not built for this architecture");
            continue;
        }
        assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size(), t, path, &k), BC_OK);
        assert_string_equal(bc_kernel_path(k), bc_kernel_path_name(path));
        double worst = 0;
        for (unsigned n = 0; n < packets; n++) {
            make_packet(n);
            const int config = (int)(n % 5);
            /* every fourth packet with velodyne-decoder's rounded firing angle */
            const bc_azimuth_mode mode = n % 4 == 3 ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED;
            bc_kernel_set_azimuth_mode(kref, mode);
            bc_kernel_set_azimuth_mode(k, mode);
            bc_correct_counters cr, cg;
            memset(&cr, 0, sizeof cr);
            memset(&cg, 0, sizeof cg);
            set_arrays(&ref, config);
            set_arrays(&got, config);
            assert_int_equal(bc_correct_packet(kref, pkt, sizeof pkt, &ref.p, &cr), BC_OK);
            assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &got.p, &cg), BC_OK);
            assert_memory_equal(&cr, &cg, sizeof cr);
            double w = compare(what, path);
            worst = w > worst ? w : worst;
            assert_int_equal(bc_packet_decode(pkt, sizeof pkt, &dec), BC_OK);
            set_arrays(&ref, config);
            set_arrays(&got, config);
            assert_int_equal(bc_correct_decoded(kref, &dec, &ref.p, &cr), BC_OK);
            assert_int_equal(bc_correct_decoded(k, &dec, &got.p, &cg), BC_OK);
            assert_memory_equal(&cr, &cg, sizeof cr);
            w = compare(what, path);
            worst = w > worst ? w : worst;
        }
        print_message("%s: path %s agrees with generic on %u packets, max |dxyz| %.3g m%s\n",
                      what, bc_kernel_path_name(path), packets, worst,
                      exact_path(path) ? " (bit-identical)" : "");
    }
    free(mem);
    free(mem_ref);
}

static void test_factory_fixed(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_FACTORY_TWO_POINT, 0);
    check_paths(&t, 600, "factory table");
}

static void test_eq1_fixed(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_EQ1, 0);
    check_paths(&t, 600, "eq1 table");
}

static void test_random_tables_disabled_lasers(void **state)
{
    (void)state;
    bc_table t;
    for (int round = 0; round < 6; round++) {
        t_make_table(&t, round % 2 ? BC_MODEL_EQ1 : BC_MODEL_FACTORY_TWO_POINT, 1);
        for (int l = 0; l < 64; l++)
            if (t_rng() % 9 == 0)
                t.flags[l] |= BC_TABLE_RECORD_FLAG_DISABLED;
        if (round == 4)
            t.laser_count = 40;
        check_paths(&t, 150, round % 2 ? "random eq1 table" : "random factory table");
    }
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_factory_fixed),
        cmocka_unit_test(test_eq1_fixed),
        cmocka_unit_test(test_random_tables_disabled_lasers),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
