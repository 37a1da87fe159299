/* beamcald command line and configuration file (--config FILE: the same options as
 * 'key = value' lines; the command line overrides the file). */
#ifndef BCD_OPTIONS_H
#define BCD_OPTIONS_H

#include <stddef.h>

#include "beamcal/bc_correct.h"
#include "udp_addr.h"

#define BCD_MAX_FORWARD 8
#define BCD_CONFIG_PATH_MAX 4096
#define BCD_SERVICE_USER "beamcal"   /* User= of packaging/systemd/beamcald@.service */

/* --monitor (config key 'monitor'); UNSET: the environment decides (BEAMCALD_MONITOR) */
enum { BCD_MONITOR_UNSET = -1, BCD_MONITOR_OFF = 0, BCD_MONITOR_THREAD = 1, BCD_MONITOR_SYNC = 2 };

typedef struct bcd_options {
    const char *table_path;
    bcd_addr listen;
    bcd_addr forward[BCD_MAX_FORWARD];
    size_t forward_count;
    size_t datagram_bytes;
    double stats_interval_s;     /* 0: only at exit */
    const char *pcap_in;
    double speed;                /* pcap: 1 = recorded timing; 0 = as fast as possible (--max) */
    const char *pcap_out;
    int forward_position;
    bcd_addr position_listen;    /* default: listen address, port 8308 */
    unsigned position_port;      /* destination port of forwarded position packets (8308) */
    int watch_table;             /* reload also when the file's mtime/size/inode change */
    int gro;                     /* UDP_GRO on the receive socket (default on; --no-gro) */
    unsigned max_wait_us;        /* bounded wait for more datagrams after a batch (0: none) */
    int gso;                     /* UDP_SEGMENT on sends (default on) */
    unsigned batch;              /* recvmmsg batch (datagrams) */
    unsigned multicast_ttl;
    unsigned multicast_ifindex;  /* 0: the routing table decides */
    unsigned rcvbuf_bytes;
    double max_seconds;          /* 0: until a signal */
    unsigned realtime;           /* SCHED_FIFO priority, 0 = normal scheduling */
    unsigned hold_us;            /* after a partial batch, sleep this long before the next receive */
    const char *can_iface;       /* --can: CAN interface or unix:PATH (test transport); NULL = off */
    double can_interval_s;       /* --can-interval, default 1 s */
    bc_kernel_path_id kernel_path; /* --kernel-path; AUTO: BEAMCAL_KERNEL_PATH or the best */
    int have_source;             /* --source: only datagrams from this address (port 0: any port) */
    bcd_addr source;
    const char *config_path;     /* --config FILE, or NULL */
    const char *table_origin;    /* "FILE:LINE: key 'table'" when the table came from the file */
    int check_config;            /* --check-config: validate options and table, then exit */
    const char *check_as;        /* --check-as USER: --check-config's file access as USER (NULL: as
                                    root, the service user BCD_SERVICE_USER if it exists) */
    int monitor_mode;            /* --monitor off|on|sync (BCD_MONITOR_*; UNSET: BEAMCALD_MONITOR) */
    unsigned monitor_decimation; /* --monitor-decimation N (0: BEAMCALD_MONITOR_DECIMATION, else 16) */
    const char *evidence_dir;    /* --evidence-dir DIR (NULL: BEAMCALD_EVIDENCE_DIR, else none) */
} bcd_options;

/* 0: run; 1: exit 0 (help or version printed); 2: usage error (message printed to stderr);
 * 3: exit 1 (--version with a kernel path this binary or CPU cannot run, reason printed). */
int bcd_parse_options(int argc, char **argv, bcd_options *opt);

#endif
