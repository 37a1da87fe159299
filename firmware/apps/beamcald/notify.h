/* systemd service notification (sd_notify(3) protocol, implemented here: no libsystemd).
 * READY=1 once the socket is bound and the table loaded, WATCHDOG=1 from the main loop,
 * RELOADING=1 / READY=1 around a table reload, STOPPING=1 at exit, STATUS= lines. Without
 * $NOTIFY_SOCKET every call is a no-op. */
#ifndef BCD_NOTIFY_H
#define BCD_NOTIFY_H

#include <stdint.h>
#include <sys/socket.h>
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

#endif
