/* Sensor time done right: the HDL-64E S2 stamps each packet with µs past the top of the hour
 * (protocol/sensor-packet.md, byte 1200). beamcald resolves the hour against a reference clock
 * (the kernel receive time, CLOCK_REALTIME, on the network; the capture time in --pcap replay),
 * follows the sensor's own clock across the top of the hour from packet to packet (so the
 * resolved times stay monotonic when the host clock is a little off), counts a time jump when a
 * step of the sensor time disagrees with the step of the reference by more than 100 ms (then it
 * re-resolves against the reference), and reads the GPS status byte of the status rotation
 * ('G': 0 none, 'P' PPS only, 'V' NMEA only, 'A' both). */
#ifndef BCD_GPS_TIME_H
#define BCD_GPS_TIME_H

#include <stdint.h>

#define BCD_HOUR_NS 3600000000000ull
#define BCD_TIME_JUMP_NS 100000000ull       /* a step disagreeing with the reference by more */

/* GPS status as reported (stats JSON names, CAN and stream codes: protocol/point-stream.md) */
typedef enum bcd_gps_status {
    BCD_GPS_UNKNOWN = 0,   /* no 'G' status byte seen yet */
    BCD_GPS_NONE = 1,      /* value 0 */
    BCD_GPS_PPS = 2,       /* 'P' */
    BCD_GPS_NMEA = 3,      /* 'V' */
    BCD_GPS_LOCKED = 4,    /* 'A': PPS and NMEA, the time is GPS time */
    BCD_GPS_INVALID = 5    /* any other value */
} bcd_gps_status;

typedef struct bcd_gps_time {
    int have;
    uint32_t last_us;            /* last packet's µs past the hour */
    uint64_t last_ref_ns;        /* its reference time */
    uint64_t last_abs_ns;        /* its resolved time, ns since the Unix epoch */
    uint64_t first_abs_ns;
    int64_t offset_ns;           /* resolved sensor time minus reference, last packet */
    uint64_t jumps;              /* time jumps (re-resolutions after a disagreeing step) */
    uint64_t backward_steps;     /* small steps back (reordered datagrams), not jumps */
    uint64_t hour_rollovers;     /* top-of-hour crossings followed */
    bcd_gps_status status;
    uint64_t status_bytes;       /* 'G' bytes seen */
} bcd_gps_time;

/* The hour of ref_ns that puts µs-past-the-hour gps_us closest to it (±30 min). */
uint64_t bcd_gps_resolve_closest(uint32_t gps_us, uint64_t ref_ns);
/* Resolve one packet's time; returns ns since the epoch. */
uint64_t bcd_gps_time_update(bcd_gps_time *g, uint32_t gps_us, uint64_t ref_ns);
/* Status rotation bytes 1204/1205 of a valid packet. */
void bcd_gps_status_update(bcd_gps_time *g, uint8_t status_type, uint8_t status_value);
const char *bcd_gps_status_name(bcd_gps_status s);

#endif
