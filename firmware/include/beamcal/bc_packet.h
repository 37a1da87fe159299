/* HDL-64E S2 data packet (protocol/sensor-packet.md): validation and decoding to arrays. */
#ifndef BC_PACKET_H
#define BC_PACKET_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_error.h"
#include "beamcal/bc_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

/* One decoded packet as structure of arrays, BC_PKT_POINTS_PER_PACKET slots in wire order
 * (block-major). Slot i is block i/32, position i%32. range_raw == 0 means no return. */
typedef struct bc_decoded_packet {
    uint16_t range_raw[BC_PKT_POINTS_PER_PACKET];     /* [2 mm] */
    uint16_t azimuth_cdeg[BC_PKT_POINTS_PER_PACKET];  /* encoder angle epsilon [0.01 deg], 0..35999 */
    /* the interpolated angle's fraction phi [0.01 deg], |phi| <= 0.5 + 2^-7: the firing angle
     * without the 0.01 deg rounding is epsilon + phi (protocol/sensor-packet.md); the kernel
     * uses it unless set to BC_AZIMUTH_ROUNDED (bc_correct.h) */
    float azimuth_frac[BC_PKT_POINTS_PER_PACKET];
    uint16_t time_offset_100ns[BC_PKT_POINTS_PER_PACKET]; /* firing time t(b, j) [0.1 us] */
    uint8_t intensity[BC_PKT_POINTS_PER_PACKET];
    uint8_t laser_id[BC_PKT_POINTS_PER_PACKET];       /* 0..63 */
    uint8_t emit[BC_PKT_POINTS_PER_PACKET];           /* 1 if this slot is a point */
    uint32_t gps_timestamp_us;
    uint8_t status_type, status_value;
    uint8_t dual_return;
    uint16_t no_return_count;                         /* slots with range 0 (or duplicate dual) */
    uint16_t dual_duplicate_count;   /* of those: last returns equal to the strongest (not emitted) */
    uint16_t block_rotation[BC_PKT_BLOCK_COUNT];      /* raw rotation of each block [0.01 deg] */
} bc_decoded_packet;
/* Invariants after BC_OK: laser_id[i] == i % 64 (banks alternate upper, lower); emit[i] == 0
 * exactly for range 0 and dual duplicates; azimuth_cdeg < 36000. */

/* Validate (length, block ids, rotations) and decode; never reads past length. */
BC_MUST_USE bc_status bc_packet_decode(const uint8_t *bytes, size_t length, bc_decoded_packet *out);

/* Only the checks of bc_packet_decode (length, block ids, rotations), no decoding. */
BC_MUST_USE bc_status bc_packet_validate(const uint8_t *bytes, size_t length);

/* The encoder angle rule of protocol/sensor-packet.md for one firing: block rotation, packet
 * rotation rate [0.01 deg/s] and in-column firing offset dt [s], all binary32. */
uint16_t bc_packet_encoder_angle(uint16_t rotation, float rate, float dt_s);
/* The same, and the fraction phi of the unrounded angle epsilon + phi in *frac (may be NULL). */
uint16_t bc_packet_encoder_angle_frac(uint16_t rotation, float rate, float dt_s, float *frac);

#ifdef __cplusplus
}
#endif

#endif
