/* libFuzzer harness: corrected-point stream decoder and encoder.
 * Invariants: the decoder never reads past the datagram and accepts only datagrams whose length
 * is exactly header_bytes + point_count * point_bytes; the encoder, driven by arbitrary packets,
 * produces datagrams that decode, never exceed the datagram size, hold every point exactly once
 * in order, and whose counters add up. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "beamcal/bc_stream.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define SLOTS 64u
#define MAX_PTS 384u

static void check(int ok)
{
    if (!ok)
        abort();
}

static void fuzz_decode(const uint8_t *data, size_t size)
{
    /* copy to an exact-size heap block so ASan sees any read past the datagram */
    uint8_t *copy = malloc(size ? size : 1);
    if (!copy)
        return;
    memcpy(copy, data, size);
    static bc_stream_point pts[4096];
    bc_stream_header h;
    bc_status st = bc_stream_decode(copy, size, &h, pts, 4096);
    if (st == BC_OK) {
        check((size_t)h.header_bytes + (size_t)h.point_count * h.point_bytes == size);
        check(h.version_major == BC_STREAM_VERSION_MAJOR);
        for (size_t i = 0; i < h.point_count; i++)
            check(pts[i].laser_id < 64);
    }
    check(bc_strerror(st) != NULL);
    free(copy);
}

static uint32_t take(const uint8_t **p, size_t *n, unsigned bytes)
{
    uint32_t v = 0;
    for (unsigned i = 0; i < bytes && *n; i++, (*p)++, (*n)--)
        v |= (uint32_t)**p << (8 * i);
    return v;
}

static void fuzz_encode(const uint8_t *data, size_t size)
{
    static uint8_t arena[SLOTS * 1472];
    static uint32_t lengths[SLOTS];
    static float x[MAX_PTS], y[MAX_PTS], z[MAX_PTS];
    static uint8_t inten[MAX_PTS], laser[MAX_PTS];
    static uint16_t toff[MAX_PTS];
    static float all_x[SLOTS * 90];
    static bc_stream_point out[4096];
    const size_t min_dgram = BC_STREAM_HEADER_BYTES + BC_STREAM_POINT_BYTES;  /* 64 in 1.1 */
    size_t dgram = min_dgram + take(&data, &size, 2) % (1472 - min_dgram + 1);
    bc_stream_encoder enc;
    check(bc_stream_encoder_init(&enc, arena, lengths, SLOTS, dgram, take(&data, &size, 4)) == BC_OK);
    size_t total = 0;
    for (int packet = 0; packet < 32 && size > 0; packet++) {
        size_t n = take(&data, &size, 2) % (MAX_PTS + 1);
        uint32_t table = take(&data, &size, 1) % 3u;
        uint32_t gps = take(&data, &size, 4);
        int dual = (int)(take(&data, &size, 1) & 1u);
        for (size_t i = 0; i < n; i++) {
            x[i] = (float)(total + i);
            y[i] = (float)take(&data, &size, 1);
            z[i] = -1.0f;
            inten[i] = (uint8_t)i;
            laser[i] = (uint8_t)(take(&data, &size, 1) % 64u);
            toff[i] = (uint16_t)(take(&data, &size, 2) % 2900u);
        }
        bc_points p = {.x_m = x, .y_m = y, .z_m = z, .intensity = inten, .laser_id = laser,
                       .time_offset_100ns = toff, .capacity = MAX_PTS, .count = n};
        if (bc_stream_free_slots(&enc) < bc_stream_slots_needed(&enc, n))
            break;
        check(bc_stream_encode_packet(&enc, &p, table, 0, gps, dual) == BC_OK);
        for (size_t i = 0; i < n && total + i < sizeof all_x / sizeof all_x[0]; i++)
            all_x[total + i] = x[i];
        total += n;
    }
    bc_stream_close(&enc);
    check(enc.points_encoded == total);
    check(enc.datagrams_closed == enc.done);
    size_t seen = 0;
    for (size_t i = 0; i < enc.done; i++) {
        bc_stream_header h;
        check(lengths[i] <= dgram);
        check(bc_stream_decode(bc_stream_datagram(&enc, i), lengths[i], &h, out, 4096) == BC_OK);
        check(h.point_count > 0);
        for (size_t k = 0; k < h.point_count; k++, seen++)
            check(seen < sizeof all_x / sizeof all_x[0] && out[k].x_m == all_x[seen]);
    }
    check(seen == total);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    fuzz_decode(data, size);
    if (size > 0 && (data[0] & 1u))
        fuzz_encode(data + 1, size - 1);
    return 0;
}
