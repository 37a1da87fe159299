/* Private: the decoding core shared by bc_packet_decode and the fast path of
 * bc_correct_packet (validates; fills range, epsilon, intensity; counts zero ranges). */
#ifndef BC_PACKET_INTERNAL_H
#define BC_PACKET_INTERNAL_H

#include "beamcal/bc_packet.h"

/* Arrays of BC_PKT_POINTS_PER_PACKET; block_rotation (12) may be NULL. */
bc_status bc_packet_decode_core(const uint8_t *bytes, size_t length, uint16_t *range_raw,
                                uint16_t *azimuth_cdeg, uint8_t *intensity_out,
                                uint16_t *block_rotation, unsigned *zero_count, int *dual_return);

/* emit[i] = range != 0, minus the dual-return duplicates; returns the number of duplicates. */
unsigned bc_packet_emit(const uint16_t *range_raw, int dual, uint8_t *emit);

#endif
