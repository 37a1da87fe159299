/* --out-pcap writer. */
#define _GNU_SOURCE
#include "pcap_out.h"
#include "notify.h"

#include <errno.h>
#include <netinet/in.h>
#include <pcap/pcap.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define ETH_BYTES 14u
#define IP4_BYTES 20u
#define UDP_BYTES 8u
#define FRAME_HEADER_BYTES (ETH_BYTES + IP4_BYTES + UDP_BYTES)

struct bcd_pcap_out {
    pcap_t *dead;
    pcap_dumper_t *dumper;
    uint32_t dst_ip;             /* host order */
    uint16_t dst_port;
    uint16_t ip_id;
    uint8_t frame[FRAME_HEADER_BYTES + BC_STREAM_MAX_DATAGRAM_BYTES];
};

static uint16_t ip_checksum(const uint8_t *p, size_t n)
{
    uint32_t sum = 0;
    for (size_t i = 0; i + 1 < n; i += 2)
        sum += (uint32_t)(p[i] << 8 | p[i + 1]);
    while (sum >> 16)
        sum = (sum & 0xffffu) + (sum >> 16);
    return (uint16_t)~sum;
}

bcd_pcap_out *bcd_pcap_out_open(const char *path, const bcd_addr *dst)
{
    bcd_pcap_out *o = calloc(1, sizeof *o);
    if (!o)
        return NULL;
    o->dst_ip = 0x7f000001u;
    o->dst_port = BC_STREAM_DEFAULT_PORT;
    if (dst && dst->ss.ss_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)&dst->ss;
        o->dst_ip = ntohl(a->sin_addr.s_addr);
        o->dst_port = ntohs(a->sin_port);
    } else if (dst && dst->ss.ss_family == AF_INET6) {
        o->dst_port = ntohs(((const struct sockaddr_in6 *)(const void *)&dst->ss)->sin6_port);
    }
    o->dead = pcap_open_dead_with_tstamp_precision(DLT_EN10MB, 65535, PCAP_TSTAMP_PRECISION_NANO);
    if (!o->dead) {
        free(o);
        return NULL;
    }
    o->dumper = pcap_dump_open(o->dead, path);
    if (!o->dumper) {
        bcd_log(LOG_ERR, "beamcald: --out-pcap %s: %s\n", path, pcap_geterr(o->dead));
        pcap_close(o->dead);
        free(o);
        return NULL;
    }
    return o;
}

void bcd_pcap_out_write(bcd_pcap_out *o, const bc_stream_encoder *enc, bcd_counters *c)
{
    for (size_t i = 0; i < enc->done; i++) {
        const uint8_t *d = bc_stream_datagram(enc, i);
        size_t n = enc->lengths[i];
        uint8_t *f = o->frame;
        memset(f, 0, FRAME_HEADER_BYTES);
        f[12] = 0x08;  /* EtherType IPv4; MAC addresses zero */
        uint8_t *ip = f + ETH_BYTES;
        size_t ip_len = IP4_BYTES + UDP_BYTES + n;
        ip[0] = 0x45;
        ip[2] = (uint8_t)(ip_len >> 8);
        ip[3] = (uint8_t)ip_len;
        ip[4] = (uint8_t)(o->ip_id >> 8);
        ip[5] = (uint8_t)o->ip_id;
        o->ip_id++;
        ip[6] = 0x40;  /* don't fragment */
        ip[8] = 64;
        ip[9] = 17;
        ip[12] = 127; ip[15] = 1;  /* source 127.0.0.1 */
        ip[16] = (uint8_t)(o->dst_ip >> 24); ip[17] = (uint8_t)(o->dst_ip >> 16);
        ip[18] = (uint8_t)(o->dst_ip >> 8); ip[19] = (uint8_t)o->dst_ip;
        uint16_t sum = ip_checksum(ip, IP4_BYTES);
        ip[10] = (uint8_t)(sum >> 8);
        ip[11] = (uint8_t)sum;
        uint8_t *udp = ip + IP4_BYTES;
        udp[0] = (uint8_t)(BC_STREAM_DEFAULT_PORT >> 8); udp[1] = (uint8_t)BC_STREAM_DEFAULT_PORT;
        udp[2] = (uint8_t)(o->dst_port >> 8); udp[3] = (uint8_t)o->dst_port;
        udp[4] = (uint8_t)((UDP_BYTES + n) >> 8); udp[5] = (uint8_t)(UDP_BYTES + n);
        memcpy(f + FRAME_HEADER_BYTES, d, n);  /* UDP checksum 0: not computed (IPv4) */
        uint64_t t = 0;
        for (int k = 7; k >= 0; k--)
            t = t << 8 | d[BC_STREAM_HEADER_RECEIVE_TIME_NS_OFFSET + (unsigned)k];
        struct pcap_pkthdr h;
        h.ts.tv_sec = (time_t)(t / 1000000000u);
        h.ts.tv_usec = (suseconds_t)(t % 1000000000u);  /* nanosecond precision file */
        h.caplen = h.len = (bpf_u_int32)(FRAME_HEADER_BYTES + n);
        pcap_dump((u_char *)o->dumper, &h, f);  /* returns nothing: the stream's error flag tells */
        if (ferror(pcap_dump_file(o->dumper)))
            c->pcap_write_errors++;
        else
            c->pcap_written++;
    }
}

int bcd_pcap_out_close(bcd_pcap_out *o, bcd_counters *c)
{
    if (!o)
        return 0;
    const int failed = pcap_dump_flush(o->dumper) != 0 || ferror(pcap_dump_file(o->dumper));
    if (failed) {
        /* datagrams still in the stdio buffer are lost: at least one, maybe all counted written */
        bcd_log(LOG_ERR, "beamcald: --out-pcap: write failed (%s); the output pcap is incomplete\n",
                strerror(errno));
        if (c->pcap_write_errors == 0)
            c->pcap_write_errors = 1;
    }
    pcap_dump_close(o->dumper);
    pcap_close(o->dead);
    free(o);
    return failed ? -1 : 0;
}
