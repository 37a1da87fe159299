/* UDP endpoint text <-> sockaddr, shared by beamcald and beamcal-replay. */
#ifndef BEAMCAL_UDP_ADDR_H
#define BEAMCAL_UDP_ADDR_H

#include <stddef.h>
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

#endif
