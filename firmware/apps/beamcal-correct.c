/* beamcal-correct --table T.bcal IN.pcap --csv OUT.csv
 * Corrects every sensor datagram (UDP to port 2368) of a pcap/pcapng capture and writes one CSV
 * row per valid return. `packet` is the index of the sensor datagram (UDP to port 2368) in file
 * order, counting malformed ones too, so that rows map back to the capture. */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "beamcal/bc_correct.h"
#include "beamcal/bc_pcap_reader.h"

#define BC_MAX_TABLE_BYTES (1u << 24)

static void usage(FILE *f)
{
    fprintf(f,
            "usage: beamcal-correct --table T.bcal IN.pcap --csv OUT.csv\n"
            "  --table T.bcal   calibration table (protocol/calibration-table.md)\n"
            "  IN.pcap          pcap or pcapng capture; UDP to port %u is sensor data\n"
            "  --csv OUT.csv    output, '-' for stdout: packet,block,laser,azimuth_cdeg,\n"
            "                   range_raw,intensity,x,y,z (metres, sensor frame of Eq. (1))\n"
            "  --port N         sensor data port (default %u)\n"
            "  --azimuth MODE   firing angle for the points (protocol/sensor-packet.md):\n"
            "                   interpolated (default, no rounding) or rounded (to 0.01 deg, as\n"
            "                   velodyne-decoder 3.1); the azimuth_cdeg column is the rounded one\n"
            "  --kernel-paths   list the correction kernel paths (built, run by this CPU) and exit;\n"
            "                   BEAMCAL_KERNEL_PATH=generic|avx2|avx512|avx512vbmi2|neon forces one\n"
            "  --help           this text\n"
            "`packet` counts every sensor datagram in file order, malformed ones included.\n"
            "A summary goes to stderr. Exit 0 ok, 1 bad input, 2 usage.\n",
            BC_PKT_DATA_PORT, BC_PKT_DATA_PORT);
}

static uint8_t *read_file(const char *path, size_t *size, char *err, size_t errlen)
{
    FILE *f = fopen(path, "rb");
    if (f == NULL) {
        snprintf(err, errlen, "cannot open: %s", strerror(errno));
        return NULL;
    }
    uint8_t *buf = malloc(BC_MAX_TABLE_BYTES + 1u);
    if (buf == NULL) {
        fclose(f);
        snprintf(err, errlen, "out of memory");
        return NULL;
    }
    const size_t n = fread(buf, 1, BC_MAX_TABLE_BYTES + 1u, f);
    const int bad = ferror(f);
    fclose(f);
    if (bad || n > BC_MAX_TABLE_BYTES) {
        snprintf(err, errlen, bad ? "read error" : "file larger than 16 MiB");
        free(buf);
        return NULL;
    }
    *size = n;
    return buf;
}

int main(int argc, char **argv)
{
    const char *table_path = NULL, *pcap_path = NULL, *csv_path = NULL;
    unsigned long port = BC_PKT_DATA_PORT;
    bc_azimuth_mode azimuth_mode = BC_AZIMUTH_INTERPOLATED;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (strcmp(a, "--kernel-paths") == 0) {
            /* one line per path: "NAME yes" or "NAME no: REASON" (tests skip what cannot run) */
            for (int p = BC_KERNEL_PATH_GENERIC; p < BC_KERNEL_PATH_COUNT; p++) {
                const bc_kernel_path_id id = (bc_kernel_path_id)p;
                printf("%s %s\n", bc_kernel_path_name(id),
                       bc_kernel_path_supported(id) ? "yes"
                       : bc_kernel_path_built(id)   ? "no: not supported by this CPU"
                                                    : "no: not built for this architecture");
            }
            return 0;
        } else if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            usage(stdout);
            return 0;
        } else if (strcmp(a, "--table") == 0 && i + 1 < argc) {
            table_path = argv[++i];
        } else if (strcmp(a, "--csv") == 0 && i + 1 < argc) {
            csv_path = argv[++i];
        } else if (strcmp(a, "--port") == 0 && i + 1 < argc) {
            char *end;
            port = strtoul(argv[++i], &end, 10);
            if (*end != '\0' || port == 0 || port > 65535) {
                fprintf(stderr, "beamcal-correct: bad --port '%s'\n", argv[i]);
                usage(stderr);
                return 2;
            }
        } else if (strcmp(a, "--azimuth") == 0 && i + 1 < argc) {
            const char *m = argv[++i];
            if (strcmp(m, "interpolated") == 0) {
                azimuth_mode = BC_AZIMUTH_INTERPOLATED;
            } else if (strcmp(m, "rounded") == 0) {
                azimuth_mode = BC_AZIMUTH_ROUNDED;
            } else {
                fprintf(stderr, "beamcal-correct: bad --azimuth '%s' (interpolated or rounded)\n", m);
                usage(stderr);
                return 2;
            }
        } else if (a[0] == '-' && a[1] != '\0') {
            fprintf(stderr, "beamcal-correct: unknown or incomplete option '%s'\n", a);
            usage(stderr);
            return 2;
        } else if (pcap_path == NULL) {
            pcap_path = a;
        } else {
            fprintf(stderr, "beamcal-correct: unexpected argument '%s'\n", a);
            usage(stderr);
            return 2;
        }
    }
    if (table_path == NULL || pcap_path == NULL || csv_path == NULL) {
        fprintf(stderr, "beamcal-correct: --table, IN.pcap and --csv are required\n");
        usage(stderr);
        return 2;
    }

    char err[BC_PCAP_ERRBUF_SIZE];
    size_t table_size = 0;
    uint8_t *table_bytes = read_file(table_path, &table_size, err, sizeof err);
    if (table_bytes == NULL) {
        fprintf(stderr, "beamcal-correct: %s: %s\n", table_path, err);
        return 1;
    }
    static bc_table table;
    bc_table_diagnostic diag = {-1, NULL};
    bc_status st = bc_table_parse(table_bytes, table_size, &table, &diag);
    free(table_bytes);
    if (st != BC_OK) {
        char where[96];
        fprintf(stderr, "beamcal-correct: %s: invalid calibration table: %s%s\n", table_path,
                bc_strerror(st), bc_table_diagnostic_text(&diag, where, sizeof where));
        return 1;
    }
    void *kmem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    bc_kernel *kernel = NULL;
    if (kmem == NULL || (st = bc_kernel_init(kmem, &table, &kernel)) != BC_OK) {
        fprintf(stderr, "beamcal-correct: kernel init failed: %s\n",
                kmem ? bc_strerror(st) : "out of memory");
        free(kmem);
        return 1;
    }
    bc_kernel_set_azimuth_mode(kernel, azimuth_mode);

    bc_pcap_reader *reader = bc_pcap_open(pcap_path, err);
    if (reader == NULL) {
        fprintf(stderr, "beamcal-correct: %s\n", err);
        free(kmem);
        return 1;
    }
    bc_pcap_set_port_filter(reader, (uint16_t)port);

    FILE *out = strcmp(csv_path, "-") == 0 ? stdout : fopen(csv_path, "w");
    if (out == NULL) {
        fprintf(stderr, "beamcal-correct: %s: cannot write: %s\n", csv_path, strerror(errno));
        bc_pcap_close(reader);
        free(kmem);
        return 1;
    }
    static float x[BC_PKT_POINTS_PER_PACKET], y[BC_PKT_POINTS_PER_PACKET],
        z[BC_PKT_POINTS_PER_PACKET];
    static uint8_t intensity[BC_PKT_POINTS_PER_PACKET], laser[BC_PKT_POINTS_PER_PACKET],
        block[BC_PKT_POINTS_PER_PACKET];
    static uint16_t toff[BC_PKT_POINTS_PER_PACKET], az[BC_PKT_POINTS_PER_PACKET],
        range[BC_PKT_POINTS_PER_PACKET];
    bc_points pts = {x, y, z, intensity, laser, toff, az, range, block,
                     BC_PKT_POINTS_PER_PACKET, 0};
    bc_correct_counters cnt;
    memset(&cnt, 0, sizeof cnt);
    fprintf(out, "packet,block,laser,azimuth_cdeg,range_raw,intensity,x,y,z\n");
    uint64_t index = 0;
    const uint8_t *payload;
    size_t length;
    int rc;
    while ((rc = bc_pcap_next(reader, &payload, &length, NULL, NULL)) == 1) {
        if (bc_correct_packet(kernel, payload, length, &pts, &cnt) == BC_OK) {
            for (size_t i = 0; i < pts.count; i++)
                fprintf(out, "%llu,%u,%u,%u,%u,%u,%.9f,%.9f,%.9f\n", (unsigned long long)index,
                        block[i], laser[i], az[i], range[i], intensity[i], (double)x[i],
                        (double)y[i], (double)z[i]);
        }
        index++;
    }
    int status = 0;
    if (rc < 0) {
        fprintf(stderr, "beamcal-correct: %s: %s (after %llu frames; output is partial)\n",
                pcap_path, bc_pcap_error(reader),
                (unsigned long long)bc_pcap_get_counters(reader)->frames);
        status = 1;
    }
    if (out != stdout ? fclose(out) != 0 : fflush(out) != 0) {
        fprintf(stderr, "beamcal-correct: %s: write error: %s\n", csv_path, strerror(errno));
        status = 1;
    }

    const bc_pcap_counters *pc = bc_pcap_get_counters(reader);
    uint64_t malformed = 0;
    for (int s = 0; s < BC_STATUS_COUNT; s++)
        malformed += cnt.malformed[s];
    fprintf(stderr,
            "beamcal-correct: table id %08x (%s, %u lasers, kernel path %s), %llu frames: %llu "
            "sensor datagrams, %llu corrected, %llu malformed\n",
            bc_kernel_table_id(kernel),
            bc_model_name(table.model_id), table.laser_count, bc_kernel_path(kernel),
            (unsigned long long)pc->frames, (unsigned long long)index,
            (unsigned long long)cnt.packets, (unsigned long long)malformed);
    fprintf(stderr,
            "beamcal-correct: %llu points, %llu no-return, %llu dual duplicates, %llu of "
            "disabled lasers\n",
            (unsigned long long)cnt.points, (unsigned long long)cnt.no_return,
            (unsigned long long)cnt.dual_duplicate, (unsigned long long)cnt.disabled_laser);
    if (malformed) {
        fprintf(stderr, "beamcal-correct: malformed sensor datagrams:");
        for (int s = 0; s < BC_STATUS_COUNT; s++)
            if (cnt.malformed[s])
                fprintf(stderr, " %llu %s;", (unsigned long long)cnt.malformed[s],
                        bc_strerror((bc_status)s));
        fprintf(stderr, "\n");
    }
    fprintf(stderr, "beamcal-correct: frames skipped %llu, malformed %llu:",
            (unsigned long long)pc->skipped, (unsigned long long)pc->malformed);
    for (int r = 0; r < BC_PCAP_REASON_COUNT; r++)
        fprintf(stderr, " %s=%llu", bc_pcap_reason_name((bc_pcap_reason)r),
                (unsigned long long)pc->by_reason[r]);
    fprintf(stderr, "\n");
    if (rc >= 0 && cnt.packets == 0) {
        /* an empty result is never a success: another sensor model, another port, no traffic */
        if (index == 0)
            fprintf(stderr, "beamcal-correct: %s: no UDP datagrams to port %u: not an HDL-64E S2 "
                            "data capture?\n", pcap_path, (unsigned)BC_PKT_DATA_PORT);
        else
            fprintf(stderr, "beamcal-correct: %s: none of the %llu sensor datagrams is a valid "
                            "HDL-64E S2 data packet (another sensor model?)\n",
                    pcap_path, (unsigned long long)index);
        status = 1;
    }
    bc_pcap_close(reader);
    free(kmem);
    return status;
}
