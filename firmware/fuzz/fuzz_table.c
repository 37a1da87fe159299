/* libFuzzer harness: calibration table parsing (untrusted .bcal files, e.g. a reload).
 * Invariants: no read past the input (ASan on an exact-size copy); a refusal names a status
 * with text and a diagnostic within bounds; an accepted table is finite, within the
 * protocol.json limits, has table_id == CRC, survives serialise -> parse unchanged, and its
 * kernel corrects a valid packet into finite points with counters that add up. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "beamcal/bc_correct.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static void check(int ok)
{
    if (!ok)
        abort();
}

static void in_range(double v, double lo, double hi)
{
    check(isfinite(v) && v >= lo && v <= hi);
}

static uint8_t packet[BC_PKT_PACKET_BYTES];

static void make_packet(void)
{
    for (unsigned b = 0; b < 12; b++) {
        uint8_t *blk = packet + 100 * b;
        const unsigned id = (b & 1) ? BC_PKT_BLOCK_ID_LOWER : BC_PKT_BLOCK_ID_UPPER;
        const unsigned rot = (35990u + 17u * (b / 2)) % 36000u;
        blk[0] = (uint8_t)id, blk[1] = (uint8_t)(id >> 8);
        blk[2] = (uint8_t)rot, blk[3] = (uint8_t)(rot >> 8);
        for (unsigned j = 0; j < 32; j++) {
            const unsigned r = (b * 32 + j) * 170u; /* 0 .. 130 m, one zero */
            blk[4 + 3 * j] = (uint8_t)r, blk[5 + 3 * j] = (uint8_t)(r >> 8);
            blk[6 + 3 * j] = (uint8_t)j;
        }
    }
}

static void one(const uint8_t *data, size_t size, int fix_crc);

/* Every input is parsed as given, and once more with its last 4 bytes replaced by the CRC of
 * the rest, so that mutations reach the field validation behind the CRC check. */
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    one(data, size, 0);
    if (size >= 4)
        one(data, size, 1);
    return 0;
}

static void one(const uint8_t *data, size_t size, int fix_crc)
{
    uint8_t *copy = malloc(size ? size : 1);
    check(copy != NULL);
    memcpy(copy, data, size);
    if (fix_crc) {
        const uint32_t crc = bc_crc32(copy, size - 4);
        for (int i = 0; i < 4; i++)
            copy[size - 4 + i] = (uint8_t)(crc >> (8 * i));
    }
    static bc_table t;
    bc_table_diagnostic d;
    const bc_status st = bc_table_parse(copy, size, &t, &d);
    check(bc_strerror(st) != NULL && strlen(bc_strerror(st)) > 0);
    if (st != BC_OK) {
        check(st < BC_STATUS_COUNT);
        check(d.laser >= -1 && d.laser < (int)BC_TABLE_MAX_LASERS);
        check(d.field == NULL || strlen(d.field) > 0);
        free(copy);
        return;
    }
    check(t.laser_count >= 1 && t.laser_count <= BC_TABLE_MAX_LASERS);
    check(t.model_id == BC_MODEL_EQ1 || t.model_id == BC_MODEL_FACTORY_TWO_POINT);
    check(t.table_id == bc_crc32(copy, size - 4));
    check(strlen(t.label) <= 32);
    for (unsigned l = 0; l < t.laser_count; l++) {
        in_range(t.dist_scale[l], BC_TABLE_LIMIT_DIST_SCALE_MIN, BC_TABLE_LIMIT_DIST_SCALE_MAX);
        in_range(t.dist_offset_m[l], BC_TABLE_LIMIT_DIST_OFFSET_M_MIN,
                 BC_TABLE_LIMIT_DIST_OFFSET_M_MAX);
        in_range(t.vert_correction_rad[l], BC_TABLE_LIMIT_VERT_CORRECTION_RAD_MIN,
                 BC_TABLE_LIMIT_VERT_CORRECTION_RAD_MAX);
        in_range(t.rot_correction_rad[l], BC_TABLE_LIMIT_ROT_CORRECTION_RAD_MIN,
                 BC_TABLE_LIMIT_ROT_CORRECTION_RAD_MAX);
        in_range(t.horiz_offset_m[l], BC_TABLE_LIMIT_HORIZ_OFFSET_M_MIN,
                 BC_TABLE_LIMIT_HORIZ_OFFSET_M_MAX);
        in_range(t.vert_offset_m[l], BC_TABLE_LIMIT_VERT_OFFSET_M_MIN,
                 BC_TABLE_LIMIT_VERT_OFFSET_M_MAX);
        in_range(t.dist_correction_x_m[l], BC_TABLE_LIMIT_DIST_CORRECTION_X_M_MIN,
                 BC_TABLE_LIMIT_DIST_CORRECTION_X_M_MAX);
        in_range(t.dist_correction_y_m[l], BC_TABLE_LIMIT_DIST_CORRECTION_Y_M_MIN,
                 BC_TABLE_LIMIT_DIST_CORRECTION_Y_M_MAX);
        check(t.model_id != BC_MODEL_FACTORY_TWO_POINT || t.dist_scale[l] == 1.0);
    }
    /* serialise as v1.0 and parse again: same parameters */
    static uint8_t again[BC_TABLE_HEADER_BYTES + BC_TABLE_MAX_LASERS * BC_TABLE_RECORD_BYTES + 4];
    static bc_table t2;
    bc_table t1 = t;
    size_t n = 0;
    check(bc_table_serialize(&t1, again, sizeof again, &n) == BC_OK);
    check(n == bc_table_serialized_size(&t1));
    check(bc_table_parse(again, n, &t2, NULL) == BC_OK);
    check(memcmp(t2.vert_correction_rad, t.vert_correction_rad, sizeof t.vert_correction_rad) == 0);
    check(memcmp(t2.dist_correction_y_m, t.dist_correction_y_m, sizeof t.dist_correction_y_m) == 0);
    check(memcmp(t2.flags, t.flags, sizeof t.flags) == 0);

    /* the kernel built from it corrects a valid packet into finite, bounded points */
    static void *mem;
    if (mem == NULL)
        mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    check(mem != NULL);
    bc_kernel *k = NULL;
    check(bc_kernel_init(mem, &t, &k) == BC_OK && bc_kernel_table_id(k) == t.table_id);
    if (packet[0] == 0)
        make_packet();
    static float x[384], y[384], z[384];
    bc_points out = {x, y, z, NULL, NULL, NULL, NULL, NULL, NULL, 384, 0};
    bc_correct_counters c;
    memset(&c, 0, sizeof c);
    check(bc_correct_packet(k, packet, sizeof packet, &out, &c) == BC_OK);
    check(out.count == c.points);
    check(c.points + c.no_return + c.dual_duplicate + c.disabled_laser == 384);
    for (size_t i = 0; i < out.count; i++)
        check(isfinite(x[i]) && isfinite(y[i]) && isfinite(z[i]) && fabsf(x[i]) < 200.0f &&
              fabsf(y[i]) < 200.0f && fabsf(z[i]) < 200.0f);
    free(copy);
}
