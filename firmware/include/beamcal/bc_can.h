/* CAN status channel: beamcald health as the four 8-byte frames of protocol/beamcal.dbc
 * (spec: protocol/can-status.md). Pure encoding plus a transport seam; no allocation, no syscalls. */
#ifndef BC_CAN_H
#define BC_CAN_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_can_ids.h"
#include "beamcal/bc_error.h"

#ifdef __cplusplus
extern "C" {
#endif

/* One classic CAN frame: 11-bit id, dlc bytes of data (always 8 for beamcal). */
typedef struct bc_can_frame {
    uint32_t id;
    uint8_t dlc;
    uint8_t data[8];
} bc_can_frame;

typedef enum bc_can_state {
    BC_CAN_STATE_STARTING = BC_CAN_STATUS_STATE_VALUE_STARTING,
    BC_CAN_STATE_RUNNING = BC_CAN_STATUS_STATE_VALUE_RUNNING,
    BC_CAN_STATE_DEGRADED = BC_CAN_STATUS_STATE_VALUE_DEGRADED,
    BC_CAN_STATE_ERROR = BC_CAN_STATUS_STATE_VALUE_ERROR
} bc_can_state;

/* Plain data filled by the daemon once per publish interval. Every value saturates at the DBC
 * maximum; negative values and NaN are sent as 0; an unknown state is sent as BC_CAN_STATE_ERROR. */
typedef struct bc_can_status {
    bc_can_state state;
    bool reload_refused;        /* the most recent table reload was refused */
    uint32_t table_id;          /* CRC-32 of the active .bcal */
    double uptime_s;
    double packet_rate_hz;      /* sensor data packets received per second */
    double points_rate_per_s;   /* corrected points forwarded per second (sent in kpts/s) */
    double rpm;
    /* increases of the daemon's totals since the previous publish cycle */
    uint64_t kernel_drops;
    uint64_t malformed_packets;
    uint64_t rotation_gaps;
    uint64_t send_errors;
    double latency_p50_us;
    double latency_p99_us;
    uint8_t gps_status;         /* 1.1: 0 unknown, 1 none, 2 PPS, 3 NMEA, 4 locked, 5 invalid (as the point stream) */
    uint64_t time_jumps;        /* 1.1: sensor time jumps since the previous cycle */
    uint8_t counter;            /* rolling counter of the cycle; only the low 4 bits are sent */
} bc_can_status;

/* Writes the BC_CAN_FRAME_COUNT frames of one publish cycle, in id order, into frames[0..].
 * BC_ERR_NULL_ARGUMENT / BC_ERR_BUFFER_TOO_SMALL (capacity < BC_CAN_FRAME_COUNT) leave *count = 0. */
BC_MUST_USE bc_status bc_can_encode_status(const bc_can_status *status, bc_can_frame frames[], size_t capacity,
                               size_t *count);

/* CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF) of size bytes. */
uint8_t bc_can_crc8(const uint8_t *bytes, size_t size);

/* The frame checksum: CRC-8 over id low byte, id high byte, data[0..6]. */
uint8_t bc_can_frame_crc(uint32_t id, const uint8_t data[8]);

/* Where frames go. send must not block; it returns BC_OK or an error for a frame not sent. */
typedef struct bc_can_transport {
    bc_status (*send)(void *context, const bc_can_frame *frame);
    void *context;
} bc_can_transport;

/* Encodes one cycle and hands every frame to the transport (a failed frame does not stop the
 * others). Returns how many frames were not sent: 0 on success, BC_CAN_FRAME_COUNT if an argument
 * is NULL. Add the result to a send-error counter. */
size_t bc_can_publish(const bc_can_transport *transport, const bc_can_status *status);

#ifdef __cplusplus
}
#endif

#endif
