/* CAN status frames (protocol/beamcal.dbc), publish through a mocked transport, SocketCAN errors.
 * Bit positions below are written out from the DBC on purpose: the test reads the frames with
 * its own bit extraction and CRC, independent of the encoder and of the generated header. */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cmocka.h>
#include <linux/can.h>

#include "beamcal/bc_can.h"
#include "beamcal/bc_can_socketcan.h"

enum { STATUS, RATES, LOSS, LATENCY };

static uint64_t bits_of(const bc_can_frame *frame, unsigned start, unsigned length)
{
    uint64_t value = 0;
    for (unsigned i = 0; i < length; ++i) {
        const unsigned bit = start + i;
        if ((frame->data[bit / 8] >> (bit % 8)) & 1u) {
            value |= (uint64_t)1 << i;
        }
    }
    return value;
}

/* CRC-8/SAE-J1850 as a 9-bit polynomial division, a different formulation from the encoder's. */
static uint8_t reference_crc(uint32_t id, const uint8_t data[8])
{
    uint8_t bytes[9] = {(uint8_t)(id & 0xFF), (uint8_t)(id >> 8)};
    memcpy(bytes + 2, data, 7);
    unsigned reg = 0xFF;
    for (size_t i = 0; i < sizeof bytes; ++i) {
        for (int b = 7; b >= 0; --b) {
            const unsigned in = (bytes[i] >> b) & 1u;
            const unsigned top = (reg >> 7) & 1u;
            reg = (reg << 1) & 0xFF;
            if (top ^ in) {
                reg ^= 0x1D;
            }
        }
    }
    return (uint8_t)(reg ^ 0xFF);
}

static void encode(const bc_can_status *status, bc_can_frame frames[4])
{
    size_t count = 99;
    assert_int_equal(bc_can_encode_status(status, frames, 4, &count), BC_OK);
    assert_int_equal(count, 4);
}

static bc_can_status zero_status(void)
{
    bc_can_status status;
    memset(&status, 0, sizeof status);
    status.state = BC_CAN_STATE_STARTING;
    return status;
}

static void test_crc8_check_value(void **state)
{
    (void)state;
    const uint8_t check[] = "123456789";
    assert_int_equal(bc_can_crc8(check, 9), 0x4B);
    assert_int_equal(bc_can_crc8(check, 0), 0x00);
}

/* The worked example of protocol/can-status.md (CRC from crccheck, an independent library). */
static void test_status_golden_frame(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.table_id = 0x1234ABCDu;
    status.state = BC_CAN_STATE_RUNNING;
    status.uptime_s = 3600.0;
    status.counter = 5;
    bc_can_frame frames[4];
    encode(&status, frames);
    const uint8_t expected[8] = {0xCD, 0xAB, 0x34, 0x12, 0x81, 0x16, 0x50, 0xA8};
    assert_int_equal(frames[STATUS].id, 0x6B0);
    assert_int_equal(frames[STATUS].dlc, 8);
    assert_memory_equal(frames[STATUS].data, expected, 8);
}

static void test_ids_dlc_order(void **state)
{
    (void)state;
    const bc_can_status status = zero_status();
    bc_can_frame frames[4];
    encode(&status, frames);
    const uint32_t ids[4] = {0x6B0, 0x6B1, 0x6B2, 0x6B3};
    for (int i = 0; i < 4; ++i) {
        assert_int_equal(frames[i].id, ids[i]);
        assert_int_equal(frames[i].dlc, 8);
    }
    assert_int_equal(BC_CAN_STATUS_ID, 0x6B0);
    assert_int_equal(BC_CAN_LATENCY_ID, 0x6B3);
}

static void test_status_signals(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.table_id = 0xDEADBEEFu;
    status.state = BC_CAN_STATE_DEGRADED;
    status.reload_refused = true;
    status.uptime_s = 123455.0; /* 12345.5 -> 12346 (half up) */
    bc_can_frame frames[4];
    encode(&status, frames);
    const bc_can_frame *f = &frames[STATUS];
    assert_int_equal(bits_of(f, 0, 32), 0xDEADBEEFu);
    assert_int_equal(bits_of(f, 32, 3), 2);
    assert_int_equal(bits_of(f, 35, 1), 1);
    assert_int_equal(bits_of(f, 36, 16), 12346);
    status.uptime_s = 123454.9;
    status.state = BC_CAN_STATE_ERROR;
    status.reload_refused = false;
    encode(&status, frames);
    assert_int_equal(bits_of(f, 36, 16), 12345);
    assert_int_equal(bits_of(f, 32, 3), 3);
    assert_int_equal(bits_of(f, 35, 1), 0);
}

static void test_rates_signals(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.packet_rate_hz = 3472.17;
    status.points_rate_per_s = 1333312.0;
    status.rpm = 600.04;
    bc_can_frame frames[4];
    encode(&status, frames);
    const bc_can_frame *f = &frames[RATES];
    assert_int_equal(bits_of(f, 0, 20), 3472);
    assert_int_equal(bits_of(f, 20, 18), 1333);
    assert_int_equal(bits_of(f, 38, 14), 6000);
    /* byte view of the same frame: 3472 = 0x0D90, 1333 = 0x535, 6000 = 0x1770 */
    assert_int_equal(f->data[0], 0x90);
    assert_int_equal(f->data[1], 0x0D);
    assert_int_equal(f->data[2], 0x50);
    assert_int_equal(f->data[3], 0x53);
    assert_int_equal(f->data[4], 0x00);
    assert_int_equal(f->data[5], 0xDC);
    assert_int_equal(f->data[6], 0x05);
}

static void test_loss_signals(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.kernel_drops = 1;
    status.malformed_packets = 4095;
    status.rotation_gaps = 0x1555;
    status.send_errors = 8190;
    bc_can_frame frames[4];
    encode(&status, frames);
    const bc_can_frame *f = &frames[LOSS];
    assert_int_equal(bits_of(f, 0, 13), 1);
    assert_int_equal(bits_of(f, 13, 13), 4095);
    assert_int_equal(bits_of(f, 26, 13), 0x1555);
    assert_int_equal(bits_of(f, 39, 13), 8190);
}

static void test_latency_signals(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.latency_p50_us = 4.26;  /* 42.6 -> 43 */
    status.latency_p99_us = 87.04; /* 870.4 -> 870 */
    bc_can_frame frames[4];
    encode(&status, frames);
    const bc_can_frame *f = &frames[LATENCY];
    assert_int_equal(bits_of(f, 0, 20), 43);
    assert_int_equal(bits_of(f, 20, 20), 870);
    assert_int_equal(bits_of(f, 40, 12), 0); /* reserved */
}

static void test_saturation(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.uptime_s = 1e12;
    status.packet_rate_hz = INFINITY;
    status.points_rate_per_s = 1e15;
    status.rpm = 1638.36;
    status.kernel_drops = UINT64_MAX;
    status.malformed_packets = 8191;
    status.rotation_gaps = 8192;
    status.send_errors = (uint64_t)1 << 40;
    status.latency_p50_us = 104857.5;
    status.latency_p99_us = 1e300;
    bc_can_frame frames[4];
    encode(&status, frames);
    assert_int_equal(bits_of(&frames[STATUS], 36, 16), 65535);
    assert_int_equal(bits_of(&frames[RATES], 0, 20), 1048575);
    assert_int_equal(bits_of(&frames[RATES], 20, 18), 262143);
    assert_int_equal(bits_of(&frames[RATES], 38, 14), 16383);
    assert_int_equal(bits_of(&frames[LOSS], 0, 13), 8191);
    assert_int_equal(bits_of(&frames[LOSS], 13, 13), 8191);
    assert_int_equal(bits_of(&frames[LOSS], 26, 13), 8191);
    assert_int_equal(bits_of(&frames[LOSS], 39, 13), 8191);
    assert_int_equal(bits_of(&frames[LATENCY], 0, 20), 1048575);
    assert_int_equal(bits_of(&frames[LATENCY], 20, 20), 1048575);
    /* saturation never spills into the neighbours: counter 0, reserved 0 */
    for (int i = 0; i < 4; ++i) {
        assert_int_equal(bits_of(&frames[i], 52, 4), 0);
    }
    assert_int_equal(bits_of(&frames[LATENCY], 40, 12), 0);
    /* just below the saturation point still encodes exactly */
    status.rpm = 1638.3;
    status.uptime_s = 655340.0;
    encode(&status, frames);
    assert_int_equal(bits_of(&frames[RATES], 38, 14), 16383);
    assert_int_equal(bits_of(&frames[STATUS], 36, 16), 65534);
}

static void test_negative_and_nan_are_zero(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.uptime_s = -5.0;
    status.packet_rate_hz = NAN;
    status.points_rate_per_s = -INFINITY;
    status.rpm = -0.0;
    status.latency_p50_us = NAN;
    status.latency_p99_us = -1e-300;
    bc_can_frame frames[4];
    encode(&status, frames);
    for (int i = 0; i < 4; ++i) {
        assert_int_equal(bits_of(&frames[i], 0, 52), 0);
    }
}

static void test_unknown_state_is_error(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    int unknown = 6;
    memcpy(&status.state, &unknown, sizeof unknown);
    bc_can_frame frames[4];
    encode(&status, frames);
    assert_int_equal(bits_of(&frames[STATUS], 32, 3), 3);
}

static void test_rolling_counter_and_crc(void **state)
{
    (void)state;
    bc_can_status status = zero_status();
    status.table_id = 0x01020304u;
    status.packet_rate_hz = 3472.0;
    status.kernel_drops = 7;
    status.latency_p99_us = 50.0;
    bc_can_frame frames[4];
    for (unsigned cycle = 0; cycle < 40; ++cycle) {
        status.counter = (uint8_t)cycle;
        encode(&status, frames);
        for (int i = 0; i < 4; ++i) {
            assert_int_equal(bits_of(&frames[i], 52, 4), cycle % 16);
            assert_int_equal(frames[i].data[7], reference_crc(frames[i].id, frames[i].data));
            assert_int_equal(frames[i].data[7], bc_can_frame_crc(frames[i].id, frames[i].data));
        }
    }
    /* the id is part of the checksum: the same bytes under another id fail */
    assert_int_not_equal(reference_crc(0x6B1, frames[STATUS].data), frames[STATUS].data[7]);
    /* any single flipped payload bit changes the checksum */
    for (unsigned bit = 0; bit < 56; ++bit) {
        bc_can_frame copy = frames[RATES];
        copy.data[bit / 8] ^= (uint8_t)(1u << (bit % 8));
        assert_int_not_equal(bc_can_frame_crc(copy.id, copy.data), frames[RATES].data[7]);
    }
}

static void test_encode_arguments(void **state)
{
    (void)state;
    const bc_can_status status = zero_status();
    bc_can_frame frames[4];
    size_t count = 42;
    assert_int_equal(bc_can_encode_status(NULL, frames, 4, &count), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(count, 0);
    assert_int_equal(bc_can_encode_status(&status, NULL, 4, &count), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_can_encode_status(&status, frames, 4, NULL), BC_ERR_NULL_ARGUMENT);
    count = 42;
    assert_int_equal(bc_can_encode_status(&status, frames, 3, &count), BC_ERR_BUFFER_TOO_SMALL);
    assert_int_equal(count, 0);
    bc_can_frame more[6];
    assert_int_equal(bc_can_encode_status(&status, more, 6, &count), BC_OK);
    assert_int_equal(count, 4);
}

/* ---- bc_can_publish through a mocked transport ---- */

static bc_status mock_send(void *context, const bc_can_frame *frame)
{
    check_expected_ptr(context);
    const uint32_t frame_id = frame->id;
    check_expected(frame_id);
    assert_int_equal(frame->data[7], reference_crc(frame->id, frame->data));
    return (bc_status)mock();
}

static int transport_context;

static void expect_frames(const int results[4])
{
    for (uint32_t i = 0; i < 4; ++i) {
        expect_value(mock_send, context, (uintptr_t)&transport_context);
        expect_value(mock_send, frame_id, 0x6B0 + i);
        will_return(mock_send, results[i]);
    }
}

static void test_publish_all_sent(void **state)
{
    (void)state;
    const bc_can_transport transport = {mock_send, &transport_context};
    const bc_can_status status = zero_status();
    const int ok[4] = {BC_OK, BC_OK, BC_OK, BC_OK};
    expect_frames(ok);
    assert_int_equal(bc_can_publish(&transport, &status), 0);
}

static void test_publish_counts_failures_and_keeps_going(void **state)
{
    (void)state;
    const bc_can_transport transport = {mock_send, &transport_context};
    const bc_can_status status = zero_status();
    const int mixed[4] = {BC_ERR_IO, BC_OK, BC_ERR_IO, BC_ERR_IO};
    expect_frames(mixed);
    assert_int_equal(bc_can_publish(&transport, &status), 3);
    const int all_bad[4] = {BC_ERR_IO, BC_ERR_IO, BC_ERR_IO, BC_ERR_IO};
    expect_frames(all_bad);
    assert_int_equal(bc_can_publish(&transport, &status), 4);
}

static void test_publish_null_arguments(void **state)
{
    (void)state;
    const bc_can_status status = zero_status();
    const bc_can_transport no_send = {NULL, NULL};
    const bc_can_transport transport = {mock_send, &transport_context};
    assert_int_equal(bc_can_publish(NULL, &status), 4);
    assert_int_equal(bc_can_publish(&no_send, &status), 4);
    assert_int_equal(bc_can_publish(&transport, NULL), 4); /* mock never called */
}

/* ---- SocketCAN transport ---- */

static struct can_frame last_sent;

static ssize_t mock_sys_send(int fd, const void *buffer, size_t size, int flags)
{
    (void)fd;
    check_expected(flags);
    assert_int_equal(size, sizeof(struct can_frame));
    memcpy(&last_sent, buffer, sizeof last_sent);
    const int error = (int)mock();
    const ssize_t result = (ssize_t)mock();
    errno = error;
    return result;
}

static void expect_sys_send(int error, ssize_t result)
{
    expect_value(mock_sys_send, flags, MSG_DONTWAIT | MSG_NOSIGNAL);
    will_return(mock_sys_send, error);
    will_return(mock_sys_send, result);
}

static void test_socketcan_missing_interface(void **state)
{
    (void)state;
    bc_can_socketcan can;
    char message[256];
    assert_int_equal(bc_can_socketcan_open(&can, "bcnocan7", message, sizeof message), BC_ERR_IO);
    assert_int_equal(can.fd, -1);
    assert_non_null(strstr(message, "'bcnocan7' does not exist"));
    assert_int_equal(bc_can_socketcan_open(&can, "an-interface-name-too-long", message,
                                           sizeof message),
                     BC_ERR_IO);
    assert_non_null(strstr(message, "too long"));
    assert_int_equal(bc_can_socketcan_open(&can, "", message, sizeof message), BC_ERR_IO);
    assert_int_equal(bc_can_socketcan_open(NULL, "can0", message, sizeof message),
                     BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_can_socketcan_open(&can, NULL, NULL, 0), BC_ERR_NULL_ARGUMENT);
    /* lo exists but is not CAN: refused either at socket() (no SocketCAN here) or at bind() */
    assert_int_equal(bc_can_socketcan_open(&can, "lo", message, sizeof message), BC_ERR_IO);
    assert_true(strstr(message, "'lo' is not a CAN interface") != NULL ||
                strstr(message, "cannot open a SocketCAN socket for 'lo'") != NULL);
    bc_can_socketcan_close(&can); /* harmless on a closed transport */
}

static void test_socketcan_send_counts_errno(void **state)
{
    (void)state;
    bc_can_socketcan can;
    bc_can_socketcan_attach(&can, 1000);
    can.send_fn = mock_sys_send;
    bc_can_frame frame = {0x6B2, 8, {1, 2, 3, 4, 5, 6, 7, 8}};

    expect_sys_send(0, (ssize_t)sizeof(struct can_frame));
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_OK);
    assert_int_equal(last_sent.can_id, 0x6B2);
    assert_int_equal(last_sent.can_dlc, 8);
    assert_memory_equal(last_sent.data, frame.data, 8);

    expect_sys_send(EAGAIN, -1);
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);
    expect_sys_send(ENOBUFS, -1);
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);
    expect_sys_send(ENOBUFS, -1);
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);
    expect_sys_send(ENETDOWN, -1);
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);
    expect_sys_send(0, 3); /* short write */
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);

    assert_int_equal(can.frames_sent, 1);
    assert_int_equal(can.would_block, 1);
    assert_int_equal(can.no_buffers, 2);
    assert_int_equal(can.other_errors, 2);
    assert_int_equal(bc_can_socketcan_failures(&can), 5);

    frame.dlc = 9;
    assert_int_equal(bc_can_socketcan_send(&can, &frame), BC_ERR_IO);
    assert_int_equal(can.other_errors, 3);
    assert_int_equal(bc_can_socketcan_send(NULL, &frame), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_can_socketcan_send(&can, NULL), BC_ERR_IO);
}

static void test_socketcan_publish_through_transport(void **state)
{
    (void)state;
    bc_can_socketcan can;
    bc_can_socketcan_attach(&can, 1000);
    can.send_fn = mock_sys_send;
    const bc_can_transport transport = bc_can_socketcan_transport(&can);
    const bc_can_status status = zero_status();
    expect_sys_send(0, (ssize_t)sizeof(struct can_frame));
    expect_sys_send(ENOBUFS, -1);
    expect_sys_send(EAGAIN, -1);
    expect_sys_send(0, (ssize_t)sizeof(struct can_frame));
    assert_int_equal(bc_can_publish(&transport, &status), 2);
    assert_int_equal(last_sent.can_id, 0x6B3);
    assert_int_equal(can.frames_sent, 2);
    assert_int_equal(bc_can_socketcan_failures(&can), 2);
}

/* A real non-blocking send: a datagram socket whose peer never reads fills up and the
 * transport reports EAGAIN instead of blocking. */
static void test_socketcan_never_blocks(void **state)
{
    (void)state;
    int pair[2];
    assert_int_equal(socketpair(AF_UNIX, SOCK_DGRAM, 0, pair), 0);
    bc_can_socketcan can;
    bc_can_socketcan_attach(&can, pair[0]);
    const bc_can_transport transport = bc_can_socketcan_transport(&can);
    const bc_can_status status = zero_status();
    size_t failures = 0;
    for (int cycle = 0; cycle < 20000 && failures == 0; ++cycle) {
        failures += bc_can_publish(&transport, &status);
    }
    assert_true(failures > 0);
    assert_true(can.would_block > 0);
    assert_true(can.frames_sent > 0);
    bc_can_socketcan_close(&can);
    assert_int_equal(can.fd, -1);
    close(pair[1]);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_crc8_check_value),
        cmocka_unit_test(test_status_golden_frame),
        cmocka_unit_test(test_ids_dlc_order),
        cmocka_unit_test(test_status_signals),
        cmocka_unit_test(test_rates_signals),
        cmocka_unit_test(test_loss_signals),
        cmocka_unit_test(test_latency_signals),
        cmocka_unit_test(test_saturation),
        cmocka_unit_test(test_negative_and_nan_are_zero),
        cmocka_unit_test(test_unknown_state_is_error),
        cmocka_unit_test(test_rolling_counter_and_crc),
        cmocka_unit_test(test_encode_arguments),
        cmocka_unit_test(test_publish_all_sent),
        cmocka_unit_test(test_publish_counts_failures_and_keeps_going),
        cmocka_unit_test(test_publish_null_arguments),
        cmocka_unit_test(test_socketcan_missing_interface),
        cmocka_unit_test(test_socketcan_send_counts_errno),
        cmocka_unit_test(test_socketcan_publish_through_transport),
        cmocka_unit_test(test_socketcan_never_blocks),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
