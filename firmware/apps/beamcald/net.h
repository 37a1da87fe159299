/* beamcald network I/O: batched receive with kernel timestamps and drop counts, batched/GSO send. */
#ifndef BCD_NET_H
#define BCD_NET_H

#include <stddef.h>
#include <stdint.h>
#include <sys/socket.h>

#include "beamcal/bc_stream.h"
#include "options.h"
#include "stats.h"

#define BCD_MAX_BATCH 256u
#define BCD_CONTROL_BYTES 128u

typedef struct bcd_rx {
    int fd;
    unsigned batch;
    size_t buffer_bytes;         /* per message: 2048, or 65536 with GRO */
    uint8_t *buffers;
    struct mmsghdr msgs[BCD_MAX_BATCH];
    struct iovec iov[BCD_MAX_BATCH];
    uint8_t control[BCD_MAX_BATCH][BCD_CONTROL_BYTES];
    uint32_t last_ovfl;          /* SO_RXQ_OVFL is cumulative per socket */
    int have_ovfl;
    int rcvbuf_bytes;            /* effective, as reported by getsockopt */
    int gro;                     /* UDP_GRO took effect (asked for and the kernel has it) */
    uint64_t last_rx_ns, interval_ns;  /* kernel time of the last datagram, smoothed arrival interval */
    uint64_t waits;              /* bounded waits taken by bcd_rx_recv_batch */
    int have_source;             /* --source: connected to it; anything else is counted, dropped */
    struct sockaddr_storage source;  /* in the socket's family (IPv4 as v4-mapped on [::]) */
    struct sockaddr_storage names[BCD_MAX_BATCH];
} bcd_rx;

/* One received message after recv: data, length, kernel time, GRO segment size (0: single). */
typedef struct bcd_rx_msg {
    const uint8_t *data;
    size_t length;
    uint64_t rx_ns;
    size_t segment;
} bcd_rx_msg;

/* source: NULL, or only datagrams from it (its port 0: any port). The socket then joins a
 * SO_REUSEPORT group and is connected to the source, so that several daemons can bind one port and
 * the kernel hands each the datagrams of its own sensor (a connected socket wins the lookup). */
/* multicast_ifindex: the interface a multicast listen address is joined on (0: the routing table). */
int bcd_rx_open(bcd_rx *rx, const bcd_addr *addr, unsigned batch, int gro, unsigned rcvbuf_bytes,
                double timeout_s, const bcd_addr *source, unsigned multicast_ifindex);
void bcd_rx_close(bcd_rx *rx);
/* Receive up to rx->batch datagrams; blocks until one arrives or the timeout (returns 0), or a
 * signal (returns 0). flags: MSG_WAITFORONE or MSG_DONTWAIT. Fills out[]; kernel drops into c;
 * with a source filter, datagrams from elsewhere are counted in c->source_mismatch and left out. */
int bcd_rx_recv(bcd_rx *rx, int flags, bcd_rx_msg *out, bcd_counters *c);
/* The main loop's receive: block for the first datagram, take what is queued (MSG_WAITFORONE); then,
 * if max_wait_us and the smoothed arrival interval is at most half of it, sleep until max_wait_us
 * after the first datagram's kernel time and take what arrived meanwhile (MSG_DONTWAIT), so that a
 * wake-up serves several datagrams without delaying any by more than max_wait_us. */
int bcd_rx_recv_batch(bcd_rx *rx, unsigned max_wait_us, bcd_rx_msg *out, bcd_counters *c);

typedef struct bcd_tx_dest {
    int fd;
    int family;
    bcd_addr addr;
    int gso;                     /* UDP_SEGMENT usable on this socket */
    uint64_t errors;
} bcd_tx_dest;

typedef struct bcd_tx {
    bcd_tx_dest dest[BCD_MAX_FORWARD];
    size_t count;
    size_t max_segments;         /* datagrams per GSO send */
    struct mmsghdr msgs[BCD_MAX_BATCH];
    struct iovec iov[BCD_MAX_BATCH];
    uint8_t control[BCD_MAX_BATCH][BCD_GSO_CONTROL_BYTES];
    uint32_t points[BCD_MAX_BATCH];   /* points in each message */
    uint32_t dgrams[BCD_MAX_BATCH];   /* datagrams in each message */
} bcd_tx;

/* Open one connected UDP socket per destination (port overridden if port != 0). */
int bcd_tx_open(bcd_tx *tx, const bcd_addr *dests, size_t count, unsigned port_override, int gso,
                size_t datagram_bytes, unsigned multicast_ttl, unsigned multicast_ifindex);
void bcd_tx_close(bcd_tx *tx);
/* Send every closed datagram of enc to every destination; account in c. */
void bcd_tx_send_stream(bcd_tx *tx, const bc_stream_encoder *enc, bcd_counters *c);
/* Send raw datagrams (position packets) untouched; returns datagrams sent over all destinations. */
size_t bcd_tx_send_raw(bcd_tx *tx, const bcd_rx_msg *msgs, size_t n, uint64_t *errors);

#endif
