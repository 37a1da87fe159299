/* Corrected-point stream: byte layout against protocol/point-stream.md, packing rules, and the
 * validating decoder's refusals. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <cmocka.h>

#include "beamcal/bc_stream.h"

#define CAP 384

typedef struct fixture {
    float x[CAP], y[CAP], z[CAP];
    uint8_t intensity[CAP], laser[CAP];
    uint16_t toff[CAP];
    bc_points pts;
} fixture;

static void fill(fixture *f, size_t n, float base)
{
    memset(f, 0, sizeof *f);
    for (size_t i = 0; i < n; i++) {
        f->x[i] = base + (float)i;
        f->y[i] = -(float)i * 0.5f;
        f->z[i] = 0.25f * (float)i;
        f->intensity[i] = (uint8_t)(i * 3);
        f->laser[i] = (uint8_t)(i % 64);
        f->toff[i] = (uint16_t)(i * 7 % 2800);
    }
    f->pts = (bc_points){.x_m = f->x, .y_m = f->y, .z_m = f->z, .intensity = f->intensity,
                         .laser_id = f->laser, .time_offset_100ns = f->toff, .capacity = CAP, .count = n};
}

static uint32_t rd32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static void test_points_per_datagram(void **state)
{
    (void)state;
    assert_int_equal(bc_stream_points_per_datagram(1472), 89);
    assert_int_equal(bc_stream_points_per_datagram(65507), 4091);
    assert_int_equal(bc_stream_points_per_datagram(64), 1);
    assert_int_equal(bc_stream_points_per_datagram(63), 0);
    assert_int_equal(bc_stream_points_per_datagram(65508), 0);
}

static void test_header_layout(void **state)
{
    (void)state;
    uint8_t arena[4 * 1472];
    uint32_t lengths[4];
    bc_stream_encoder enc;
    fixture f;
    fill(&f, 3, 1.0f);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 4, 1472, 0xfffffffeu), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 0xa1b2c3d4u, 0x0102030405060708ull, 123456u, 1), BC_OK);
    bc_stream_close(&enc);
    assert_int_equal(enc.done, 1);
    assert_int_equal(lengths[0], 48 + 3 * 16);
    const uint8_t *d = arena;
    assert_memory_equal(d, "BCPT", 4);
    assert_int_equal(d[4], 1);
    assert_int_equal(d[6] | d[7] << 8, 48);
    assert_int_equal(d[5], 1);
    assert_int_equal(rd32(d + 8), 0xfffffffeu);
    assert_int_equal(rd32(d + 12), 0xa1b2c3d4u);
    assert_int_equal(rd32(d + 16), 0x05060708u);
    assert_int_equal(rd32(d + 20), 0x01020304u);
    assert_int_equal(rd32(d + 24), 123456u);
    assert_int_equal(d[28] | d[29] << 8, 3);
    assert_int_equal(d[30], 16);
    assert_int_equal(d[31], BC_STREAM_FLAG_DUAL_RETURN | BC_STREAM_FLAG_END_OF_PACKET);
    /* point 1: x = 2.0f = 0x40000000, y = -0.5f = 0xbf000000, z = 0.25f = 0x3e800000 */
    const uint8_t *p = d + 48 + 16;
    assert_int_equal(rd32(p), 0x40000000u);
    assert_int_equal(rd32(p + 4), 0xbf000000u);
    assert_int_equal(rd32(p + 8), 0x3e800000u);
    assert_int_equal(p[12], 3);
    assert_int_equal(p[13], 1);
    assert_int_equal(p[14] | p[15] << 8, 7);
    /* the sequence wraps */
    fill(&f, 1, 0.0f);
    bc_stream_reset(&enc);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 1, 0, 0, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 2, 0, 0, 0), BC_OK);
    bc_stream_close(&enc);
    assert_int_equal(rd32(arena + 8), 0xffffffffu);
    assert_int_equal(rd32(arena + 1472 + 8), 0u);
}

static void test_round_trip_and_packing(void **state)
{
    (void)state;
    static uint8_t arena[16 * 1472];
    uint32_t lengths[16];
    bc_stream_encoder enc;
    fixture f;
    fill(&f, 384, 10.0f);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 16, 1472, 7), BC_OK);
    /* two packets 288 us apart: 768 points = 8 full datagrams of 89 + 56 points */
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 42, 1000, 5000, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 42, 2000, 5288, 0), BC_OK);
    bc_stream_close(&enc);
    assert_int_equal(enc.done, 9);
    size_t total = 0;
    bc_stream_point pts[100];
    for (size_t i = 0; i < enc.done; i++) {
        bc_stream_header h;
        assert_int_equal(bc_stream_decode(bc_stream_datagram(&enc, i), lengths[i], &h, pts, 100), BC_OK);
        assert_int_equal(h.sequence, 7 + i);
        assert_int_equal(h.table_id, 42);
        assert_int_equal(h.point_count, i < 8 ? 89 : 56);
        assert_int_equal(lengths[i], i < 8 ? 1472 : 48 + 56 * 16);
        for (size_t k = 0; k < h.point_count; k++, total++) {
            size_t pkt = total / 384, slot = total % 384;
            assert_true(pts[k].x_m == f.x[slot]);
            assert_true(pts[k].y_m == f.y[slot]);
            assert_int_equal(pts[k].laser_id, f.laser[slot]);
            /* time offset is relative to the datagram's first packet */
            uint64_t base_us = h.sensor_time_us == 5000 ? (pkt == 1 ? 288 : 0) : 0;
            assert_int_equal(pts[k].time_offset_100ns, base_us * 10 + f.toff[slot]);
        }
        /* datagram 4 holds points of both packets: it starts in packet 0 */
        if (i == 4) {
            assert_int_equal(h.sensor_time_us, 5000);
            assert_int_equal(h.receive_time_ns, 1000);
            assert_int_equal(h.flags & BC_STREAM_FLAG_END_OF_PACKET, 0);
        }
        if (i == 8)
            assert_int_equal(h.flags & BC_STREAM_FLAG_END_OF_PACKET, BC_STREAM_FLAG_END_OF_PACKET);
    }
    assert_int_equal(total, 768);
    assert_int_equal(enc.points_encoded, 768);
}

static void test_table_change_and_time_split(void **state)
{
    (void)state;
    static uint8_t arena[16 * 65507];
    uint32_t lengths[16];
    bc_stream_encoder enc;
    fixture f;
    fill(&f, 10, 0.0f);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 16, 65507, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 1, 0, 100, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 2, 0, 388, 0), BC_OK);     /* new table: new datagram */
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 2, 0, 388, 1), BC_OK);     /* dual flag change: new datagram */
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 2, 0, 388 + 7000, 1), BC_OK); /* 70000 > 65535: new datagram */
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 2, 0, 388 + 7288, 1), BC_OK); /* fits: same datagram */
    bc_stream_close(&enc);
    assert_int_equal(enc.done, 4);
    bc_stream_header h;
    static bc_stream_point pts[4092];
    uint32_t expect_table[4] = {1, 2, 2, 2};
    uint16_t expect_count[4] = {10, 10, 10, 20};
    for (size_t i = 0; i < 4; i++) {
        assert_int_equal(bc_stream_decode(bc_stream_datagram(&enc, i), lengths[i], &h, pts, 4092), BC_OK);
        assert_int_equal(h.table_id, expect_table[i]);
        assert_int_equal(h.point_count, expect_count[i]);
    }
    assert_int_equal(h.sensor_time_us, 388 + 7000);
    assert_int_equal(pts[10].time_offset_100ns, 2880 + f.toff[0]);
    /* GPS wraps at the top of the hour: 3599999900 -> 188 is 288 us later */
    bc_stream_reset(&enc);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 3, 0, 3599999900u, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 3, 0, 188u, 0), BC_OK);
    bc_stream_close(&enc);
    assert_int_equal(enc.done, 1);
    assert_int_equal(bc_stream_decode(arena, lengths[0], &h, pts, 4092), BC_OK);
    assert_int_equal(h.point_count, 20);
    assert_int_equal(pts[10].time_offset_100ns, 2880 + f.toff[0]);
}

static void test_slots_full(void **state)
{
    (void)state;
    uint8_t arena[3 * 1472];
    uint32_t lengths[3];
    bc_stream_encoder enc;
    fixture f;
    fill(&f, 384, 0.0f);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 3, 1472, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 1, 0, 0, 0), BC_ERR_BUFFER_TOO_SMALL);
    assert_int_equal(enc.done, 0);
    assert_int_equal(enc.open_points, 0);
    assert_int_equal(bc_stream_encode_packet(NULL, &f.pts, 1, 0, 0, 0), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 3, 40, 0), BC_ERR_BUFFER_TOO_SMALL);
}

static void test_decoder_refusals(void **state)
{
    (void)state;
    uint8_t arena[4 * 1472];
    uint32_t lengths[4];
    bc_stream_encoder enc;
    fixture f;
    fill(&f, 4, 1.0f);
    assert_int_equal(bc_stream_encoder_init(&enc, arena, lengths, 4, 1472, 0), BC_OK);
    assert_int_equal(bc_stream_encode_packet(&enc, &f.pts, 9, 0, 0, 0), BC_OK);
    bc_stream_close(&enc);
    uint8_t d[1472];
    size_t n = lengths[0];
    bc_stream_header h;
    bc_stream_point pts[8];
    memcpy(d, arena, n);
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_OK);
    assert_int_equal(bc_stream_decode(d, 31, &h, pts, 8), BC_ERR_STREAM_SHORT);
    assert_int_equal(bc_stream_decode(d, n - 1, &h, pts, 8), BC_ERR_STREAM_LENGTH);
    assert_int_equal(bc_stream_decode(d, n + 1, &h, pts, 8), BC_ERR_STREAM_LENGTH);
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 3), BC_ERR_BUFFER_TOO_SMALL);
    assert_int_equal(bc_stream_decode(NULL, n, &h, pts, 8), BC_ERR_NULL_ARGUMENT);
    d[0] = 'X';
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_ERR_STREAM_MAGIC);
    memcpy(d, arena, n);
    d[4] = 2;
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_ERR_STREAM_VERSION);
    memcpy(d, arena, n);
    d[30] = 15;
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_ERR_STREAM_LAYOUT);
    memcpy(d, arena, n);
    d[48 + 16 + 13] = 64;
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_ERR_STREAM_LASER_ID);
    memcpy(d, arena, n);
    d[48 + 3] = 0x7f; d[48 + 2] = 0xc0; /* x of point 0 = NaN */
    assert_int_equal(bc_stream_decode(d, n, &h, pts, 8), BC_ERR_STREAM_NOT_FINITE);
    /* a newer minor version with a larger header and larger points is still read */
    uint8_t big[48 + 8 + 4 * 20];
    memset(big, 0xAB, sizeof big);
    memcpy(big, arena, 48);
    big[5] = 7;
    big[6] = 56; big[7] = 0;
    big[30] = 20;
    for (int i = 0; i < 4; i++)
        memcpy(big + 56 + 20 * i, arena + 48 + 16 * i, 16);
    assert_int_equal(bc_stream_decode(big, sizeof big, &h, pts, 8), BC_OK);
    assert_int_equal(h.version_minor, 7);
    assert_true(pts[3].x_m == f.x[3]);
    assert_int_equal(pts[3].laser_id, f.laser[3]);
    for (int s = 0; s <= BC_STATUS_COUNT; s++)
        assert_non_null(bc_strerror((bc_status)s));
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_points_per_datagram),
        cmocka_unit_test(test_header_layout),
        cmocka_unit_test(test_round_trip_and_packing),
        cmocka_unit_test(test_table_change_and_time_split),
        cmocka_unit_test(test_slots_full),
        cmocka_unit_test(test_decoder_refusals),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
