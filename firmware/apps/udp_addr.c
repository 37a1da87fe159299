/* UDP endpoint text <-> sockaddr; socket set-up shared by beamcald and the floor stand-in. */
#define _GNU_SOURCE
#include "udp_addr.h"

#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/time.h>
#include <time.h>

#include "udp_offload.h"

void bcd_format_addr(const struct sockaddr *sa, char *out, size_t cap)
{
    char host[INET6_ADDRSTRLEN] = "?";
    if (sa->sa_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)sa;
        inet_ntop(AF_INET, &a->sin_addr, host, sizeof host);
        snprintf(out, cap, "%s:%u", host, ntohs(a->sin_port));
    } else if (sa->sa_family == AF_INET6) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)(const void *)sa;
        inet_ntop(AF_INET6, &a->sin6_addr, host, sizeof host);
        snprintf(out, cap, "[%s]:%u", host, ntohs(a->sin6_port));
    } else {
        snprintf(out, cap, "?");
    }
}

int bcd_parse_addr(const char *text, unsigned default_port, bcd_addr *out)
{
    char host[64];
    const char *port_text = NULL;
    memset(out, 0, sizeof *out);
    if (!text || !*text)
        return -1;
    if (text[0] == '[') {
        const char *end = strchr(text, ']');
        if (!end || (size_t)(end - text - 1) >= sizeof host)
            return -1;
        memcpy(host, text + 1, (size_t)(end - text - 1));
        host[end - text - 1] = 0;
        if (end[1] == ':')
            port_text = end + 2;
        else if (end[1] != 0)
            return -1;
    } else {
        const char *colon = strrchr(text, ':');
        size_t n = colon ? (size_t)(colon - text) : strlen(text);
        if (n >= sizeof host || (colon && strchr(text, ':') != colon))
            return -1;
        memcpy(host, text, n);
        host[n] = 0;
        if (colon)
            port_text = colon + 1;
    }
    unsigned long port = default_port;
    if (port_text) {
        char *e;
        port = strtoul(port_text, &e, 10);
        if (!*port_text || *e || port > 65535)
            return -1;
    }
    struct sockaddr_in *a4 = (struct sockaddr_in *)(void *)&out->ss;
    struct sockaddr_in6 *a6 = (struct sockaddr_in6 *)(void *)&out->ss;
    if (inet_pton(AF_INET, host, &a4->sin_addr) == 1) {
        a4->sin_family = AF_INET;
        a4->sin_port = htons((uint16_t)port);
        out->len = sizeof *a4;
    } else if (inet_pton(AF_INET6, host, &a6->sin6_addr) == 1) {
        a6->sin6_family = AF_INET6;
        a6->sin6_port = htons((uint16_t)port);
        out->len = sizeof *a6;
    } else {
        return -1;
    }
    bcd_format_addr((const struct sockaddr *)&out->ss, out->text, sizeof out->text);
    return 0;
}

unsigned bcd_port(const bcd_addr *a)
{
    if (a->ss.ss_family == AF_INET)
        return ntohs(((const struct sockaddr_in *)(const void *)&a->ss)->sin_port);
    if (a->ss.ss_family == AF_INET6)
        return ntohs(((const struct sockaddr_in6 *)(const void *)&a->ss)->sin6_port);
    return 0;
}

void bcd_set_port(bcd_addr *a, unsigned port)
{
    struct sockaddr *sa = (struct sockaddr *)&a->ss;
    if (sa->sa_family == AF_INET)
        ((struct sockaddr_in *)(void *)sa)->sin_port = htons((uint16_t)port);
    else
        ((struct sockaddr_in6 *)(void *)sa)->sin6_port = htons((uint16_t)port);
    bcd_format_addr(sa, a->text, sizeof a->text);
}

void bcd_udp_rx_options(int fd, unsigned rcvbuf_bytes, double timeout_s, int gro, bcd_rx_setup *out)
{
    memset(out, 0, sizeof *out);
    int one = 1, want = (int)rcvbuf_bytes;
    if (setsockopt(fd, SOL_SOCKET, SO_RCVBUFFORCE, &want, sizeof want) != 0)
        setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &want, sizeof want);
    socklen_t len = sizeof out->rcvbuf_bytes;
    getsockopt(fd, SOL_SOCKET, SO_RCVBUF, &out->rcvbuf_bytes, &len);
    if (setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one) != 0)
        out->timestamp_errno = errno;
    if (setsockopt(fd, SOL_SOCKET, SO_RXQ_OVFL, &one, sizeof one) != 0)
        out->ovfl_errno = errno;
    if (gro) {
        if (setsockopt(fd, SOL_UDP, UDP_GRO, &one, sizeof one) == 0)
            out->gro = 1;
        else
            out->gro_errno = errno;
    }
    struct timeval tv = {(time_t)timeout_s, (suseconds_t)((timeout_s - (double)(time_t)timeout_s) * 1e6)};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
}

void bcd_udp_tx_options(int fd, int sndbuf_bytes)
{
    if (setsockopt(fd, SOL_SOCKET, SO_SNDBUFFORCE, &sndbuf_bytes, sizeof sndbuf_bytes) != 0)
        setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &sndbuf_bytes, sizeof sndbuf_bytes);
}

void bcd_udp_rx_prepare(struct mmsghdr *msgs, struct iovec *iov, size_t first, size_t n, uint8_t *base,
                        size_t buffer_bytes, uint8_t *control, size_t control_bytes, struct sockaddr_storage *names)
{
    for (size_t i = first; i < n; i++) {
        iov[i].iov_base = base + i * buffer_bytes;
        iov[i].iov_len = buffer_bytes;
        struct msghdr *h = &msgs[i].msg_hdr;
        memset(h, 0, sizeof *h);
        h->msg_iov = &iov[i];
        h->msg_iovlen = 1;
        h->msg_control = control + i * control_bytes;
        h->msg_controllen = control_bytes;
        if (names) {
            h->msg_name = &names[i];
            h->msg_namelen = sizeof names[i];
        }
    }
}

void bcd_udp_rx_meta(struct msghdr *h, bcd_rx_meta *out)
{
    memset(out, 0, sizeof *out);
    for (struct cmsghdr *cm = CMSG_FIRSTHDR(h); cm; cm = CMSG_NXTHDR(h, cm)) {
        if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
            struct timespec ts;
            memcpy(&ts, CMSG_DATA(cm), sizeof ts);
            out->rx_ns = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
        } else if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SO_RXQ_OVFL) {
            memcpy(&out->ovfl, CMSG_DATA(cm), sizeof out->ovfl);
            out->have_ovfl = 1;
        } else if (cm->cmsg_level == SOL_UDP && cm->cmsg_type == UDP_GRO) {
            int s;
            memcpy(&s, CMSG_DATA(cm), sizeof s);
            out->segment = s > 0 ? (size_t)s : 0;
        }
    }
}

size_t bcd_udp_gso_messages(uint8_t *base, size_t slot_bytes, const uint32_t *lengths, size_t count,
                            size_t max_segments, struct mmsghdr *msgs, struct iovec *iov,
                            uint8_t (*control)[BCD_GSO_CONTROL_BYTES], uint32_t *dgrams, size_t cap)
{
    size_t nmsg = 0, i = 0;
    if (max_segments < 1)
        max_segments = 1;
    while (i < count && nmsg < cap) {
        size_t j = i, bytes = 0;
        while (j < count && j - i < max_segments) {
            bytes += lengths[j++];
            if (lengths[j - 1] != slot_bytes)
                break;  /* a short datagram ends a GSO group */
        }
        struct msghdr *h = &msgs[nmsg].msg_hdr;
        memset(h, 0, sizeof *h);
        iov[nmsg].iov_base = base + i * slot_bytes;
        iov[nmsg].iov_len = bytes;
        h->msg_iov = &iov[nmsg];
        h->msg_iovlen = 1;
        if (j - i > 1) {
            h->msg_control = control[nmsg];
            h->msg_controllen = BCD_GSO_CONTROL_BYTES;
            struct cmsghdr *cm = CMSG_FIRSTHDR(h);
            cm->cmsg_level = SOL_UDP;
            cm->cmsg_type = UDP_SEGMENT;
            cm->cmsg_len = CMSG_LEN(sizeof(uint16_t));
            uint16_t seg = (uint16_t)slot_bytes;
            memcpy(CMSG_DATA(cm), &seg, sizeof seg);
        }
        dgrams[nmsg] = (uint32_t)(j - i);
        nmsg++;
        i = j;
    }
    return nmsg;
}
