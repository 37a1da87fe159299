/* sd_notify protocol: one datagram per message to the AF_UNIX socket in $NOTIFY_SOCKET. */
#define _GNU_SOURCE
#include "notify.h"

#include <errno.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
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
        bcd_log(LOG_WARNING, "beamcald: NOTIFY_SOCKET '%s': not an absolute path or @abstract name of at most "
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
        bcd_log(LOG_WARNING, "beamcald: NOTIFY_SOCKET: socket: %s; no service notifications\n", strerror(errno));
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
            bcd_log(LOG_WARNING, "beamcald: WATCHDOG_USEC '%s' is not a positive integer; no watchdog pings\n", usec);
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

/* 1 if fd is the stream $JOURNAL_STREAM names (decimal "st_dev:st_ino", systemd.exec(5)). */
static int is_journal(int fd)
{
    const char *js = getenv("JOURNAL_STREAM");
    if (!js || !*js)
        return 0;
    char *e;
    unsigned long long dev = strtoull(js, &e, 10);
    if (*e != ':')
        return 0;
    unsigned long long ino = strtoull(e + 1, &e, 10);
    struct stat st;
    if (*e || fstat(fd, &st) != 0)
        return 0;
    return (unsigned long long)st.st_dev == dev && (unsigned long long)st.st_ino == ino;
}

static const char *const LEVEL_PREFIX[8] = {"<0>", "<1>", "<2>", "<3>", "<4>", "<5>", "<6>", "<7>"};

/* -1 unknown, 0 no, 1 yes; for fd 1 and 2. The environment and the streams do not change. */
static int g_journal[3] = {-1, -1, -1};

static int journal_fd(int fd)
{
    if (fd < 1 || fd > 2)
        return 0;
    if (g_journal[fd] < 0)
        g_journal[fd] = is_journal(fd);
    return g_journal[fd];
}

const char *bcd_log_prefix(FILE *f, int priority)
{
    int fd = f == stdout ? 1 : f == stderr ? 2 : -1;
    if (fd < 0 || !journal_fd(fd))
        return "";
    return LEVEL_PREFIX[priority & 7];
}

void bcd_log(int priority, const char *format, ...)
{
    char small[1024], small_out[2048];
    va_list ap, again;
    va_start(ap, format);
    va_copy(again, ap);
    int n = vsnprintf(small, sizeof small, format, ap);
    va_end(ap);
    char *msg = small;
    if (n >= (int)sizeof small && (msg = malloc((size_t)n + 1)) != NULL)
        vsnprintf(msg, (size_t)n + 1, format, again);  /* a long one (the usage text after an error) */
    va_end(again);
    if (n < 0 || !msg) {
        if (msg != small)
            free(msg);
        return;
    }
    const char *prefix = bcd_log_prefix(stderr, priority);
    const size_t plen = strlen(prefix), mlen = strlen(msg);
    size_t lines = 1;
    for (const char *c = msg; *c; c++)
        lines += *c == '\n';
    const size_t cap = mlen + lines * plen + 2;
    char *out = cap <= sizeof small_out ? small_out : malloc(cap);
    if (out) {
        /* the prefix at the start of every line; a missing final newline is added */
        size_t len = 0;
        for (const char *line = msg; *line;) {
            const char *nl = strchr(line, '\n');
            size_t ll = nl ? (size_t)(nl - line) : strlen(line);
            memcpy(out + len, prefix, plen);
            memcpy(out + len + plen, line, ll);
            len += plen + ll;
            out[len++] = '\n';
            line += ll + (nl ? 1 : 0);
        }
        fflush(stderr);
        fwrite(out, 1, len, stderr);
        if (out != small_out)
            free(out);
    }
    if (msg != small)
        free(msg);
}
