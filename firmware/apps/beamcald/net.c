/* beamcald network I/O. */
#define _GNU_SOURCE
#include "net.h"
#include "notify.h"

#include <errno.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

#include "udp_offload.h"


/* The source in the family of the receive socket: an IPv4 source on an IPv6 socket is v4-mapped. */
static int source_for_socket(const bcd_addr *src, int family, struct sockaddr_storage *out, socklen_t *len)
{
    memset(out, 0, sizeof *out);
    if (src->ss.ss_family == family) {
        memcpy(out, &src->ss, src->len);
        *len = src->len;
        return 0;
    }
    if (src->ss.ss_family == AF_INET && family == AF_INET6) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)&src->ss;
        struct sockaddr_in6 *m = (struct sockaddr_in6 *)(void *)out;
        m->sin6_family = AF_INET6;
        m->sin6_port = a->sin_port;
        m->sin6_addr.s6_addr[10] = 0xff;
        m->sin6_addr.s6_addr[11] = 0xff;
        memcpy(&m->sin6_addr.s6_addr[12], &a->sin_addr, 4);
        *len = sizeof *m;
        return 0;
    }
    return -1;
}

/* 1 if the datagram's sender (name) is the source: same address, and same port unless it is 0. */
static int from_source(const struct sockaddr_storage *want, const struct sockaddr_storage *name)
{
    if (want->ss_family != name->ss_family)
        return 0;
    if (want->ss_family == AF_INET) {
        const struct sockaddr_in *w = (const struct sockaddr_in *)(const void *)want;
        const struct sockaddr_in *n = (const struct sockaddr_in *)(const void *)name;
        return w->sin_addr.s_addr == n->sin_addr.s_addr && (!w->sin_port || w->sin_port == n->sin_port);
    }
    const struct sockaddr_in6 *w = (const struct sockaddr_in6 *)(const void *)want;
    const struct sockaddr_in6 *n = (const struct sockaddr_in6 *)(const void *)name;
    return memcmp(&w->sin6_addr, &n->sin6_addr, sizeof w->sin6_addr) == 0 &&
           (!w->sin6_port || w->sin6_port == n->sin6_port);
}

int bcd_rx_open(bcd_rx *rx, const bcd_addr *addr, unsigned batch, int gro, unsigned rcvbuf_bytes,
                double timeout_s, const bcd_addr *source, unsigned multicast_ifindex)
{
    memset(rx, 0, sizeof *rx);
    rx->fd = -1;
    rx->batch = batch > BCD_MAX_BATCH ? BCD_MAX_BATCH : (batch ? batch : 1);
    rx->buffer_bytes = gro ? 65536u : 2048u;
    rx->buffers = aligned_alloc(64, rx->buffer_bytes * rx->batch);
    if (!rx->buffers)
        return -1;
    memset(rx->buffers, 0, rx->buffer_bytes * rx->batch);
    const struct sockaddr *sa = (const struct sockaddr *)&addr->ss;
    int fd = socket(sa->sa_family, SOCK_DGRAM | SOCK_CLOEXEC, IPPROTO_UDP);
    if (fd < 0) {
        bcd_log(LOG_ERR, "beamcald: socket: %s\n", strerror(errno));
        return -1;
    }
    rx->fd = fd;
    int one = 1;
    /* Only a multicast group may be shared: with SO_REUSEADDR on a unicast port a second daemon
     * would bind without error and silently take all of this one's traffic. */
    const int multicast =
        (sa->sa_family == AF_INET &&
         IN_MULTICAST(ntohl(((const struct sockaddr_in *)(const void *)sa)->sin_addr.s_addr))) ||
        (sa->sa_family == AF_INET6 &&
         IN6_IS_ADDR_MULTICAST(&((const struct sockaddr_in6 *)(const void *)sa)->sin6_addr));
    if (multicast)
        setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    socklen_t source_len = 0;
    if (source) {
        if (source_for_socket(source, sa->sa_family, &rx->source, &source_len) != 0) {
            bcd_log(LOG_ERR, "beamcald: --source %s cannot reach a socket listening on %s\n", source->text,
                    addr->text);
            return -1;
        }
        rx->have_source = 1;
        /* every daemon of the group filters by its own source; same uid required by the kernel */
        if (setsockopt(fd, SOL_SOCKET, SO_REUSEPORT, &one, sizeof one) != 0)
            bcd_log(LOG_WARNING, "beamcald: SO_REUSEPORT: %s\n", strerror(errno));
    }
    if (sa->sa_family == AF_INET6) {
        int zero = 0;  /* [::] also receives IPv4 */
        setsockopt(fd, IPPROTO_IPV6, IPV6_V6ONLY, &zero, sizeof zero);
    }
    int want = (int)rcvbuf_bytes;
    if (setsockopt(fd, SOL_SOCKET, SO_RCVBUFFORCE, &want, sizeof want) != 0)
        setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &want, sizeof want);
    socklen_t len = sizeof rx->rcvbuf_bytes;
    getsockopt(fd, SOL_SOCKET, SO_RCVBUF, &rx->rcvbuf_bytes, &len);
    if (setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one) != 0)
        bcd_log(LOG_WARNING, "beamcald: SO_TIMESTAMPNS: %s (latency uses user time)\n", strerror(errno));
    if (setsockopt(fd, SOL_SOCKET, SO_RXQ_OVFL, &one, sizeof one) != 0)
        bcd_log(LOG_WARNING, "beamcald: SO_RXQ_OVFL: %s (kernel drops not counted)\n", strerror(errno));
    if (gro && setsockopt(fd, SOL_UDP, UDP_GRO, &one, sizeof one) != 0)
        bcd_log(LOG_WARNING, "beamcald: UDP_GRO: %s (single receives)\n", strerror(errno));
    struct timeval tv = {(time_t)timeout_s, (suseconds_t)((timeout_s - (double)(time_t)timeout_s) * 1e6)};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    /* multicast group as listen address: join it on any interface */
    if (sa->sa_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)sa;
        if (IN_MULTICAST(ntohl(a->sin_addr.s_addr))) {
            struct ip_mreqn m = {.imr_multiaddr = a->sin_addr, .imr_ifindex = (int)multicast_ifindex};
            if (setsockopt(fd, IPPROTO_IP, IP_ADD_MEMBERSHIP, &m, sizeof m) != 0)
                bcd_log(LOG_WARNING, "beamcald: join %s: %s\n", addr->text, strerror(errno));
        }
    } else if (sa->sa_family == AF_INET6) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)(const void *)sa;
        if (IN6_IS_ADDR_MULTICAST(&a->sin6_addr)) {
            struct ipv6_mreq m = {.ipv6mr_multiaddr = a->sin6_addr, .ipv6mr_interface = multicast_ifindex};
            if (setsockopt(fd, IPPROTO_IPV6, IPV6_JOIN_GROUP, &m, sizeof m) != 0)
                bcd_log(LOG_WARNING, "beamcald: join %s: %s\n", addr->text, strerror(errno));
        }
    }
    if (bind(fd, sa, addr->len) != 0) {
        bcd_log(LOG_ERR, "beamcald: bind %s: %s\n", addr->text, strerror(errno));
        return -1;
    }
    if (rx->have_source && connect(fd, (const struct sockaddr *)&rx->source, source_len) != 0) {
        bcd_log(LOG_ERR, "beamcald: --source %s: connect: %s\n", source->text, strerror(errno));
        return -1;
    }
    for (unsigned i = 0; i < rx->batch; i++) {
        rx->iov[i].iov_base = rx->buffers + i * rx->buffer_bytes;
        rx->iov[i].iov_len = rx->buffer_bytes;
    }
    return 0;
}

void bcd_rx_close(bcd_rx *rx)
{
    if (rx->fd >= 0)
        close(rx->fd);
    free(rx->buffers);
    rx->fd = -1;
    rx->buffers = NULL;
}

int bcd_rx_recv(bcd_rx *rx, int flags, bcd_rx_msg *out, bcd_counters *c)
{
    for (unsigned i = 0; i < rx->batch; i++) {
        struct msghdr *h = &rx->msgs[i].msg_hdr;
        memset(h, 0, sizeof *h);
        h->msg_iov = &rx->iov[i];
        h->msg_iovlen = 1;
        h->msg_control = rx->control[i];
        h->msg_controllen = BCD_CONTROL_BYTES;
        if (rx->have_source) {
            h->msg_name = &rx->names[i];
            h->msg_namelen = sizeof rx->names[i];
        }
    }
    int n = recvmmsg(rx->fd, rx->msgs, rx->batch, flags, NULL);
    if (n <= 0)
        return 0;
    int kept = 0;
    for (int i = 0; i < n; i++) {
        struct msghdr *h = &rx->msgs[i].msg_hdr;
        /* queued between bind and connect, or a multicast copy: not this daemon's sensor */
        int foreign = rx->have_source && !from_source(&rx->source, &rx->names[i]);
        bcd_rx_msg *m = &out[kept];
        m->data = rx->iov[i].iov_base;
        m->length = rx->msgs[i].msg_len;
        if (h->msg_flags & MSG_TRUNC)
            m->length = rx->buffer_bytes;  /* longer than any valid datagram: counted bad_length */
        m->rx_ns = 0;
        m->segment = 0;
        for (struct cmsghdr *cm = CMSG_FIRSTHDR(h); cm; cm = CMSG_NXTHDR(h, cm)) {
            if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(cm), sizeof ts);
                m->rx_ns = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
            } else if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SO_RXQ_OVFL) {
                uint32_t v;
                memcpy(&v, CMSG_DATA(cm), sizeof v);
                if (rx->have_ovfl)
                    c->kernel_drops += (uint32_t)(v - rx->last_ovfl);
                else
                    c->kernel_drops += v;
                rx->last_ovfl = v;
                rx->have_ovfl = 1;
            } else if (cm->cmsg_level == SOL_UDP && cm->cmsg_type == UDP_GRO) {
                int s;
                memcpy(&s, CMSG_DATA(cm), sizeof s);
                m->segment = s > 0 ? (size_t)s : 0;
            }
        }
        if (m->rx_ns == 0) {
            struct timespec ts;
            clock_gettime(CLOCK_REALTIME, &ts);
            m->rx_ns = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
        }
        if (foreign)
            c->source_mismatch++;  /* after the cmsg loop: its SO_RXQ_OVFL still counts */
        else
            kept++;
    }
    return kept;
}

int bcd_tx_open(bcd_tx *tx, const bcd_addr *dests, size_t count, unsigned port_override, int gso,
                size_t datagram_bytes, unsigned multicast_ttl, unsigned multicast_ifindex)
{
    memset(tx, 0, sizeof *tx);
    size_t max_seg = datagram_bytes ? 65000u / datagram_bytes : 1;
    if (max_seg > 64)
        max_seg = 64;
    if (max_seg < 2)
        gso = 0;
    tx->max_segments = gso ? max_seg : 1;
    for (size_t i = 0; i < count; i++) {
        bcd_tx_dest *d = &tx->dest[i];
        d->addr = dests[i];
        struct sockaddr *sa = (struct sockaddr *)&d->addr.ss;
        if (port_override)
            bcd_set_port(&d->addr, port_override);
        d->family = sa->sa_family;
        d->fd = socket(sa->sa_family, SOCK_DGRAM | SOCK_CLOEXEC, IPPROTO_UDP);
        if (d->fd < 0) {
            bcd_log(LOG_ERR, "beamcald: socket for %s: %s\n", d->addr.text, strerror(errno));
            return -1;
        }
        tx->count = i + 1;
        int sndbuf = 4 << 20;
        if (setsockopt(d->fd, SOL_SOCKET, SO_SNDBUFFORCE, &sndbuf, sizeof sndbuf) != 0)
            setsockopt(d->fd, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
        int ttl = (int)multicast_ttl, one = 1;
        int ifindex = (int)multicast_ifindex;
        if (sa->sa_family == AF_INET) {
            setsockopt(d->fd, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof ttl);
            setsockopt(d->fd, IPPROTO_IP, IP_MULTICAST_LOOP, &one, sizeof one);
            struct ip_mreqn m = {.imr_ifindex = ifindex};
            if (ifindex && setsockopt(d->fd, IPPROTO_IP, IP_MULTICAST_IF, &m, sizeof m) != 0)
                bcd_log(LOG_WARNING, "beamcald: IP_MULTICAST_IF for %s: %s\n", d->addr.text, strerror(errno));
        } else {
            setsockopt(d->fd, IPPROTO_IPV6, IPV6_MULTICAST_HOPS, &ttl, sizeof ttl);
            setsockopt(d->fd, IPPROTO_IPV6, IPV6_MULTICAST_LOOP, &one, sizeof one);
            if (ifindex && setsockopt(d->fd, IPPROTO_IPV6, IPV6_MULTICAST_IF, &ifindex, sizeof ifindex) != 0)
                bcd_log(LOG_WARNING, "beamcald: IPV6_MULTICAST_IF for %s: %s\n", d->addr.text, strerror(errno));
        }
        if (connect(d->fd, sa, d->addr.len) != 0) {
            bcd_log(LOG_ERR, "beamcald: connect %s: %s\n", d->addr.text, strerror(errno));
            return -1;
        }
        d->gso = gso;
    }
    return 0;
}

void bcd_tx_close(bcd_tx *tx)
{
    for (size_t i = 0; i < tx->count; i++)
        if (tx->dest[i].fd >= 0)
            close(tx->dest[i].fd);
    tx->count = 0;
}

/* Build messages for slots [0, enc->done): GSO groups of full datagrams (last may be short). */
static size_t build_messages(bcd_tx *tx, const bc_stream_encoder *enc, int gso)
{
    size_t nmsg = 0, i = 0;
    size_t max_seg = gso ? tx->max_segments : 1;
    while (i < enc->done && nmsg < BCD_MAX_BATCH) {
        size_t j = i, bytes = 0, points = 0;
        while (j < enc->done && j - i < max_seg) {
            bytes += enc->lengths[j];
            points += (enc->lengths[j] - BC_STREAM_HEADER_BYTES) / BC_STREAM_POINT_BYTES;
            j++;
            if (enc->lengths[j - 1] != enc->datagram_bytes)
                break;  /* a short datagram ends a GSO group */
        }
        struct msghdr *h = &tx->msgs[nmsg].msg_hdr;
        memset(h, 0, sizeof *h);
        tx->iov[nmsg].iov_base = bc_stream_datagram(enc, i);
        tx->iov[nmsg].iov_len = bytes;
        h->msg_iov = &tx->iov[nmsg];
        h->msg_iovlen = 1;
        if (j - i > 1) {
            h->msg_control = tx->control[nmsg];
            h->msg_controllen = CMSG_SPACE(sizeof(uint16_t));
            struct cmsghdr *cm = CMSG_FIRSTHDR(h);
            cm->cmsg_level = SOL_UDP;
            cm->cmsg_type = UDP_SEGMENT;
            cm->cmsg_len = CMSG_LEN(sizeof(uint16_t));
            uint16_t seg = (uint16_t)enc->datagram_bytes;
            memcpy(CMSG_DATA(cm), &seg, sizeof seg);
        }
        tx->points[nmsg] = (uint32_t)points;
        tx->dgrams[nmsg] = (uint32_t)(j - i);
        nmsg++;
        i = j;
    }
    return nmsg;
}

static void send_messages(bcd_tx_dest *d, bcd_tx *tx, size_t nmsg, bcd_counters *c)
{
    size_t next = 0;
    int retried = 0;
    for (size_t guard = 0; next < nmsg && guard < 2 * nmsg + 4; guard++) {
        int n = sendmmsg(d->fd, tx->msgs + next, (unsigned)(nmsg - next), 0);
        if (n > 0) {
            for (int k = 0; k < n; k++) {
                c->datagrams_sent += tx->dgrams[next + (size_t)k];
                c->points_sent += tx->points[next + (size_t)k];
            }
            next += (size_t)n;
            retried = 0;
            continue;
        }
        if (n < 0 && errno == EINTR)
            continue;
        c->forward_send_errors++;
        d->errors++;
        c->last_errno = (uint64_t)errno;
        /* ECONNREFUSED reports an earlier ICMP error and consumes it: retry this message once */
        if (!retried && (errno == ECONNREFUSED || errno == ENOBUFS || errno == EAGAIN)) {
            retried = 1;
            continue;
        }
        c->forward_datagrams_dropped += tx->dgrams[next];
        c->forward_points_dropped += tx->points[next];
        next++;
        retried = 0;
    }
    for (; next < nmsg; next++) {
        c->forward_datagrams_dropped += tx->dgrams[next];
        c->forward_points_dropped += tx->points[next];
    }
}

void bcd_tx_send_stream(bcd_tx *tx, const bc_stream_encoder *enc, bcd_counters *c)
{
    if (enc->done == 0)
        return;
    for (size_t di = 0; di < tx->count; di++) {
        bcd_tx_dest *d = &tx->dest[di];
        size_t nmsg = build_messages(tx, enc, d->gso);
        uint64_t errors_before = c->forward_send_errors;
        send_messages(d, tx, nmsg, c);
        if (d->gso && c->forward_send_errors != errors_before && (c->last_errno == EIO || c->last_errno == EINVAL)) {
            /* the route cannot segment: one datagram per send from now on (this batch is counted) */
            bcd_log(LOG_WARNING, "beamcald: UDP GSO to %s failed (%s); sending datagrams singly\n",
                    d->addr.text, strerror((int)c->last_errno));
            d->gso = 0;
        }
    }
}

size_t bcd_tx_send_raw(bcd_tx *tx, const bcd_rx_msg *msgs, size_t n, uint64_t *errors)
{
    size_t sent = 0;
    if (n > BCD_MAX_BATCH)
        n = BCD_MAX_BATCH;
    for (size_t i = 0; i < n; i++) {
        struct msghdr *h = &tx->msgs[i].msg_hdr;
        memset(h, 0, sizeof *h);
        tx->iov[i].iov_base = (void *)(uintptr_t)msgs[i].data;
        tx->iov[i].iov_len = msgs[i].length;
        h->msg_iov = &tx->iov[i];
        h->msg_iovlen = 1;
    }
    for (size_t di = 0; di < tx->count; di++) {
        size_t next = 0;
        for (size_t guard = 0; next < n && guard < 2 * n + 2; guard++) {
            int k = sendmmsg(tx->dest[di].fd, tx->msgs + next, (unsigned)(n - next), 0);
            if (k > 0) {
                next += (size_t)k;
                sent += (size_t)k;
            } else if (!(k < 0 && errno == EINTR)) {
                (*errors)++;
                next++;
            }
        }
    }
    return sent;
}
