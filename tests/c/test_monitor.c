/* Calibration health monitor (firmware/monitor): the SPSC queue under overload, the plane and
 * least-squares fits on exact data, the BEAMCAL_MONITOR CAN frame (bits written out from the DBC),
 * and a monitor fed synthetic planar packets staying ok. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <cmocka.h>

#include "beamcal/bc_monitor.h"

static bc_table *identity_table(void)
{
    static bc_table t;
    memset(&t, 0, sizeof t);
    t.laser_count = 64;
    t.model_id = BC_MODEL_EQ1;
    for (int i = 0; i < 64; ++i) {
        t.dist_scale[i] = 1.0;
        t.vert_correction_rad[i] = (-24.0 + 0.4 * i) * 3.14159265358979323846 / 180.0;
    }
    return &t;
}

static float px[384], py[384], pz[384];
static uint8_t pin[384], plas[384], pblk[384];
static uint16_t ptoff[384], paz[384], prng[384];

/* one packet of points on the ground z = -1.9 (identity table, eq1) */
static bc_points ground_packet(uint16_t azimuth0)
{
    bc_points pts = {px, py, pz, pin, plas, ptoff, paz, prng, pblk, 384, 0};
    const double pi = 3.14159265358979323846;
    size_t n = 0;
    for (int block = 0; block < 12; ++block) {
        for (int pos = 0; pos < 32; ++pos) {
            const int laser = pos + 32 * (block % 2);
            const double d = (-24.0 + 0.4 * laser) * pi / 180.0;
            const double az = (azimuth0 + 17 * (block / 2)) % 36000;
            const double th = az * pi / 18000.0;
            const double r = 1.9 / sin(-d);
            if (r > 100.0) {
                continue;
            }
            const uint16_t raw = (uint16_t)lround(r / 0.002);
            const double rq = raw * 0.002;
            px[n] = (float)(rq * cos(d) * sin(th));
            py[n] = (float)(rq * cos(d) * cos(th));
            pz[n] = (float)(rq * sin(d));
            plas[n] = (uint8_t)laser;
            pblk[n] = (uint8_t)block;
            paz[n] = (uint16_t)az;
            prng[n] = raw;
            pin[n] = 100;
            ++n;
        }
    }
    pts.count = n;
    return pts;
}

static void queue_overload_drops_and_counts(void **state)
{
    (void)state;
    bc_monitor_config cfg;
    bc_monitor_default_config(&cfg);
    cfg.queue_capacity = 8;
    bc_monitor *m = NULL;
    assert_int_equal(bc_monitor_create(identity_table(), &cfg, NULL, &m), BC_OK);
    bc_points pts = ground_packet(0);
    int queued = 0;
    for (int i = 0; i < 100; ++i) {
        queued += bc_monitor_push(m, &pts, 0.001 * i);   /* never blocks */
    }
    assert_int_equal(queued, 8);
    bc_monitor_summary s;
    assert_int_equal(bc_monitor_get_summary(m, &s), BC_OK);
    assert_int_equal(s.packets_pushed, 8);
    assert_int_equal(s.packets_dropped, 92);
    assert_int_equal(bc_monitor_process(m, 0), 8);
    /* room again after the consumer drained it */
    assert_int_equal(bc_monitor_push(m, &pts, 1.0), 1);
    /* a packet without the arrays the monitor needs is refused, not read */
    bc_points bare = pts;
    bare.block = NULL;
    assert_int_equal(bc_monitor_push(m, &bare, 1.0), 0);
    bc_monitor_destroy(m);
}

/* bc_monitor_offer: bursts of burst_packets consecutive packets of every burst x decimation */
static void offer_pushes_bursts(void **state)
{
    (void)state;
    bc_monitor_config cfg;
    bc_monitor_default_config(&cfg);
    cfg.burst_packets = 4;
    cfg.decimation = 3;
    cfg.queue_capacity = 64;
    bc_monitor *m = NULL;
    assert_int_equal(bc_monitor_create(identity_table(), &cfg, NULL, &m), BC_OK);
    bc_points pts = ground_packet(0);
    int pushed[24];
    for (int i = 0; i < 24; ++i)
        pushed[i] = bc_monitor_offer(m, &pts, 1e-3 * i);
    for (int i = 0; i < 24; ++i)
        assert_int_equal(pushed[i], i % 12 < 4);
    bc_monitor_summary s;
    assert_int_equal(bc_monitor_get_summary(m, &s), BC_OK);
    assert_int_equal(s.packets_pushed, 8);
    assert_int_equal(s.packets_dropped, 0);
    bc_monitor_destroy(m);
}

static void monitor_thread_consumes(void **state)
{
    (void)state;
    bc_monitor *m = NULL;
    assert_int_equal(bc_monitor_create(identity_table(), NULL, NULL, &m), BC_OK);
    assert_int_equal(bc_monitor_start(m), BC_OK);
    bc_points pts = ground_packet(100);
    int queued = 0;
    for (int i = 0; i < 50; ++i) {
        queued += bc_monitor_push(m, &pts, 0.01 * i);
    }
    bc_monitor_stop(m);   /* drains what was queued */
    bc_monitor_flush(m);
    bc_monitor_summary s;
    assert_int_equal(bc_monitor_get_summary(m, &s), BC_OK);
    assert_int_equal(s.packets_processed, (uint64_t)queued);
    assert_int_equal(s.packets_pushed + s.packets_dropped, 50);
    bc_monitor_destroy(m);
}

static void plane_fit_exact(void **state)
{
    (void)state;
    double xyz[3 * 20], n[3], c[3], ev[3];
    const double nx = 0.2, ny = -0.3, nz = sqrt(1 - 0.13);
    for (int i = 0; i < 20; ++i) {
        const double a = i % 5, b = i / 5;
        /* two in-plane directions orthogonal to the normal */
        const double u[3] = {nz, 0, -nx}, v[3] = {ny * -nx, nz * nz + nx * nx, -ny * nz};
        for (int k = 0; k < 3; ++k) {
            xyz[3 * i + k] = (k == 2 ? 5.0 : 1.0) + a * u[k] + b * v[k] * 0.7;
        }
    }
    assert_int_equal(bc_monitor_fit_plane(xyz, 20, n, c, ev), BC_OK);
    const double dot = fabs(n[0] * nx + n[1] * ny + n[2] * nz);
    assert_true(fabs(dot - 1.0) < 1e-12);
    assert_true(ev[0] < 1e-12 && ev[1] > 0.1);
    assert_int_equal(bc_monitor_fit_plane(xyz, 2, n, c, ev), BC_ERR_BUFFER_TOO_SMALL);
}

static void wls_exact(void **state)
{
    (void)state;
    double a[4 * 10], y[10], x[4], cov[16];
    for (int i = 0; i < 10; ++i) {
        a[4 * i] = 1;
        a[4 * i + 1] = i;
        a[4 * i + 2] = i * i * 0.1;
        a[4 * i + 3] = sin(i);
        y[i] = 2 - 0.5 * i + 0.3 * i * i * 0.1 + 4 * sin(i);
    }
    assert_int_equal(bc_monitor_solve_wls(a, y, NULL, 10, 4, x, cov), BC_OK);
    assert_true(fabs(x[0] - 2) < 1e-9 && fabs(x[1] + 0.5) < 1e-9 && fabs(x[2] - 0.3) < 1e-9 &&
                fabs(x[3] - 4) < 1e-9);
}

static uint64_t bits_of(const bc_can_frame *f, unsigned start, unsigned length)
{
    uint64_t v = 0;
    for (unsigned i = 0; i < length; ++i) {
        const unsigned bit = start + i;
        if ((f->data[bit / 8] >> (bit % 8)) & 1u) {
            v |= (uint64_t)1 << i;
        }
    }
    return v;
}

static void can_frame_layout(void **state)
{
    (void)state;
    bc_monitor_summary s;
    memset(&s, 0, sizeof s);
    s.state = BC_MONITOR_STALE;
    s.common_state = BC_MONITOR_SUSPECT;
    s.worst_laser = 17;
    s.worst_parameter = 2;
    s.worst_statistic = 23.46;
    s.common_delta_rad = -0.1 * 3.14159265358979323846 / 180.0;
    s.suspect_lasers = 2;
    s.stale_lasers = 1;
    bc_can_frame f;
    assert_int_equal(bc_monitor_encode_can(&s, 9, &f), BC_OK);
    assert_int_equal(f.id, 0x6B4);
    assert_int_equal(f.dlc, 8);
    assert_int_equal(bits_of(&f, 0, 2), 2);
    assert_int_equal(bits_of(&f, 2, 2), 1);
    assert_int_equal(bits_of(&f, 4, 7), 17);
    assert_int_equal(bits_of(&f, 11, 3), 2);
    assert_int_equal(bits_of(&f, 14, 14), 235);
    assert_int_equal(bits_of(&f, 28, 14), 1000);
    assert_int_equal(bits_of(&f, 42, 1), 1);
    assert_int_equal(bits_of(&f, 43, 7), 3);
    assert_int_equal(bits_of(&f, 52, 4), 9);
    assert_int_equal(f.data[7], bc_can_frame_crc(f.id, f.data));
    s.worst_laser = BC_MONITOR_NO_LASER;
    s.worst_statistic = 1e9;   /* saturates */
    assert_int_equal(bc_monitor_encode_can(&s, 0, &f), BC_OK);
    assert_int_equal(bits_of(&f, 4, 7), 127);
    assert_int_equal(bits_of(&f, 11, 3), 7);
    assert_int_equal(bits_of(&f, 14, 14), 16383);
}

static void planar_ground_stays_ok(void **state)
{
    (void)state;
    bc_monitor *m = NULL;
    assert_int_equal(bc_monitor_create(identity_table(), NULL, NULL, &m), BC_OK);
    for (int i = 0; i < 120; ++i) {   /* 4.8 s of data time, 4 windows (fast under ASan) */
        bc_points pts = ground_packet((uint16_t)((i * 1000) % 36000));
        assert_int_equal(bc_monitor_push(m, &pts, 0.04 * i), 1);
        assert_int_equal(bc_monitor_process(m, 0), 1);
    }
    bc_monitor_flush(m);
    bc_monitor_summary s;
    assert_int_equal(bc_monitor_get_summary(m, &s), BC_OK);
    assert_true(s.windows >= 4);
    assert_true(s.observations > 10000);
    assert_int_not_equal(s.state, BC_MONITOR_STALE);
    assert_int_equal(s.common_state, BC_MONITOR_OK);
    assert_true(fabs(s.common_delta_rad) < 0.01 * 3.14159265358979323846 / 180.0);
    bc_monitor_destroy(m);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(queue_overload_drops_and_counts),
        cmocka_unit_test(offer_pushes_bursts),
        cmocka_unit_test(monitor_thread_consumes),
        cmocka_unit_test(plane_fit_exact),
        cmocka_unit_test(wls_exact),
        cmocka_unit_test(can_frame_layout),
        cmocka_unit_test(planar_ground_stays_ok),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
