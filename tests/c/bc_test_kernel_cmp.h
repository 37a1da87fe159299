/* Shared by test_kernel_paths.c (every kernel path the CPU runs) and test_kernel_emulated.c
 * (the avx512 paths emulated with SIMDe): the packets they correct and the comparison of a
 * path's output with the generic path's on the same packet. Include after cmocka.h. */
#ifndef BC_TEST_KERNEL_CMP_H
#define BC_TEST_KERNEL_CMP_H

#include "bc_test_util.h"

/* ~5 float32 ulps (2^-23 = 1.2e-7) of the size of the terms (|x| + |y| + |z| + 8 m): fused
 * and unfused roundings of the same terms (measured up to 4.6e-5 m beyond 128 m) */
#define TOL_FMA_REL 6e-7

static uint8_t pkt[BC_PKT_PACKET_BYTES];
static bc_decoded_packet dec;
static t_points ref, got;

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

/* compares got with ref (the generic path): every array bit for bit, x, y, z bit for bit when
 * `exact`, else within TOL_FMA_REL; returns the largest |dx|, |dy|, |dz| */
static double compare(const char *what, const char *path, int exact)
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
            if (exact ? memcmp(&g[a][i], &r[a][i], sizeof(float)) != 0
                      : !(d <= TOL_FMA_REL * size))
                fail_msg("%s, path %s, point %zu axis %d: %.9g vs generic %.9g", what, path, i, a,
                         (double)g[a][i], (double)r[a][i]);
            if (d > worst)
                worst = d;
        }
    return worst;
}

/* pkt corrected by kref (generic, into ref) and k (into got) through both entry points
 * (bc_correct_packet, bc_correct_decoded of dec) with the arrays of `config`: compare() and
 * the counters bit for bit; returns the largest |dxyz|. got and dec are left from the
 * decoded call. */
static double compare_packet(bc_kernel *kref, bc_kernel *k, int config, const char *what,
                             const char *path, int exact)
{
    bc_correct_counters cr, cg;
    memset(&cr, 0, sizeof cr);
    memset(&cg, 0, sizeof cg);
    set_arrays(&ref, config);
    set_arrays(&got, config);
    assert_int_equal(bc_correct_packet(kref, pkt, sizeof pkt, &ref.p, &cr), BC_OK);
    assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &got.p, &cg), BC_OK);
    assert_memory_equal(&cr, &cg, sizeof cr);
    double worst = compare(what, path, exact);
    assert_int_equal(bc_packet_decode(pkt, sizeof pkt, &dec), BC_OK);
    set_arrays(&ref, config);
    set_arrays(&got, config);
    assert_int_equal(bc_correct_decoded(kref, &dec, &ref.p, &cr), BC_OK);
    assert_int_equal(bc_correct_decoded(k, &dec, &got.p, &cg), BC_OK);
    assert_memory_equal(&cr, &cg, sizeof cr);
    const double w = compare(what, path, exact);
    return w > worst ? w : worst;
}

/* The table cases both kernel tests run through their check (check_paths, check_emulated): the
 * fixed factory and eq1 tables, then random tables with disabled lasers and a short table. */
typedef void (*t_table_check)(const bc_table *t, unsigned packets, const char *what);

static void t_case_factory_fixed(t_table_check check)
{
    bc_table t;
    t_make_table(&t, BC_MODEL_FACTORY_TWO_POINT, 0);
    check(&t, 600, "factory table");
}

static void t_case_eq1_fixed(t_table_check check)
{
    bc_table t;
    t_make_table(&t, BC_MODEL_EQ1, 0);
    check(&t, 600, "eq1 table");
}

static void t_case_random_tables_disabled_lasers(t_table_check check)
{
    bc_table t;
    for (int round = 0; round < 6; round++) {
        t_make_table(&t, round % 2 ? BC_MODEL_EQ1 : BC_MODEL_FACTORY_TWO_POINT, 1);
        for (int l = 0; l < 64; l++)
            if (t_rng() % 9 == 0)
                t.flags[l] |= BC_TABLE_RECORD_FLAG_DISABLED;
        if (round == 4)
            t.laser_count = 40;
        check(&t, 150, round % 2 ? "random eq1 table" : "random factory table");
    }
}

#endif
