/* SocketCAN (CAN_RAW) transport: non-blocking, counts every frame it could not queue. */
#define _GNU_SOURCE
#include "beamcal/bc_can_socketcan.h"

#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

static void bc_can_say(char *message, size_t size, const char *format, const char *ifname,
                       const char *reason)
{
    if (message && size > 0) {
        snprintf(message, size, format, ifname, reason);
    }
}

static void bc_can_socketcan_reset(bc_can_socketcan *can)
{
    memset(can, 0, sizeof *can);
    can->fd = -1;
    can->send_fn = send;
}

void bc_can_socketcan_attach(bc_can_socketcan *can, int fd)
{
    if (!can) {
        return;
    }
    bc_can_socketcan_reset(can);
    can->fd = fd;
}

bc_status bc_can_socketcan_open(bc_can_socketcan *can, const char *ifname, char *message,
                                size_t message_size)
{
    if (message && message_size > 0) {
        message[0] = '\0';
    }
    if (!can || !ifname) {
        return BC_ERR_NULL_ARGUMENT;
    }
    bc_can_socketcan_reset(can);
    const size_t length = strlen(ifname);
    if (length == 0 || length >= IFNAMSIZ) {
        bc_can_say(message, message_size,
                   "CAN interface name '%s' is empty or too long%s (at most 15 characters)",
                   ifname, "");
        return BC_ERR_IO;
    }
    const unsigned ifindex = if_nametoindex(ifname);
    if (ifindex == 0) {
        bc_can_say(message, message_size,
                   "CAN interface '%s' does not exist (%s); see `ip link`, or create a virtual "
                   "one with `ip link add type vcan` if the vcan module is available",
                   ifname, strerror(errno));
        return BC_ERR_IO;
    }
    const int fd = socket(PF_CAN, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, CAN_RAW);
    if (fd < 0) {
        bc_can_say(message, message_size,
                   "cannot open a SocketCAN socket for '%s': %s (kernel without CAN_RAW?)",
                   ifname, strerror(errno));
        return BC_ERR_IO;
    }
    /* Transmit only: an empty filter list means the socket receives nothing. */
    if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, NULL, 0) != 0) {
        bc_can_say(message, message_size, "cannot set the CAN_RAW filter on '%s': %s", ifname,
                   strerror(errno));
        close(fd);
        return BC_ERR_IO;
    }
    struct sockaddr_can address;
    memset(&address, 0, sizeof address);
    address.can_family = AF_CAN;
    address.can_ifindex = (int)ifindex;
    if (bind(fd, (const struct sockaddr *)&address, sizeof address) != 0) {
        const int error = errno;
        bc_can_say(message, message_size,
                   error == ENODEV ? "'%s' is not a CAN interface (%s)"
                                   : "cannot bind a CAN socket to '%s': %s",
                   ifname, strerror(error));
        close(fd);
        return BC_ERR_IO;
    }
    can->fd = fd;
    can->ifindex = ifindex;
    return BC_OK;
}

bc_status bc_can_socketcan_send(void *context, const bc_can_frame *frame)
{
    bc_can_socketcan *can = context;
    if (!can) {
        return BC_ERR_NULL_ARGUMENT;
    }
    if (!frame || frame->dlc > CAN_MAX_DLEN || can->fd < 0 || !can->send_fn) {
        ++can->other_errors;
        can->last_errno = frame && frame->dlc > CAN_MAX_DLEN ? EINVAL : EBADF;
        return BC_ERR_IO;
    }
    struct can_frame out;
    memset(&out, 0, sizeof out);
    out.can_id = frame->id & CAN_SFF_MASK;
    out.can_dlc = frame->dlc;
    memcpy(out.data, frame->data, frame->dlc);
    const ssize_t sent = can->send_fn(can->fd, &out, sizeof out, MSG_DONTWAIT | MSG_NOSIGNAL);
    if (sent == (ssize_t)sizeof out) {
        ++can->frames_sent;
        return BC_OK;
    }
    if (sent >= 0) {
        ++can->other_errors;
        can->last_errno = EMSGSIZE;
    } else {
        can->last_errno = errno;
        if (errno == EAGAIN || errno == EWOULDBLOCK) {
            ++can->would_block;
        } else if (errno == ENOBUFS) {
            ++can->no_buffers;
        } else {
            ++can->other_errors;
        }
    }
    return BC_ERR_IO;
}

bc_can_transport bc_can_socketcan_transport(bc_can_socketcan *can)
{
    bc_can_transport transport = {bc_can_socketcan_send, can};
    return transport;
}

uint64_t bc_can_socketcan_failures(const bc_can_socketcan *can)
{
    return can ? can->would_block + can->no_buffers + can->other_errors : 0;
}

void bc_can_socketcan_close(bc_can_socketcan *can)
{
    if (can && can->fd >= 0) {
        close(can->fd);
        can->fd = -1;
    }
}
