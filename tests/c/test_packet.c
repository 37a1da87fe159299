/* Sensor datagram validation and decoding, and the encoder angle rule (bit-exact). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_util.h"

static uint8_t pkt[BC_PKT_PACKET_BYTES + 8];
static bc_decoded_packet dec;

static void test_valid_single_return(void **state)
{
    (void)state;
    t_make_packet(pkt, 1000, 17, 1, 65535, 10);
    assert_int_equal(bc_packet_decode(pkt, BC_PKT_PACKET_BYTES, &dec), BC_OK);
    assert_int_equal(dec.dual_return, 0);
    assert_int_equal(dec.gps_timestamp_us, 0x12345678u);
    assert_int_equal(dec.status_type, 'T');
    assert_int_equal(dec.status_value, 41);
    unsigned zero = 0;
    for (unsigned i = 0; i < 384; i++) {
        const unsigned b = i / 32, j = i % 32;
        const uint8_t *m = pkt + 100 * b + 4 + 3 * j;
        assert_int_equal(dec.range_raw[i], t_get16(m));
        assert_int_equal(dec.intensity[i], m[2]);
        assert_int_equal(dec.laser_id[i], (b % 2) * 32 + j);
        assert_int_equal(dec.laser_id[i], i % 64);
        assert_int_equal(dec.emit[i], t_get16(m) != 0);
        /* t(b, j) = 48 floor(b/2) + 6 floor(j/4) + pattern, in 0.1 us */
        static const double pat[4] = {0, 1.26, 2.46, 3.66};
        const double t_us = 48.0 * (b / 2) + 6.0 * (j / 4) + pat[j % 4];
        assert_int_equal(dec.time_offset_100ns[i], lround(t_us * 10.0));
        assert_int_equal(dec.azimuth_cdeg[i], t_ref_azimuth(pkt, b, j));
        zero += t_get16(m) == 0;
    }
    assert_int_equal(dec.no_return_count, zero);
    assert_int_equal(dec.dual_duplicate_count, 0);
    for (unsigned b = 0; b < 12; b++)
        assert_int_equal(dec.block_rotation[b], (1000 + 17 * (b / 2)) % 36000);
    /* block azimuth at the first firing of each column; later firings advance */
    assert_int_equal(dec.azimuth_cdeg[0], 1000);
    assert_int_equal(dec.azimuth_cdeg[32], 1000);
    assert_true(dec.azimuth_cdeg[31] > 1000);
}

static void test_lengths(void **state)
{
    (void)state;
    t_make_packet(pkt, 0, 17, 1, 100, 0);
    const size_t bad[] = {0, 1, 100, 1205, 1207, 1214, 512};
    for (size_t k = 0; k < sizeof bad / sizeof bad[0]; k++)
        assert_int_equal(bc_packet_decode(pkt, bad[k], &dec), BC_ERR_PACKET_LENGTH);
    assert_int_equal(bc_packet_decode(NULL, 1206, &dec), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_packet_decode(pkt, 1206, NULL), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_packet_validate(pkt, 1206), BC_OK);
}

static void test_block_ids(void **state)
{
    (void)state;
    for (unsigned b = 0; b < 12; b++) {
        t_make_packet(pkt, 0, 17, 1, 100, 0);
        t_put16(pkt + 100 * b, 0x1234);
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_ERR_PACKET_BLOCK_ID);
        /* the other bank's id in this position: order broken */
        t_put16(pkt + 100 * b, (b & 1) ? BC_PKT_BLOCK_ID_UPPER : BC_PKT_BLOCK_ID_LOWER);
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_ERR_PACKET_BLOCK_ID);
    }
    /* wire bytes FF EE: byte-swapped EE FF is wrong */
    t_make_packet(pkt, 0, 17, 1, 100, 0);
    pkt[0] = 0xEE;
    pkt[1] = 0xFF;
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_ERR_PACKET_BLOCK_ID);
}

static void test_rotation_range(void **state)
{
    (void)state;
    for (unsigned b = 0; b < 12; b++) {
        t_make_packet(pkt, 0, 17, 1, 100, 0);
        t_put16(pkt + 100 * b + 2, 36000);
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_ERR_PACKET_ROTATION);
        t_put16(pkt + 100 * b + 2, 65535);
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_ERR_PACKET_ROTATION);
        t_put16(pkt + 100 * b + 2, 35999);
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    }
}

static void test_encoder_wrap(void **state)
{
    (void)state;
    /* rotations 35990 + 17 per column: blocks wrap 35999 -> 0 inside the packet */
    t_make_packet(pkt, 35990, 17, 1, 100, 0);
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    assert_int_equal(dec.block_rotation[2], 7);
    int wrapped = 0;
    for (unsigned i = 0; i < 384; i++) {
        assert_true(dec.azimuth_cdeg[i] < 36000);
        assert_int_equal(dec.azimuth_cdeg[i], t_ref_azimuth(pkt, i / 32, i % 32));
        if (i < 64 && dec.azimuth_cdeg[i] < 100)
            wrapped = 1;
    }
    /* the first column at 35990 advances past 35999 within its 45.66 us of firings:
     * rate = 85 cdeg / 240 us, so the last firing is ~16 cdeg later -> wraps to ~6 */
    assert_true(wrapped);
    assert_int_equal(dec.azimuth_cdeg[0], 35990);
    /* a block at 35999 with the next at 0 */
    t_make_packet(pkt, 35999, 1, 1, 100, 0);
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    assert_int_equal(dec.azimuth_cdeg[0], 35999);
    assert_int_equal(dec.azimuth_cdeg[64], 0);
    assert_int_equal(bc_packet_encoder_angle(35999, 0.0f, 0.0f), 35999);
    assert_int_equal(bc_packet_encoder_angle(35999, 1.0e6f, 1e-6f), 0);
    /* round half away from zero: 0.5 -> 1 */
    assert_int_equal(bc_packet_encoder_angle(0, 0.5f, 1.0f), 1);
    assert_int_equal(bc_packet_encoder_angle(0, 0.49f, 1.0f), 0);
    /* a + 36000 is rounded to binary32 first: 0.4999 becomes 36000.5 and rounds up */
    assert_int_equal(bc_packet_encoder_angle(0, 0.4999f, 1.0f), 1);
}

/* The epsilon rule is bit-exact against velodyne-decoder's literal rule on random packets,
 * including wild rotations (corrupt or spin-up: any order), with whatever -march. */
static void test_encoder_rule_random_packets(void **state)
{
    (void)state;
    for (int n = 0; n < 3000; n++) {
        const unsigned rot0 = t_rng() % 36000u;
        const unsigned step = (n % 3 == 0) ? t_rng() % 36000u : t_rng() % 60u;
        t_make_packet(pkt, rot0, step, 0, 65535, 5);
        if (n % 5 == 0) /* wild: every block random */
            for (unsigned b = 0; b < 12; b++)
                t_put16(pkt + 100 * b + 2, t_rng() % 36000u);
        if (n % 7 == 0) /* dual-return layout */
            t_put16(pkt + 202, t_get16(pkt + 2));
        assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
        for (unsigned i = 0; i < 384; i++)
            if (dec.azimuth_cdeg[i] != t_ref_azimuth(pkt, i / 32, i % 32))
                fail_msg("packet %d slot %u: epsilon %u, reference %u", n, i,
                         dec.azimuth_cdeg[i], t_ref_azimuth(pkt, i / 32, i % 32));
    }
}

/* Dual return: blocks 4q, 4q+1 strongest, 4q+2, 4q+3 last of the same firings. */
/* phi: epsilon + phi is rotation + rate * dt (the binary32 step) exactly, |phi| <= 1/2 + 2^-7,
 * and bc_packet_decode carries it. */
static void test_encoder_fraction(void **state)
{
    (void)state;
    for (unsigned n = 0; n < 20000; n++) {
        const uint16_t rot = (uint16_t)(t_rng() % 36000u);
        const float rate = (float)(t_rng() % 36000u) / 240e-6f;
        const float dt = (float)(t_rng() % 47u) * 1e-6f;
        float frac = 99.0f;
        const unsigned eps = bc_packet_encoder_angle_frac(rot, rate, dt, &frac);
        assert_int_equal(eps, bc_packet_encoder_angle(rot, rate, dt));
        assert_true(fabsf(frac) <= 0.5f + 0x1p-7f);
        const float step = rate * dt; /* rounded to binary32 (FLT_EVAL_METHOD 1 on s390x) */
        const double exact = (double)rot + (double)step;
        const double delta =
            fmod((double)eps + (double)frac - exact + 18000.0 + 36000.0 * 4, 36000.0) - 18000.0;
        if (delta != 0.0)
            fail_msg("rot %u rate %.9g dt %.9g: eps %u frac %.9g, exact %.9f", rot, (double)rate,
                     (double)dt, eps, (double)frac, exact);
    }
    t_make_packet(pkt, 100, 17, 450, 65535, 0);
    assert_int_equal(bc_packet_decode(pkt, BC_PKT_PACKET_BYTES, &dec), BC_OK);
    for (unsigned i = 0; i < 384; i++)
        assert_true(fabsf(dec.azimuth_frac[i]) <= 0.5f + 0x1p-7f);
    assert_true(dec.azimuth_frac[0] == 0.0f); /* dt = 0: the rotation itself */
}

static void test_dual_return(void **state)
{
    (void)state;
    t_make_packet(pkt, 500, 0, 1000, 2000, 0);
    for (unsigned q = 0; q < 3; q++)
        for (unsigned k = 0; k < 4; k++)
            t_put16(pkt + 100 * (4 * q + k) + 2, 500 + 20 * q + (k % 2 ? 0 : 0));
    /* strongest == last for laser position 0 of every block pair; last zero for position 1;
     * strongest zero for position 2 */
    for (unsigned q = 0; q < 3; q++)
        for (unsigned k = 0; k < 2; k++) {
            uint8_t *s = pkt + 100 * (4 * q + k) + 4, *l = pkt + 100 * (4 * q + k + 2) + 4;
            t_put16(l, t_get16(s));
            t_put16(l + 3, 0);
            t_put16(s + 6, 0);
        }
    /* the last-return blocks carry a different rotation: the strongest block's one is used */
    t_put16(pkt + 100 * 3 + 2, 777);
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    assert_int_equal(dec.dual_return, 1);
    assert_int_equal(dec.dual_duplicate_count, 6);
    assert_int_equal(dec.no_return_count, 6 + 6 + 6);
    for (unsigned q = 0; q < 3; q++)
        for (unsigned k = 0; k < 2; k++) {
            const unsigned s = (4 * q + k) * 32, l = (4 * q + k + 2) * 32;
            assert_int_equal(dec.emit[s + 0], 1);
            assert_int_equal(dec.emit[l + 0], 0); /* duplicate of the strongest */
            assert_int_equal(dec.emit[s + 1], 1);
            assert_int_equal(dec.emit[l + 1], 0); /* zero */
            assert_int_equal(dec.emit[s + 2], 0); /* zero */
            assert_int_equal(dec.emit[l + 2], 1);
            for (unsigned j = 0; j < 32; j++) {
                assert_int_equal(dec.azimuth_cdeg[l + j], dec.azimuth_cdeg[s + j]);
                assert_int_equal(dec.laser_id[l + j], k * 32 + j);
                /* t(b, j) = 48 floor(b/4) + ... */
                assert_int_equal(dec.time_offset_100ns[s + j], dec.time_offset_100ns[l + j]);
                assert_int_equal(dec.time_offset_100ns[s + j] / 480, q);
                assert_int_equal(dec.azimuth_cdeg[l + j], t_ref_azimuth(pkt, 4 * q + k + 2, j));
            }
        }
    /* the rate spans 96 us in dual mode: rotation 500 -> 540 over 2 columns */
    assert_true(dec.azimuth_cdeg[31] > 500);
}

static void test_single_not_dual_when_block2_differs(void **state)
{
    (void)state;
    t_make_packet(pkt, 100, 0, 1, 100, 0); /* step 0: all blocks same rotation -> dual */
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    assert_int_equal(dec.dual_return, 1);
    t_put16(pkt + 202, 101);
    assert_int_equal(bc_packet_decode(pkt, 1206, &dec), BC_OK);
    assert_int_equal(dec.dual_return, 0);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_valid_single_return),
        cmocka_unit_test(test_lengths),
        cmocka_unit_test(test_block_ids),
        cmocka_unit_test(test_rotation_range),
        cmocka_unit_test(test_encoder_wrap),
        cmocka_unit_test(test_encoder_rule_random_packets),
        cmocka_unit_test(test_encoder_fraction),
        cmocka_unit_test(test_dual_return),
        cmocka_unit_test(test_single_not_dual_when_block2_differs),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
