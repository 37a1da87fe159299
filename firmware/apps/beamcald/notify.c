/* sd_notify protocol: one datagram per message to the AF_UNIX socket in $NOTIFY_SOCKET. */
#define _GNU_SOURCE
#include "notify.h"

#include <errno.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

int bcd_notify_init(bcd_notify *n)
{
    memset(n, 0, sizeof *n);
    n->fd = -1;
    const char *path = getenv("NOTIFY_SOCKET");
    if (!path || !*path)
        return 0;
    size_t len = strlen(path);
    if ((path[0] != '/' && path[0] != '@') || len >= sizeof n->addr.sun_path) {
        fprintf(stderr, "beamcald: NOTIFY_SOCKET '%s': not an absolute path or @abstract name of at most "
                "%zu bytes; no service notifications\n", path, sizeof n->addr.sun_path - 1);
        return -1;
    }
    n->addr.sun_family = AF_UNIX;
    memcpy(n->addr.sun_path, path, len);
    if (path[0] == '@')
        n->addr.sun_path[0] = 0;  /* abstract namespace: no terminating NUL counted */
    n->addr_len = (socklen_t)(offsetof(struct sockaddr_un, sun_path) + len + (path[0] == '/' ? 1 : 0));
    n->fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
    if (n->fd < 0) {
        fprintf(stderr, "beamcald: NOTIFY_SOCKET: socket: %s; no service notifications\n", strerror(errno));
        return -1;
    }
    const char *usec = getenv("WATCHDOG_USEC"), *pid = getenv("WATCHDOG_PID");
    if (usec && *usec) {
        char *e;
        unsigned long long v = strtoull(usec, &e, 10);
        int for_us = 1;
        if (pid && *pid) {
            char *pe;
            unsigned long long p = strtoull(pid, &pe, 10);
            for_us = !*pe && p == (unsigned long long)getpid();
        }
        if (*e || v == 0)
            fprintf(stderr, "beamcald: WATCHDOG_USEC '%s' is not a positive integer; no watchdog pings\n", usec);
        else if (for_us)
            n->watchdog_ns = v * 1000u;
    }
    return 0;
}

int bcd_notify_send(bcd_notify *n, const char *message)
{
    if (n->fd < 0)
        return 0;
    ssize_t r;
    do
        r = sendto(n->fd, message, strlen(message), MSG_NOSIGNAL, (const struct sockaddr *)&n->addr, n->addr_len);
    while (r < 0 && errno == EINTR);
    return r < 0 ? -1 : 0;
}

void bcd_notify_watchdog(bcd_notify *n, uint64_t now_mono_ns)
{
    if (n->fd < 0 || n->watchdog_ns == 0 || now_mono_ns - n->last_ping_ns < n->watchdog_ns / 2)
        return;
    if (bcd_notify_send(n, "WATCHDOG=1") == 0)
        n->pings++;
    n->last_ping_ns = now_mono_ns;
}

void bcd_notify_close(bcd_notify *n)
{
    if (n->fd >= 0)
        close(n->fd);
    n->fd = -1;
}
