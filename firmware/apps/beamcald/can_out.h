/* beamcald CAN status channel (protocol/can-status.md): one publish cycle of the four
 * BEAMCAL_* frames per --can-interval, via SocketCAN or the Unix-datagram test transport. */
#ifndef BCD_CAN_OUT_H
#define BCD_CAN_OUT_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_can.h"
#include "beamcal/bc_can_socketcan.h"
#include "stats.h"

#define BCD_CAN_UNIX_PREFIX "unix:"
#define BCD_CAN_INPUT_TIMEOUT_NS 1000000000u  /* no sensor packet for longer: state error */

typedef struct bcd_can {
    bc_can_socketcan sock;
    bc_can_transport tx;
    bcd_counters prev;          /* totals at the previous cycle (deltas) */
    bcd_latency lat;            /* latencies since the previous cycle */
    uint64_t last_publish_ns, last_input_ns, packets_seen;
    uint8_t counter;
    int seen_input;
    int reload_refused;
    char unix_path[108];        /* the test transport's socket: reconnected after a cycle that failed */
} bcd_can;

/* spec: an interface name ("can0") or "unix:PATH" (a bound AF_UNIX datagram socket receiving each
 * frame as a 16-byte Linux struct can_frame). 0 on success; -1 with a one-line reason in msg. */
int bcd_can_open(bcd_can *can, const char *spec, uint64_t now_ns, char *msg, size_t cap);

/* Called from housekeeping: notes input and publishes a cycle when interval_ns has passed.
 * Frames not sent are added to c->can_send_errors; never blocks. */
void bcd_can_tick(bcd_can *can, bcd_counters *c, uint64_t now_ns, uint64_t interval_ns,
                  double uptime_s, uint32_t table_id, uint8_t gps_status);

/* State of the interval from counter deltas (exposed for clarity of the rules). */
bc_can_state bcd_can_state(const bcd_can *can, const bcd_counters *c, uint64_t now_ns);

void bcd_can_close(bcd_can *can);

#endif
