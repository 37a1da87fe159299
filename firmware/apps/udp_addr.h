/* UDP endpoint text <-> sockaddr (beamcald, beamcal-replay), and the receive/send socket set-up,
 * control-message parsing and GSO grouping that beamcald and the pipeline benchmark's floor
 * stand-in share, so that the floor measures exactly the daemon's network path. */
#ifndef BEAMCAL_UDP_ADDR_H
#define BEAMCAL_UDP_ADDR_H

#include <stddef.h>
#include <stdint.h>
#include <sys/socket.h>

typedef struct bcd_addr {
    struct sockaddr_storage ss;
    socklen_t len;
    char text[80];       /* as bcd_format_addr prints it */
} bcd_addr;

/* Parse "A.B.C.D:PORT", "[v6]:PORT" (and "HOST" with default_port if no colon). 0 on success. */
int bcd_parse_addr(const char *text, unsigned default_port, bcd_addr *out);
void bcd_format_addr(const struct sockaddr *sa, char *out, size_t cap);
/* The port of an IPv4/IPv6 address (host order; 0 for other families), and setting it (text too). */
unsigned bcd_port(const bcd_addr *a);
void bcd_set_port(bcd_addr *a, unsigned port);

/* Receive socket options: buffer (SO_RCVBUFFORCE, else SO_RCVBUF), SO_TIMESTAMPNS, SO_RXQ_OVFL,
 * SO_RCVTIMEO, and UDP_GRO if gro. What took effect, and the errno of each option that did not. */
typedef struct bcd_rx_setup {
    int rcvbuf_bytes;            /* effective, as getsockopt reports it */
    int timestamp_errno, ovfl_errno;
    int gro;                     /* UDP_GRO on */
    int gro_errno;               /* why not (0: not asked for) */
} bcd_rx_setup;
void bcd_udp_rx_options(int fd, unsigned rcvbuf_bytes, double timeout_s, int gro, bcd_rx_setup *out);
/* Send buffer: SO_SNDBUFFORCE, else SO_SNDBUF. */
void bcd_udp_tx_options(int fd, int sndbuf_bytes);

/* Ready msgs[first, n) for recvmmsg: message i receives into iov[i] (base + i * buffer_bytes), its
 * control messages into control + i * control_bytes, and the sender's address into names[i] (if
 * names is not NULL). */
void bcd_udp_rx_prepare(struct mmsghdr *msgs, struct iovec *iov, size_t first, size_t n, uint8_t *base,
                        size_t buffer_bytes, uint8_t *control, size_t control_bytes, struct sockaddr_storage *names);

/* What the kernel said about one received message. */
typedef struct bcd_rx_meta {
    uint64_t rx_ns;              /* SCM_TIMESTAMPNS; 0 if absent */
    uint32_t ovfl;               /* SO_RXQ_OVFL: the socket's cumulative drop count */
    int have_ovfl;
    size_t segment;              /* UDP_GRO segment size (0: a single datagram) */
} bcd_rx_meta;
void bcd_udp_rx_meta(struct msghdr *h, bcd_rx_meta *out);

#define BCD_GSO_CONTROL_BYTES CMSG_SPACE(sizeof(uint16_t))
/* Messages for count datagrams stored slot_bytes apart from base (lengths[i] each): groups of up to
 * max_segments full datagrams sent as one UDP_SEGMENT message (a short datagram ends a group), at
 * most cap messages. dgrams[m]: datagrams in message m. Returns the number of messages. */
size_t bcd_udp_gso_messages(uint8_t *base, size_t slot_bytes, const uint32_t *lengths, size_t count,
                            size_t max_segments, struct mmsghdr *msgs, struct iovec *iov,
                            uint8_t (*control)[BCD_GSO_CONTROL_BYTES], uint32_t *dgrams, size_t cap);

#endif
