/* UDP endpoint text <-> sockaddr, shared by beamcald and beamcal-replay. */
#include "udp_addr.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void bcd_format_addr(const struct sockaddr *sa, char *out, size_t cap)
{
    char host[INET6_ADDRSTRLEN] = "?";
    if (sa->sa_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)sa;
        inet_ntop(AF_INET, &a->sin_addr, host, sizeof host);
        snprintf(out, cap, "%s:%u", host, ntohs(a->sin_port));
    } else if (sa->sa_family == AF_INET6) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)(const void *)sa;
        inet_ntop(AF_INET6, &a->sin6_addr, host, sizeof host);
        snprintf(out, cap, "[%s]:%u", host, ntohs(a->sin6_port));
    } else {
        snprintf(out, cap, "?");
    }
}

int bcd_parse_addr(const char *text, unsigned default_port, bcd_addr *out)
{
    char host[64];
    const char *port_text = NULL;
    memset(out, 0, sizeof *out);
    if (!text || !*text)
        return -1;
    if (text[0] == '[') {
        const char *end = strchr(text, ']');
        if (!end || (size_t)(end - text - 1) >= sizeof host)
            return -1;
        memcpy(host, text + 1, (size_t)(end - text - 1));
        host[end - text - 1] = 0;
        if (end[1] == ':')
            port_text = end + 2;
        else if (end[1] != 0)
            return -1;
    } else {
        const char *colon = strrchr(text, ':');
        size_t n = colon ? (size_t)(colon - text) : strlen(text);
        if (n >= sizeof host || (colon && strchr(text, ':') != colon))
            return -1;
        memcpy(host, text, n);
        host[n] = 0;
        if (colon)
            port_text = colon + 1;
    }
    unsigned long port = default_port;
    if (port_text) {
        char *e;
        port = strtoul(port_text, &e, 10);
        if (!*port_text || *e || port > 65535)
            return -1;
    }
    struct sockaddr_in *a4 = (struct sockaddr_in *)(void *)&out->ss;
    struct sockaddr_in6 *a6 = (struct sockaddr_in6 *)(void *)&out->ss;
    if (inet_pton(AF_INET, host, &a4->sin_addr) == 1) {
        a4->sin_family = AF_INET;
        a4->sin_port = htons((uint16_t)port);
        out->len = sizeof *a4;
    } else if (inet_pton(AF_INET6, host, &a6->sin6_addr) == 1) {
        a6->sin6_family = AF_INET6;
        a6->sin6_port = htons((uint16_t)port);
        out->len = sizeof *a6;
    } else {
        return -1;
    }
    bcd_format_addr((const struct sockaddr *)&out->ss, out->text, sizeof out->text);
    return 0;
}

unsigned bcd_port(const bcd_addr *a)
{
    if (a->ss.ss_family == AF_INET)
        return ntohs(((const struct sockaddr_in *)(const void *)&a->ss)->sin_port);
    if (a->ss.ss_family == AF_INET6)
        return ntohs(((const struct sockaddr_in6 *)(const void *)&a->ss)->sin6_port);
    return 0;
}

void bcd_set_port(bcd_addr *a, unsigned port)
{
    struct sockaddr *sa = (struct sockaddr *)&a->ss;
    if (sa->sa_family == AF_INET)
        ((struct sockaddr_in *)(void *)sa)->sin_port = htons((uint16_t)port);
    else
        ((struct sockaddr_in6 *)(void *)sa)->sin6_port = htons((uint16_t)port);
    bcd_format_addr(sa, a->text, sizeof a->text);
}
