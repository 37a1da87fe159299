/* Calibration table parse/serialise: every error code, diagnostics, versioning. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_util.h"

#define MAXB (BC_TABLE_HEADER_BYTES + 64 * 128 + 64)

static uint8_t buf[MAXB];
static size_t len;
static bc_table table, parsed;

static void put_u32(uint8_t *p, uint32_t v)
{
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}

static void put_f64(uint8_t *p, double d)
{
    uint64_t u;
    memcpy(&u, &d, 8);
    for (int i = 0; i < 8; i++)
        p[i] = (uint8_t)(u >> (8 * i));
}

static void fix_crc(void)
{
    put_u32(buf + len - 4, bc_crc32(buf, len - 4));
}

static void fresh(uint8_t model)
{
    t_make_table(&table, model, 0);
    assert_int_equal(bc_table_serialize(&table, buf, sizeof buf, &len), BC_OK);
    assert_int_equal(len, 64 + 64 * 72 + 4);
}

static bc_status parse(bc_table_diagnostic *d)
{
    return bc_table_parse(buf, len, &parsed, d);
}

static uint8_t *record(int laser)
{
    return buf + 64 + 72 * laser;
}

static void test_diagnostic_text_and_model_name(void **state)
{
    (void)state;
    char out[96];
    const bc_table_diagnostic both = {17, "dist_scale"}, field = {-1, "magic"}, laser = {3, NULL},
                              none = {-1, NULL};
    assert_string_equal(bc_table_diagnostic_text(&both, out, sizeof out), " (field dist_scale, laser 17)");
    assert_string_equal(bc_table_diagnostic_text(&field, out, sizeof out), " (field magic)");
    assert_string_equal(bc_table_diagnostic_text(&laser, out, sizeof out), " (laser 3)");
    assert_string_equal(bc_table_diagnostic_text(&none, out, sizeof out), "");
    assert_string_equal(bc_table_diagnostic_text(NULL, out, sizeof out), "");
    assert_string_equal(bc_model_name(BC_MODEL_EQ1), "eq1");
    assert_string_equal(bc_model_name(BC_MODEL_FACTORY_TWO_POINT), "factory_two_point");
    assert_string_equal(bc_model_name(7), "unknown");
}

static void test_crc32_known_value(void **state)
{
    (void)state;
    /* zlib.crc32(b"123456789") == 0xCBF43926 */
    assert_int_equal(bc_crc32((const uint8_t *)"123456789", 9), 0xCBF43926u);
    assert_int_equal(bc_crc32((const uint8_t *)"", 0), 0u);
}

static void test_roundtrip(void **state)
{
    (void)state;
    for (int model = 0; model < 2; model++) {
        fresh((uint8_t)model);
        bc_table_diagnostic d;
        assert_int_equal(parse(&d), BC_OK);
        assert_int_equal(d.laser, -1);
        assert_null(d.field);
        assert_int_equal(parsed.table_id, table.table_id);
        assert_int_equal(parsed.table_id, bc_crc32(buf, len - 4));
        assert_int_equal(parsed.model_id, model);
        assert_int_equal(parsed.laser_count, 64);
        assert_string_equal(parsed.label, "test table");
        assert_memory_equal(parsed.vert_correction_rad, table.vert_correction_rad,
                            sizeof table.vert_correction_rad);
        assert_memory_equal(parsed.dist_correction_y_m, table.dist_correction_y_m,
                            sizeof table.dist_correction_y_m);
        assert_memory_equal(parsed.flags, table.flags, sizeof table.flags);
    }
}

static void test_too_short_and_truncated(void **state)
{
    (void)state;
    fresh(BC_MODEL_EQ1);
    bc_table_diagnostic d;
    assert_int_equal(bc_table_parse(buf, 67, &parsed, &d), BC_ERR_TABLE_TOO_SHORT);
    assert_int_equal(bc_table_parse(buf, 0, &parsed, &d), BC_ERR_TABLE_TOO_SHORT);
    /* truncated in the records: the size no longer matches the header */
    for (size_t cut = 68; cut < len; cut += 97)
        assert_int_equal(bc_table_parse(buf, cut, &parsed, &d), BC_ERR_TABLE_SIZE);
    assert_int_equal(bc_table_parse(NULL, len, &parsed, &d), BC_ERR_NULL_ARGUMENT);
    assert_int_equal(bc_table_parse(buf, len, NULL, &d), BC_ERR_NULL_ARGUMENT);
}

static void test_magic(void **state)
{
    (void)state;
    fresh(BC_MODEL_EQ1);
    buf[0] = 'X';
    fix_crc();
    assert_int_equal(parse(NULL), BC_ERR_TABLE_MAGIC);
}

static void test_newer_major_refused(void **state)
{
    (void)state;
    fresh(BC_MODEL_EQ1);
    bc_table_diagnostic d;
    t_put16(buf + 4, 2);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_VERSION);
    assert_string_equal(d.field, "version_major");
    assert_non_null(strstr(bc_strerror(BC_ERR_TABLE_VERSION), "newer"));
    t_put16(buf + 4, 0);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_VERSION);
}

/* A 1.3 file with 16 more header bytes and 8 more record bytes is read. */
static void test_newer_minor_larger_layout_accepted(void **state)
{
    (void)state;
    fresh(BC_MODEL_FACTORY_TWO_POINT);
    static uint8_t v13[MAXB];
    const size_t hb = 80, rb = 80;
    memset(v13, 0xA5, sizeof v13);
    memcpy(v13, buf, 64);
    t_put16(v13 + 6, 3);
    t_put16(v13 + 8, (unsigned)hb);
    t_put16(v13 + 10, (unsigned)rb);
    for (int l = 0; l < 64; l++)
        memcpy(v13 + hb + rb * l, buf + 64 + 72 * l, 72);
    const size_t n = hb + 64 * rb + 4;
    put_u32(v13 + n - 4, bc_crc32(v13, n - 4));
    assert_int_equal(bc_table_parse(v13, n, &parsed, NULL), BC_OK);
    assert_memory_equal(parsed.rot_correction_rad, table.rot_correction_rad,
                        sizeof table.rot_correction_rad);
    assert_memory_equal(parsed.horiz_offset_m, table.horiz_offset_m, sizeof table.horiz_offset_m);
    assert_memory_equal(parsed.flags, table.flags, sizeof table.flags);
    assert_int_equal(parsed.table_id, bc_crc32(v13, n - 4));
}

static void test_layout(void **state)
{
    (void)state;
    bc_table_diagnostic d;
    fresh(BC_MODEL_EQ1);
    t_put16(buf + 8, 63);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_LAYOUT);
    assert_string_equal(d.field, "header_bytes");
    fresh(BC_MODEL_EQ1);
    t_put16(buf + 10, 71);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_LAYOUT);
    assert_string_equal(d.field, "record_bytes");
}

static void test_laser_count(void **state)
{
    (void)state;
    fresh(BC_MODEL_EQ1);
    t_put16(buf + 12, 0);
    fix_crc();
    assert_int_equal(parse(NULL), BC_ERR_TABLE_LASER_COUNT);
    t_put16(buf + 12, 65);
    fix_crc();
    assert_int_equal(parse(NULL), BC_ERR_TABLE_LASER_COUNT);
    /* 32 lasers with a file sized for 64: size error; correctly sized: ok */
    t_put16(buf + 12, 32);
    fix_crc();
    assert_int_equal(parse(NULL), BC_ERR_TABLE_SIZE);
    len = 64 + 32 * 72 + 4;
    fix_crc();
    assert_int_equal(parse(NULL), BC_OK);
    assert_int_equal(parsed.laser_count, 32);
    assert_true(parsed.dist_scale[40] == 0.0);
}

static void test_size_and_crc(void **state)
{
    (void)state;
    fresh(BC_MODEL_EQ1);
    buf[len] = 0;
    len++;
    fix_crc();
    assert_int_equal(parse(NULL), BC_ERR_TABLE_SIZE);
    fresh(BC_MODEL_EQ1);
    bc_table_diagnostic d;
    for (size_t i = 0; i < len; i += 131) { /* a flipped bit anywhere is caught */
        buf[i] ^= 0x10;
        const bc_status st = parse(&d);
        assert_true(st != BC_OK);
        if (i >= 16 && i < len - 4) /* past magic/version/layout fields */
            assert_int_equal(st, BC_ERR_TABLE_CRC);
        buf[i] ^= 0x10;
    }
    buf[len - 1] ^= 1;
    assert_int_equal(parse(&d), BC_ERR_TABLE_CRC);
    assert_null(d.field);
}

static void test_model_ids(void **state)
{
    (void)state;
    bc_table_diagnostic d;
    fresh(BC_MODEL_EQ1);
    buf[14] = 2;
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_MODEL);
    assert_string_equal(d.field, "model_id");
    fresh(BC_MODEL_EQ1);
    buf[15] = 3;
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_MODEL);
    assert_string_equal(d.field, "sensor_model_id");
}

static void test_not_finite_names_field_and_laser(void **state)
{
    (void)state;
    static const struct { size_t off; const char *name; } fields[] = {
        {0, "dist_scale"}, {8, "dist_offset_m"}, {16, "vert_correction_rad"},
        {24, "rot_correction_rad"}, {32, "horiz_offset_m"}, {40, "vert_offset_m"},
        {48, "dist_correction_x_m"}, {56, "dist_correction_y_m"},
    };
    bc_table_diagnostic d;
    for (size_t k = 0; k < 8; k++) {
        const int laser = (int)(5 + 7 * k);
        fresh(BC_MODEL_EQ1);
        put_f64(record(laser) + fields[k].off, NAN);
        fix_crc();
        assert_int_equal(parse(&d), BC_ERR_TABLE_NOT_FINITE);
        assert_int_equal(d.laser, laser);
        assert_string_equal(d.field, fields[k].name);
        put_f64(record(laser) + fields[k].off, -INFINITY);
        fix_crc();
        assert_int_equal(parse(&d), BC_ERR_TABLE_NOT_FINITE);
        assert_int_equal(d.laser, laser);
    }
    fresh(BC_MODEL_EQ1);
    put_f64(buf + 24, NAN); /* variance factor */
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_NOT_FINITE);
    assert_string_equal(d.field, "variance_factor");
}

static void test_out_of_range_names_field_and_laser(void **state)
{
    (void)state;
    bc_table_diagnostic d;
    /* a YAML in degrees: vertical correction -24.9 instead of -0.4346 rad */
    fresh(BC_MODEL_FACTORY_TWO_POINT);
    put_f64(record(63) + 16, -24.9);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_OUT_OF_RANGE);
    assert_int_equal(d.laser, 63);
    assert_string_equal(d.field, "vert_correction_rad");
    /* centimetres instead of metres */
    fresh(BC_MODEL_EQ1);
    put_f64(record(3) + 8, 120.0);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_OUT_OF_RANGE);
    assert_int_equal(d.laser, 3);
    assert_string_equal(d.field, "dist_offset_m");
    fresh(BC_MODEL_EQ1);
    put_f64(record(0) + 0, 0.5);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_OUT_OF_RANGE);
    assert_string_equal(d.field, "dist_scale");
    fresh(BC_MODEL_EQ1);
    put_f64(record(9) + 24, 0.36);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_OUT_OF_RANGE);
    assert_string_equal(d.field, "rot_correction_rad");
    fresh(BC_MODEL_EQ1);
    put_f64(record(9) + 40, -0.51);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_OUT_OF_RANGE);
    assert_string_equal(d.field, "vert_offset_m");
    /* the limits themselves are accepted */
    fresh(BC_MODEL_EQ1);
    put_f64(record(1) + 0, 1.1);
    put_f64(record(1) + 16, -0.7);
    put_f64(record(1) + 32, 0.5);
    fix_crc();
    assert_int_equal(parse(&d), BC_OK);
}

static void test_factory_scale_must_be_one(void **state)
{
    (void)state;
    bc_table_diagnostic d;
    fresh(BC_MODEL_FACTORY_TWO_POINT);
    put_f64(record(17), 1.0001);
    fix_crc();
    assert_int_equal(parse(&d), BC_ERR_TABLE_SCALE_NOT_ONE);
    assert_int_equal(d.laser, 17);
    assert_string_equal(d.field, "dist_scale");
    /* the same value in an eq1 table is fine */
    buf[14] = BC_MODEL_EQ1;
    fix_crc();
    assert_int_equal(parse(&d), BC_OK);
}

static void test_serialize_errors(void **state)
{
    (void)state;
    t_make_table(&table, BC_MODEL_EQ1, 0);
    size_t w = 0;
    assert_int_equal(bc_table_serialize(&table, buf, 100, &w), BC_ERR_BUFFER_TOO_SMALL);
    table.laser_count = 0;
    assert_int_equal(bc_table_serialize(&table, buf, sizeof buf, &w), BC_ERR_TABLE_LASER_COUNT);
    assert_int_equal(bc_table_serialize(NULL, buf, sizeof buf, &w), BC_ERR_NULL_ARGUMENT);
}

static void test_strerror_every_code(void **state)
{
    (void)state;
    for (int s = 0; s < BC_STATUS_COUNT; s++) {
        const char *m = bc_strerror((bc_status)s);
        assert_non_null(m);
        assert_true(strlen(m) > 1);
        assert_null(strstr(m, "unknown status"));
        for (int o = 0; o < s; o++)
            assert_string_not_equal(m, bc_strerror((bc_status)o));
    }
    assert_non_null(strstr(bc_strerror((bc_status)999), "unknown"));
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_crc32_known_value),
        cmocka_unit_test(test_roundtrip),
        cmocka_unit_test(test_too_short_and_truncated),
        cmocka_unit_test(test_magic),
        cmocka_unit_test(test_newer_major_refused),
        cmocka_unit_test(test_newer_minor_larger_layout_accepted),
        cmocka_unit_test(test_layout),
        cmocka_unit_test(test_laser_count),
        cmocka_unit_test(test_size_and_crc),
        cmocka_unit_test(test_model_ids),
        cmocka_unit_test(test_not_finite_names_field_and_laser),
        cmocka_unit_test(test_out_of_range_names_field_and_laser),
        cmocka_unit_test(test_factory_scale_must_be_one),
        cmocka_unit_test(test_serialize_errors),
        cmocka_unit_test(test_strerror_every_code),
        cmocka_unit_test(test_diagnostic_text_and_model_name),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
