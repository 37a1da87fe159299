/* beamcal-replay: send the sensor packets of a pcap/pcapng over UDP at the recorded timing,
 * N times faster, or as fast as possible; bounded in loops, packets and seconds. */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <getopt.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "beamcal/bc_pcap_reader.h"
#include "beamcal/bc_protocol.h"
#include "udp_addr.h"

static const char USAGE[] =
    "usage: beamcal-replay IN.pcap --to ADDR:PORT [--speed N | --max] [--loop K]\n"
    "                      [--port P] [--max-packets N] [--max-seconds S]\n"
    "Sends the UDP payloads to port P (default 2368, 0 = every UDP datagram) of a pcap or pcapng\n"
    "to ADDR:PORT ([IPv6]:PORT ok) at the recorded timing (--speed 1), N times faster, or as fast\n"
    "as possible (--max), K times over (default 1, at most 1000000). Stops after --max-packets\n"
    "(default 100000000) or --max-seconds (default 3600). Prints one JSON summary line.\n";

static volatile sig_atomic_t g_stop;
static void on_signal(int sig) { g_stop = sig; }

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static int number(const char *s, double lo, double hi, double *out)
{
    char *e;
    double v = strtod(s, &e);
    if (!*s || *e || !(v >= lo && v <= hi))
        return -1;
    *out = v;
    return 0;
}

int main(int argc, char **argv)
{
    enum { O_TO = 256, O_SPEED, O_MAX, O_LOOP, O_PORT, O_MAXPKT, O_MAXSEC, O_HELP };
    static const struct option longopts[] = {
        {"to", required_argument, 0, O_TO}, {"speed", required_argument, 0, O_SPEED},
        {"max", no_argument, 0, O_MAX}, {"loop", required_argument, 0, O_LOOP},
        {"port", required_argument, 0, O_PORT}, {"max-packets", required_argument, 0, O_MAXPKT},
        {"max-seconds", required_argument, 0, O_MAXSEC}, {"help", no_argument, 0, O_HELP}, {0, 0, 0, 0}};
    const char *to = NULL;
    double speed = 1, loops = 1, port = BC_PKT_DATA_PORT, max_packets = 1e8, max_seconds = 3600;
    int have_speed = 0, have_max = 0;
    for (;;) {
        int which = -1;
        int c = getopt_long(argc, argv, "h", longopts, &which);
        if (c == -1)
            break;
        int bad = 0;
        switch (c) {
        case O_TO: to = optarg; break;
        case O_SPEED: bad = number(optarg, 1e-3, 1e6, &speed); have_speed = 1; break;
        case O_MAX: have_max = 1; break;
        case O_LOOP: bad = number(optarg, 1, 1e6, &loops) || loops != (double)(long long)loops; break;
        case O_PORT: bad = number(optarg, 0, 65535, &port); break;
        case O_MAXPKT: bad = number(optarg, 0, 1e12, &max_packets); break;
        case O_MAXSEC: bad = number(optarg, 0, 1e7, &max_seconds); break;
        case 'h':
        case O_HELP: fputs(USAGE, stdout); return 0;
        default: fputs(USAGE, stderr); return 2;
        }
        if (bad) {
            fprintf(stderr, "beamcal-replay: bad value '%s' for --%s\n", optarg,
                    which >= 0 ? longopts[which].name : "?");
            return 2;
        }
    }
    if (optind != argc - 1 || !to) {
        fprintf(stderr, "beamcal-replay: need exactly one IN.pcap and --to ADDR:PORT\n%s", USAGE);
        return 2;
    }
    if (have_speed && have_max) {
        fprintf(stderr, "beamcal-replay: --speed and --max exclude each other\n");
        return 2;
    }
    if (have_max)
        speed = 0;
    const char *path = argv[optind];
    bcd_addr dest;   /* the port is required (no default) and must not be 0 */
    if (bcd_parse_addr(to, 0, &dest) != 0 || bcd_port(&dest) == 0) {
        fprintf(stderr, "beamcal-replay: --to %s: expected ADDR:PORT or [IPv6]:PORT\n", to);
        return 2;
    }
    int fd = socket(dest.ss.ss_family, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd < 0 || connect(fd, (struct sockaddr *)&dest.ss, dest.len) != 0) {
        fprintf(stderr, "beamcal-replay: %s: %s\n", to, strerror(errno));
        return 1;
    }
    int sndbuf = 4 << 20;
    setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    uint64_t start = mono_ns(), deadline = start + (uint64_t)(max_seconds * 1e9);
    uint64_t sent = 0, errors = 0, frames = 0, skipped = 0, malformed = 0;
    uint64_t loop_base_ns = 0;   /* recorded time offset at which the current loop starts */
    int rc = 0, stop = 0;
    for (unsigned long loop = 0; loop < (unsigned long)loops && !stop; loop++) {
        char err[BC_PCAP_ERRBUF_SIZE] = "";
        bc_pcap_reader *r = bc_pcap_open(path, err);
        if (!r) {
            fprintf(stderr, "beamcal-replay: %s: %s\n", path, err);
            return 1;
        }
        bc_pcap_set_port_filter(r, (uint16_t)port);
        uint64_t first = 0, last = 0, count = 0;
        for (;;) {
            if (g_stop || sent >= (uint64_t)max_packets || mono_ns() >= deadline) {
                stop = 1;
                break;
            }
            const uint8_t *payload;
            size_t length;
            uint64_t ts;
            int got = bc_pcap_next(r, &payload, &length, &ts, NULL);
            if (got == 0)
                break;
            if (got < 0) {
                fprintf(stderr, "beamcal-replay: %s: %s\n", path, bc_pcap_error(r));
                rc = 1;
                stop = 1;
                break;
            }
            if (count++ == 0)
                first = ts;
            last = ts > last ? ts : last;
            if (speed > 0) {
                uint64_t rec = loop_base_ns + (ts > first ? ts - first : 0);
                uint64_t target = start + (uint64_t)((double)rec / speed);
                if (target > deadline)
                    target = deadline;
                for (int guard = 0; guard < 1000 && !g_stop && mono_ns() < target; guard++) {
                    struct timespec t = {(time_t)(target / 1000000000u), (long)(target % 1000000000u)};
                    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
                }
            }
            if (send(fd, payload, length, 0) == (ssize_t)length)
                sent++;
            else
                errors++;
        }
        const bc_pcap_counters *c = bc_pcap_get_counters(r);
        frames += c->frames;
        skipped += c->skipped;
        malformed += c->malformed;
        bc_pcap_close(r);
        if (count == 0) {
            fprintf(stderr, "beamcal-replay: %s: no datagrams to port %g\n", path, port);
            break;
        }
        /* the next loop continues one mean packet interval after this loop's last packet */
        uint64_t span = last - first;
        loop_base_ns += span + (count > 1 ? span / (count - 1) : 288000u);
    }
    double secs = (double)(mono_ns() - start) * 1e-9;
    printf("{\"sent\":%llu,\"send_errors\":%llu,\"frames\":%llu,\"skipped\":%llu,\"malformed\":%llu,"
           "\"seconds\":%.3f,\"rate_pps\":%.1f}\n",
           (unsigned long long)sent, (unsigned long long)errors, (unsigned long long)frames,
           (unsigned long long)skipped, (unsigned long long)malformed, secs, secs > 0 ? (double)sent / secs : 0.0);
    close(fd);
    return rc;
}
