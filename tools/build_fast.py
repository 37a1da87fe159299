#!/usr/bin/env python3
"""Build the cffi (API mode) extension ``_beamcal_fast`` that binds the firmware kernel.

    tools/build_fast.py [--build BUILD_DIR] [--force]

Links the CMake-built static library (BUILD_DIR/firmware/libbeamcal*.a, position-independent)
and uses only the public headers in firmware/include. The module lands in BUILD_DIR/python/,
where beamcal.fast finds it (or $BEAMCAL_FAST_DIR). Skipped when up to date.
"""
from __future__ import annotations

import argparse
import hashlib
import pathlib
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODULE = "_beamcal_fast"

# The binding's own types, declared to cffi (CDEF) and defined in the extension (SOURCE) from
# this one text.
TYPES = r"""
typedef struct {
    float *x_m, *y_m, *z_m;
    uint8_t *intensity, *laser, *block;
    uint16_t *time_offset_100ns, *azimuth_cdeg, *range_raw;
} bcf_columns;

/* One row of fast.PACKET_DTYPE (a numpy dtype with align=True: the same layout). */
typedef struct {
    uint64_t index;
    uint32_t gps_us;
    double capture_s;   /* set by the caller: NaN when unknown */
    double time_s;      /* absolute time of the packet's GPS stamp, NaN if refused */
    uint8_t status, dual;
    uint16_t points;
} bcf_packet;

/* Time of the stream: GPS us past the hour resolved against the capture time when known (the
 * value = gps mod 1 h nearest it), else hour rollovers counted along the stream from
 * reference_s (0: seconds since the first hour). fast.resolve_gps_time_s and
 * fast._HourUnwrapper are the same in numpy. */
typedef struct {
    double reference_s, base_s, last_gps_s, first_s, last_s;
    int started, have_time;
    int capture_unknown;    /* set: no capture times, bcf_correct_chunk sets capture_s NaN */
} bcf_time_state;
"""

CDEF = r"""
typedef int... bc_status;
typedef struct bc_kernel bc_kernel;
typedef struct { uint32_t table_id; uint16_t laser_count; uint8_t model_id; char label[33]; ...; } bc_table;
typedef struct { int laser; const char *field; } bc_table_diagnostic;
typedef struct {
    uint64_t packets, points, no_return, disabled_laser, dual_duplicate;
    uint64_t malformed[...];
} bc_correct_counters;
typedef struct bc_pcap_reader bc_pcap_reader;
typedef struct {
    uint64_t frames, datagrams;
    uint64_t by_reason[...];
    uint64_t skipped, malformed;
} bc_pcap_counters;

#define BC_STATUS_COUNT ...
#define BC_PCAP_REASON_COUNT ...
#define BC_PCAP_ERRBUF_SIZE ...
#define BC_PKT_PACKET_BYTES ...
#define BC_PKT_POINTS_PER_PACKET ...
typedef enum { BC_AZIMUTH_INTERPOLATED, BC_AZIMUTH_ROUNDED, ... } bc_azimuth_mode;

const char *bc_strerror(bc_status status);
size_t bc_kernel_size(void);
bc_status bc_table_parse(const uint8_t *bytes, size_t length, bc_table *table,
                         bc_table_diagnostic *diagnostic);
const char *bc_table_diagnostic_text(const bc_table_diagnostic *diagnostic, char *out,
                                     size_t capacity);
const char *bc_model_name(uint8_t model_id);
uint32_t bc_kernel_table_id(const bc_kernel *kernel);
void bc_kernel_set_azimuth_mode(bc_kernel *kernel, bc_azimuth_mode mode);
bc_azimuth_mode bc_kernel_azimuth_mode(const bc_kernel *kernel);
const char *bc_kernel_path(const bc_kernel *kernel);

bc_pcap_reader *bc_pcap_open(const char *path, char *errbuf);
void bc_pcap_set_port_filter(bc_pcap_reader *reader, uint16_t dst_port);
const bc_pcap_counters *bc_pcap_get_counters(const bc_pcap_reader *reader);
const char *bc_pcap_error(const bc_pcap_reader *reader);
const char *bc_pcap_reason_name(int reason);
void bc_pcap_close(bc_pcap_reader *reader);
""" + TYPES + r"""
void *bcf_kernel_new(const bc_table *table, bc_kernel **kernel, bc_status *status);
void bcf_kernel_free(void *memory);
int bcf_pcap_read(bc_pcap_reader *reader, uint8_t *data, size_t stride, size_t max_count,
                  uint32_t *lengths, uint64_t *timestamp_ns, size_t *count);
int64_t bcf_pcap_skip(bc_pcap_reader *reader, uint64_t count);
size_t bcf_correct_chunk(const bc_kernel *kernel, const uint8_t *data, size_t stride,
                         const uint32_t *lengths, size_t count, uint64_t first_index,
                         bcf_columns *out, bc_correct_counters *counters, bcf_packet *packets,
                         bcf_time_state *time);
void bcf_expand(const bcf_packet *packets, size_t count, const uint16_t *time_offset_100ns,
                const uint8_t *laser, const uint8_t *ring_of_laser, double *time_s,
                uint64_t *packet, uint8_t *ring);
uint64_t bcf_bench_pass(const bc_kernel *kernel, const uint8_t *data, size_t count,
                        double *checksum);
extern size_t bcf_streaming_bytes;
"""

SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "beamcal/bc_correct.h"
#include "beamcal/bc_pcap_reader.h"
#include <emmintrin.h>
""" + TYPES + r"""
static void *bcf_kernel_new(const bc_table *table, bc_kernel **kernel, bc_status *status)
{
    void *memory = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    if (memory == NULL) {
        *status = BC_ERR_BUFFER_TOO_SMALL;
        return NULL;
    }
    *status = bc_kernel_init(memory, table, kernel);
    if (*status != BC_OK) {
        free(memory);
        return NULL;
    }
    return memory;
}

static void bcf_kernel_free(void *memory) { free(memory); }

#define BCF_HOUR_S 3600.0

static double bcf_resolve(double gps_s, double capture_s)
{
    return nearbyint((capture_s - gps_s) / BCF_HOUR_S) * BCF_HOUR_S + gps_s;
}

static double bcf_packet_time(bcf_time_state *t, uint32_t gps_us, double capture_s)
{
    const double gps_s = (double)gps_us * 1e-6;
    if (isfinite(capture_s))
        return bcf_resolve(gps_s, capture_s);
    if (!t->started) {
        t->base_s = t->reference_s != 0.0 ? bcf_resolve(gps_s, t->reference_s) - gps_s : 0.0;
        t->last_gps_s = gps_s;
        t->started = 1;
    }
    if (gps_s - t->last_gps_s < -BCF_HOUR_S / 2)
        t->base_s += BCF_HOUR_S;
    t->last_gps_s = gps_s;
    return t->base_s + gps_s;
}

/* The row of datagram `index` after bc_correct_packet gave st and m points (both paths below). */
static void bcf_packet_done(bcf_packet *p, const uint8_t *bytes, uint64_t index, bc_status st,
                            size_t m, bcf_time_state *time)
{
    p->index = index;
    p->status = (uint8_t)st;
    p->gps_us = 0;
    p->points = 0;
    p->dual = 0;
    p->time_s = NAN;
    if (st != BC_OK)
        return;
    p->gps_us = (uint32_t)bytes[1200] | (uint32_t)bytes[1201] << 8 |
                (uint32_t)bytes[1202] << 16 | (uint32_t)bytes[1203] << 24;
    p->points = (uint16_t)m;
    /* dual return mode: block 2 repeats block 0's rotation (sensor-packet.md) */
    p->dual = bytes[2] == bytes[202] && bytes[3] == bytes[203];
    p->time_s = bcf_packet_time(time, p->gps_us, p->capture_s);
    if (!time->have_time || p->time_s < time->first_s)
        time->first_s = p->time_s;
    if (!time->have_time || p->time_s > time->last_s)
        time->last_s = p->time_s;
    time->have_time = 1;
}

/* Streaming (non-temporal) copy: the destination's cache lines are written without being read
 * first and without filling the cache. */
static void bcf_nt_copy(void *dst, const void *src, size_t bytes)
{
    uint8_t *d = dst;
    const uint8_t *s = src;
    size_t head = (16u - ((uintptr_t)d & 15u)) & 15u;
    if (head > bytes)
        head = bytes;
    memcpy(d, s, head);
    d += head; s += head; bytes -= head;
    for (; bytes >= 64; bytes -= 64, d += 64, s += 64) {
        __m128i a = _mm_loadu_si128((const __m128i *)s), b = _mm_loadu_si128((const __m128i *)(s + 16));
        __m128i c = _mm_loadu_si128((const __m128i *)(s + 32)), e = _mm_loadu_si128((const __m128i *)(s + 48));
        _mm_stream_si128((__m128i *)d, a);
        _mm_stream_si128((__m128i *)(d + 16), b);
        _mm_stream_si128((__m128i *)(d + 32), c);
        _mm_stream_si128((__m128i *)(d + 48), e);
    }
    for (; bytes >= 16; bytes -= 16, d += 16, s += 16)
        _mm_stream_si128((__m128i *)d, _mm_loadu_si128((const __m128i *)s));
    memcpy(d, s, bytes);
}

/* Correct `count` datagrams stored `stride` bytes apart (lengths[i] their true lengths; a
 * length above stride is refused by the kernel's length check before any read). Columns must
 * hold count * 384 points; x_m, y_m, z_m are required, any other column may be NULL (not
 * computed). Returns the points written. packets[i] (capture_s preset by the caller, or set
 * NaN here when time->capture_unknown) gets
 * index, status, gps_us, points (how many of the points are datagram i's, in order), dual
 * (dual return mode) and time_s; `time` keeps the hour count and the first / last time across
 * calls. One pass: the per-chunk cost from Python is one call.
 *
 * streaming, for chunks whose columns do not stay in the cache: each datagram is corrected
 * into one L1-resident 384-point set of columns and streamed from there into the chunk's
 * columns. A kernel storing straight into 6+ MB of columns reads every line before writing it
 * (the stores' read-for-ownership) through memory the other jobs share; measured on 1000
 * packets with the bench's columns, interleaved: 549-638 Mpts/s direct, 663-758 this way. */
static inline __attribute__((always_inline)) size_t
bcf_correct_rows(const bc_kernel *kernel, const uint8_t *data, size_t stride,
                 const uint32_t *lengths, size_t count, uint64_t first_index, bcf_columns *out,
                 bc_correct_counters *counters, bcf_packet *packets, bcf_time_state *time,
                 const int streaming)
{
    enum { K = BC_PKT_POINTS_PER_PACKET };
    /* the streaming path's set, on the stack (8 KB): the C call runs without the GIL, and
     * threads (a Dask worker's, a user's) may correct chunks at the same time */
    _Alignas(64) float sx[K], sy[K], sz[K];
    _Alignas(64) uint8_t sin_[K], sid[K], sbl[K];
    _Alignas(64) uint16_t sto[K], saz[K], sra[K];
    size_t n = 0;
    for (size_t i = 0; i < count; i++) {
        const uint8_t *bytes = data + i * stride;
        bcf_packet *p = &packets[i];
        if (time->capture_unknown)
            p->capture_s = NAN;
        /* column c of the points: the chunk's at n, or the streaming set (NULL: not computed) */
#define BCF_AT(column, s) ((out->column) == NULL ? NULL : streaming ? (s) : out->column + n)
        bc_points pts = {BCF_AT(x_m, sx), BCF_AT(y_m, sy), BCF_AT(z_m, sz),
                         BCF_AT(intensity, sin_), BCF_AT(laser, sid),
                         BCF_AT(time_offset_100ns, sto), BCF_AT(azimuth_cdeg, saz),
                         BCF_AT(range_raw, sra), BCF_AT(block, sbl), K, 0};
#undef BCF_AT
        size_t length = lengths[i];
        if (length > stride)
            length = stride + 1u;  /* still the wrong length; never read past the slot */
        const bc_status st = bc_correct_packet(kernel, bytes, length, &pts, counters);
        bcf_packet_done(p, bytes, first_index + i, st, pts.count, time);
        if (st != BC_OK)
            continue;
        const size_t m = pts.count;
        if (streaming) {
            bcf_nt_copy(out->x_m + n, sx, m * 4);
            bcf_nt_copy(out->y_m + n, sy, m * 4);
            bcf_nt_copy(out->z_m + n, sz, m * 4);
            if (out->intensity) bcf_nt_copy(out->intensity + n, sin_, m);
            if (out->laser) bcf_nt_copy(out->laser + n, sid, m);
            if (out->block) bcf_nt_copy(out->block + n, sbl, m);
            if (out->time_offset_100ns) bcf_nt_copy(out->time_offset_100ns + n, sto, m * 2);
            if (out->azimuth_cdeg) bcf_nt_copy(out->azimuth_cdeg + n, saz, m * 2);
            if (out->range_raw) bcf_nt_copy(out->range_raw + n, sra, m * 2);
        }
        n += m;
    }
    if (streaming)
        _mm_sfence();
    return n;
}

/* Above this many bytes of columns per chunk the output goes around the cache; below it the
 * consumer finds its chunk (and the one before it) in the cache. Streaming 8000 packets with
 * the bench's columns: 1000- and 2048-packet chunks (6.1 / 12.6 MB) 459 / 543 Mpts/s stored
 * directly, 573 / 654 streamed (load 6.6); 384 / 512 / 768-packet chunks (2.4 / 3.1 / 4.7 MB)
 * 414 / 413 / 400 directly, 311 / 317 / 332 streamed (load 16). A variable: the benchmark and
 * the tests set it to compare the two paths on the same chunks. */
static size_t bcf_streaming_bytes = 5u << 20;

/* Either path; counters are this chunk's (zeroed here: the binding keeps one struct per
 * stream). */
static size_t bcf_correct_chunk(const bc_kernel *kernel, const uint8_t *data, size_t stride,
                                const uint32_t *lengths, size_t count, uint64_t first_index,
                                bcf_columns *out, bc_correct_counters *counters,
                                bcf_packet *packets, bcf_time_state *time)
{
    memset(counters, 0, sizeof *counters);   /* this chunk's counts (one struct per stream) */
    size_t bytes_per_point = 12;
    bytes_per_point += (out->intensity != NULL) + (out->laser != NULL) + (out->block != NULL);
    bytes_per_point += 2u * ((out->time_offset_100ns != NULL) + (out->azimuth_cdeg != NULL) +
                             (out->range_raw != NULL));
    /* (two calls: each path compiled with its constant) */
    if (count * BC_PKT_POINTS_PER_PACKET * bytes_per_point > bcf_streaming_bytes)
        return bcf_correct_rows(kernel, data, stride, lengths, count, first_index, out,
                                counters, packets, time, 1);
    return bcf_correct_rows(kernel, data, stride, lengths, count, first_index, out, counters,
                            packets, time, 0);
}

/* Per-point columns from the packet table: absolute time (packet time + firing offset; needs
 * time_offset_100ns), stream packet index and ring (lookup of the laser; needs laser). Any
 * output may be NULL. */
static void bcf_expand(const bcf_packet *packets, size_t count,
                       const uint16_t *time_offset_100ns, const uint8_t *laser,
                       const uint8_t *ring_of_laser, double *time_s, uint64_t *packet,
                       uint8_t *ring)
{
    size_t n = 0;
    for (size_t i = 0; i < count; i++) {
        const size_t end = n + packets[i].points;
        if (time_s) {
            const double t = packets[i].time_s;
            for (size_t k = n; k < end; k++)
                time_s[k] = t + (double)time_offset_100ns[k] * 1e-7;
        }
        if (packet)
            for (size_t k = n; k < end; k++)
                packet[k] = packets[i].index;
        if (ring)
            for (size_t k = n; k < end; k++)
                ring[k] = ring_of_laser[laser[k]];
        n = end;
    }
}

/* One pass of `beamcal-bench kernel`'s decode + correct loop (bench_kernel.c run_model_alt,
 * mode 0): every datagram into the same cache-resident 384-point buffer (x y z intensity laser
 * time_offset), for tools/bench_binding.py to time the C kernel in the binding's own process,
 * interleaved with the binding's passes (the same load on both). Returns the points (0 if a
 * packet was refused: the benchmark's packets are all valid). */
static uint64_t bcf_bench_pass(const bc_kernel *kernel, const uint8_t *data, size_t count,
                               double *checksum)
{
    _Alignas(64) float x[BC_PKT_POINTS_PER_PACKET], y[BC_PKT_POINTS_PER_PACKET],
        z[BC_PKT_POINTS_PER_PACKET];
    _Alignas(64) uint8_t in[BC_PKT_POINTS_PER_PACKET], id[BC_PKT_POINTS_PER_PACKET];
    _Alignas(64) uint16_t to[BC_PKT_POINTS_PER_PACKET];
    bc_points out = {x, y, z, in, id, to, NULL, NULL, NULL, BC_PKT_POINTS_PER_PACKET, 0};
    bc_correct_counters cnt;
    memset(&cnt, 0, sizeof cnt);
    double acc = 0.0;
    for (size_t i = 0; i < count; i++) {
        if (bc_correct_packet(kernel, data + i * BC_PKT_PACKET_BYTES, BC_PKT_PACKET_BYTES, &out,
                              &cnt) != BC_OK)
            return 0;
        acc += (double)x[i % BC_PKT_POINTS_PER_PACKET];
    }
    *checksum += acc;
    return cnt.points;
}

/* Read past `count` datagrams (to start at a piece of a capture). Returns how many were
 * skipped (fewer at the end of the file), or -1 on a read error. */
static int64_t bcf_pcap_skip(bc_pcap_reader *reader, uint64_t count)
{
    uint64_t n = 0;
    while (n < count) {
        const int rc = bc_pcap_next(reader, NULL, NULL, NULL, NULL);
        if (rc < 0)
            return -1;
        if (rc == 0)
            break;
        n++;
    }
    return (int64_t)n;
}

/* Up to max_count datagrams into slots of `stride` bytes (longer ones are cut, their true
 * length kept). 1: more may follow, 0: end of file, -1: read error. */
static int bcf_pcap_read(bc_pcap_reader *reader, uint8_t *data, size_t stride, size_t max_count,
                         uint32_t *lengths, uint64_t *timestamp_ns, size_t *count)
{
    size_t n = 0;
    int rc = 1;
    while (n < max_count) {
        const uint8_t *payload;
        size_t length;
        uint64_t ns = 0;
        rc = bc_pcap_next(reader, &payload, &length, &ns, NULL);
        if (rc != 1)
            break;
        memcpy(data + n * stride, payload, length < stride ? length : stride);
        lengths[n] = length > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)length;
        timestamp_ns[n] = ns;
        n++;
    }
    *count = n;
    return rc;
}
"""


def libraries(build: pathlib.Path) -> list:
    found = sorted((build / "firmware").glob("libbeamcal*.a"))
    if not found:
        sys.exit(f"build_fast: no libbeamcal*.a under {build}/firmware: run `make build-release` first")
    return found


def fingerprint(libs) -> str:
    digest = hashlib.sha256((CDEF + SOURCE).encode())
    for lib in libs:
        digest.update(lib.read_bytes())
    digest.update(sys.version.encode())
    return digest.hexdigest()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--build", default=str(ROOT / "build"), help="CMake build directory (default build/)")
    parser.add_argument("--force", action="store_true", help="rebuild even if up to date")
    args = parser.parse_args(argv)
    build = pathlib.Path(args.build).resolve()
    out = build / "python"
    libs = libraries(build)
    stamp = out / f"{MODULE}.sha256"
    want = fingerprint(libs)
    if not args.force and stamp.is_file() and stamp.read_text().strip() == want \
            and list(out.glob(f"{MODULE}*.so")):
        return 0
    import cffi
    ffi = cffi.FFI()
    ffi.cdef(CDEF)
    ffi.set_source(MODULE, SOURCE, include_dirs=[str(ROOT / "firmware" / "include")],
                   extra_link_args=["-Wl,--start-group", *map(str, libs), "-Wl,--end-group",
                                    "-lpcap", "-lm"],
                   extra_compile_args=["-O3", "-std=c11", "-march=native", "-ffp-contract=off"])
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="build_fast.") as tmp:
        built = pathlib.Path(ffi.compile(tmpdir=tmp, verbose=False))
        for old in out.glob(f"{MODULE}*.so"):
            old.unlink()
        target = out / built.name
        shutil.copy2(built, out / (built.name + ".tmp"))
        (out / (built.name + ".tmp")).replace(target)
    # a smoke check in a fresh interpreter: the module loads and the symbols resolve
    check = ("import sys; sys.path.insert(0, sys.argv[1]); import _beamcal_fast as m; "
             "assert m.lib.bc_kernel_size() > 0")
    subprocess.run([sys.executable, "-c", check, str(out)], check=True)
    stamp.write_text(want + "\n")
    print(f"build_fast: {target.relative_to(ROOT) if target.is_relative_to(ROOT) else target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
