/* The float32 kernel against a straightforward float64 implementation (<= 0.1 mm), and its
 * accounting: zero ranges, disabled lasers, dual duplicates, malformed datagrams. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_util.h"

#define TOL_M 1e-4

static uint8_t pkt[BC_PKT_PACKET_BYTES];
static t_points tp;
static bc_decoded_packet dec;

/* Corrects packets and compares every point with the float64 reference; returns max error. */
static double check_packets(const bc_table *t, int packets, unsigned lo, unsigned hi,
                            unsigned zero_percent)
{
    void *mem;
    bc_kernel *k = t_kernel(t, &mem);
    assert_non_null(k);
    assert_int_equal(bc_kernel_table_id(k), t->table_id);
    double worst = 0;
    for (int n = 0; n < packets; n++) {
        const unsigned step = (n % 4 == 0) ? t_rng() % 36000u : 10u + t_rng() % 20u;
        t_make_packet(pkt, t_rng() % 36000u, step, lo, hi, zero_percent);
        if (n % 6 == 5)
            t_put16(pkt + 202, t_get16(pkt + 2)); /* dual */
        if (n % 5 == 3) /* banks of a column at different rotations: no shared epsilon */
            for (unsigned b = 1; b < 12; b += 2)
                t_put16(pkt + 100 * b + 2, (t_get16(pkt + 100 * b + 2) + 1 + b) % 36000u);
        /* every third packet with velodyne-decoder's rounded firing angle */
        const int rounded = n % 3 == 2;
        bc_kernel_set_azimuth_mode(k, rounded ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED);
        assert_int_equal(bc_kernel_azimuth_mode(k),
                         rounded ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED);
        t_points_init(&tp);
        bc_correct_counters c;
        memset(&c, 0, sizeof c);
        assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, &c), BC_OK);
        assert_int_equal(bc_packet_decode(pkt, sizeof pkt, &dec), BC_OK);
        size_t m = 0;
        for (unsigned i = 0; i < 384; i++) {
            if (!dec.emit[i])
                continue;
            assert_true(m < tp.p.count);
            assert_int_equal(tp.block[m], i / 32);
            assert_int_equal(tp.laser[m], i % 64);
            assert_int_equal(tp.range[m], dec.range_raw[i]);
            assert_int_equal(tp.az[m], dec.azimuth_cdeg[i]);
            assert_int_equal(tp.intensity[m], dec.intensity[i]);
            assert_int_equal(tp.toff[m], dec.time_offset_100ns[i]);
            double ref[3];
            assert_true(fabs(dec.azimuth_frac[i]) <= 0.5 + 0x1p-7);
            t_ref_point(t, i % 64, dec.range_raw[i],
                        dec.azimuth_cdeg[i] + (rounded ? 0.0 : (double)dec.azimuth_frac[i]), ref);
            const double e[3] = {fabs(tp.x[m] - ref[0]), fabs(tp.y[m] - ref[1]),
                                 fabs(tp.z[m] - ref[2])};
            for (int a = 0; a < 3; a++) {
                if (!(e[a] <= TOL_M))
                    fail_msg("model %u laser %u raw %u az %u axis %d: kernel %.9f ref %.9f",
                             t->model_id, i % 64, dec.range_raw[i], dec.azimuth_cdeg[i], a,
                             (double)(a == 0 ? tp.x[m] : a == 1 ? tp.y[m] : tp.z[m]), ref[a]);
                if (e[a] > worst)
                    worst = e[a];
            }
            m++;
        }
        assert_int_equal(m, tp.p.count);
        assert_int_equal(c.points + c.no_return + c.dual_duplicate + c.disabled_laser, 384);
    }
    free(mem);
    return worst;
}

static void test_eq1_realistic(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_EQ1, 0);
    const double w = check_packets(&t, 300, 450, 65535, 3);
    print_message("eq1 realistic: max |error| %.3g m\n", w);
}

static void test_factory_realistic_near_and_far(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_FACTORY_TWO_POINT, 0);
    double w = check_packets(&t, 300, 1, 14000, 3); /* mostly in the two-point region */
    w = fmax(w, check_packets(&t, 100, 12000, 65535, 0));
    print_message("factory realistic: max |error| %.3g m\n", w);
}

static void test_random_tables_both_models(void **state)
{
    (void)state;
    for (int n = 0; n < 20; n++) {
        bc_table t;
        t_make_table(&t, (uint8_t)(n % 2), 1);
        check_packets(&t, 20, 450, 65535, 5);
        check_packets(&t, 10, 1, 13000, 5);
    }
}

static void test_two_point_boundary(void **state)
{
    (void)state;
    /* R = raw * 0.002 < 25.04 m in float64: raw 12519 is near, 12520 is not */
    bc_table t;
    t_make_table(&t, BC_MODEL_FACTORY_TWO_POINT, 0);
    for (int l = 0; l < 64; l++)
        t.dist_correction_x_m[l] = t.dist_offset_m[l] + 0.5; /* a visible jump */
    void *mem;
    bc_kernel *k = t_kernel(&t, &mem);
    for (unsigned raw = 12517; raw <= 12522; raw++) {
        t_make_packet(pkt, 4500, 17, raw, raw, 0);
        t_points_init(&tp);
        assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, NULL), BC_OK);
        assert_int_equal(bc_packet_decode(pkt, sizeof pkt, &dec), BC_OK);
        assert_int_equal(tp.p.count, 384);
        for (size_t m = 0; m < tp.p.count; m++) {
            double ref[3];
            t_ref_point(&t, tp.laser[m], raw, tp.az[m] + (double)dec.azimuth_frac[m], ref);
            assert_true(fabs(tp.x[m] - ref[0]) <= TOL_M);
            assert_true(fabs(tp.y[m] - ref[1]) <= TOL_M);
            assert_true(fabs(tp.z[m] - ref[2]) <= TOL_M);
        }
    }
    free(mem);
}

static void test_identity_table_is_plain_polar(void **state)
{
    (void)state;
    bc_table t;
    memset(&t, 0, sizeof t);
    t.laser_count = 64;
    t.model_id = BC_MODEL_EQ1;
    t.sensor_model_id = 1;
    for (int l = 0; l < 64; l++)
        t.dist_scale[l] = 1.0;
    void *mem;
    bc_kernel *k = t_kernel(&t, &mem);
    t_make_packet(pkt, 9000, 0, 5000, 5000, 0); /* 10 m at 90 deg, step 0 -> dual layout */
    t_put16(pkt + 202, 9001);                    /* single */
    t_points_init(&tp);
    assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, NULL), BC_OK);
    assert_int_equal(tp.p.count, 384);
    assert_int_equal(tp.az[0], 9000);
    assert_true(fabs(tp.x[0] - 10.0) < 1e-5);
    assert_true(fabs(tp.y[0]) < 1e-5);
    assert_true(fabs(tp.z[0]) < 1e-5);
    free(mem);
}

static void test_accounting_zero_disabled_duplicates(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_EQ1, 0);
    t.flags[5] |= BC_TABLE_RECORD_FLAG_DISABLED;
    t.flags[40] |= BC_TABLE_RECORD_FLAG_DISABLED;
    void *mem;
    bc_kernel *k = t_kernel(&t, &mem);
    bc_correct_counters c;
    memset(&c, 0, sizeof c);
    t_make_packet(pkt, 100, 17, 500, 600, 0);
    t_put16(pkt + 100 * 0 + 4 + 3 * 7, 0); /* laser 7, block 0 */
    t_put16(pkt + 100 * 1 + 4 + 3 * 8, 0); /* laser 40, block 1: zero and disabled */
    t_points_init(&tp);
    assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, &c), BC_OK);
    assert_int_equal(c.packets, 1);
    assert_int_equal(c.no_return, 2);
    assert_int_equal(c.disabled_laser, 6 + 5); /* laser 5 in 6 columns, laser 40 in 5 */
    assert_int_equal(c.points, 384 - 2 - 11);
    assert_int_equal(tp.p.count, c.points);
    for (size_t m = 0; m < tp.p.count; m++)
        assert_true(tp.laser[m] != 5 && tp.laser[m] != 40);
    /* dual duplicates */
    t_make_packet(pkt, 100, 0, 500, 500, 0); /* all equal -> dual, every last == strongest */
    assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, &c), BC_OK);
    assert_int_equal(c.dual_duplicate, 192);
    assert_int_equal(c.packets, 2);
    assert_int_equal(c.points + c.no_return + c.dual_duplicate + c.disabled_laser, 2 * 384);
    /* a table of 32 lasers: the lower bank is counted as disabled */
    t.laser_count = 32;
    free(mem);
    k = t_kernel(&t, &mem);
    memset(&c, 0, sizeof c);
    t_make_packet(pkt, 100, 17, 500, 600, 0);
    assert_int_equal(bc_correct_packet(k, pkt, sizeof pkt, &tp.p, &c), BC_OK);
    assert_int_equal(c.disabled_laser, 192 + 6);
    free(mem);
}

static void test_malformed_counted_nothing_written(void **state)
{
    (void)state;
    bc_table t;
    t_make_table(&t, BC_MODEL_FACTORY_TWO_POINT, 0);
    void *mem;
    bc_kernel *k = t_kernel(&t, &mem);
    bc_correct_counters c;
    memset(&c, 0, sizeof c);
    t_points_init(&tp);
    t_make_packet(pkt, 100, 17, 500, 600, 0);
    assert_int_equal(bc_correct_packet(k, pkt, 1205, &tp.p, &c), BC_ERR_PACKET_LENGTH);
    assert_int_equal(tp.p.count, 0);
    t_put16(pkt + 300, 0xABCD);
    assert_int_equal(bc_correct_packet(k, pkt, 1206, &tp.p, &c), BC_ERR_PACKET_BLOCK_ID);
    t_make_packet(pkt, 100, 17, 500, 600, 0);
    t_put16(pkt + 302, 40000);
    assert_int_equal(bc_correct_packet(k, pkt, 1206, &tp.p, &c), BC_ERR_PACKET_ROTATION);
    assert_int_equal(c.malformed[BC_ERR_PACKET_LENGTH], 1);
    assert_int_equal(c.malformed[BC_ERR_PACKET_BLOCK_ID], 1);
    assert_int_equal(c.malformed[BC_ERR_PACKET_ROTATION], 1);
    assert_int_equal(c.packets, 0);
    assert_int_equal(c.points, 0);
    /* capacity and arguments */
    t_make_packet(pkt, 100, 17, 500, 600, 0);
    tp.p.capacity = 383;
    assert_int_equal(bc_correct_packet(k, pkt, 1206, &tp.p, &c), BC_ERR_BUFFER_TOO_SMALL);
    tp.p.capacity = 384;
    tp.p.x_m = NULL;
    assert_int_equal(bc_correct_packet(k, pkt, 1206, &tp.p, &c), BC_ERR_NULL_ARGUMENT);
    /* optional arrays may be NULL */
    t_points_init(&tp);
    tp.p.intensity = NULL;
    tp.p.laser_id = NULL;
    tp.p.time_offset_100ns = NULL;
    tp.p.azimuth_cdeg = NULL;
    tp.p.range_raw = NULL;
    tp.p.block = NULL;
    assert_int_equal(bc_correct_packet(k, pkt, 1206, &tp.p, NULL), BC_OK);
    assert_int_equal(tp.p.count, 384);
    /* a decoded packet whose laser ids break the slot layout is refused */
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    dec.laser_id[3] = 9;
    assert_int_equal(bc_correct_decoded(k, &dec, &tp.p, NULL), BC_ERR_PACKET_BLOCK_ID);
    /* every slot is checked (the SSE2 checks go 16 ids / 8 angles at a time): the last ones, a
     * later column, and an epsilon at or past the grid's 36000 entries */
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    dec.laser_id[383] = 62;
    assert_int_equal(bc_correct_decoded(k, &dec, &tp.p, NULL), BC_ERR_PACKET_BLOCK_ID);
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    dec.laser_id[200] = (uint8_t)(200 % 64 + 128);
    assert_int_equal(bc_correct_decoded(k, &dec, &tp.p, NULL), BC_ERR_PACKET_BLOCK_ID);
    const unsigned az_slots[] = {0, 7, 8, 200, 383};
    for (unsigned i = 0; i < sizeof az_slots / sizeof az_slots[0]; i++) {
        const uint16_t bad[] = {36000, 36001, 65535};
        for (unsigned v = 0; v < 3; v++) {
            assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
            dec.azimuth_cdeg[az_slots[i]] = bad[v];
            assert_int_equal(bc_correct_decoded(k, &dec, &tp.p, NULL), BC_ERR_PACKET_ROTATION);
        }
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
        dec.azimuth_cdeg[az_slots[i]] = 35999;
        assert_int_equal(bc_correct_decoded(k, &dec, &tp.p, NULL), BC_OK);
    }
    /* kernel init errors */
    assert_int_equal(bc_kernel_init(NULL, &t, &k), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_kernel_init((char *)mem + 4, &t, &k), BC_ERR_ALIGNMENT);
    assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size() - 1, &t, BC_KERNEL_PATH_AUTO, &k),
                     BC_ERR_BUFFER_TOO_SMALL);
    assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size(), &t, BC_KERNEL_PATH_COUNT, &k),
                     BC_ERR_KERNEL_PATH_UNKNOWN);
    free(mem);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_eq1_realistic),
        cmocka_unit_test(test_factory_realistic_near_and_far),
        cmocka_unit_test(test_random_tables_both_models),
        cmocka_unit_test(test_two_point_boundary),
        cmocka_unit_test(test_identity_table_is_plain_polar),
        cmocka_unit_test(test_accounting_zero_disabled_duplicates),
        cmocka_unit_test(test_malformed_counted_nothing_written),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
