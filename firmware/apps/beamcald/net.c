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
    bcd_rx_setup setup;
    bcd_udp_rx_options(fd, rcvbuf_bytes, timeout_s, gro, &setup);
    rx->rcvbuf_bytes = setup.rcvbuf_bytes;
    rx->gro = setup.gro;
    if (setup.timestamp_errno)
        bcd_log(LOG_WARNING, "beamcald: SO_TIMESTAMPNS: %s (latency uses user time)\n", strerror(setup.timestamp_errno));
    if (setup.ovfl_errno)
        bcd_log(LOG_WARNING, "beamcald: SO_RXQ_OVFL: %s (kernel drops not counted)\n", strerror(setup.ovfl_errno));
    if (gro && !setup.gro)  /* kernels before 5.0: one datagram per message, counted as receive_gro false */
        bcd_log(LOG_WARNING, "beamcald: UDP_GRO on %s: %s; single receives\n", addr->text, strerror(setup.gro_errno));
    if (!rx->gro && rx->buffer_bytes > 2048u) {
        free(rx->buffers);  /* no coalesced messages: datagram-sized buffers */
        rx->buffer_bytes = 2048u;
        rx->buffers = aligned_alloc(64, rx->buffer_bytes * rx->batch);
        if (!rx->buffers)
            return -1;
        memset(rx->buffers, 0, rx->buffer_bytes * rx->batch);
    }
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

/* One recvmmsg into slots [first, batch): the kept messages go to out[]; returns how many, and in
 * *used the slots the received messages (kept or not) occupy. */
static int recv_slots(bcd_rx *rx, unsigned first, int flags, bcd_rx_msg *out, bcd_counters *c, unsigned *used)
{
    *used = first;
    bcd_udp_rx_prepare(rx->msgs, rx->iov, first, rx->batch, rx->buffers, rx->buffer_bytes, &rx->control[0][0],
                       BCD_CONTROL_BYTES, rx->have_source ? rx->names : NULL);
    int n = recvmmsg(rx->fd, rx->msgs + first, rx->batch - first, flags, NULL);
    if (n <= 0)
        return 0;
    *used = first + (unsigned)n;
    c->receive_wakeups += !(flags & MSG_DONTWAIT) || first == 0;
    int kept = 0;
    for (unsigned i = first; i < first + (unsigned)n; i++) {
        struct msghdr *h = &rx->msgs[i].msg_hdr;
        /* queued between bind and connect, or a multicast copy: not this daemon's sensor */
        int foreign = rx->have_source && !from_source(&rx->source, &rx->names[i]);
        bcd_rx_msg *m = &out[kept];
        m->data = rx->iov[i].iov_base;
        m->length = rx->msgs[i].msg_len;
        if (h->msg_flags & MSG_TRUNC)
            m->length = rx->buffer_bytes;  /* longer than any valid datagram: counted bad_length */
        bcd_rx_meta meta;
        bcd_udp_rx_meta(h, &meta);
        if (meta.have_ovfl) {
            /* cumulative per socket; still counted for a foreign datagram */
            c->kernel_drops += rx->have_ovfl ? (uint32_t)(meta.ovfl - rx->last_ovfl) : meta.ovfl;
            rx->last_ovfl = meta.ovfl;
            rx->have_ovfl = 1;
        }
        m->segment = meta.segment;
        m->rx_ns = meta.rx_ns;
        if (m->rx_ns == 0) {
            struct timespec ts;
            clock_gettime(CLOCK_REALTIME, &ts);
            m->rx_ns = (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
        }
        if (foreign)
            c->source_mismatch++;
        else
            kept++;
    }
    return kept;
}

int bcd_rx_recv(bcd_rx *rx, int flags, bcd_rx_msg *out, bcd_counters *c)
{
    unsigned used;
    return recv_slots(rx, 0, flags, out, c, &used);
}

/* Datagrams in a received message (a GRO message holds several). */
static size_t datagrams_of(const bcd_rx_msg *m)
{
    return m->segment && m->length > m->segment ? (m->length + m->segment - 1) / m->segment : 1;
}

int bcd_rx_recv_batch(bcd_rx *rx, unsigned max_wait_us, bcd_rx_msg *out, bcd_counters *c)
{
    unsigned used;
    int n = recv_slots(rx, 0, MSG_WAITFORONE, out, c, &used);
    if (n <= 0)
        return n;
    /* smoothed arrival interval from the kernel receive times (1/8 per batch) */
    size_t dgrams = 0;
    for (int i = 0; i < n; i++)
        dgrams += datagrams_of(&out[i]);
    const uint64_t first = out[0].rx_ns, last = out[n - 1].rx_ns;
    if (rx->last_rx_ns && last > rx->last_rx_ns) {
        const uint64_t interval = (last - rx->last_rx_ns) / dgrams;
        rx->interval_ns = rx->interval_ns ? rx->interval_ns - rx->interval_ns / 8 + interval / 8 : interval;
    }
    rx->last_rx_ns = last;
    const uint64_t wait_ns = (uint64_t)max_wait_us * 1000u;
    /* wait only where another datagram is due well within the wait: at 1x (one packet per 288 us)
     * never, so the latency stays the wake-up's; at higher rates one wake-up takes several */
    if (!wait_ns || used >= rx->batch || rx->interval_ns == 0 || 2 * rx->interval_ns > wait_ns)
        return n;
    struct timespec ts = {(time_t)((first + wait_ns) / 1000000000u), (long)((first + wait_ns) % 1000000000u)};
    clock_nanosleep(CLOCK_REALTIME, TIMER_ABSTIME, &ts, NULL);  /* EINTR: the batch goes as it is */
    rx->waits++;
    int more = recv_slots(rx, used, MSG_DONTWAIT, out + n, c, &used);
    return n + more;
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
        bcd_udp_tx_options(d->fd, 4 << 20);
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

/* Messages for slots [0, enc->done): GSO groups of full datagrams (the last may be short). */
static size_t build_messages(bcd_tx *tx, const bc_stream_encoder *enc, int gso)
{
    size_t nmsg = bcd_udp_gso_messages(enc->arena, enc->datagram_bytes, enc->lengths, enc->done,
                                       gso ? tx->max_segments : 1, tx->msgs, tx->iov, tx->control, tx->dgrams,
                                       BCD_MAX_BATCH);
    for (size_t m = 0; m < nmsg; m++)
        tx->points[m] = (uint32_t)((tx->iov[m].iov_len - tx->dgrams[m] * BC_STREAM_HEADER_BYTES) / BC_STREAM_POINT_BYTES);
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
