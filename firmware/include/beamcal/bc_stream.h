/* Corrected-point stream (protocol/point-stream.md): encoder into caller-owned datagram slots and
 * a validating decoder. No allocation, no syscalls. */
#ifndef BC_STREAM_H
#define BC_STREAM_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Decoder verdicts (a stream datagram is not a sensor packet, so it has its own reasons). */
/* bc_stream_decode and bc_stream_decode_header return a bc_status (BC_ERR_STREAM_*,
 * BC_ERR_NULL_ARGUMENT, BC_ERR_BUFFER_TOO_SMALL for a point array too small); text: bc_strerror. */

typedef struct bc_stream_header {
    uint8_t version_major, version_minor;
    uint16_t header_bytes;
    uint32_t sequence;
    uint32_t table_id;
    uint64_t receive_time_ns;
    uint32_t sensor_time_us;
    uint16_t point_count;
    uint8_t point_bytes;
    uint8_t flags;               /* BC_STREAM_FLAG_*; bits 2-4 the GPS status (1.1) */
    uint64_t sensor_time_ns;     /* 1.1: the resolved sensor time, ns since the epoch; 0 in 1.0 / unresolved */
} bc_stream_header;

typedef struct bc_stream_point {
    float x_m, y_m, z_m;
    uint8_t intensity;
    uint8_t laser_id;
    uint16_t time_offset_100ns;  /* after header.sensor_time_us */
} bc_stream_point;

/* Points a datagram of datagram_bytes holds; 0 if datagram_bytes is outside [64, 65507]. */
size_t bc_stream_points_per_datagram(size_t datagram_bytes);

/* Write the 48-byte v1.1 header (capacity >= 48) / read a v1.0 (32-byte) or v1.1 header. */
void bc_stream_write_header(const bc_stream_header *header, uint8_t out[BC_STREAM_HEADER_BYTES]);
BC_MUST_USE bc_status bc_stream_decode_header(const uint8_t *bytes, size_t length, bc_stream_header *header);

/* Validate a whole datagram and copy its points (header.point_count of them) to points[]. */
BC_MUST_USE bc_status bc_stream_decode(const uint8_t *bytes, size_t length, bc_stream_header *header,
                                  bc_stream_point *points, size_t capacity);

/* Packs the points of consecutive sensor packets into datagrams of exactly datagram_bytes
 * (the last one of a flush may be shorter). Datagram i occupies arena[i * datagram_bytes ...] and
 * has lengths[i] bytes, so full datagrams are contiguous (one UDP GSO send). A datagram is closed
 * when full, when the table id or the dual-return flag changes, before a time offset would pass
 * 65535, and by bc_stream_close(). All fields are private except through the functions. */
typedef struct bc_stream_encoder {
    uint8_t *arena;
    uint32_t *lengths;
    size_t slot_count;
    size_t datagram_bytes;
    size_t max_points;
    size_t done;                 /* closed datagrams in the arena */
    size_t open_points;          /* points in datagram `done`; 0 = none open */
    uint32_t next_sequence;
    uint32_t open_table_id;
    uint64_t open_receive_time_ns;
    uint32_t open_sensor_time_us;
    uint64_t open_sensor_time_ns;
    uint8_t open_flags;
    uint64_t datagrams_closed;   /* totals since init */
    uint64_t points_encoded;
} bc_stream_encoder;

/* arena: slot_count * datagram_bytes bytes; lengths: slot_count entries; both caller-owned. */
BC_MUST_USE bc_status bc_stream_encoder_init(bc_stream_encoder *enc, uint8_t *arena, uint32_t *lengths,
                                 size_t slot_count, size_t datagram_bytes, uint32_t first_sequence);

/* Free slots needed before bc_stream_encode_packet of n points can never overflow. */
size_t bc_stream_slots_needed(const bc_stream_encoder *enc, size_t n_points);
size_t bc_stream_free_slots(const bc_stream_encoder *enc);

/* Append the points[0 .. points->count) of one sensor packet. gps_timestamp_us is the packet's
 * GPS time, receive_time_ns its kernel receive time. BC_ERR_BUFFER_TOO_SMALL (and nothing
 * appended) if fewer than bc_stream_slots_needed() slots are free. */
BC_MUST_USE bc_status bc_stream_encode_packet(bc_stream_encoder *enc, const bc_points *points, uint32_t table_id,
                                  uint64_t receive_time_ns, uint32_t gps_timestamp_us, int dual_return);

/* One sensor packet's time and status for the header (1.1). */
typedef struct bc_stream_packet_info {
    uint64_t receive_time_ns;    /* kernel receive time (or capture time) */
    uint32_t gps_timestamp_us;   /* µs past the hour, as the sensor sent it */
    uint64_t sensor_time_ns;     /* that time resolved to ns since the epoch; 0 = not resolved */
    uint8_t gps_status;          /* BC_STREAM_GPS_STATUS_* */
    int time_jump;               /* the packet's time was re-resolved (a jump): starts a datagram */
    int dual_return;
} bc_stream_packet_info;

/* bc_stream_encode_packet with the 1.1 header fields. A datagram is also closed when the GPS
 * status changes, and before a packet with time_jump (which sets BC_STREAM_FLAG_TIME_JUMP in the
 * datagram it opens). */
BC_MUST_USE bc_status bc_stream_encode_packet_info(bc_stream_encoder *enc, const bc_points *points,
                                                   uint32_t table_id, const bc_stream_packet_info *info);

/* Close the open datagram, if any. */
void bc_stream_close(bc_stream_encoder *enc);

/* Forget the closed datagrams (after sending them); the sequence continues. Closes first. */
void bc_stream_reset(bc_stream_encoder *enc);

static inline uint8_t *bc_stream_datagram(const bc_stream_encoder *enc, size_t i)
{
    return enc->arena + i * enc->datagram_bytes;
}

#ifdef __cplusplus
}
#endif

#endif
