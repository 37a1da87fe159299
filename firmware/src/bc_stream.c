/* Corrected-point stream encoder and decoder (protocol/point-stream.md). */
#include "beamcal/bc_stream.h"

#include <math.h>
#include <string.h>

#include "bc_le.h" /* the byte order helpers of the whole library */

#define HOUR_US 3600000000u

_Static_assert(BC_STREAM_POINT_X_M_OFFSET == 0 && BC_STREAM_POINT_Y_M_OFFSET == 4 &&
                   BC_STREAM_POINT_Z_M_OFFSET == 8 && BC_STREAM_POINT_INTENSITY_OFFSET == 12 &&
                   BC_STREAM_POINT_LASER_ID_OFFSET == 13 && BC_STREAM_POINT_TIME_OFFSET_100NS_OFFSET == 14 &&
                   BC_STREAM_POINT_BYTES == 16,
               "write_points() assumes the v1.0 point layout");
#define MAX_TIME_OFFSET 65535u


size_t bc_stream_points_per_datagram(size_t datagram_bytes)
{
    if (datagram_bytes < BC_STREAM_HEADER_BYTES + BC_STREAM_POINT_BYTES ||
        datagram_bytes > BC_STREAM_MAX_DATAGRAM_BYTES)
        return 0;
    size_t n = (datagram_bytes - BC_STREAM_HEADER_BYTES) / BC_STREAM_POINT_BYTES;
    return n > UINT16_MAX ? UINT16_MAX : n;
}

void bc_stream_write_header(const bc_stream_header *h, uint8_t out[BC_STREAM_HEADER_BYTES])
{
    memcpy(out + BC_STREAM_HEADER_MAGIC_OFFSET, BC_STREAM_MAGIC, 4);
    out[BC_STREAM_HEADER_VERSION_MAJOR_OFFSET] = h->version_major;
    out[BC_STREAM_HEADER_VERSION_MINOR_OFFSET] = h->version_minor;
    bc_put_u16(out + BC_STREAM_HEADER_HEADER_BYTES_OFFSET, h->header_bytes);
    bc_put_u32(out + BC_STREAM_HEADER_SEQUENCE_OFFSET, h->sequence);
    bc_put_u32(out + BC_STREAM_HEADER_TABLE_ID_OFFSET, h->table_id);
    bc_put_u64(out + BC_STREAM_HEADER_RECEIVE_TIME_NS_OFFSET, h->receive_time_ns);
    bc_put_u32(out + BC_STREAM_HEADER_SENSOR_TIME_US_OFFSET, h->sensor_time_us);
    bc_put_u16(out + BC_STREAM_HEADER_POINT_COUNT_OFFSET, h->point_count);
    out[BC_STREAM_HEADER_POINT_BYTES_OFFSET] = h->point_bytes;
    out[BC_STREAM_HEADER_FLAGS_OFFSET] = h->flags;
    bc_put_u64(out + BC_STREAM_HEADER_SENSOR_TIME_NS_OFFSET, h->sensor_time_ns);
    bc_put_u64(out + BC_STREAM_HEADER_RESERVED_OFFSET, 0);
}

bc_status bc_stream_decode_header(const uint8_t *bytes, size_t length, bc_stream_header *h)
{
    if (!bytes || !h)
        return BC_ERR_NULL_ARGUMENT;
    memset(h, 0, sizeof *h);
    if (length < BC_STREAM_MIN_HEADER_BYTES)
        return BC_ERR_STREAM_SHORT;
    if (memcmp(bytes + BC_STREAM_HEADER_MAGIC_OFFSET, BC_STREAM_MAGIC, 4) != 0)
        return BC_ERR_STREAM_MAGIC;
    h->version_major = bytes[BC_STREAM_HEADER_VERSION_MAJOR_OFFSET];
    h->version_minor = bytes[BC_STREAM_HEADER_VERSION_MINOR_OFFSET];
    h->header_bytes = bc_le_u16(bytes + BC_STREAM_HEADER_HEADER_BYTES_OFFSET);
    h->sequence = bc_le_u32(bytes + BC_STREAM_HEADER_SEQUENCE_OFFSET);
    h->table_id = bc_le_u32(bytes + BC_STREAM_HEADER_TABLE_ID_OFFSET);
    h->receive_time_ns = bc_le_u64(bytes + BC_STREAM_HEADER_RECEIVE_TIME_NS_OFFSET);
    h->sensor_time_us = bc_le_u32(bytes + BC_STREAM_HEADER_SENSOR_TIME_US_OFFSET);
    h->point_count = bc_le_u16(bytes + BC_STREAM_HEADER_POINT_COUNT_OFFSET);
    h->point_bytes = bytes[BC_STREAM_HEADER_POINT_BYTES_OFFSET];
    h->flags = bytes[BC_STREAM_HEADER_FLAGS_OFFSET];
    if (h->version_major != BC_STREAM_VERSION_MAJOR)
        return BC_ERR_STREAM_VERSION;
    if (h->header_bytes < BC_STREAM_MIN_HEADER_BYTES || h->point_bytes < BC_STREAM_POINT_BYTES ||
        (h->version_minor >= 1 && h->header_bytes < BC_STREAM_HEADER_BYTES))
        return BC_ERR_STREAM_LAYOUT;
    if ((uint64_t)h->header_bytes + (uint64_t)h->point_count * h->point_bytes != length)
        return BC_ERR_STREAM_LENGTH;
    /* 1.1 fields; a 1.0 datagram has none (its flags bits 2-7 are reserved, read as 0) */
    if (h->version_minor >= 1)
        h->sensor_time_ns = bc_le_u64(bytes + BC_STREAM_HEADER_SENSOR_TIME_NS_OFFSET);
    else
        h->flags &= (uint8_t)(BC_STREAM_FLAG_DUAL_RETURN | BC_STREAM_FLAG_END_OF_PACKET);
    return BC_OK;
}

bc_status bc_stream_decode(const uint8_t *bytes, size_t length, bc_stream_header *h,
                                  bc_stream_point *points, size_t capacity)
{
    bc_status st = bc_stream_decode_header(bytes, length, h);
    if (st != BC_OK)
        return st;
    if (h->point_count > 0 && !points)
        return BC_ERR_NULL_ARGUMENT;
    if (h->point_count > capacity)
        return BC_ERR_BUFFER_TOO_SMALL;
    for (size_t i = 0; i < h->point_count; i++) {
        const uint8_t *p = bytes + h->header_bytes + i * h->point_bytes;
        bc_stream_point *o = &points[i];
        o->x_m = bc_le_f32(p + BC_STREAM_POINT_X_M_OFFSET);
        o->y_m = bc_le_f32(p + BC_STREAM_POINT_Y_M_OFFSET);
        o->z_m = bc_le_f32(p + BC_STREAM_POINT_Z_M_OFFSET);
        o->intensity = p[BC_STREAM_POINT_INTENSITY_OFFSET];
        o->laser_id = p[BC_STREAM_POINT_LASER_ID_OFFSET];
        o->time_offset_100ns = bc_le_u16(p + BC_STREAM_POINT_TIME_OFFSET_100NS_OFFSET);
        if (o->laser_id >= BC_PKT_LASER_COUNT)
            return BC_ERR_STREAM_LASER_ID;
        if (!isfinite(o->x_m) || !isfinite(o->y_m) || !isfinite(o->z_m))
            return BC_ERR_STREAM_NOT_FINITE;
    }
    return BC_OK;
}

bc_status bc_stream_encoder_init(bc_stream_encoder *enc, uint8_t *arena, uint32_t *lengths,
                                 size_t slot_count, size_t datagram_bytes, uint32_t first_sequence)
{
    if (!enc || !arena || !lengths)
        return BC_ERR_NULL_ARGUMENT;
    size_t max_points = bc_stream_points_per_datagram(datagram_bytes);
    if (max_points == 0 || slot_count == 0)
        return BC_ERR_BUFFER_TOO_SMALL;
    memset(enc, 0, sizeof *enc);
    enc->arena = arena;
    enc->lengths = lengths;
    enc->slot_count = slot_count;
    enc->datagram_bytes = datagram_bytes;
    enc->max_points = max_points;
    enc->next_sequence = first_sequence;
    return BC_OK;
}

size_t bc_stream_free_slots(const bc_stream_encoder *enc)
{
    return enc->slot_count - enc->done;
}

size_t bc_stream_slots_needed(const bc_stream_encoder *enc, size_t n_points)
{
    /* the open slot may be closed first, then n points can start at most one extra slot for a
     * time-offset wrap */
    return (n_points + enc->max_points - 1) / enc->max_points + 2;
}

void bc_stream_close(bc_stream_encoder *enc)
{
    if (enc->open_points == 0)
        return;
    uint8_t *d = bc_stream_datagram(enc, enc->done);
    bc_stream_header h = {
        .version_major = BC_STREAM_VERSION_MAJOR,
        .version_minor = BC_STREAM_VERSION_MINOR,
        .header_bytes = BC_STREAM_HEADER_BYTES,
        .sequence = enc->next_sequence++,
        .table_id = enc->open_table_id,
        .receive_time_ns = enc->open_receive_time_ns,
        .sensor_time_us = enc->open_sensor_time_us,
        .point_count = (uint16_t)enc->open_points,
        .point_bytes = BC_STREAM_POINT_BYTES,
        .flags = enc->open_flags,
        .sensor_time_ns = enc->open_sensor_time_ns,
    };
    bc_stream_write_header(&h, d);
    enc->lengths[enc->done] = (uint32_t)(BC_STREAM_HEADER_BYTES + enc->open_points * BC_STREAM_POINT_BYTES);
    enc->done++;
    enc->open_points = 0;
    enc->datagrams_closed++;
}

void bc_stream_reset(bc_stream_encoder *enc)
{
    bc_stream_close(enc);
    enc->done = 0;
}

static void open_datagram(bc_stream_encoder *enc, uint32_t table_id, const bc_stream_packet_info *info,
                          uint8_t flags)
{
    enc->open_table_id = table_id;
    enc->open_receive_time_ns = info->receive_time_ns;
    enc->open_sensor_time_us = info->gps_timestamp_us;
    enc->open_sensor_time_ns = info->sensor_time_ns;
    enc->open_flags = flags;
}

/* Write points[first .. first+count) at p while base + time offset fits 16 bits; returns how
 * many were written. */
static size_t write_points(uint8_t *restrict p, const bc_points *points, size_t first, size_t count,
                           uint64_t base)
{
    const float *restrict x = points->x_m + first;
    const float *restrict y = points->y_m + first;
    const float *restrict z = points->z_m + first;
    const uint8_t *restrict in = points->intensity + first;
    const uint8_t *restrict id = points->laser_id + first;
    const uint16_t *restrict t = points->time_offset_100ns + first;
    uint16_t t_max = 0;
    for (size_t i = 0; i < count; i++)
        t_max = t[i] > t_max ? t[i] : t_max;
    if (base + t_max > MAX_TIME_OFFSET) {
        /* rare (a datagram spanning > 6.5 ms of packets): find the first point that does not fit */
        for (size_t i = 0; i < count; i++)
            if (base + t[i] > MAX_TIME_OFFSET) {
                count = i;
                break;
            }
    }
    for (size_t i = 0; i < count; i++, p += BC_STREAM_POINT_BYTES) {
        uint64_t off = base + t[i];
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
        /* the host order is the wire order: build the 16-byte point, one store */
        uint32_t w[4];
        memcpy(&w[0], &x[i], 4);
        memcpy(&w[1], &y[i], 4);
        memcpy(&w[2], &z[i], 4);
        w[3] = (uint32_t)in[i] | (uint32_t)id[i] << 8 | (uint32_t)off << 16;
        memcpy(p, w, sizeof w);
#else
        bc_put_f32(p + BC_STREAM_POINT_X_M_OFFSET, x[i]);
        bc_put_f32(p + BC_STREAM_POINT_Y_M_OFFSET, y[i]);
        bc_put_f32(p + BC_STREAM_POINT_Z_M_OFFSET, z[i]);
        p[BC_STREAM_POINT_INTENSITY_OFFSET] = in[i];
        p[BC_STREAM_POINT_LASER_ID_OFFSET] = id[i];
        bc_put_u16(p + BC_STREAM_POINT_TIME_OFFSET_100NS_OFFSET, (uint16_t)off);
#endif
    }
    return count;
}

bc_status bc_stream_encode_packet(bc_stream_encoder *enc, const bc_points *points, uint32_t table_id,
                                  uint64_t receive_time_ns, uint32_t gps_timestamp_us, int dual_return)
{
    const bc_stream_packet_info info = {receive_time_ns, gps_timestamp_us, 0, BC_STREAM_GPS_STATUS_UNKNOWN, 0,
                                        dual_return};
    return bc_stream_encode_packet_info(enc, points, table_id, &info);
}

bc_status bc_stream_encode_packet_info(bc_stream_encoder *enc, const bc_points *points, uint32_t table_id,
                                       const bc_stream_packet_info *info)
{
    if (!info)
        return BC_ERR_NULL_ARGUMENT;
    const uint32_t gps_timestamp_us = info->gps_timestamp_us;
    const int dual_return = info->dual_return;
    if (!enc || !points)
        return BC_ERR_NULL_ARGUMENT;
    size_t n = points->count;
    if (n == 0)
        return BC_OK;
    if (!points->x_m || !points->y_m || !points->z_m || !points->intensity || !points->laser_id ||
        !points->time_offset_100ns)
        return BC_ERR_NULL_ARGUMENT;
    if (bc_stream_free_slots(enc) < bc_stream_slots_needed(enc, n))
        return BC_ERR_BUFFER_TOO_SMALL;
    const uint8_t dual_flag = dual_return ? BC_STREAM_FLAG_DUAL_RETURN : 0;
    const uint8_t gps_flags = (uint8_t)((info->gps_status << BC_STREAM_FLAG_GPS_STATUS_SHIFT) &
                                        BC_STREAM_FLAG_GPS_STATUS_MASK);
    const uint8_t same_flags = BC_STREAM_FLAG_DUAL_RETURN | BC_STREAM_FLAG_GPS_STATUS_MASK;
    /* a datagram's flags hold for all its points; a time jump starts a datagram (its flag marks it) */
    if (enc->open_points && (enc->open_table_id != table_id || info->time_jump ||
                             (enc->open_flags & same_flags) != (dual_flag | gps_flags)))
        bc_stream_close(enc);
    const uint8_t first_flags = (uint8_t)(dual_flag | gps_flags | (info->time_jump ? BC_STREAM_FLAG_TIME_JUMP : 0));
    const uint8_t next_flags = (uint8_t)(dual_flag | gps_flags);
    /* time of this packet after the open datagram's first packet, [0.1 us], modulo the hour */
    uint64_t base = 0;
    if (enc->open_points) {
        uint64_t d_us = ((uint64_t)gps_timestamp_us + HOUR_US - enc->open_sensor_time_us % HOUR_US) % HOUR_US;
        base = d_us * 10u;
        if (base > MAX_TIME_OFFSET)
            bc_stream_close(enc);
    }
    if (enc->open_points == 0) {
        open_datagram(enc, table_id, info, first_flags);
        base = 0;
    }
    enc->open_flags &= (uint8_t)~BC_STREAM_FLAG_END_OF_PACKET;
    size_t i = 0;
    while (i < n) {
        if (enc->open_points == enc->max_points) {
            bc_stream_close(enc);
            open_datagram(enc, table_id, info, next_flags);
            base = 0;
        }
        /* a run of points that fits the open datagram; the time check stays per point */
        size_t run = enc->max_points - enc->open_points;
        if (run > n - i)
            run = n - i;
        uint8_t *p = bc_stream_datagram(enc, enc->done) + BC_STREAM_HEADER_BYTES +
                     enc->open_points * BC_STREAM_POINT_BYTES;
        size_t written = write_points(p, points, i, run, base);
        enc->open_points += written;
        i += written;
        if (written < run) {
            /* point i would pass 65535: start a datagram at this packet */
            bc_stream_close(enc);
            open_datagram(enc, table_id, info, next_flags);
            base = 0;
        }
    }
    enc->open_flags |= BC_STREAM_FLAG_END_OF_PACKET;
    enc->points_encoded += n;
    return BC_OK;
}
