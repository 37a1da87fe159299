/* beamcal-can-dump: print (and optionally send) the CAN status frames the C encoder produces for
 * status values given on the command line, as candump log lines `(t) can0 6B0#0102...`.
 * Used by tests/python/test_can_dbc.py to check the encoder against the DBC with cantools. */
#define _GNU_SOURCE
#include <errno.h>
#include <getopt.h>
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "beamcal/bc_can.h"
#include "beamcal/bc_can_socketcan.h"

static const char USAGE[] =
    "usage: beamcal-can-dump [--state starting|running|degraded|error|N] [--reload-refused]\n"
    "         [--table-id N] [--uptime S] [--packet-rate HZ] [--points-rate PTS_PER_S] [--rpm R]\n"
    "         [--kernel-drops N] [--malformed N] [--gaps N] [--send-errors N]\n"
    "         [--p50 US] [--p99 US] [--gps-status CODE] [--time-jumps N] [--counter N] [--cycles K]\n"
    "         [--iface NAME] [--time T]\n"
    "         [--send IFACE]\n"
    "Prints the frames of K publish cycles (counter, counter+1, ...) in candump log format;\n"
    "with --send also sends them through SocketCAN on IFACE.\n";

static int fail(const char *option, const char *value, const char *why)
{
    fprintf(stderr, "beamcal-can-dump: error: %s '%s': %s\n", option, value, why);
    return 2;
}

static int parse_double(const char *option, const char *text, double *out)
{
    char *end = NULL;
    errno = 0;
    const double value = strtod(text, &end);
    if (end == text || *end != '\0') {
        return fail(option, text, "not a number");
    }
    *out = value; /* out-of-range, negative, inf and nan are allowed: the encoder saturates */
    return 0;
}

static int parse_u64(const char *option, const char *text, uint64_t *out)
{
    char *end = NULL;
    errno = 0;
    if (text[0] == '-') {
        return fail(option, text, "must not be negative");
    }
    const unsigned long long value = strtoull(text, &end, 0);
    if (end == text || *end != '\0') {
        return fail(option, text, "not an unsigned integer");
    }
    if (errno == ERANGE) {
        return fail(option, text, "larger than 2^64-1");
    }
    *out = (uint64_t)value;
    return 0;
}

static int parse_state(const char *text, bc_can_state *out)
{
    static const char *const names[] = {"starting", "running", "degraded", "error"};
    for (int i = 0; i < 4; ++i) {
        if (strcmp(text, names[i]) == 0) {
            *out = (bc_can_state)i;
            return 0;
        }
    }
    uint64_t number = 0;
    if (parse_u64("--state", text, &number) != 0 || number > 255) {
        return fail("--state", text, "expected starting, running, degraded, error or 0..255");
    }
    int raw = (int)number; /* deliberately allows unknown states: the encoder sends them as error */
    memcpy(out, &raw, sizeof raw < sizeof *out ? sizeof raw : sizeof *out);
    return 0;
}

static void print_frame(double t, const char *iface, const bc_can_frame *frame)
{
    printf("(%.6f) %s %03" PRIX32 "#", t, iface, frame->id);
    for (unsigned i = 0; i < frame->dlc; ++i) {
        printf("%02X", frame->data[i]);
    }
    printf("\n");
}

int main(int argc, char **argv)
{
    enum { O_STATE = 256, O_RELOAD, O_TABLE, O_UPTIME, O_PKT, O_PTS, O_RPM, O_KDROP, O_MAL,
           O_GAPS, O_SERR, O_P50, O_P99, O_COUNTER, O_CYCLES, O_IFACE, O_TIME, O_SEND, O_GPS, O_JUMPS,
           O_HELP };
    static const struct option options[] = {
        {"state", required_argument, NULL, O_STATE}, {"reload-refused", no_argument, NULL, O_RELOAD},
        {"table-id", required_argument, NULL, O_TABLE}, {"uptime", required_argument, NULL, O_UPTIME},
        {"packet-rate", required_argument, NULL, O_PKT}, {"points-rate", required_argument, NULL, O_PTS},
        {"rpm", required_argument, NULL, O_RPM}, {"kernel-drops", required_argument, NULL, O_KDROP},
        {"malformed", required_argument, NULL, O_MAL}, {"gaps", required_argument, NULL, O_GAPS},
        {"send-errors", required_argument, NULL, O_SERR}, {"p50", required_argument, NULL, O_P50},
        {"p99", required_argument, NULL, O_P99}, {"counter", required_argument, NULL, O_COUNTER},
        {"cycles", required_argument, NULL, O_CYCLES}, {"iface", required_argument, NULL, O_IFACE},
        {"time", required_argument, NULL, O_TIME}, {"send", required_argument, NULL, O_SEND},
        {"gps-status", required_argument, NULL, O_GPS}, {"time-jumps", required_argument, NULL, O_JUMPS},
        {"help", no_argument, NULL, O_HELP}, {NULL, 0, NULL, 0}};

    bc_can_status status;
    memset(&status, 0, sizeof status);
    status.state = BC_CAN_STATE_RUNNING;
    uint64_t table_id = 0, counter = 0, cycles = 1;
    const char *iface = "can0", *send_iface = NULL;
    double t = -1.0;
    int rc = 0, option, index = 0;
    char name[32];
    while (rc == 0 && (option = getopt_long(argc, argv, "h", options, &index)) != -1) {
        snprintf(name, sizeof name, "--%s", option >= O_STATE ? options[index].name : "?");
        switch (option) {
        case O_STATE: rc = parse_state(optarg, &status.state); break;
        case O_RELOAD: status.reload_refused = true; break;
        case O_TABLE:
            rc = parse_u64(name, optarg, &table_id);
            if (rc == 0 && table_id > UINT32_MAX) {
                rc = fail("--table-id", optarg, "larger than 32 bits");
            }
            break;
        case O_UPTIME: rc = parse_double(name, optarg, &status.uptime_s); break;
        case O_PKT: rc = parse_double(name, optarg, &status.packet_rate_hz); break;
        case O_PTS: rc = parse_double(name, optarg, &status.points_rate_per_s); break;
        case O_RPM: rc = parse_double(name, optarg, &status.rpm); break;
        case O_KDROP: rc = parse_u64(name, optarg, &status.kernel_drops); break;
        case O_MAL: rc = parse_u64(name, optarg, &status.malformed_packets); break;
        case O_GAPS: rc = parse_u64(name, optarg, &status.rotation_gaps); break;
        case O_SERR: rc = parse_u64(name, optarg, &status.send_errors); break;
        case O_P50: rc = parse_double(name, optarg, &status.latency_p50_us); break;
        case O_P99: rc = parse_double(name, optarg, &status.latency_p99_us); break;
        case O_GPS: {
            uint64_t g = 0;
            rc = parse_u64(name, optarg, &g);
            if (rc == 0 && g > 255)
                rc = fail("--gps-status", optarg, "expected 0..255 (codes 0..5, others sent as 5 = invalid)");
            status.gps_status = (uint8_t)g;
            break;
        }
        case O_JUMPS: rc = parse_u64(name, optarg, &status.time_jumps); break;
        case O_COUNTER: rc = parse_u64(name, optarg, &counter); break;
        case O_CYCLES:
            rc = parse_u64(name, optarg, &cycles);
            if (rc == 0 && (cycles < 1 || cycles > 1000000)) {
                rc = fail("--cycles", optarg, "expected 1..1000000");
            }
            break;
        case O_IFACE: iface = optarg; break;
        case O_TIME: rc = parse_double(name, optarg, &t); break;
        case O_SEND: send_iface = optarg; break;
        case O_HELP:
        case 'h': fputs(USAGE, stdout); return 0;
        default: fputs(USAGE, stderr); return 2;
        }
    }
    if (rc != 0) {
        return rc;
    }
    if (optind < argc) {
        return fail("argument", argv[optind], "unexpected (every value is an --option)");
    }
    status.table_id = (uint32_t)table_id;
    if (t < 0.0) {
        struct timespec now;
        clock_gettime(CLOCK_REALTIME, &now);
        t = (double)now.tv_sec + (double)now.tv_nsec * 1e-9;
    }

    bc_can_socketcan can;
    bc_can_transport transport = {NULL, NULL};
    if (send_iface) {
        char message[256];
        if (bc_can_socketcan_open(&can, send_iface, message, sizeof message) != BC_OK) {
            fprintf(stderr, "beamcal-can-dump: error: %s\n", message);
            return 1;
        }
        transport = bc_can_socketcan_transport(&can);
    }
    size_t failures = 0;
    for (uint64_t cycle = 0; cycle < cycles; ++cycle) {
        status.counter = (uint8_t)((counter + cycle) & 0xFFu);
        bc_can_frame frames[BC_CAN_FRAME_COUNT];
        size_t count = 0;
        if (bc_can_encode_status(&status, frames, BC_CAN_FRAME_COUNT, &count) != BC_OK) {
            fprintf(stderr, "beamcal-can-dump: error: encoding failed\n");
            return 1;
        }
        for (size_t i = 0; i < count; ++i) {
            print_frame(t, iface, &frames[i]);
        }
        if (send_iface) {
            failures += bc_can_publish(&transport, &status);
        }
    }
    if (send_iface) {
        fprintf(stderr, "beamcal-can-dump: sent %" PRIu64 " frames on %s, %zu not sent "
                "(EAGAIN %" PRIu64 ", ENOBUFS %" PRIu64 ", other %" PRIu64 ")\n",
                can.frames_sent, send_iface, failures, can.would_block, can.no_buffers,
                can.other_errors);
        bc_can_socketcan_close(&can);
        return failures ? 1 : 0;
    }
    return 0;
}
