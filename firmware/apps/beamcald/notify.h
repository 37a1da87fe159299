/* systemd service notification (sd_notify(3) protocol, implemented here: no libsystemd).
 * READY=1 once the socket is bound and the table loaded, WATCHDOG=1 from the main loop,
 * RELOADING=1 / READY=1 around a table reload, STOPPING=1 at exit, STATUS= lines. Without
 * $NOTIFY_SOCKET every call is a no-op. */
#ifndef BCD_NOTIFY_H
#define BCD_NOTIFY_H

#include <stdint.h>
#include <stdio.h>
#include <sys/socket.h>
#include <syslog.h>   /* LOG_ERR, LOG_WARNING, LOG_NOTICE, LOG_INFO: the sd-daemon(3) levels */
#include <sys/un.h>

typedef struct bcd_notify {
    int fd;                      /* -1: not under a notify-aware supervisor */
    struct sockaddr_un addr;
    socklen_t addr_len;
    uint64_t watchdog_ns;        /* $WATCHDOG_USEC for this process (0: no watchdog) */
    uint64_t last_ping_ns;       /* CLOCK_MONOTONIC of the last WATCHDOG=1 */
    uint64_t pings;
} bcd_notify;

/* Reads $NOTIFY_SOCKET (a path, or '@' for the abstract namespace), $WATCHDOG_USEC and
 * $WATCHDOG_PID (the watchdog applies only if it names this process). 0, or -1 with a reason
 * printed (a malformed variable; the daemon then runs without notifications). */
int bcd_notify_init(bcd_notify *n);
/* Send one message (newline-separated assignments). 0 sent or no socket, -1 failed. */
int bcd_notify_send(bcd_notify *n, const char *message);
/* From the main loop: WATCHDOG=1 when half the watchdog interval has passed since the last. */
void bcd_notify_watchdog(bcd_notify *n, uint64_t now_mono_ns);
void bcd_notify_close(bcd_notify *n);

/* Log lines. Every line the daemon writes (stderr events, stdout stats) starts with the
 * sd-daemon(3) priority prefix "<N>" when its stream is the journal's: systemd names that stream
 * in $JOURNAL_STREAM ("DEVICE:INODE" of the socket it connected to stdout/stderr), so under
 * beamcald@.service journalctl shows errors and warnings with their priority (-p warning) and on a
 * terminal or pipe the lines stay as they were. A message with several lines gets the prefix on
 * each. One write per message. */
void bcd_log(int priority, const char *format, ...) __attribute__((format(printf, 2, 3)));
/* "<N>" when f is stdout or stderr and connected to the journal, else "" (for lines written with
 * stdio directly, such as the stats JSON). */
const char *bcd_log_prefix(FILE *f, int priority);

#endif
