#include "beamcal/bc_table.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "bc_le.h"

/* The eight f64 fields of a record, in file order, with their limits from protocol.json. */
typedef struct bc_field_spec {
    const char *name;
    size_t offset;
    double min, max;
} bc_field_spec;

static const bc_field_spec bc_fields[] = {
    {"dist_scale", BC_TABLE_RECORD_DIST_SCALE_OFFSET,
     BC_TABLE_LIMIT_DIST_SCALE_MIN, BC_TABLE_LIMIT_DIST_SCALE_MAX},
    {"dist_offset_m", BC_TABLE_RECORD_DIST_OFFSET_M_OFFSET,
     BC_TABLE_LIMIT_DIST_OFFSET_M_MIN, BC_TABLE_LIMIT_DIST_OFFSET_M_MAX},
    {"vert_correction_rad", BC_TABLE_RECORD_VERT_CORRECTION_RAD_OFFSET,
     BC_TABLE_LIMIT_VERT_CORRECTION_RAD_MIN, BC_TABLE_LIMIT_VERT_CORRECTION_RAD_MAX},
    {"rot_correction_rad", BC_TABLE_RECORD_ROT_CORRECTION_RAD_OFFSET,
     BC_TABLE_LIMIT_ROT_CORRECTION_RAD_MIN, BC_TABLE_LIMIT_ROT_CORRECTION_RAD_MAX},
    {"horiz_offset_m", BC_TABLE_RECORD_HORIZ_OFFSET_M_OFFSET,
     BC_TABLE_LIMIT_HORIZ_OFFSET_M_MIN, BC_TABLE_LIMIT_HORIZ_OFFSET_M_MAX},
    {"vert_offset_m", BC_TABLE_RECORD_VERT_OFFSET_M_OFFSET,
     BC_TABLE_LIMIT_VERT_OFFSET_M_MIN, BC_TABLE_LIMIT_VERT_OFFSET_M_MAX},
    {"dist_correction_x_m", BC_TABLE_RECORD_DIST_CORRECTION_X_M_OFFSET,
     BC_TABLE_LIMIT_DIST_CORRECTION_X_M_MIN, BC_TABLE_LIMIT_DIST_CORRECTION_X_M_MAX},
    {"dist_correction_y_m", BC_TABLE_RECORD_DIST_CORRECTION_Y_M_OFFSET,
     BC_TABLE_LIMIT_DIST_CORRECTION_Y_M_MIN, BC_TABLE_LIMIT_DIST_CORRECTION_Y_M_MAX},
};
#define BC_FIELD_COUNT (sizeof bc_fields / sizeof bc_fields[0])

static double *bc_field_array(bc_table *t, size_t k)
{
    double *const arrays[BC_FIELD_COUNT] = {
        t->dist_scale, t->dist_offset_m, t->vert_correction_rad, t->rot_correction_rad,
        t->horiz_offset_m, t->vert_offset_m, t->dist_correction_x_m, t->dist_correction_y_m,
    };
    return arrays[k];
}

static bc_status bc_fail(bc_table_diagnostic *diag, bc_status status, int laser, const char *field)
{
    if (diag) {
        diag->laser = laser;
        diag->field = field;
    }
    return status;
}

bc_status bc_table_parse(const uint8_t *bytes, size_t length, bc_table *table,
                         bc_table_diagnostic *diagnostic)
{
    if (diagnostic) {
        diagnostic->laser = -1;
        diagnostic->field = NULL;
    }
    if (bytes == NULL || table == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (length < BC_TABLE_HEADER_BYTES + BC_TABLE_CRC_BYTES)
        return bc_fail(diagnostic, BC_ERR_TABLE_TOO_SHORT, -1, NULL);
    if (memcmp(bytes + BC_TABLE_HEADER_MAGIC_OFFSET, BC_TABLE_MAGIC, 4) != 0)
        return bc_fail(diagnostic, BC_ERR_TABLE_MAGIC, -1, "magic");
    const uint16_t major = bc_le_u16(bytes + BC_TABLE_HEADER_VERSION_MAJOR_OFFSET);
    if (major != BC_TABLE_VERSION_MAJOR)
        return bc_fail(diagnostic, BC_ERR_TABLE_VERSION, -1, "version_major");
    const size_t header_bytes = bc_le_u16(bytes + BC_TABLE_HEADER_HEADER_BYTES_OFFSET);
    const size_t record_bytes = bc_le_u16(bytes + BC_TABLE_HEADER_RECORD_BYTES_OFFSET);
    if (header_bytes < BC_TABLE_HEADER_BYTES)
        return bc_fail(diagnostic, BC_ERR_TABLE_LAYOUT, -1, "header_bytes");
    if (record_bytes < BC_TABLE_RECORD_BYTES)
        return bc_fail(diagnostic, BC_ERR_TABLE_LAYOUT, -1, "record_bytes");
    const size_t count = bc_le_u16(bytes + BC_TABLE_HEADER_LASER_COUNT_OFFSET);
    if (count == 0 || count > BC_TABLE_MAX_LASERS)
        return bc_fail(diagnostic, BC_ERR_TABLE_LASER_COUNT, -1, "laser_count");
    /* At most 65535 + 64 * 65535 + 4 bytes: no overflow in size_t. */
    const size_t expected = header_bytes + count * record_bytes + BC_TABLE_CRC_BYTES;
    if (length != expected)
        return bc_fail(diagnostic, BC_ERR_TABLE_SIZE, -1, NULL);
    const uint32_t crc = bc_crc32(bytes, length - BC_TABLE_CRC_BYTES);
    if (crc != bc_le_u32(bytes + length - BC_TABLE_CRC_BYTES))
        return bc_fail(diagnostic, BC_ERR_TABLE_CRC, -1, NULL);
    const uint8_t model = bytes[BC_TABLE_HEADER_MODEL_ID_OFFSET];
    if (model != BC_MODEL_EQ1 && model != BC_MODEL_FACTORY_TWO_POINT)
        return bc_fail(diagnostic, BC_ERR_TABLE_MODEL, -1, "model_id");
    const uint8_t sensor = bytes[BC_TABLE_HEADER_SENSOR_MODEL_ID_OFFSET];
    if (sensor != BC_SENSOR_MODEL_HDL64E_S2)
        return bc_fail(diagnostic, BC_ERR_TABLE_MODEL, -1, "sensor_model_id");
    const double variance = bc_le_f64(bytes + BC_TABLE_HEADER_VARIANCE_FACTOR_OFFSET);
    if (!isfinite(variance))
        return bc_fail(diagnostic, BC_ERR_TABLE_NOT_FINITE, -1, "variance_factor");

    bc_table t;
    memset(&t, 0, sizeof t);
    t.table_id = crc;
    t.laser_count = (uint16_t)count;
    t.model_id = model;
    t.sensor_model_id = sensor;
    t.created_unix_s = (int64_t)bc_le_u64(bytes + BC_TABLE_HEADER_CREATED_UNIX_S_OFFSET);
    t.variance_factor = variance;
    memcpy(t.label, bytes + BC_TABLE_HEADER_LABEL_OFFSET, 32);
    t.label[32] = '\0';

    for (size_t i = 0; i < count; i++) {
        const uint8_t *rec = bytes + header_bytes + i * record_bytes;
        for (size_t k = 0; k < BC_FIELD_COUNT; k++) {
            const double v = bc_le_f64(rec + bc_fields[k].offset);
            if (!isfinite(v))
                return bc_fail(diagnostic, BC_ERR_TABLE_NOT_FINITE, (int)i, bc_fields[k].name);
            if (!(v >= bc_fields[k].min && v <= bc_fields[k].max))
                return bc_fail(diagnostic, BC_ERR_TABLE_OUT_OF_RANGE, (int)i, bc_fields[k].name);
            bc_field_array(&t, k)[i] = v;
        }
        if (model == BC_MODEL_FACTORY_TWO_POINT && t.dist_scale[i] != 1.0)
            return bc_fail(diagnostic, BC_ERR_TABLE_SCALE_NOT_ONE, (int)i, "dist_scale");
        t.flags[i] = bc_le_u32(rec + BC_TABLE_RECORD_FLAGS_OFFSET);
    }
    *table = t;
    return BC_OK;
}

const char *bc_table_diagnostic_text(const bc_table_diagnostic *d, char *out, size_t capacity)
{
    if (out == NULL || capacity == 0)
        return "";
    out[0] = '\0';
    if (d == NULL)
        return out;
    if (d->field && d->laser >= 0)
        snprintf(out, capacity, " (field %s, laser %d)", d->field, d->laser);
    else if (d->field)
        snprintf(out, capacity, " (field %s)", d->field);
    else if (d->laser >= 0)
        snprintf(out, capacity, " (laser %d)", d->laser);
    return out;
}

const char *bc_model_name(uint8_t model_id)
{
    switch (model_id) {
    case BC_MODEL_EQ1: return "eq1";
    case BC_MODEL_FACTORY_TWO_POINT: return "factory_two_point";
    default: return "unknown";
    }
}

size_t bc_table_serialized_size(const bc_table *table)
{
    if (table == NULL)
        return 0;
    return BC_TABLE_HEADER_BYTES + (size_t)table->laser_count * BC_TABLE_RECORD_BYTES +
           BC_TABLE_CRC_BYTES;
}

bc_status bc_table_serialize(bc_table *table, uint8_t *out, size_t capacity, size_t *written)
{
    if (table == NULL || out == NULL)
        return BC_ERR_NULL_ARGUMENT;
    if (table->laser_count == 0 || table->laser_count > BC_TABLE_MAX_LASERS)
        return BC_ERR_TABLE_LASER_COUNT;
    const size_t size = bc_table_serialized_size(table);
    if (capacity < size)
        return BC_ERR_BUFFER_TOO_SMALL;
    memset(out, 0, size);
    memcpy(out + BC_TABLE_HEADER_MAGIC_OFFSET, BC_TABLE_MAGIC, 4);
    bc_put_u16(out + BC_TABLE_HEADER_VERSION_MAJOR_OFFSET, BC_TABLE_VERSION_MAJOR);
    bc_put_u16(out + BC_TABLE_HEADER_VERSION_MINOR_OFFSET, BC_TABLE_VERSION_MINOR);
    bc_put_u16(out + BC_TABLE_HEADER_HEADER_BYTES_OFFSET, BC_TABLE_HEADER_BYTES);
    bc_put_u16(out + BC_TABLE_HEADER_RECORD_BYTES_OFFSET, BC_TABLE_RECORD_BYTES);
    bc_put_u16(out + BC_TABLE_HEADER_LASER_COUNT_OFFSET, table->laser_count);
    out[BC_TABLE_HEADER_MODEL_ID_OFFSET] = table->model_id;
    out[BC_TABLE_HEADER_SENSOR_MODEL_ID_OFFSET] = table->sensor_model_id;
    bc_put_u64(out + BC_TABLE_HEADER_CREATED_UNIX_S_OFFSET, (uint64_t)table->created_unix_s);
    bc_put_f64(out + BC_TABLE_HEADER_VARIANCE_FACTOR_OFFSET, table->variance_factor);
    for (size_t k = 0; k < 32 && table->label[k] != '\0'; k++)
        out[BC_TABLE_HEADER_LABEL_OFFSET + k] = (uint8_t)table->label[k];
    for (size_t i = 0; i < table->laser_count; i++) {
        uint8_t *rec = out + BC_TABLE_HEADER_BYTES + i * BC_TABLE_RECORD_BYTES;
        for (size_t k = 0; k < BC_FIELD_COUNT; k++)
            bc_put_f64(rec + bc_fields[k].offset, bc_field_array(table, k)[i]);
        bc_put_u32(rec + BC_TABLE_RECORD_FLAGS_OFFSET, table->flags[i]);
    }
    const uint32_t crc = bc_crc32(out, size - BC_TABLE_CRC_BYTES);
    bc_put_u32(out + size - BC_TABLE_CRC_BYTES, crc);
    table->table_id = crc;
    if (written)
        *written = size;
    return BC_OK;
}
