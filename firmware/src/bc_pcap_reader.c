#define _DEFAULT_SOURCE /* libpcap headers need u_char, u_int (BSD types) */
#include "beamcal/bc_pcap_reader.h"

#include <pcap/pcap.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bc_le.h"

/* link types as stored in files (LINKTYPE_*), some also reported under DLT_* numbers */
#define BC_LT_NULL 0
#define BC_LT_ETHERNET 1
#define BC_LT_RAW_DLT12 12
#define BC_LT_RAW_DLT14 14
#define BC_LT_RAW 101
#define BC_LT_LINUX_SLL 113
#define BC_LT_LOOP 108
#define BC_LT_IPV4 228
#define BC_LT_IPV6 229
#define BC_LT_LINUX_SLL2 276

struct bc_pcap_reader {
    pcap_t *pcap;
    int linktype;
    uint16_t port_filter;
    bc_pcap_counters counters;
    char error[BC_PCAP_ERRBUF_SIZE];
};

static uint16_t bc_be16(const uint8_t *p)
{
    return (uint16_t)((p[0] << 8) | p[1]);
}

const char *bc_pcap_reason_name(bc_pcap_reason reason)
{
    static const char *const names[BC_PCAP_REASON_COUNT] = {
        "not_ip", "not_udp", "other_port", "fragment", "truncated", "bad_ip_header",
        "bad_udp_length",
    };
    return (unsigned)reason < BC_PCAP_REASON_COUNT ? names[reason] : "unknown";
}

bc_pcap_reader *bc_pcap_open(const char *path, char *errbuf)
{
    char perr[PCAP_ERRBUF_SIZE] = "";
    if (errbuf)
        errbuf[0] = '\0';
    if (path == NULL) {
        if (errbuf)
            snprintf(errbuf, BC_PCAP_ERRBUF_SIZE, "no capture file given");
        return NULL;
    }
    pcap_t *p = pcap_open_offline_with_tstamp_precision(path, PCAP_TSTAMP_PRECISION_NANO, perr);
    if (p == NULL) {
        if (errbuf)
            snprintf(errbuf, BC_PCAP_ERRBUF_SIZE, "%s: cannot read capture: %s", path, perr);
        return NULL;
    }
    const int lt = pcap_datalink(p);
    switch (lt) {
    case BC_LT_NULL: case BC_LT_ETHERNET: case BC_LT_RAW_DLT12: case BC_LT_RAW_DLT14:
    case BC_LT_RAW: case BC_LT_LINUX_SLL: case BC_LT_LOOP: case BC_LT_IPV4: case BC_LT_IPV6:
    case BC_LT_LINUX_SLL2:
        break;
    default:
        if (errbuf)
            snprintf(errbuf, BC_PCAP_ERRBUF_SIZE, "%s: unsupported link type %d (%s)", path, lt,
                     pcap_datalink_val_to_name(lt) ? pcap_datalink_val_to_name(lt) : "?");
        pcap_close(p);
        return NULL;
    }
    bc_pcap_reader *r = calloc(1, sizeof *r);
    if (r == NULL) {
        if (errbuf)
            snprintf(errbuf, BC_PCAP_ERRBUF_SIZE, "out of memory");
        pcap_close(p);
        return NULL;
    }
    r->pcap = p;
    r->linktype = lt;
    return r;
}

void bc_pcap_set_port_filter(bc_pcap_reader *reader, uint16_t dst_port)
{
    if (reader)
        reader->port_filter = dst_port;
}

const bc_pcap_counters *bc_pcap_get_counters(const bc_pcap_reader *reader)
{
    return reader ? &reader->counters : NULL;
}

const char *bc_pcap_error(const bc_pcap_reader *reader)
{
    return reader ? reader->error : "no reader";
}

void bc_pcap_close(bc_pcap_reader *reader)
{
    if (reader == NULL)
        return;
    pcap_close(reader->pcap);
    free(reader);
}

/* Find the network-layer packet: sets *ethertype (0x0800 IPv4, 0x86DD IPv6) and the offset.
 * Returns -1 for a non-IP frame, -2 for a truncated one. */
static int bc_link_payload(int lt, const uint8_t *f, size_t n, size_t *off, uint16_t *ethertype)
{
    size_t o = 0;
    uint16_t et = 0;
    switch (lt) {
    case BC_LT_ETHERNET:
        if (n < 14)
            return -2;
        et = bc_be16(f + 12);
        o = 14;
        while (et == 0x8100 || et == 0x88A8 || et == 0x9100) { /* VLAN / QinQ tags */
            if (n < o + 4)
                return -2;
            et = bc_be16(f + o + 2);
            o += 4;
        }
        break;
    case BC_LT_LINUX_SLL:
        if (n < 16)
            return -2;
        et = bc_be16(f + 14);
        o = 16;
        break;
    case BC_LT_LINUX_SLL2:
        if (n < 20)
            return -2;
        et = bc_be16(f);
        o = 20;
        break;
    case BC_LT_NULL:
    case BC_LT_LOOP: {
        if (n < 4)
            return -2;
        /* address family in host order of the writer (NULL) or network order (LOOP) */
        const uint32_t le = bc_le_u32(f), be = ((uint32_t)f[0] << 24) | ((uint32_t)f[1] << 16) |
                                                  ((uint32_t)f[2] << 8) | f[3];
        const uint32_t af = lt == BC_LT_LOOP ? be : (le < 256 ? le : be);
        o = 4;
        if (af == 2)
            et = 0x0800;
        else if (af == 10 || af == 24 || af == 28 || af == 30)
            et = 0x86DD;
        else
            return -1;
        break;
    }
    default: /* raw IP: version nibble decides */
        if (n < 1)
            return -2;
        et = (f[0] >> 4) == 4 ? 0x0800 : (f[0] >> 4) == 6 ? 0x86DD : 0;
        if (et == 0)
            return -1;
        break;
    }
    if (et != 0x0800 && et != 0x86DD)
        return -1;
    *off = o;
    *ethertype = et;
    return 0;
}

/* Classify one frame: returns BC_PCAP_REASON_COUNT for a UDP datagram to deliver. */
static bc_pcap_reason bc_parse_frame(const bc_pcap_reader *r, const uint8_t *f, size_t caplen,
                                     size_t wirelen, const uint8_t **payload, size_t *length,
                                     uint16_t *dport)
{
    size_t o;
    uint16_t et;
    const int lk = bc_link_payload(r->linktype, f, caplen, &o, &et);
    if (lk == -1)
        return BC_PCAP_SKIP_NOT_IP;
    if (lk == -2)
        return BC_PCAP_MALFORMED_TRUNCATED;
    const uint8_t *ip = f + o;
    const size_t avail = caplen - o;
    size_t l4, l4_len; /* offset of the UDP header from ip, bytes of IP payload */
    uint8_t proto;
    if (et == 0x0800) {
        if (avail < 20)
            return BC_PCAP_MALFORMED_TRUNCATED;
        const size_t ihl = (size_t)(ip[0] & 0x0Fu) * 4u;
        const size_t total = bc_be16(ip + 2);
        if ((ip[0] >> 4) != 4 || ihl < 20 || total < ihl)
            return BC_PCAP_MALFORMED_IP_HEADER;
        if (avail < ihl)
            return BC_PCAP_MALFORMED_TRUNCATED;
        const uint16_t frag = bc_be16(ip + 6);
        proto = ip[9];
        if ((frag & 0x2000u) || (frag & 0x1FFFu))
            return proto == 17 ? BC_PCAP_SKIP_FRAGMENT : BC_PCAP_SKIP_NOT_UDP;
        l4 = ihl;
        l4_len = total - ihl;
    } else {
        if (avail < 40)
            return BC_PCAP_MALFORMED_TRUNCATED;
        if ((ip[0] >> 4) != 6)
            return BC_PCAP_MALFORMED_IP_HEADER;
        l4_len = bc_be16(ip + 4);
        proto = ip[6];
        l4 = 40;
        /* extension headers: hop-by-hop 0, routing 43, destination options 60, fragment 44 */
        for (int hops = 0; hops < 8 && (proto == 0 || proto == 43 || proto == 60 || proto == 44);
             hops++) {
            if (avail < l4 + 8)
                return BC_PCAP_MALFORMED_TRUNCATED;
            if (proto == 44)
                return BC_PCAP_SKIP_FRAGMENT;
            const size_t ext = ((size_t)ip[l4 + 1] + 1u) * 8u;
            if (l4_len < ext)
                return BC_PCAP_MALFORMED_IP_HEADER;
            proto = ip[l4];
            l4 += ext;
            l4_len -= ext;
        }
    }
    if (proto != 17)
        return BC_PCAP_SKIP_NOT_UDP;
    if (avail < l4 + 8)
        return BC_PCAP_MALFORMED_TRUNCATED;
    const uint8_t *udp = ip + l4;
    const uint16_t dst = bc_be16(udp + 2);
    const size_t ulen = bc_be16(udp + 4);
    if (ulen < 8 || ulen > l4_len)
        return BC_PCAP_MALFORMED_UDP_LENGTH;
    if (r->port_filter != 0 && dst != r->port_filter)
        return BC_PCAP_SKIP_OTHER_PORT;
    if (avail < l4 + ulen || caplen < wirelen)
        return BC_PCAP_MALFORMED_TRUNCATED;
    *payload = udp + 8;
    *length = ulen - 8;
    *dport = dst;
    return BC_PCAP_REASON_COUNT;
}

int bc_pcap_next(bc_pcap_reader *reader, const uint8_t **payload, size_t *length,
                 uint64_t *timestamp_ns, uint16_t *dst_port)
{
    if (reader == NULL)
        return -1;
    for (;;) {
        struct pcap_pkthdr *h;
        const u_char *data;
        const int rc = pcap_next_ex(reader->pcap, &h, &data);
        if (rc == PCAP_ERROR_BREAK)
            return 0;
        if (rc != 1) {
            snprintf(reader->error, sizeof reader->error, "capture read error: %s",
                     pcap_geterr(reader->pcap));
            return -1;
        }
        reader->counters.frames++;
        const uint8_t *pl = NULL;
        size_t len = 0;
        uint16_t dport = 0;
        const bc_pcap_reason why = bc_parse_frame(reader, data, h->caplen, h->len, &pl, &len,
                                                  &dport);
        if (why != BC_PCAP_REASON_COUNT) {
            reader->counters.by_reason[why]++;
            if (why >= BC_PCAP_FIRST_MALFORMED)
                reader->counters.malformed++;
            else
                reader->counters.skipped++;
            continue;
        }
        reader->counters.datagrams++;
        if (payload)
            *payload = pl;
        if (length)
            *length = len;
        if (timestamp_ns)
            *timestamp_ns = (uint64_t)h->ts.tv_sec * 1000000000u + (uint64_t)h->ts.tv_usec;
        if (dst_port)
            *dst_port = dport;
        return 1;
    }
}
