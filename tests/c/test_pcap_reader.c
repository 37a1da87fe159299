/* The pcap/pcapng reader: link types, IPv4/IPv6, VLAN, extension headers, every skip and
 * malformed reason, truncated and garbage files. Captures are written by the test itself. */
#define _POSIX_C_SOURCE 200809L
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_util.h"
#include "beamcal/bc_pcap_reader.h"

#ifndef BEAMCAL_BINARY_DIR
#define BEAMCAL_BINARY_DIR "."
#endif

static uint8_t frame[4096];
static uint8_t sensor[BC_PKT_PACKET_BYTES];

static void be16(uint8_t *p, unsigned v)
{
    p[0] = (uint8_t)(v >> 8);
    p[1] = (uint8_t)v;
}

static void le32(uint8_t *p, uint32_t v)
{
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}

/* IPv4 (ihl 20) + UDP at p; returns bytes written. */
static size_t ipv4_udp(uint8_t *p, unsigned dport, const uint8_t *pl, size_t n, unsigned frag)
{
    memset(p, 0, 28);
    p[0] = 0x45;
    be16(p + 2, (unsigned)(28 + n));
    be16(p + 6, frag);
    p[8] = 64;
    p[9] = 17;
    p[12] = 192, p[13] = 168, p[14] = 1, p[15] = 201;
    p[16] = 255, p[17] = 255, p[18] = 255, p[19] = 255;
    be16(p + 20, 2368);
    be16(p + 22, dport);
    be16(p + 24, (unsigned)(8 + n));
    memcpy(p + 28, pl, n);
    return 28 + n;
}

/* IPv6 (+ optional hop-by-hop header) + UDP. */
static size_t ipv6_udp(uint8_t *p, unsigned dport, const uint8_t *pl, size_t n, int hop)
{
    memset(p, 0, 48);
    p[0] = 0x60;
    const size_t ext = hop ? 8 : 0;
    be16(p + 4, (unsigned)(ext + 8 + n));
    p[6] = hop ? 0 : 17;
    p[7] = 64;
    p[23] = 1;
    p[39] = 1;
    if (hop) {
        p[40] = 17; /* next header */
        p[41] = 0;  /* 8 bytes */
    }
    uint8_t *u = p + 40 + ext;
    be16(u, 2368);
    be16(u + 2, dport);
    be16(u + 4, (unsigned)(8 + n));
    memcpy(u + 8, pl, n);
    return 40 + ext + 8 + n;
}

static size_t eth(uint8_t *p, unsigned ethertype, int vlan)
{
    memset(p, 0xFF, 6);
    memset(p + 6, 0x11, 6);
    if (vlan) {
        be16(p + 12, 0x8100);
        be16(p + 14, 5);
        be16(p + 16, ethertype);
        return 18;
    }
    be16(p + 12, ethertype);
    return 14;
}

typedef struct capture {
    FILE *f;
    int ng;
    char path[512];
} capture;

static void cap_open(capture *c, const char *name, int ng, uint32_t linktype)
{
    snprintf(c->path, sizeof c->path, "%s/tests/tmp_%s", BEAMCAL_BINARY_DIR, name);
    c->f = fopen(c->path, "wb");
    assert_non_null(c->f);
    c->ng = ng;
    uint8_t h[64];
    if (!ng) {
        le32(h, 0xA1B2C3D4u);
        h[4] = 2, h[5] = 0, h[6] = 4, h[7] = 0;
        le32(h + 8, 0);
        le32(h + 12, 0);
        le32(h + 16, 65535);
        le32(h + 20, linktype);
        fwrite(h, 1, 24, c->f);
    } else {
        le32(h, 0x0A0D0D0Au);
        le32(h + 4, 28);
        le32(h + 8, 0x1A2B3C4Du);
        h[12] = 1, h[13] = 0, h[14] = 0, h[15] = 0;
        memset(h + 16, 0xFF, 8);
        le32(h + 24, 28);
        le32(h + 28, 1); /* IDB */
        le32(h + 32, 20);
        h[36] = (uint8_t)linktype, h[37] = (uint8_t)(linktype >> 8), h[38] = 0, h[39] = 0;
        le32(h + 40, 65535);
        le32(h + 44, 20);
        fwrite(h, 1, 48, c->f);
    }
}

/* ts in microseconds; caplen <= len */
static void cap_add(capture *c, const uint8_t *data, size_t caplen, size_t len, uint64_t ts_us)
{
    uint8_t h[28];
    if (!c->ng) {
        le32(h, (uint32_t)(ts_us / 1000000u));
        le32(h + 4, (uint32_t)(ts_us % 1000000u));
        le32(h + 8, (uint32_t)caplen);
        le32(h + 12, (uint32_t)len);
        fwrite(h, 1, 16, c->f);
        fwrite(data, 1, caplen, c->f);
    } else {
        const size_t pad = (4 - caplen % 4) % 4, total = 32 + caplen + pad;
        le32(h, 6);
        le32(h + 4, (uint32_t)total);
        le32(h + 8, 0);
        le32(h + 12, (uint32_t)(ts_us >> 32));
        le32(h + 16, (uint32_t)ts_us);
        le32(h + 20, (uint32_t)caplen);
        le32(h + 24, (uint32_t)len);
        fwrite(h, 1, 28, c->f);
        fwrite(data, 1, caplen, c->f);
        static const uint8_t zeros[4];
        fwrite(zeros, 1, pad, c->f);
        le32(h, (uint32_t)total);
        fwrite(h, 1, 4, c->f);
    }
}

static void cap_close(capture *c)
{
    assert_int_equal(fclose(c->f), 0);
}

static bc_pcap_reader *open_ok(const capture *c)
{
    char err[BC_PCAP_ERRBUF_SIZE];
    bc_pcap_reader *r = bc_pcap_open(c->path, err);
    if (r == NULL)
        fail_msg("%s", err);
    return r;
}

static void expect_sensor(bc_pcap_reader *r, uint64_t ts_us)
{
    const uint8_t *pl;
    size_t len;
    uint64_t ts;
    uint16_t port;
    assert_int_equal(bc_pcap_next(r, &pl, &len, &ts, &port), 1);
    assert_int_equal(len, BC_PKT_PACKET_BYTES);
    assert_int_equal(port, 2368);
    assert_memory_equal(pl, sensor, BC_PKT_PACKET_BYTES);
    assert_int_equal(ts, ts_us * 1000u);
}

/* Ethernet capture with every kind of frame; pcap and pcapng. */
static void write_ethernet(capture *c, const char *name, int ng)
{
    cap_open(c, name, ng, 1);
    size_t n;
    uint64_t ts = 1700000000000000u;
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    cap_add(c, frame, n, n, ts++); /* 1: sensor */
    static uint8_t pos[512];
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 8308, pos, sizeof pos, 0);
    cap_add(c, frame, n, n, ts++); /* 2: position packet: other port */
    n = eth(frame, 0x0806, 0);
    memset(frame + n, 0, 28);
    cap_add(c, frame, n + 28, n + 28, ts++); /* 3: ARP: not ip */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, 40, 0);
    frame[14 + 9] = 6;
    cap_add(c, frame, n, n, ts++); /* 4: TCP: not udp */
    n = eth(frame, 0x0800, 1);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    cap_add(c, frame, n, n, ts++); /* 5: VLAN sensor */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0x2000);
    cap_add(c, frame, n, n, ts++); /* 6: fragment */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    cap_add(c, frame, 200, n, ts++); /* 7: snapped short: truncated */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    frame[14] = 0x43;
    cap_add(c, frame, n, n, ts++); /* 8: IHL 12: bad ip header */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    be16(frame + 14 + 24, 3000);
    cap_add(c, frame, n, n, ts++); /* 9: UDP length > IP payload */
    n = eth(frame, 0x86DD, 0);
    n += ipv6_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    cap_add(c, frame, n, n, ts++); /* 10: IPv6 sensor */
    n = eth(frame, 0x86DD, 0);
    n += ipv6_udp(frame + n, 2368, sensor, sizeof sensor, 1);
    cap_add(c, frame, n, n, ts++); /* 11: IPv6 + hop-by-hop sensor */
    n = eth(frame, 0x0800, 0);
    n += ipv4_udp(frame + n, 2368, sensor, sizeof sensor, 0);
    memset(frame + n, 0, 6);
    cap_add(c, frame, n + 6, n + 6, ts++); /* 12: trailing padding after the UDP datagram */
    cap_add(c, frame, 10, 10, ts++);       /* 13: runt: truncated */
    cap_close(c);
}

static void check_ethernet(const capture *c)
{
    bc_pcap_reader *r = open_ok(c);
    bc_pcap_set_port_filter(r, 2368);
    const uint64_t t0 = 1700000000000000u;
    expect_sensor(r, t0 + 0);
    expect_sensor(r, t0 + 4);
    expect_sensor(r, t0 + 9);
    expect_sensor(r, t0 + 10);
    expect_sensor(r, t0 + 11);
    assert_int_equal(bc_pcap_next(r, NULL, NULL, NULL, NULL), 0);
    const bc_pcap_counters *k = bc_pcap_get_counters(r);
    assert_int_equal(k->frames, 13);
    assert_int_equal(k->datagrams, 5);
    assert_int_equal(k->by_reason[BC_PCAP_SKIP_OTHER_PORT], 1);
    assert_int_equal(k->by_reason[BC_PCAP_SKIP_NOT_IP], 1);
    assert_int_equal(k->by_reason[BC_PCAP_SKIP_NOT_UDP], 1);
    assert_int_equal(k->by_reason[BC_PCAP_SKIP_FRAGMENT], 1);
    assert_int_equal(k->by_reason[BC_PCAP_MALFORMED_TRUNCATED], 2);
    assert_int_equal(k->by_reason[BC_PCAP_MALFORMED_IP_HEADER], 1);
    assert_int_equal(k->by_reason[BC_PCAP_MALFORMED_UDP_LENGTH], 1);
    assert_int_equal(k->skipped, 4);
    assert_int_equal(k->malformed, 4);
    assert_int_equal(k->frames, k->datagrams + k->skipped + k->malformed);
    bc_pcap_close(r);
    /* without a filter the position packet comes out too */
    r = open_ok(c);
    int n = 0, pos = 0;
    const uint8_t *pl;
    size_t len;
    uint16_t port;
    while (bc_pcap_next(r, &pl, &len, NULL, &port) == 1) {
        n++;
        pos += port == 8308 && len == 512;
    }
    assert_int_equal(n, 6);
    assert_int_equal(pos, 1);
    bc_pcap_close(r);
    remove(c->path);
}

static void test_ethernet_pcap(void **state)
{
    (void)state;
    capture c;
    write_ethernet(&c, "eth.pcap", 0);
    check_ethernet(&c);
}

static void test_ethernet_pcapng(void **state)
{
    (void)state;
    capture c;
    write_ethernet(&c, "eth.pcapng", 1);
    check_ethernet(&c);
}

static void test_other_link_types(void **state)
{
    (void)state;
    static const uint32_t types[] = {113, 276, 101, 228, 0};
    for (size_t t = 0; t < sizeof types / sizeof types[0]; t++) {
        for (int v6 = 0; v6 < 2; v6++) {
            if ((types[t] == 228 && v6))
                continue;
            capture c;
            char name[64];
            snprintf(name, sizeof name, "link%u_%d.pcap", types[t], v6);
            cap_open(&c, name, (int)(t % 2), types[t]);
            size_t h = 0;
            memset(frame, 0, 64);
            switch (types[t]) {
            case 113: be16(frame + 14, v6 ? 0x86DD : 0x0800); h = 16; break;
            case 276: be16(frame, v6 ? 0x86DD : 0x0800); h = 20; break;
            case 0: le32(frame, v6 ? 10 : 2); h = 4; break;
            default: h = 0; break;
            }
            const size_t n = h + (v6 ? ipv6_udp(frame + h, 2368, sensor, sizeof sensor, 0)
                                     : ipv4_udp(frame + h, 2368, sensor, sizeof sensor, 0));
            cap_add(&c, frame, n, n, 5);
            cap_close(&c);
            bc_pcap_reader *r = open_ok(&c);
            expect_sensor(r, 5);
            assert_int_equal(bc_pcap_next(r, NULL, NULL, NULL, NULL), 0);
            bc_pcap_close(r);
            remove(c.path);
        }
    }
}

static void test_truncated_file(void **state)
{
    (void)state;
    capture c;
    write_ethernet(&c, "trunc.pcap", 0);
    size_t n;
    uint8_t *b = t_read_file(c.path, &n);
    assert_non_null(b);
    /* cut inside the 5th record's data */
    FILE *f = fopen(c.path, "wb");
    const size_t cut = 24 + 4 * 16 + (14 + 28 + 1206) + (14 + 28 + 512) + 42 + 82 + 16 + 100;
    fwrite(b, 1, cut, f);
    fclose(f);
    bc_pcap_reader *r = open_ok(&c);
    bc_pcap_set_port_filter(r, 2368);
    expect_sensor(r, 1700000000000000u);
    assert_int_equal(bc_pcap_next(r, NULL, NULL, NULL, NULL), -1);
    assert_true(strlen(bc_pcap_error(r)) > 10);
    print_message("truncated capture: %s\n", bc_pcap_error(r));
    assert_int_equal(bc_pcap_get_counters(r)->frames, 4);
    bc_pcap_close(r);
    /* cut inside the file header: refused at open with a message */
    f = fopen(c.path, "wb");
    fwrite(b, 1, 10, f);
    fclose(f);
    char err[BC_PCAP_ERRBUF_SIZE];
    assert_null(bc_pcap_open(c.path, err));
    assert_non_null(strstr(err, c.path));
    free(b);
    remove(c.path);
}

static void test_garbage_and_missing_files(void **state)
{
    (void)state;
    char path[512], err[BC_PCAP_ERRBUF_SIZE];
    snprintf(path, sizeof path, "%s/tests/tmp_garbage.pcap", BEAMCAL_BINARY_DIR);
    FILE *f = fopen(path, "wb");
    for (int i = 0; i < 5000; i++)
        fputc((int)(t_rng() & 0xFF), f);
    fclose(f);
    assert_null(bc_pcap_open(path, err));
    print_message("garbage: %s\n", err);
    assert_true(strlen(err) > 10);
    f = fopen(path, "wb");
    fclose(f);
    assert_null(bc_pcap_open(path, err));
    remove(path);
    assert_null(bc_pcap_open("/nonexistent/x.pcap", err));
    assert_non_null(strstr(err, "/nonexistent/x.pcap"));
    assert_null(bc_pcap_open(NULL, err));
    /* unsupported link type (802.11) */
    capture c;
    cap_open(&c, "wifi.pcap", 0, 105);
    cap_close(&c);
    assert_null(bc_pcap_open(c.path, err));
    assert_non_null(strstr(err, "link type"));
    remove(c.path);
    assert_int_equal(bc_pcap_next(NULL, NULL, NULL, NULL, NULL), -1);
    assert_null(bc_pcap_get_counters(NULL));
    bc_pcap_close(NULL);
    for (int k = 0; k < BC_PCAP_REASON_COUNT; k++)
        assert_null(strstr(bc_pcap_reason_name((bc_pcap_reason)k), "unknown"));
}

int main(void)
{
    t_make_packet(sensor, 1234, 17, 1, 65535, 5);
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_ethernet_pcap),
        cmocka_unit_test(test_ethernet_pcapng),
        cmocka_unit_test(test_other_link_types),
        cmocka_unit_test(test_truncated_file),
        cmocka_unit_test(test_garbage_and_missing_files),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
