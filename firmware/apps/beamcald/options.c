/* beamcald command line parsing. */
#define _GNU_SOURCE
#include "options.h"
#include "notify.h"

#include <arpa/inet.h>
#include <errno.h>
#include <getopt.h>
#include <net/if.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <pwd.h>
#include <grp.h>
#include <sys/types.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include "beamcal/bc_protocol.h"
#include "beamcal/bc_version.h"
#include "cpu_model.h"

static const char USAGE[] =
    "usage: beamcald --table PATH --forward ADDR:PORT [--forward ADDR:PORT ...]\n"
    "       beamcald --config FILE [OPTION ...] [--check-config]\n"
    "                [--listen ADDR:PORT] [--source ADDR[:PORT]] [--datagram-bytes B] [--stats-interval S]\n"
    "                [--pcap IN.pcap [--speed N | --max]] [--out-pcap OUT.pcap]\n"
    "                [--forward-position] [--position-listen ADDR:PORT] [--position-port P]\n"
    "                [--watch-table] [--no-gro] [--no-gso] [--batch N] [--multicast-ttl N] [--multicast-if IF]\n"
    "                [--rcvbuf BYTES] [--realtime PRIO] [--max-wait-us N] [--hold-us N] [--max-seconds S]\n"
    "                [--can IFACE [--can-interval S]] [--kernel-path P] [--version] [--help]\n"
    "\n"
    "Receives HDL-64E S2 data packets (UDP, default 0.0.0.0:2368; IPv6 as [::]:2368), corrects\n"
    "every point with the table and forwards the corrected-point stream (protocol/point-stream.md)\n"
    "to every --forward destination (unicast or multicast). SIGHUP reloads the table (validated\n"
    "first; a bad table is refused and the old one keeps running). Stats: one JSON line on stdout\n"
    "per --stats-interval and at exit (SIGINT/SIGTERM). Logs go to stderr.\n"
    "\n"
    "  --config FILE         read options from FILE first: one 'key = value' per line, the keys\n"
    "                        are the long option names below ('table = /var/lib/beamcal/tables/\n"
    "                        front.bcal', 'forward = 127.0.0.1:2369' (repeatable), flags as\n"
    "                        'gro = true'); '#' starts a comment line; options given on the\n"
    "                        command line override the file (--forward replaces its list).\n"
    "                        An unknown key or bad value is refused naming file, line and key\n"
    "  --check-config        validate the options and load the table, print the result, exit\n"
    "                        (0 valid, 1 table refused, 2 bad option or file); also checks\n"
    "                        that the listen address is this host's and its port bindable, the\n"
    "                        CAN interface exists, --pcap is readable, --out-pcap's directory\n"
    "                        writable (a port in use is only noted)\n"
    "  --check-as USER       with --check-config: check that USER can read the table, the\n"
    "                        config and --pcap and write the --out-pcap and --evidence-dir\n"
    "                        directories (root only; run as root, the service user 'beamcal'\n"
    "                        is checked when it exists, since root itself reads everything)\n"
    "  --table PATH          calibration table (.bcal); refused at start if invalid\n"
    "  --listen ADDR:PORT    receive address (default 0.0.0.0:2368)\n"
    "  --source ADDR[:PORT]  only datagrams sent from ADDR (and PORT if given): two sensors\n"
    "                        sending to one port are split between two daemons by the kernel\n"
    "                        (a connected socket in a SO_REUSEPORT group); anything else that\n"
    "                        reaches the socket is counted in source_mismatch, not corrected\n"
    "  --forward ADDR:PORT   destination of the corrected stream (repeatable, up to 8)\n"
    "  --datagram-bytes B    output UDP payload size, 64..65507 (default 1472)\n"
    "  --stats-interval S    seconds between stats lines (default 0: only at exit)\n"
    "  --pcap IN             read sensor packets from a pcap/pcapng instead of the network\n"
    "  --speed N             pcap at N times the recorded timing (default 1)\n"
    "  --max                 pcap as fast as possible\n"
    "  --out-pcap OUT        also write the corrected stream to OUT (pcap, UDP/IPv4)\n"
    "  --forward-position    forward position packets (UDP 8308) untouched to the destinations'\n"
    "                        hosts at --position-port (default 8308)\n"
    "  --multicast-ttl N     TTL / hop limit of multicast forwards (default 1)\n"
    "  --multicast-if IF     interface of multicast forwards and of the group join when --listen\n"
    "                        is a multicast group (e.g. eth1; default: the routing table)\n"
    "  --watch-table         also reload when the table file changes (checked every second)\n"
    "  --gro, --no-gro       UDP_GRO on the receive socket: the kernel hands over datagrams of\n"
    "                        one flow that arrive together as one message (default on; a kernel\n"
    "                        without it, before 5.0, is logged and receives singly)\n"
    "  --no-gso              one send per datagram (sendmmsg) instead of UDP_SEGMENT\n"
    "  --batch N             datagrams per recvmmsg, 1..256 (default 64)\n"
    "  --rcvbuf BYTES        receive buffer (SO_RCVBUFFORCE as root, default 32 MiB)\n"
    "  --realtime PRIO       SCHED_FIFO priority 1..99 and locked memory (needs CAP_SYS_NICE)\n"
    "  --max-wait-us N       after a wake-up, wait until N us (0..1000) after its first datagram\n"
    "                        for more, but only while datagrams arrive at least twice as often\n"
    "                        as that (never at 1x: 288 us apart): fewer wake-ups at high rates,\n"
    "                        no datagram delayed by more than N us (default 0: off)\n"
    "  --hold-us N           after a partial batch wait N us (0..100000) before receiving again:\n"
    "                        fewer wake-ups (CPU) for up to N us more latency (default 0)\n"
    "  --max-seconds S       stop after S seconds (default: run until a signal)\n"
    "  --can IFACE           publish the CAN status frames (protocol/beamcal.dbc) on a SocketCAN\n"
    "                        interface (e.g. can0); unix:PATH sends each frame as a 16-byte\n"
    "                        struct can_frame to a bound Unix datagram socket (tests)\n"
    "  --can-interval S      seconds between CAN publish cycles, 0.01..3600 (default 1)\n"
    "  --monitor MODE        calibration health monitor (docs/design.md, issue 12): off, on (its\n"
    "                        own thread) or sync (its work in the point path: reproducible\n"
    "                        replays); default: the environment's BEAMCALD_MONITOR=1|sync|0,\n"
    "                        else off. Needs a build with the monitor (BEAMCAL_MONITOR)\n"
    "  --monitor-decimation N  bursts of 32 consecutive packets of every 32 x N go to the\n"
    "                        monitor, 1..1024 (default 16; 1 for a capture decimated already,\n"
    "                        as the drive simulator's; alias BEAMCALD_MONITOR_DECIMATION)\n"
    "  --evidence-dir DIR    where the monitor writes an evidence snapshot (the last two\n"
    "                        revolutions as pcap + the estimates as JSON) when a laser turns\n"
    "                        stale (default: BEAMCALD_EVIDENCE_DIR, else none)\n"
    "  --kernel-path P       correction kernel: generic, avx2, avx512, avx512vbmi2 or neon\n"
    "                        (default: BEAMCAL_KERNEL_PATH, else the best this CPU runs);\n"
    "                        a path the CPU cannot run is refused at start\n"
    "  --version             version, kernel path and CPU, then exit\n";

/* "beamcald 0.9.0, kernel path avx2 (best on this CPU: avx2), CPU ..."; 0, or -1 when the
 * requested path cannot run here (the reason is printed instead of the path). */
static int print_version(bc_kernel_path_id requested)
{
    char cpu[256];
    bc_app_cpu_model(cpu, sizeof cpu);
    bc_kernel_path_id path = requested;
    bc_status st = BC_OK;
    if (path == BC_KERNEL_PATH_AUTO)
        st = bc_kernel_path_default(&path);
    else if (!bc_kernel_path_supported(path))
        st = BC_ERR_KERNEL_PATH_UNSUPPORTED;
    printf("beamcald %s (beamcal library %s), ", BC_VERSION_STRING, BC_VERSION_STRING);
    if (st == BC_OK)
        printf("kernel path %s", bc_kernel_path_name(path));
    else
        printf("kernel path %s: %s",
               path == BC_KERNEL_PATH_COUNT ? "(BEAMCAL_KERNEL_PATH)" : bc_kernel_path_name(path),
               bc_strerror(st));
    printf(" (best on this CPU: %s), CPU %s\n", bc_kernel_path_name(bc_kernel_path_best()), cpu);
    return st == BC_OK ? 0 : -1;
}

static int parse_double(const char *s, double lo, double hi, double *out)
{
    char *e;
    double v = strtod(s, &e);
    if (!*s || *e || !(v >= lo && v <= hi))
        return -1;
    *out = v;
    return 0;
}

/* A number option in [lo, hi]: 0, or -1 with "must be ..." (range_text) in why. */
static int parse_range(const char *arg, double lo, double hi, const char *range_text, double *out, char *why,
                       size_t cap)
{
    if (parse_double(arg, lo, hi, out) == 0)
        return 0;
    snprintf(why, cap, "%s", range_text);
    return -1;
}

/* An integer option in [lo, hi]: 0, or -1 with "must be ..." (range_text) in why. */
static int parse_unsigned(const char *arg, double lo, double hi, const char *range_text, unsigned *out, char *why,
                          size_t cap)
{
    double v;
    if (parse_double(arg, lo, hi, &v) != 0 || v != (double)(unsigned)v) {
        snprintf(why, cap, "%s", range_text);
        return -1;
    }
    *out = (unsigned)v;
    return 0;
}

enum { O_TABLE = 256, O_LISTEN, O_FORWARD, O_DGRAM, O_STATS, O_PCAP, O_SPEED, O_MAX, O_OUT_PCAP,
       O_FWD_POS, O_POS_LISTEN, O_POS_PORT, O_WATCH, O_GRO, O_NO_GSO, O_BATCH, O_TTL, O_RCVBUF,
       O_MAX_SECONDS, O_REALTIME, O_HOLD, O_MCIF, O_CAN, O_CAN_INTERVAL, O_KERNEL_PATH, O_SOURCE,
       O_NO_GRO, O_MAX_WAIT, O_MONITOR, O_MONITOR_DECIMATION, O_EVIDENCE_DIR, O_CONFIG, O_CHECK_CONFIG,
       O_CHECK_AS, O_VERSION, O_HELP };

static const struct option longopts[] = {
    {"table", required_argument, 0, O_TABLE},
    {"listen", required_argument, 0, O_LISTEN},
    {"source", required_argument, 0, O_SOURCE},
    {"forward", required_argument, 0, O_FORWARD},
    {"datagram-bytes", required_argument, 0, O_DGRAM},
    {"stats-interval", required_argument, 0, O_STATS},
    {"pcap", required_argument, 0, O_PCAP},
    {"speed", required_argument, 0, O_SPEED},
    {"max", no_argument, 0, O_MAX},
    {"out-pcap", required_argument, 0, O_OUT_PCAP},
    {"forward-position", no_argument, 0, O_FWD_POS},
    {"position-listen", required_argument, 0, O_POS_LISTEN},
    {"position-port", required_argument, 0, O_POS_PORT},
    {"watch-table", no_argument, 0, O_WATCH},
    {"gro", no_argument, 0, O_GRO},
    {"no-gro", no_argument, 0, O_NO_GRO},
    {"max-wait-us", required_argument, 0, O_MAX_WAIT},
    {"no-gso", no_argument, 0, O_NO_GSO},
    {"batch", required_argument, 0, O_BATCH},
    {"multicast-ttl", required_argument, 0, O_TTL},
    {"rcvbuf", required_argument, 0, O_RCVBUF},
    {"max-seconds", required_argument, 0, O_MAX_SECONDS},
    {"realtime", required_argument, 0, O_REALTIME},
    {"hold-us", required_argument, 0, O_HOLD},
    {"multicast-if", required_argument, 0, O_MCIF},
    {"can", required_argument, 0, O_CAN},
    {"can-interval", required_argument, 0, O_CAN_INTERVAL},
    {"kernel-path", required_argument, 0, O_KERNEL_PATH},
    {"monitor", required_argument, 0, O_MONITOR},
    {"monitor-decimation", required_argument, 0, O_MONITOR_DECIMATION},
    {"evidence-dir", required_argument, 0, O_EVIDENCE_DIR},
    {"config", required_argument, 0, O_CONFIG},
    {"check-config", no_argument, 0, O_CHECK_CONFIG},
    {"check-as", required_argument, 0, O_CHECK_AS},
    {"version", no_argument, 0, O_VERSION},
    {"help", no_argument, 0, O_HELP},
    {0, 0, 0, 0},
};

/* NULL, or why a --source address cannot be a sensor's. */
static const char *source_problem(const bcd_addr *a)
{
    if (a->ss.ss_family == AF_INET) {
        uint32_t v = ntohl(((const struct sockaddr_in *)(const void *)&a->ss)->sin_addr.s_addr);
        if (v == INADDR_ANY)
            return "the unspecified address 0.0.0.0";
        if (v == INADDR_BROADCAST)
            return "the broadcast address";
        if (IN_MULTICAST(v))
            return "a multicast group (listen on the group instead)";
        return NULL;
    }
    const struct in6_addr *v6 = &((const struct sockaddr_in6 *)(const void *)&a->ss)->sin6_addr;
    if (IN6_IS_ADDR_UNSPECIFIED(v6))
        return "the unspecified address ::";
    if (IN6_IS_ADDR_MULTICAST(v6))
        return "a multicast group (listen on the group instead)";
    return NULL;
}

/* 0 if spec is a SocketCAN interface name (1..15 bytes, no '/', ':' or white space, not . or ..)
 * or unix:PATH with an absolute PATH that fits a Unix socket address; else -1 with why. */
static int can_name_problem(const char *spec, char *why, size_t cap)
{
    if (strncmp(spec, "unix:", 5) == 0) {
        const char *path = spec + 5;
        if (path[0] != '/' || strlen(path) >= sizeof(((struct sockaddr_un *)0)->sun_path)) {
            snprintf(why, cap, "unix:PATH needs an absolute PATH of at most %zu bytes",
                     sizeof(((struct sockaddr_un *)0)->sun_path) - 1);
            return -1;
        }
        return 0;
    }
    size_t n = strlen(spec);
    int bad = n == 0 || n >= IF_NAMESIZE || strcmp(spec, ".") == 0 || strcmp(spec, "..") == 0;
    for (const char *c = spec; *c && !bad; c++)
        bad = *c == '/' || *c == ':' || *c <= ' ' || *c == 0x7f;
    if (bad) {
        snprintf(why, cap, "not an interface name (1..%d characters, no '/', ':' or spaces, e.g. can0) "
                 "nor unix:PATH", IF_NAMESIZE - 1);
        return -1;
    }
    return 0;
}

/* What the consistency checks need to know about where options came from. */
typedef struct parse_state {
    int have_pos_listen, have_speed, have_max, have_can_interval, version;
    int forward_from_command_line;   /* the first --forward replaces the config file's list */
} parse_state;

/* Apply one option (by id) with its argument. 0, or -1 with the reason in why (the value is named
 * by the caller). enabled: 1 for a flag given on the command line; a config flag's true/false. */
static int apply_option(bcd_options *opt, parse_state *ps, int id, const char *arg, int enabled,
                        char *why, size_t cap)
{
    double v;
    switch (id) {
    case O_TABLE: opt->table_path = arg; return 0;
    case O_LISTEN:
        if (bcd_parse_addr(arg, BC_PKT_DATA_PORT, &opt->listen) == 0)
            return 0;
        snprintf(why, cap, "expected ADDR:PORT or [IPv6]:PORT");
        return -1;
    case O_SOURCE:
        if (bcd_parse_addr(arg, 0, &opt->source) == 0) {
            const char *bad = source_problem(&opt->source);
            if (bad) {
                snprintf(why, cap, "%s: a sensor sends from its own unicast address", bad);
                return -1;
            }
            opt->have_source = 1;
            return 0;
        }
        snprintf(why, cap, "expected the sensor's address, ADDR or ADDR:PORT ([IPv6] or [IPv6]:PORT)");
        return -1;
    case O_FORWARD:
        if (opt->forward_count == BCD_MAX_FORWARD) {
            snprintf(why, cap, "at most %d forward destinations", BCD_MAX_FORWARD);
            return -1;
        }
        if (bcd_parse_addr(arg, BC_STREAM_DEFAULT_PORT, &opt->forward[opt->forward_count]) != 0) {
            snprintf(why, cap, "expected ADDR:PORT or [IPv6]:PORT");
            return -1;
        }
        opt->forward_count++;
        return 0;
    case O_DGRAM:
        if (parse_double(arg, BC_STREAM_HEADER_BYTES + BC_STREAM_POINT_BYTES, BC_STREAM_MAX_DATAGRAM_BYTES, &v)) {
            snprintf(why, cap, "must be %u..%u", BC_STREAM_HEADER_BYTES + BC_STREAM_POINT_BYTES,
                     BC_STREAM_MAX_DATAGRAM_BYTES);
            return -1;
        }
        opt->datagram_bytes = (size_t)v;
        return 0;
    case O_STATS: return parse_range(arg, 0.0, 86400.0, "must be 0..86400 seconds", &opt->stats_interval_s, why, cap);
    case O_PCAP: opt->pcap_in = arg; return 0;
    case O_SPEED:
        ps->have_speed = 1;
        return parse_range(arg, 1e-3, 1e6, "must be 0.001..1e6", &opt->speed, why, cap);
    case O_MAX: ps->have_max = enabled; return 0;
    case O_OUT_PCAP: opt->pcap_out = arg; return 0;
    case O_FWD_POS: opt->forward_position = enabled; return 0;
    case O_POS_LISTEN:
        if (bcd_parse_addr(arg, BC_PKT_POSITION_PORT, &opt->position_listen)) {
            snprintf(why, cap, "expected ADDR:PORT");
            return -1;
        }
        ps->have_pos_listen = 1;
        return 0;
    case O_POS_PORT: return parse_unsigned(arg, 1, 65535, "must be 1..65535", &opt->position_port, why, cap);
    case O_WATCH: opt->watch_table = enabled; return 0;
    case O_GRO: opt->gro = enabled; return 0;
    case O_NO_GRO: opt->gro = !enabled; return 0;
    case O_MAX_WAIT: return parse_unsigned(arg, 0, 1000, "must be 0..1000", &opt->max_wait_us, why, cap);
    case O_NO_GSO: opt->gso = !enabled; return 0;
    case O_BATCH: return parse_unsigned(arg, 1, 256, "must be 1..256", &opt->batch, why, cap);
    case O_TTL: return parse_unsigned(arg, 0, 255, "must be 0..255", &opt->multicast_ttl, why, cap);
    case O_RCVBUF: return parse_unsigned(arg, 4096, 1 << 30, "must be 4096..2^30", &opt->rcvbuf_bytes, why, cap);
    case O_MAX_SECONDS: return parse_range(arg, 0, 1e9, "must be >= 0", &opt->max_seconds, why, cap);
    case O_REALTIME: return parse_unsigned(arg, 1, 99, "must be 1..99", &opt->realtime, why, cap);
    case O_MCIF:
        opt->multicast_ifindex = if_nametoindex(arg);
        if (opt->multicast_ifindex)
            return 0;
        snprintf(why, cap, "no such interface");
        return -1;
    case O_HOLD: return parse_unsigned(arg, 0, 100000, "must be 0..100000", &opt->hold_us, why, cap);
    case O_CAN:
        if (can_name_problem(arg, why, cap))
            return -1;
        opt->can_iface = arg;
        return 0;
    case O_CAN_INTERVAL:
        ps->have_can_interval = 1;
        return parse_range(arg, 0.01, 3600.0, "must be 0.01..3600 seconds", &opt->can_interval_s, why, cap);
    case O_MONITOR:
        if (strcmp(arg, "off") == 0 || strcmp(arg, "0") == 0)
            opt->monitor_mode = BCD_MONITOR_OFF;
        else if (strcmp(arg, "on") == 0 || strcmp(arg, "1") == 0 || strcmp(arg, "thread") == 0)
            opt->monitor_mode = BCD_MONITOR_THREAD;
        else if (strcmp(arg, "sync") == 0)
            opt->monitor_mode = BCD_MONITOR_SYNC;
        else {
            snprintf(why, cap, "expected off, on or sync");
            return -1;
        }
        return 0;
    case O_MONITOR_DECIMATION:
        return parse_unsigned(arg, 1, 1024, "must be 1..1024", &opt->monitor_decimation, why, cap);
    case O_EVIDENCE_DIR:
        if (!arg[0]) {
            snprintf(why, cap, "expected a directory");
            return -1;
        }
        opt->evidence_dir = arg;
        return 0;
    case O_KERNEL_PATH:
        opt->kernel_path = bc_kernel_path_from_name(arg);
        if (opt->kernel_path != BC_KERNEL_PATH_COUNT)
            return 0;
        snprintf(why, cap, "%s", bc_strerror(BC_ERR_KERNEL_PATH_UNKNOWN));
        return -1;
    default:
        snprintf(why, cap, "not an option");
        return -1;
    }
}

/* ---- configuration file: "key = value" lines, keys are the long option names ---- */

#define BCD_CONFIG_MAX_BYTES (64u * 1024u)
static char config_text[BCD_CONFIG_MAX_BYTES + 1];   /* values point into it: no allocation */
static char table_origin[BCD_CONFIG_PATH_MAX + 32];
static const char *origin_file;                      /* the --config file, for the messages */
static unsigned origin_line[O_HELP + 1];             /* line of the key in it; 0: not from the file */

/* Where an option's value came from, for messages: "FILE:LINE: key 'listen'" or "--listen". */
static const char *origin_of(int id, char *buf, size_t cap)
{
    const char *name = "?";
    for (const struct option *o = longopts; o->name; o++)
        if (o->val == id)
            name = o->name;
    if (origin_line[id] && origin_file)
        snprintf(buf, cap, "%s:%u: key '%s'", origin_file, origin_line[id], name);
    else
        snprintf(buf, cap, "--%s", name);
    return buf;
}

static char *trim(char *s)
{
    while (*s == ' ' || *s == '\t')
        s++;
    char *e = s + strlen(s);
    while (e > s && (e[-1] == ' ' || e[-1] == '\t' || e[-1] == '\r'))
        *--e = 0;
    return s;
}

static int parse_bool(const char *s, int *out)
{
    static const char *const yes[] = {"true", "yes", "on", "1"}, *const no[] = {"false", "no", "off", "0"};
    for (size_t i = 0; i < 4; i++) {
        if (strcmp(s, yes[i]) == 0) {
            *out = 1;
            return 0;
        }
        if (strcmp(s, no[i]) == 0) {
            *out = 0;
            return 0;
        }
    }
    return -1;
}

/* Read and apply the file. 0, or 2 (usage error, message printed: file, line, key). */
static int load_config(const char *path, bcd_options *opt, parse_state *ps)
{
    FILE *f = fopen(path, "rb");
    if (!f) {
        bcd_log(LOG_ERR, "beamcald: --config %s: cannot open: %s\n", path, strerror(errno));
        return 2;
    }
    size_t n = fread(config_text, 1, sizeof config_text, f);
    int err = ferror(f) ? errno : 0;
    fclose(f);
    if (err) {
        bcd_log(LOG_ERR, "beamcald: --config %s: cannot read: %s\n", path, strerror(err));
        return 2;
    }
    if (n > BCD_CONFIG_MAX_BYTES) {
        bcd_log(LOG_ERR, "beamcald: --config %s: larger than %u bytes, refused\n", path, BCD_CONFIG_MAX_BYTES);
        return 2;
    }
    config_text[n] = 0;
    if (memchr(config_text, 0, n)) {
        bcd_log(LOG_ERR, "beamcald: --config %s: contains a NUL byte (not a text file)\n", path);
        return 2;
    }
    opt->config_path = path;
    origin_file = path;
    unsigned line_no = 0;
    for (char *line = config_text; line && *line;) {
        char *next = strchr(line, '\n');
        if (next)
            *next++ = 0;
        line_no++;
        char *t = trim(line);
        line = next;
        if (!*t || *t == '#')
            continue;
        char *eq = strchr(t, '=');
        if (!eq) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: expected 'key = value', got '%s'\n", path, line_no, t);
            return 2;
        }
        *eq = 0;
        char *key = trim(t), *value = trim(eq + 1);
        size_t vl = strlen(value);
        if (vl >= 2 && value[0] == '"' && value[vl - 1] == '"') {
            value[vl - 1] = 0;
            value++;
        }
        const struct option *o = NULL;
        for (const struct option *c = longopts; c->name; c++)
            if (strcmp(c->name, key) == 0)
                o = c;
        if (!o) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: unknown key '%s' (the keys are the long option names; "
                    "see beamcald --help)\n", path, line_no, key);
            return 2;
        }
        if (o->val == O_CONFIG || o->val == O_CHECK_CONFIG || o->val == O_CHECK_AS || o->val == O_VERSION ||
            o->val == O_HELP) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: key '%s' is a command-line option only\n", path, line_no, key);
            return 2;
        }
        if (!*value) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: key '%s' has no value\n", path, line_no, key);
            return 2;
        }
        int enabled = 1;
        char why[160] = "";
        if (o->has_arg == no_argument && parse_bool(value, &enabled) != 0) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: key '%s': bad value '%s': expected true or false\n", path,
                    line_no, key, value);
            return 2;
        }
        if (apply_option(opt, ps, o->val, value, enabled, why, sizeof why) != 0) {
            bcd_log(LOG_ERR, "beamcald: %s:%u: key '%s': bad value '%s': %s\n", path, line_no, key, value, why);
            return 2;
        }
        origin_line[o->val] = line_no;
        if (o->val == O_TABLE) {
            snprintf(table_origin, sizeof table_origin, "%s:%u: key 'table'", path, line_no);
            opt->table_origin = table_origin;
        }
    }
    return 0;
}

/* The directory part of path (".", "/" or the text before the last '/'). */
static void directory_of(const char *path, char *dir, size_t cap)
{
    snprintf(dir, cap, "%s", path);
    char *slash = strrchr(dir, '/');
    if (!slash)
        snprintf(dir, cap, ".");
    else if (slash == dir)
        dir[1] = 0;
    else
        *slash = 0;
}

/* --check-config: what only this host can tell. The listen address must be one of this host's
 * (or a multicast group) and its port bindable (in use is only noted: the running instance of the
 * same configuration holds it); a SocketCAN interface must exist; the pcap input must be readable
 * and the out-pcap directory writable. Each problem names where the value came from. 0 or 2. */
static int check_environment(const bcd_options *opt)
{
    char where[BCD_CONFIG_PATH_MAX + 64];
    int rc = 0;
    if (!opt->pcap_in) {
        const bcd_addr *a = &opt->listen;
        const struct sockaddr *sa = (const struct sockaddr *)&a->ss;
        int multicast = (sa->sa_family == AF_INET &&
                         IN_MULTICAST(ntohl(((const struct sockaddr_in *)(const void *)sa)->sin_addr.s_addr))) ||
                        (sa->sa_family == AF_INET6 &&
                         IN6_IS_ADDR_MULTICAST(&((const struct sockaddr_in6 *)(const void *)sa)->sin6_addr));
        for (int pass = 0; pass < 2 && !multicast; pass++) {
            /* pass 0: the address alone (port 0), pass 1: the port too */
            bcd_addr probe = *a;
            if (pass == 0)
                bcd_set_port(&probe, 0);
            else if (bcd_port(a) == 0)
                break;
            int fd = socket(sa->sa_family, SOCK_DGRAM | SOCK_CLOEXEC, IPPROTO_UDP);
            if (fd < 0)
                break;
            int one = 1;
            if (opt->have_source)
                setsockopt(fd, SOL_SOCKET, SO_REUSEPORT, &one, sizeof one);
            int err = bind(fd, (const struct sockaddr *)&probe.ss, probe.len) == 0 ? 0 : errno;
            close(fd);
            if (!err)
                continue;
            origin_of(O_LISTEN, where, sizeof where);
            if (pass == 1 && err == EADDRINUSE) {
                bcd_log(LOG_WARNING, "beamcald: %s: port of %s in use now (by this configuration's running "
                        "daemon? a second one without its own --source will not start)\n", where, a->text);
                break;
            }
            bcd_log(LOG_ERR, "beamcald: %s: cannot bind %s%s: %s%s\n", where, a->text, pass ? "" : " (the address)",
                    strerror(err), err == EADDRNOTAVAIL ? " (not an address of this host)"
                                   : err == EACCES ? " (a port below 1024 needs CAP_NET_BIND_SERVICE)" : "");
            rc = 2;
            break;
        }
    }
    if (opt->can_iface && strncmp(opt->can_iface, "unix:", 5) != 0 && if_nametoindex(opt->can_iface) == 0) {
        bcd_log(LOG_ERR, "beamcald: %s: CAN interface '%s': %s (ip link show type can)\n",
                origin_of(O_CAN, where, sizeof where), opt->can_iface, strerror(errno));
        rc = 2;
    }
    if (opt->pcap_in && access(opt->pcap_in, R_OK) != 0) {
        bcd_log(LOG_ERR, "beamcald: %s: %s: %s\n", origin_of(O_PCAP, where, sizeof where), opt->pcap_in,
                strerror(errno));
        rc = 2;
    }
    if (opt->pcap_out) {
        char dir[BCD_CONFIG_PATH_MAX];
        directory_of(opt->pcap_out, dir, sizeof dir);
        if (access(dir, W_OK | X_OK) != 0) {
            bcd_log(LOG_ERR, "beamcald: %s: %s: directory %s: %s\n", origin_of(O_OUT_PCAP, where, sizeof where),
                    opt->pcap_out, dir, strerror(errno));
            rc = 2;
        }
    }
    return rc;
}

/* 0 if the current identity has mode (access(2) bits) on path, else 1 with the problem logged,
 * naming where the path came from. A path that does not exist is left to the checks that name it
 * for every user (the table loader, check_environment). */
static int denied(const char *path, int mode, const char *what, const char *where, const char *user)
{
    if (access(path, mode) == 0 || errno == ENOENT)
        return 0;
    bcd_log(LOG_ERR, "beamcald: %s: user %s cannot %s %s: %s\n", where, user,
            mode & W_OK ? "write into" : "read", what, strerror(errno));
    return 1;
}

/* The service runs as its unit's User=, but a check run by root reads everything: the files the
 * daemon opens are checked again with the identity of --check-as USER (or, as root, of the service
 * user if it exists), in a child process that drops to it. 0 or 2. */
static int check_as_user(const bcd_options *opt)
{
    const char *name = opt->check_as;
    int implicit = 0;
    if (!name) {
        if (geteuid() != 0 || !getpwnam(BCD_SERVICE_USER))
            return 0;
        name = BCD_SERVICE_USER;
        implicit = 1;
    }
    const struct passwd *pw = getpwnam(name);
    if (!pw) {
        bcd_log(LOG_ERR, "beamcald: --check-as %s: no such user\n", name);
        return 2;
    }
    uid_t uid = pw->pw_uid;
    gid_t gid = pw->pw_gid;
    if (geteuid() != 0 && uid != geteuid()) {
        bcd_log(LOG_ERR, "beamcald: --check-as %s: checking as another user needs root\n", name);
        return 2;
    }
    fflush(stdout);
    fflush(stderr);
    pid_t pid = fork();
    if (pid < 0) {
        bcd_log(LOG_ERR, "beamcald: --check-as %s: fork: %s\n", name, strerror(errno));
        return 2;
    }
    if (pid == 0) {
        if (geteuid() == 0 && (initgroups(name, gid) != 0 || setgid(gid) != 0 || setuid(uid) != 0))
            _exit(3);
        char where[BCD_CONFIG_PATH_MAX + 64], dir[BCD_CONFIG_PATH_MAX];
        int bad = denied(opt->table_path, R_OK, "the table", origin_of(O_TABLE, where, sizeof where), name);
        if (opt->config_path) {
            snprintf(where, sizeof where, "--config %s", opt->config_path);
            bad |= denied(opt->config_path, R_OK, "the config file", where, name);
        }
        if (opt->pcap_in)
            bad |= denied(opt->pcap_in, R_OK, "the capture", origin_of(O_PCAP, where, sizeof where), name);
        if (opt->pcap_out) {
            directory_of(opt->pcap_out, dir, sizeof dir);
            bad |= denied(dir, W_OK | X_OK, "the directory", origin_of(O_OUT_PCAP, where, sizeof where), name);
        }
        if (opt->evidence_dir)
            bad |= denied(opt->evidence_dir, W_OK | X_OK, "the directory",
                          origin_of(O_EVIDENCE_DIR, where, sizeof where), name);
        fflush(stderr);
        _exit(bad ? 2 : 0);
    }
    int status = 0;
    while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
    }
    if (!WIFEXITED(status) || WEXITSTATUS(status) == 3) {
        bcd_log(LOG_ERR, "beamcald: --check-as %s: could not take the user's identity\n", name);
        return 2;
    }
    if (WEXITSTATUS(status) != 0)
        return 2;
    bcd_log(LOG_INFO, "beamcald: files checked as user %s%s\n", name,
            implicit ? " (the service user; --check-as USER for another)" : "");
    return 0;
}

int bcd_parse_options(int argc, char **argv, bcd_options *opt)
{
    memset(opt, 0, sizeof *opt);
    opt->datagram_bytes = BC_STREAM_DEFAULT_DATAGRAM_BYTES;
    opt->speed = 1.0;
    opt->gso = 1;
    opt->gro = 1;
    opt->batch = 64;
    opt->multicast_ttl = 1;
    opt->rcvbuf_bytes = 32u << 20;  /* ~14000 sensor packets: 4 s at 1x, 40 ms at 100x */
    opt->position_port = BC_PKT_POSITION_PORT;
    bcd_parse_addr("0.0.0.0", BC_PKT_DATA_PORT, &opt->listen);
    opt->can_interval_s = 1.0;
    opt->monitor_mode = BCD_MONITOR_UNSET;
    parse_state ps;
    memset(&ps, 0, sizeof ps);
    opterr = 0;
    /* pass 1: --config, --help (the file is applied first, so that flags override it) */
    const char *config = NULL;
    optind = 1;
    for (;;) {
        int c = getopt_long(argc, argv, "h", longopts, NULL);
        if (c == -1)
            break;
        if (c == 'h' || c == O_HELP) {
            fputs(USAGE, stdout);
            return 1;
        }
        if (c == O_CONFIG) {
            if (config) {
                bcd_log(LOG_ERR, "beamcald: --config given twice\n");
                return 2;
            }
            config = optarg;
        }
    }
    if (config) {
        int rc = load_config(config, opt, &ps);
        if (rc)
            return rc;
    }
    optind = 1;
    for (;;) {
        int c = getopt_long(argc, argv, "h", longopts, NULL);
        if (c == -1)
            break;
        if (c == O_CONFIG)
            continue;
        if (c == O_CHECK_CONFIG) {
            opt->check_config = 1;
            continue;
        }
        if (c == O_CHECK_AS) {
            opt->check_as = optarg;
            continue;
        }
        if (c == O_VERSION) {
            ps.version = 1;
            continue;
        }
        if (c == '?' || c == ':') {
            bcd_log(LOG_ERR, "beamcald: unknown or incomplete option '%s'\n%s", argv[optind - 1], USAGE);
            return 2;
        }
        if (c == O_FORWARD && !ps.forward_from_command_line) {
            ps.forward_from_command_line = 1;
            opt->forward_count = 0;  /* the command line's destinations replace the file's */
        }
        if (c == O_TABLE)
            opt->table_origin = NULL;
        if (c >= 0 && c <= O_HELP)
            origin_line[c] = 0;  /* from the command line now */
        char why[160] = "";
        if (apply_option(opt, &ps, c, optarg, 1, why, sizeof why) != 0) {
            const char *name = "?";
            for (const struct option *o = longopts; o->name; o++)
                if (o->val == c)
                    name = o->name;
            bcd_log(LOG_ERR, "beamcald: --%s %s: %s\n", name, optarg ? optarg : "", why);
            return 2;
        }
    }
    if (ps.version)
        return print_version(opt->kernel_path) == 0 ? 1 : 3;
    if (optind < argc) {
        bcd_log(LOG_ERR, "beamcald: unexpected argument '%s'\n", argv[optind]);
        return 2;
    }
    const char *in = config ? " (command line or --config file)" : "";
    if (!opt->table_path) {
        bcd_log(LOG_ERR, "beamcald: --table PATH is required%s\n", config ? " (key 'table' in the --config file)" : "");
        return 2;
    }
    if (opt->forward_count == 0 && !opt->pcap_out) {
        bcd_log(LOG_ERR, "beamcald: at least one --forward ADDR:PORT (or --out-pcap) is required%s\n", in);
        return 2;
    }
    if (ps.have_speed && ps.have_max) {
        bcd_log(LOG_ERR, "beamcald: --speed and --max exclude each other%s\n", in);
        return 2;
    }
    if ((ps.have_speed || ps.have_max) && !opt->pcap_in) {
        bcd_log(LOG_ERR, "beamcald: --speed/--max only apply to --pcap input%s\n", in);
        return 2;
    }
    if (ps.have_can_interval && !opt->can_iface) {
        bcd_log(LOG_ERR, "beamcald: --can-interval only applies with --can IFACE%s\n", in);
        return 2;
    }
    if (opt->have_source && opt->source.ss.ss_family != opt->listen.ss.ss_family &&
        opt->listen.ss.ss_family == AF_INET) {
        bcd_log(LOG_ERR, "beamcald: --source %s is IPv6 but --listen %s is IPv4%s\n", opt->source.text,
                opt->listen.text, in);
        return 2;
    }
    if (opt->have_source && opt->pcap_in) {
        bcd_log(LOG_ERR, "beamcald: --source applies to network input, not --pcap%s\n", in);
        return 2;
    }
    if (opt->check_as && !opt->check_config) {
        bcd_log(LOG_ERR, "beamcald: --check-as only applies with --check-config\n");
        return 2;
    }
    if (opt->check_config && (check_environment(opt) | check_as_user(opt)) != 0)
        return 2;
    if (ps.have_max)
        opt->speed = 0.0;
    if (!ps.have_pos_listen) {
        opt->position_listen = opt->listen;
        bcd_set_port(&opt->position_listen, BC_PKT_POSITION_PORT);
    }
    return 0;
}
