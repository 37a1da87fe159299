/* beamcald event log lines. */
#include "events.h"
#include "notify.h"

#include <stdio.h>
#include <string.h>

#define BCD_EVENT_PERIOD_NS 1000000000u

static bcd_loss loss_of(const bcd_counters *c)
{
    bcd_loss l;
    memset(&l, 0, sizeof l);
    l.kernel_drops = c->kernel_drops;
    for (int i = 0; i < BC_STATUS_COUNT; i++)
        l.malformed += c->correct.malformed[i];
    l.rotation_gaps = c->rotation_gaps;
    l.forward_dropped = c->forward_datagrams_dropped;
    l.source_mismatch = c->source_mismatch;
    l.time_jumps = c->time_jumps;
    return l;
}

static int any_increase(const bcd_loss *a, const bcd_loss *b)
{
    return a->kernel_drops != b->kernel_drops || a->malformed != b->malformed ||
           a->rotation_gaps != b->rotation_gaps || a->forward_dropped != b->forward_dropped;
}

static void print_loss(int priority, const char *what, const bcd_loss *now, const bcd_loss *from, double seconds)
{
    bcd_log(priority,
            "beamcald: %s (%.1f s): %llu kernel drops, %llu malformed, %llu rotation gaps, %llu forward "
            "datagrams dropped\n",
            what, seconds, (unsigned long long)(now->kernel_drops - from->kernel_drops),
            (unsigned long long)(now->malformed - from->malformed),
            (unsigned long long)(now->rotation_gaps - from->rotation_gaps),
            (unsigned long long)(now->forward_dropped - from->forward_dropped));
}

void bcd_events_tick(bcd_events *e, const bcd_counters *c, uint64_t now, const char *can_iface)
{
    if (!e->started) {
        e->started = 1;
        e->last_check_ns = now;
        e->last = loss_of(c);
        e->can_errors_last = c->can_send_errors;
        return;
    }
    if (can_iface && c->can_send_errors != e->can_errors_last) {
        if (!e->can_down) {
            e->can_down = 1;
            e->can_down_since_ns = now;
            bcd_log(LOG_WARNING, "beamcald: CAN status on %s down: frames not sent (can_send_errors %llu)\n", can_iface,
                    (unsigned long long)c->can_send_errors);
        }
        e->can_errors_last = c->can_send_errors;
        e->can_sent_at_error = c->can_frames_sent;
    } else if (can_iface && e->can_down && c->can_frames_sent > e->can_sent_at_error) {
        /* frames went out after the last failure, and none failed since */
        e->can_down = 0;
        bcd_log(LOG_NOTICE, "beamcald: CAN status on %s up again after %.1f s (can_send_errors %llu)\n", can_iface,
                (double)(now - e->can_down_since_ns) * 1e-9, (unsigned long long)c->can_send_errors);
    }
    if (now - e->last_check_ns < BCD_EVENT_PERIOD_NS)
        return;
    bcd_loss l = loss_of(c);
    if (l.time_jumps != e->last.time_jumps)  /* not a loss: its own line, at most one per second */
        bcd_log(LOG_WARNING, "beamcald: sensor time jumped %llu times in the last %.1f s (%llu in total); "
                "resolved again against the host clock\n", (unsigned long long)(l.time_jumps - e->last.time_jumps),
                (double)(now - e->last_check_ns) * 1e-9, (unsigned long long)l.time_jumps);
    if (any_increase(&l, &e->last)) {
        if (!e->in_burst) {
            e->in_burst = 1;
            e->bursts++;
            e->burst_start_ns = e->last_check_ns;
            e->burst_start = e->last;
            print_loss(LOG_WARNING, "loss burst begins", &l, &e->last, (double)(now - e->last_check_ns) * 1e-9);
        }
    } else if (e->in_burst) {
        e->in_burst = 0;
        print_loss(LOG_NOTICE, "loss burst ended, in total", &l, &e->burst_start, (double)(e->last_check_ns - e->burst_start_ns) * 1e-9);
    }
    e->last = l;
    e->last_check_ns = now;
}
