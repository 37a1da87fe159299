/* libFuzzer harness: pcap/pcapng reader (libpcap underneath) feeding the packet corrector, as
 * beamcald --pcap and beamcal-replay do. Invariants: no read past a frame or a payload (ASan on
 * an exact-size copy), every frame is a datagram, skipped or malformed, and the corrector's
 * counters account for every payload. */
#define _GNU_SOURCE
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_pcap_reader.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static void check(int ok)
{
    if (!ok)
        abort();
}

static bc_kernel *kernel(void)
{
    static bc_kernel *k;
    if (k)
        return k;
    static bc_table t;
    memset(&t, 0, sizeof t);
    t.laser_count = 64;
    t.model_id = BC_MODEL_EQ1;
    t.sensor_model_id = BC_SENSOR_MODEL_HDL64E_S2;
    for (int i = 0; i < 64; i++)
        t.dist_scale[i] = 1.0;
    void *mem = aligned_alloc(64, (bc_kernel_size() + 63) & ~(size_t)63);
    check(mem && bc_kernel_init(mem, &t, &k) == BC_OK);
    return k;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static int fd = -1;
    if (fd < 0)
        fd = memfd_create("fuzz_pcap", MFD_CLOEXEC);
    check(fd >= 0);
    check(ftruncate(fd, 0) == 0);
    check(pwrite(fd, data, size, 0) == (ssize_t)size);
    char path[64];
    snprintf(path, sizeof path, "/proc/self/fd/%d", fd);
    char err[BC_PCAP_ERRBUF_SIZE];
    bc_pcap_reader *r = bc_pcap_open(path, err);
    if (!r)
        return 0;
    static float x[384], y[384], z[384];
    static uint8_t inten[384], laser[384];
    static uint16_t toff[384];
    bc_points pts = {.x_m = x, .y_m = y, .z_m = z, .intensity = inten, .laser_id = laser,
                     .time_offset_100ns = toff, .capacity = 384};
    bc_correct_counters c;
    memset(&c, 0, sizeof c);
    uint64_t calls = 0;
    for (int i = 0; i < 10000; i++) {
        const uint8_t *payload;
        size_t length;
        uint64_t ts;
        uint16_t port;
        int got = bc_pcap_next(r, &payload, &length, &ts, &port);
        if (got <= 0)
            break;
        check(length <= 65535);
        uint8_t *copy = malloc(length ? length : 1);
        check(copy != NULL);
        memcpy(copy, payload, length);
        pts.count = 0;
        bc_status st = bc_correct_packet(kernel(), copy, length, &pts, &c);
        check(st == BC_OK ? pts.count <= 384 : pts.count == 0);
        for (size_t k = 0; k < pts.count; k++)
            check(laser[k] < 64 && x[k] == x[k] && y[k] == y[k] && z[k] == z[k]);
        free(copy);
        calls++;
    }
    const bc_pcap_counters *pc = bc_pcap_get_counters(r);
    uint64_t reasons = 0;
    for (int i = 0; i < BC_PCAP_REASON_COUNT; i++)
        reasons += pc->by_reason[i];
    check(pc->skipped + pc->malformed == reasons);
    check(pc->datagrams == calls || pc->frames == pc->datagrams + reasons);
    check(pc->frames == pc->datagrams + reasons);
    uint64_t malformed = 0;
    for (int i = 0; i < BC_STATUS_COUNT; i++)
        malformed += c.malformed[i];
    check(c.packets + malformed == calls);
    bc_pcap_close(r);
    return 0;
}
