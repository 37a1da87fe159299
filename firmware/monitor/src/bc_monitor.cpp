// Calibration health monitor: see bc_monitor.h and docs/design.md ("Calibration health monitor").
#include "beamcal/bc_monitor.h"

#include <Eigen/Dense>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <new>
#ifdef __linux__
#include <pthread.h>
#include <sched.h>
#endif
#include <thread>
#include <utility>
#include <vector>

#include "beamcal/bc_protocol.h"
#include "spsc_queue.hpp"

namespace {

constexpr int kParams = BC_MONITOR_PARAMETERS;
constexpr int kMaxLasers = BC_MAX_LASERS;
constexpr int kColumns = BC_PKT_BLOCK_COUNT / 2;
constexpr double kPi = 3.14159265358979323846;
constexpr double kCdegToRad = kPi / 18000.0;
// the common mode's CUSUM: tolerated / detected drift in office sigmas of the common delta (its
// estimate is one parameter, no bound needed: 20/20 detected, thirds 0/20 stale at 49f014c)
// one surface: the neighbours within kRangeGate of their median range (+ 0.2 m). It was 15 %:
// on the ground a neighbour laser's strip near the gate's edge was kept when its own range noise
// brought it nearer (and so higher: the beam points down), which biased the lasers whose
// neighbours spread over ranges by up to 3.5 office sigmas of delta, the same for a whole drive
// (seed 2: lasers 35, 36, 46; the single-parameter estimates of 36 -3.5 -> +0.1 sigma at 50 %),
// and kept a fifth of the comparisons. The one-surface test below does the rest
constexpr double kRangeGate = 0.5;
// beta's rows only from surfaces whose normal's vertical component is at most this (steeper
// than ~45 deg: walls, poles, car sides); see process_burst
constexpr double kBetaMaxNormalZ = 0.7;
// the start value of each channel's variance ratio (sigma_inflation^2) counts as this many windows
constexpr double kVifPrior = 3.0;
// A patch holds the returns of at least this many neighbour lasers. Two lasers' strips are two
// nearly parallel lines, and two such lines always lie on one plane: the planarity and one-surface
// tests cannot see a break between surfaces in them. Laser 9 (beta 9 deg) had only lasers 8
// (0.2 deg below) and 23 (3.3 deg above) within 4 deg of its beta: where 23 met the foot of a car
// or a wall at 30 m and 8 the ground at 16 m, the "plane" through them rose 0.2-0.3 m over 14 m
// (tilted 0.7-4 deg, where the ground is within 0.4 deg of the sensor's level) and laser 9's
// ground returns next to 8's strip read delta +2..+4.5 office sigmas: stale in 18 of 140 clean
// 62 s drives. Each laser's neighbour set is widened to this many lasers (bc_monitor_create)
constexpr int kMinPatchLasers = 3;
// ... and to this many on each side in elevation: on the ground the range gate drops the strip of
// a neighbour far up or down the order (laser 14 of seed 4: 0 at 12.5 m, 15 at 19.6 m, 12 at 44 m),
// and with only one laser left on that side the patch had two strips (delta of 14 went unseen)
constexpr int kMinSideLasers = 2;
constexpr double kCommonM0 = 2.0, kCommonM1 = 4.0, kCommonMaxStep = 6.0;
// internal units of the parameters (conditioning): 0.001 deg, 0.001 deg, 1 mm, 1e-5
constexpr double kUnit[kParams] = {kPi / 180.0 * 1e-3, kPi / 180.0 * 1e-3, 1e-3, 1e-5};
// the sensor's motion over a burst, the nuisance: velocity (sensor frame) and yaw rate, in units
// of 1 m/s and 0.01 rad/s, with a weak prior (50 m/s, 2 rad/s)
constexpr int kNuisance = 4;
constexpr double kNuisanceUnit[kNuisance] = {1.0, 1.0, 1.0, 0.01};
constexpr double kNuisancePrior[kNuisance] = {50.0, 50.0, 50.0, 200.0};

struct Point {
    float x, y, z;
    std::uint16_t azimuth_cdeg, range_raw;
    std::uint8_t laser, block;
};

struct Packet {
    double time_s;
    std::uint32_t count;
    Point points[BC_PKT_POINTS_PER_PACKET];
};

struct LaserConst {
    double cos_d, sin_d, beta, h, s, d;
    bool used;
};

struct Cusum {
    double up[kParams] = {0, 0, 0, 0};
    double down[kParams] = {0, 0, 0, 0};
    double eup[kParams] = {0, 0, 0, 0};   // the same sums without the clip (attribution)
    double edown[kParams] = {0, 0, 0, 0};
};

struct Ewma {
    double info[kParams] = {0, 0, 0, 0};
    double mean[kParams] = {0, 0, 0, 0};
};

// One laser's comparisons in the current burst: normal equations of its own four parameters (the
// neighbours' at the office values) and its coupling to the burst's motion
struct BurstLaser {
    Eigen::Matrix4d n = Eigen::Matrix4d::Zero();
    Eigen::Vector4d b = Eigen::Vector4d::Zero();
    Eigen::Matrix4d c = Eigen::Matrix4d::Zero();   // parameters x nuisance
    std::uint32_t obs = 0;
};

// One laser's window: per parameter the sums over the bursts of the single-parameter normal
// equations (b_k, N_k) and of their squares, for the between-burst (sandwich) variance
struct WindowLaser {
    double sb[kParams] = {0, 0, 0, 0}, sn[kParams] = {0, 0, 0, 0};
    double sbb[kParams] = {0, 0, 0, 0}, sbn[kParams] = {0, 0, 0, 0}, snn[kParams] = {0, 0, 0, 0};
    Eigen::Matrix4d sN = Eigen::Matrix4d::Zero();   // the window's 4 x 4 normal matrix (for the bound)
    int bursts = 0;
};

// One laser's window as it enters a block: per parameter the single-parameter sums and the
// window's 4 x 4 normal matrix (for the bound), the comparisons
struct WindowSums {
    double sb[kParams] = {0, 0, 0, 0}, sn[kParams] = {0, 0, 0, 0};
    Eigen::Matrix4d sN = Eigen::Matrix4d::Zero();
    std::uint64_t obs = 0;
};
// the longest block of windows (block_windows is clamped to it)
constexpr int kMaxBlock = 32;

bc_monitor_state worse(bc_monitor_state a, bc_monitor_state b) {
    if (a == BC_MONITOR_NO_DATA) return b;
    if (b == BC_MONITOR_NO_DATA) return a;
    return a > b ? a : b;
}

}  // namespace

struct bc_monitor {
    bc_monitor_config config{};
    int laser_count = 0;
    LaserConst lasers[kMaxLasers]{};
    int rank_of[kMaxLasers]{};          // elevation rank of each laser
    int laser_at[kMaxLasers]{};         // laser of each rank
    // each laser's neighbour lasers, as rank offsets (ascending): see bc_monitor_create
    std::vector<int> nbr_dr;            // laser x nbr_stride
    int nbr_stride = 0;
    int nbr_count[kMaxLasers]{};
    double office_sigma[kMaxLasers][kParams]{};
    beamcal::SpscQueue<Packet> queue;
    std::vector<Packet> burst;          // consecutive packets being collected
    std::vector<std::int32_t> grid;     // column x rank -> point of the burst
    std::vector<double> col_az;
    Eigen::Matrix<double, kNuisance, 1> last_motion = Eigen::Matrix<double, kNuisance, 1>::Zero();

    // consumer state
    BurstLaser burst_laser[kMaxLasers];
    WindowLaser window_laser[kMaxLasers];
    double vif[kMaxLasers][kParams]{};  // variance inflation: between-burst / least-squares (EWMA)
    int vif_n[kMaxLasers][kParams]{};   // windows in it
    std::vector<Eigen::Vector4d> ground;   // x, y, rho_h, z of ground points in the window
    double window_start = NAN;
    double last_time = NAN;
    std::uint64_t window_obs[kMaxLasers]{};
    std::uint64_t total_obs[kMaxLasers]{};
    std::uint64_t processed = 0, observations = 0, ground_points = 0, windows = 0;
    Cusum cusum[kMaxLasers];
    Ewma ewma[kMaxLasers];
    double window_x[kMaxLasers][kParams]{}, window_sd[kMaxLasers][kParams]{};
    // blocks: each laser's last kMaxBlock windows (a ring) and per parameter how many of the most
    // recent ones wait in its block (not yet in a CUSUM step)
    std::vector<WindowSums> ring;       // laser x kMaxBlock
    int ring_next[kMaxLasers]{};
    int steep_at[kMaxLasers]{};         // per rank: the centre column of the burst whose patch was steep
    // per laser: beta not resolved by its last window with margin (its sigma above half of
    // max_window_sigma office sigmas):
    // the extra centres on steep surfaces are spent on these lasers only (the upper lasers see
    // walls in every window and resolve beta without them: 1.2 % of a core saved)
    bool beta_short[kMaxLasers];
    int pending[kMaxLasers][kParams]{};
    bool judged[kMaxLasers]{};
    bool stale[kMaxLasers]{};
    double common_up = 0, common_down = 0, common_info = 0, common_mean = 0;
    bool common_judged = false, common_stale = false;

    // published results
    std::mutex lock;
    bc_monitor_laser out[kMaxLasers]{};
    bc_monitor_summary summary{};

    std::FILE *trace_n = nullptr;
    std::FILE *trace = nullptr;         // BEAMCAL_MONITOR_TRACE: per window, laser, parameter the bound y, its sigma, f

    std::thread thread;
    std::atomic<bool> running{false};
    std::uint64_t offered = 0;          // producer side (bc_monitor_offer)

    explicit bc_monitor(std::size_t capacity) : queue(capacity) {}
};

namespace {

void fit_plane(const Eigen::Vector3d *pts, int n, Eigen::Vector3d &centroid, Eigen::Matrix3d &vectors,
               Eigen::Vector3d &values) {
    centroid.setZero();
    for (int j = 0; j < n; ++j) centroid += pts[j];
    centroid /= n;
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    for (int j = 0; j < n; ++j) {
        const Eigen::Vector3d q = pts[j] - centroid;
        cov.noalias() += q * q.transpose();
    }
    cov /= n;
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver;
    solver.computeDirect(cov);
    values = solver.eigenvalues();      // ascending
    vectors = solver.eigenvectors();
}

// dp/d(delta, beta, D, s) of a point in internal units (office table)
void jacobian(const LaserConst &k, double eps_rad, double range_m, Eigen::Matrix<double, 3, kParams> &j) {
    const double theta = eps_rad - k.beta;
    const double st = std::sin(theta), ct = std::cos(theta);
    const double r = k.s * range_m + k.d;
    j.col(0) << -r * k.sin_d * st, -r * k.sin_d * ct, r * k.cos_d;
    j.col(1) << -(r * k.cos_d * ct + k.h * st), r * k.cos_d * st - k.h * ct, 0.0;
    const Eigen::Vector3d u(k.cos_d * st, k.cos_d * ct, k.sin_d);
    j.col(2) = u;
    j.col(3) = k.s * range_m * u;
    for (int p = 0; p < kParams; ++p) j.col(p) *= kUnit[p];
}

// One burst of consecutive packets (firing columns 48 us apart, continuous in azimuth). For each
// return p of laser i, the neighbours are the returns of the lasers next in elevation whose beams
// point the same way: laser q's firing column closest in azimuth to p's beam (beta differs by up to
// ~18 deg between lasers, so that column is up to ~100 columns, 5 ms, away, usually in another
// packet of the burst) and the columns either side. Over those milliseconds the sensor moves (up to
// 10 cm at 20 m/s, 0.2 deg of yaw in a corner), so the sensor's velocity and yaw rate are nuisance
// parameters of the burst, eliminated from the window's normal matrix at the end of the burst.
void process_burst(bc_monitor *m) {
    const auto &cfg = m->config;
    const int nb = int(m->burst.size());
    if (nb == 0) return;
    const int G = nb * kColumns;
    const int L = m->laser_count;
    std::vector<std::int32_t> &grid = m->grid;
    grid.assign(std::size_t(G) * L, -1);
    std::vector<double> &col_az = m->col_az;        // unwrapped azimuth of each column [cdeg]
    col_az.assign(G, NAN);
    for (int k = 0; k < nb; ++k) {
        const Packet &pkt = m->burst[k];
        for (std::uint32_t i = 0; i < pkt.count; ++i) {
            const Point &p = pkt.points[i];
            const int col = k * kColumns + std::min(kColumns - 1, int(p.block) / 2);
            if (std::isnan(col_az[col])) col_az[col] = p.azimuth_cdeg;
            if (p.laser >= L || !m->lasers[p.laser].used || p.range_raw == 0) continue;
            grid[std::size_t(col) * L + m->rank_of[p.laser]] = k * BC_PKT_POINTS_PER_PACKET + std::int32_t(i);
        }
    }
    // azimuth step between firing columns [rad] (0.173 deg at 600 rpm), over the burst
    double col_rad = 0.1728 * kPi / 180.0;
    {
        int first = -1, last = -1;
        double unwrap = 0.0, prev = NAN, first_az = 0.0, last_az = 0.0;
        for (int g = 0; g < G; ++g) {
            if (std::isnan(col_az[g])) continue;
            double a = col_az[g];
            if (!std::isnan(prev)) {
                if (a + unwrap < prev - 18000.0) unwrap += 36000.0;
            }
            a += unwrap;
            prev = a;
            if (first < 0) { first = g; first_az = a; }
            last = g;
            last_az = a;
        }
        if (last > first) {
            const double d = (last_az - first_az) / double(last - first);
            if (d > 0 && d < 500) col_rad = d * kCdegToRad;
        }
    }
    const double col_dt = BC_PKT_FIRING_COLUMN_US * 1e-6;
    auto point = [&](std::int32_t idx) -> const Point & {
        return m->burst[idx / BC_PKT_POINTS_PER_PACKET].points[idx % BC_PKT_POINTS_PER_PACKET];
    };
    const double sigma = cfg.range_sigma_m;
    const double az_sigma = cfg.azimuth_sigma_rad;
    const int cmax = std::max(0, cfg.neighbour_columns);
    constexpr int kMaxN = 96;
    Eigen::Vector3d pts[kMaxN];
    std::int32_t who[kMaxN];
    double dts[kMaxN];
    bool side[kMaxN];
    int strip[kMaxN];           // the neighbour's rank offset (its laser)
    Eigen::Matrix<double, kNuisance, kNuisance> nnn = Eigen::Matrix<double, kNuisance, kNuisance>::Zero();
    Eigen::Matrix<double, kNuisance, 1> bn = Eigen::Matrix<double, kNuisance, 1>::Zero();
    // Two passes: the first (every third column) estimates the burst's motion with the table as
    // it is; the second moves the neighbours to p's firing time with it before fitting the
    // surfaces. Without it a neighbour strip fired milliseconds earlier slides sideways by up to
    // 10 cm, and its noisy tilt across the strip, times that offset, biased beta of the ground
    // lasers by 0.03-0.06 deg (14 of 64 false stales in a 20 s drive)
    Eigen::Matrix<double, kNuisance, 1> motion = Eigen::Matrix<double, kNuisance, 1>::Zero();
    for (int pass = 0; pass < 2; ++pass) {
    const bool first_pass = pass == 0;
    if (!first_pass) {
        for (int k = 0; k < kNuisance; ++k) nnn(k, k) += 1.0 / (kNuisancePrior[k] * kNuisancePrior[k]);
        const Eigen::LDLT<Eigen::Matrix<double, kNuisance, kNuisance>> solver1(nnn);
        if (solver1.info() == Eigen::Success) motion = solver1.solve(bn);
        for (int k = 0; k < kNuisance; ++k) motion(k) *= kNuisanceUnit[k];   // m/s, rad/s
        nnn.setZero();
        bn.setZero();
    }
    const Eigen::Vector3d vel(motion(0), motion(1), motion(2));
    const double yaw_rate = motion(3);
    // centres: every centre_stride-th column (each neighbour return is in many comparisons
    // anyway); the motion pass every third of those
    const int stride = std::max(1, cfg.centre_stride);
    // beta on steep surfaces: where a centre's patch was steep (a wall, a pole, a car's side),
    // the columns up to the next centre are centres too, for beta alone (its row and column of
    // the normal matrix, its right-hand side): the ground lasers see beta only there
    const bool steep_extra = !first_pass && cfg.steep_centres && stride > 1;
    int *steep_at = m->steep_at;
    std::fill(steep_at, steep_at + L, -1);
    for (int g = first_pass ? 1 : 0; g < G; g += first_pass ? 3 * stride : (steep_extra ? 1 : stride)) {
        const bool extra = !first_pass && g % stride != 0;   // (the motion pass: columns 1, 1 + 3 stride, ...)
        for (int rank = 0; rank < L; ++rank) {
            if (extra && (steep_at[rank] != g - g % stride || !m->beta_short[m->laser_at[rank]])) continue;
            const std::int32_t ip = grid[std::size_t(g) * L + rank];
            if (ip < 0) continue;
            const Point &p = point(ip);
            // ground for the common mode: below the sensor, 3-40 m away, and locally level: the
            // returns of the lasers next in elevation in the same and adjacent columns rise by
            // less than 6 % of their horizontal distance from p (both sides)
            const double rho_h = std::sqrt(double(p.x) * p.x + double(p.y) * p.y);   // (hypot: 15 % of the time)
            if (!first_pass && !extra && p.z < -1.0 && rho_h > 3.0 && rho_h < 40.0 && m->ground.size() < 200000) {
                int level_up = 0, level_down = 0, steep = 0;
                for (int dr = -2; dr <= 2; ++dr) {
                    if (dr == 0 || rank + dr < 0 || rank + dr >= L) continue;
                    for (int dc = -1; dc <= 1; ++dc) {
                        if (g + dc < 0 || g + dc >= G) continue;
                        const std::int32_t iq = grid[std::size_t(g + dc) * L + rank + dr];
                        if (iq < 0) continue;
                        const Point &q = point(iq);
                        const double dx = double(q.x) - p.x, dy = double(q.y) - p.y;
                        const double dh2 = dx * dx + dy * dy;
                        if (dh2 < 0.05 * 0.05) continue;
                        const double dz = double(q.z) - p.z;
                        if (dz * dz < 0.06 * 0.06 * dh2) (dr > 0 ? level_up : level_down) += 1;
                        else steep += 1;
                    }
                }
                if (level_up > 0 && level_down > 0 && steep == 0) m->ground.emplace_back(p.x, p.y, rho_h, p.z);
            }
            int n = 0, above = 0, below = 0;
            const int *nbr = &m->nbr_dr[std::size_t(p.laser) * m->nbr_stride];
            for (int k = 0; k < m->nbr_count[p.laser]; ++k) {
                const int dr = nbr[k];
                const int lq = m->laser_at[rank + dr];
                // q's beam hits p's spot where their returns' azimuths about the sensor agree:
                // a return's azimuth is eps - beta - h / rho (h the laser's horizontal offset,
                // rho the horizontal range), so q fires (beta_q - beta_p + (h_q - h_p) / rho)
                // later. Aligned by beta alone, p sat (h_q - h_p) / rho off its patch's centre
                // along the strips (2-4 columns on a wall at 5-10 m, the sign of h_p) and the
                // errors-in-variables residual of the normal's tilt times that offset read as
                // beta biases of 1-6 office sigmas with the sign of -h_p on clean drives
                const double dh = rho_h > 0.5 ? (m->lasers[lq].h - m->lasers[p.laser].h) / rho_h : 0.0;
                const double shift = (m->lasers[lq].beta - m->lasers[p.laser].beta + dh) / col_rad;
                const int c0 = g + int(std::lround(shift));
                for (int dc = -cmax; dc <= cmax; ++dc) {
                    if (c0 + dc < 0 || c0 + dc >= G || n >= kMaxN) continue;
                    const std::int32_t iq = grid[std::size_t(c0 + dc) * L + rank + dr];
                    if (iq < 0) continue;
                    const Point &q = point(iq);
                    // q moved to p's firing time: x_q - dt (omega z x x_q + V), dt = t_p - t_q
                    const double dt = double(g - (c0 + dc)) * col_dt;
                    pts[n] = Eigen::Vector3d(q.x - dt * (vel(0) - yaw_rate * q.y), q.y - dt * (vel(1) + yaw_rate * q.x),
                                             q.z - dt * vel(2));
                    side[n] = dr > 0;
                    strip[n] = dr;
                    dts[n] = dt;
                    who[n++] = iq;
                }
            }
            // one surface: the neighbours within kRangeGate (+ 0.2 m) of their median range. The gate
            // must not look at p's own range, whose noise it would then select (a bias of
            // millimetres measured on flat ground)
            if (n < 5) continue;
            int strips = 0;             // neighbour lasers in the patch
            {
                double ranges[kMaxN];
                for (int j = 0; j < n; ++j) ranges[j] = point(who[j]).range_raw * BC_PKT_DISTANCE_UNIT_M;
                std::nth_element(ranges, ranges + n / 2, ranges + n);
                const double med = ranges[n / 2];
                int kept = 0, prev = 0;
                for (int j = 0; j < n; ++j) {
                    const double rq = point(who[j]).range_raw * BC_PKT_DISTANCE_UNIT_M;
                    if (std::fabs(rq - med) > kRangeGate * med + 0.2) continue;
                    pts[kept] = pts[j];
                    who[kept] = who[j];
                    dts[kept] = dts[j];
                    (side[j] ? above : below) += 1;
                    if (kept == 0 || strip[j] != prev) strips += 1;   // (the points come grouped by laser)
                    prev = strip[j];
                    ++kept;
                }
                n = kept;
            }
            // the lasers at the ends of the elevation order have neighbours on one side only:
            // their patches are extrapolated (p up to 3 patch widths outside; noisier, but a
            // plane is a plane). Without them a change of the lowest laser went unseen while it
            // moved its neighbour's patches by half its size (that neighbour turned stale)
            const bool end_laser = rank == 0 || rank == L - 1;
            if (n < 5 || strips < kMinPatchLasers || (!end_laser && (above == 0 || below == 0))) continue;
            Eigen::Vector3d c, values;
            Eigen::Matrix3d vec;
            fit_plane(pts, n, c, vec, values);
            // planar within the noise (4 sigma^2 along the normal; the motion of the sensor over
            // the burst moves neighbours by centimetres, but rigidly), not a line
            if (values(0) > 4.0 * sigma * sigma || values(1) < 9.0 * values(0) || values(1) < 1e-6) continue;
            const Eigen::Vector3d normal = vec.col(0), t1 = vec.col(1), t2 = vec.col(2);
            const bool steep = std::fabs(normal(2)) <= kBetaMaxNormalZ;
            if (extra && !steep) continue;
            const Eigen::Vector3d pp(p.x, p.y, p.z);
            const double e = normal.dot(pp - c);
            const double tp1 = t1.dot(pp - c), tp2 = t2.dot(pp - c);
            // p must lie inside its neighbours' patch (interpolated, not extrapolated)
            const double inside = end_laser ? 9.0 : 4.0;
            if (tp1 * tp1 > inside * values(1) || tp2 * tp2 > inside * values(2)) continue;
            // The observation: e = n.(p - c) against p's own four parameters, -n.J_p (the
            // neighbours' parameters at the office values: a changed neighbour q moves the patch by
            // its share of the points, w_q ~ 1/n, which no neighbour test mistakes for its own
            // change at the sizes tested: 1/5 .. 1/12 of a 4-sigma change), and the same through
            // the in-plane axes t1, t2 for the errors-in-variables correction below
            Eigen::Matrix<double, 3, kParams> jac;
            const LaserConst &kp = m->lasers[p.laser];
            const double rp = p.range_raw * BC_PKT_DISTANCE_UNIT_M;
            jacobian(kp, p.azimuth_cdeg * kCdegToRad, rp, jac);
            // beta only on steep surfaces: on a near-level one it moves the return within the
            // surface, and its row is the beam's horizontal step times the normal's small tilt
            // (the mount's, the road's) plus h times the radial tilt, second-order terms the most
            // exposed to the errors-in-variables residual of that tilt (on the 20 beta drives the
            // same 9 detections with and without them, 2-5 s earlier without)
            if (!steep) jac.col(1).setZero();
            const Eigen::Matrix<double, 1, kParams> row = -(normal.transpose() * jac), row1 = -(t1.transpose() * jac),
                                                    row2 = -(t2.transpose() * jac);
            // the noise along the normal of a return: range noise along the beam, firing-angle
            // noise across it (the beam direction from the point itself: q / |q|, no trigonometry)
            auto noise_var = [&](const Eigen::Vector3d &x, double range_m) {
                const double rr = x.norm(), rh = std::sqrt(x(0) * x(0) + x(1) * x(1));
                if (!(rr > 0) || !(rh > 0)) return sigma * sigma;
                const double nu = normal.dot(x) / rr;
                const double nh = (normal(0) * x(1) - normal(1) * x(0)) / rh;
                return nu * nu * sigma * sigma + std::pow(nh * range_m * az_sigma, 2);
            };
            double var = noise_var(pp, rp);
            Eigen::Matrix<double, 3, kNuisance> nuj = Eigen::Matrix<double, 3, kNuisance>::Zero();
            double var_q = 0.0;          // the neighbours' mean noise along the normal
            bool one_surface = true;
            for (int j = 0; j < n; ++j) {
                const Point &q = point(who[j]);
                const Eigen::Vector3d d = pts[j] - c;
                const double w = 1.0 / n + tp1 * t1.dot(d) / (n * values(1)) + tp2 * t2.dot(d) / (n * values(2));
                const double vq = noise_var(Eigen::Vector3d(q.x, q.y, q.z), q.range_raw * BC_PKT_DISTANCE_UNIT_M);
                // every neighbour on the plane within its own noise along the normal (4 sigma,
                // the 2 mm range quantum as a floor): a patch with one return of another surface
                // (a car's side over the ground, a kerb of leaves) passed the looser test above
                // (4 x 15 mm^2 of variance, where ground returns have ~4 mm along the normal) and
                // pulled the plane: ground lasers at -10 .. -16 deg that meet parked cars had
                // biases of 2-4 office sigmas in delta / s / D, parked as well as driving
                const double dn = normal.dot(d);
                if (dn * dn > cfg.patch_outlier_sigma * cfg.patch_outlier_sigma * (vq + 1e-6)) {
                    one_surface = false;
                    break;
                }
                var += w * w * vq;
                var_q += vq / n;
                // the sensor's motion between q's firing and p's: delta x_q = -dt (omega z x q + V)
                const double f = -w * dts[j];
                nuj(0, 0) += f * kNuisanceUnit[0];
                nuj(1, 1) += f * kNuisanceUnit[1];
                nuj(2, 2) += f * kNuisanceUnit[2];
                nuj(0, 3) += -pts[j](1) * (f * kNuisanceUnit[3]);
                nuj(1, 3) += pts[j](0) * (f * kNuisanceUnit[3]);
            }
            if (!one_surface) continue;
            const Eigen::Matrix<double, 1, kNuisance> nu = normal.transpose() * nuj, nu1 = t1.transpose() * nuj,
                                                      nu2 = t2.transpose() * nuj;
            // Errors in variables: the fitted normal tilts by a_k ~ N(0, v_k) towards t_k
            // (v_k = var_q / (n lambda_k)); the row (through n) and the residual (a_k tp_k, p's
            // offset from the centroid) share that tilt, which biased every least-squares sum by
            // v_k (t_k row) tp_k and v_k (t_k row)^2 (0.03-0.07 deg of beta on flat ground, where
            // beta is seen only through the noisy tilt; the aligned column's rounding offsets p
            // from the strip by up to half a column). Subtracted per observation (corrected LS).
            const double v1 = var_q / (n * values(1)), v2 = var_q / (n * values(2));
            var = std::max(var, 0.05 * sigma * sigma);
            if (std::fabs(e) > 5.0 * std::sqrt(var)) continue;      // an edge, a leaf, a blunder
            const double weight = 1.0 / var;
            const double w1 = weight * v1, w2 = weight * v2;
            if (!first_pass && !extra && steep) steep_at[rank] = g;
            // the burst's motion from every comparison (the extra centres' too: their coupling
            // to the motion is in beta's row below, and eliminating it against the centres'
            // motion information alone over-eliminated: laser 21's beta read 1.4x its change)
            nnn.noalias() += weight * (nu.transpose() * nu) - w1 * (nu1.transpose() * nu1) - w2 * (nu2.transpose() * nu2);
            bn.noalias() += (weight * e) * nu.transpose() - (w1 * tp1) * nu1.transpose() - (w2 * tp2) * nu2.transpose();
            if (first_pass) continue;
            BurstLaser &bl = m->burst_laser[p.laser];
            if (extra) {
                // beta's row and column of the normal matrix and its right-hand side (the
                // cross terms keep the bound exact: b_beta carries every parameter's change
                // through them); the other channels are the centres' alone
                const Eigen::Matrix<double, 1, kParams> nbeta = weight * row(1) * row - w1 * row1(1) * row1 - w2 * row2(1) * row2;
                bl.n.row(1) += nbeta;
                bl.n.col(1) += nbeta.transpose();
                bl.n(1, 1) -= nbeta(1);
                bl.b(1) += weight * e * row(1) - w1 * tp1 * row1(1) - w2 * tp2 * row2(1);
                bl.c.row(1) += weight * row(1) * nu - w1 * row1(1) * nu1 - w2 * row2(1) * nu2;
                bl.obs += 1;
                m->window_obs[p.laser] += 1;
                m->observations += 1;
                continue;
            }
            bl.n.noalias() += weight * (row.transpose() * row) - w1 * (row1.transpose() * row1) - w2 * (row2.transpose() * row2);
            bl.b.noalias() += (weight * e) * row.transpose() - (w1 * tp1) * row1.transpose() - (w2 * tp2) * row2.transpose();
            bl.c.noalias() += weight * (row.transpose() * nu) - w1 * (row1.transpose() * nu1) - w2 * (row2.transpose() * nu2);
            bl.obs += 1;
            m->window_obs[p.laser] += 1;
            m->observations += 1;
        }
    }
    }
    // eliminate the burst's remaining motion per laser (a weak prior keeps it regular: 50 m/s,
    // 2 rad/s; the coupling between lasers through the shared motion estimate, which rests on
    // every laser's comparisons, is left out), then add the burst to the window: the sums of the
    // single-parameter normal equations and of their squares (bursts are 0.15 s and a revolution's
    // sixth apart, independent scenes: their scatter is the window's variance, with every
    // correlation between comparisons of one burst, shared neighbours and the scene's own
    // surfaces, in it)
    for (int k = 0; k < kNuisance; ++k) nnn(k, k) += 1.0 / (kNuisancePrior[k] * kNuisancePrior[k]);
    const Eigen::LDLT<Eigen::Matrix<double, kNuisance, kNuisance>> solver(nnn);
    const bool motion_ok = solver.info() == Eigen::Success;
    if (motion_ok) m->last_motion = motion;
    const Eigen::Matrix<double, kNuisance, 1> bn_solved = motion_ok ? Eigen::Matrix<double, kNuisance, 1>(solver.solve(bn))
                                                                    : Eigen::Matrix<double, kNuisance, 1>::Zero();
    for (int l = 0; l < L; ++l) {
        BurstLaser &bl = m->burst_laser[l];
        if (bl.obs == 0) continue;
        if (motion_ok) {
            const Eigen::Matrix4d t = solver.solve(bl.c.transpose());
            bl.n.noalias() -= bl.c * t;
            bl.b.noalias() -= bl.c * bn_solved;
        }
        WindowLaser &wl = m->window_laser[l];
        wl.sN.noalias() += bl.n;
        for (int q = 0; q < kParams; ++q) {
            const double bq = bl.b(q), nq = bl.n(q, q);
            if (!(nq > 0)) continue;
            wl.sb[q] += bq;
            wl.sn[q] += nq;
            wl.sbb[q] += bq * bq;
            wl.sbn[q] += bq * nq;
            wl.snn[q] += nq * nq;
        }
        wl.bursts += 1;
        bl = BurstLaser{};
    }
    m->burst.clear();
}


bool wls(const Eigen::MatrixXd &a, const Eigen::VectorXd &y, const Eigen::VectorXd &w, Eigen::VectorXd &x,
         Eigen::MatrixXd &cov) {
    const Eigen::MatrixXd aw = a.transpose() * w.asDiagonal();
    const Eigen::MatrixXd n = aw * a;
    Eigen::LDLT<Eigen::MatrixXd> ldlt(n);
    if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().array() > 0).all()) return false;
    x = ldlt.solve(aw * y);
    cov = ldlt.solve(Eigen::MatrixXd::Identity(a.cols(), a.cols()));
    return true;
}

// One CUSUM step of the log likelihood ratio of drift m1 against m0, the step clipped to
// +-max_step: one window alone (a model error of one scene, 13 sigma seen on clean drives) cannot
// turn a parameter stale; a drift takes at least h_stale / max_step windows
void cusum_step(double x, double sd, double m0, double m1, double max_step, double &up, double &down) {
    const double var = sd * sd;
    const double k = (m1 - m0) / var;
    const double mid = 0.5 * (m0 + m1);
    auto clip = [&](double v) { return std::max(-max_step, std::min(max_step, v)); };
    up = std::max(0.0, up + clip(k * (x - mid)));
    down = std::max(0.0, down + clip(k * (-x - mid)));
}

bc_monitor_state state_of(double stat, bool stale, const bc_monitor_config &cfg) {
    if (stale) return BC_MONITOR_STALE;
    return stat >= cfg.h_suspect ? BC_MONITOR_SUSPECT : BC_MONITOR_OK;
}

void close_window(bc_monitor *m) {
    const auto &cfg = m->config;
    const int L = m->laser_count;
    const double alpha = std::exp(-cfg.window_s / std::max(cfg.ewma_tau_s, 1e-3));
    std::uint64_t window_total = 0;
    for (int l = 0; l < L; ++l) window_total += m->window_obs[l];
    bc_monitor_laser res[kMaxLasers];
    std::memset(res, 0, sizeof res);
    if (window_total > 0) {
        // Per laser and parameter the single-parameter estimate x = sum b / sum N (the other
        // three at the office values): on flat ground delta, D and s all move a return along the
        // vertical, and a joint estimate with the office prior split a 2 cm D change into 55 % D
        // and the rest delta and s, none of them reaching m1; each single-parameter estimate sees
        // the whole displacement (the parameter named is the one whose pattern fits best, the
        // laser is the right one). Its variance is the between-burst (sandwich) variance
        // B/(B-1) sum (b_k - x N_k)^2 / (sum N)^2, through an EWMA of its ratio to the
        // least-squares variance 1 / sum N (the variance inflation: the comparisons of a burst
        // share neighbour returns and one scene; one window's 6-7 bursts alone give a noisy
        // ratio, so it is pooled over vif_windows windows, starting at sigma_inflation^2).
        const double beta_v = std::exp(-1.0 / std::max(cfg.vif_windows, 1.0));
        for (int l = 0; l < L; ++l) {
            m->total_obs[l] += m->window_obs[l];
            WindowLaser &wl = m->window_laser[l];
            bool informative = false;
            // The bound of each channel (design.md, "Magnitude: the bound"): in office units
            // (u_p = Delta_p / sigma_office_p, N~ = S N S) the window's b~_p = (N~ u)_p. A change
            // c e_q of one parameter q reads c N~_pq / N~_pp in the single-parameter channel p
            // (on the ground at 5 m a D change reads as s x 2 and delta x 1.7), so channel p's
            // estimate times g_p = N~_pp / max_q |N~_pq| (<= 1) is at most |c|: a third-size
            // change of any one parameter (1.33 office sigmas) cannot read larger than 1.33 in any
            // channel; a full-size change of p (4) reads 4 g_p in its own (g ~ 0.5-1)
            double so_int[kParams];
            for (int p = 0; p < kParams; ++p) so_int[p] = m->office_sigma[l][p] / kUnit[p];
            if (m->trace_n) {
                std::fprintf(m->trace_n, "%.3f %d %d %llu", m->last_time, l, wl.bursts, (unsigned long long)m->window_obs[l]);
                for (int p = 0; p < kParams; ++p) std::fprintf(m->trace_n, " %.9g", wl.sb[p]);
                for (int a = 0; a < kParams; ++a)
                    for (int b = 0; b < kParams; ++b) std::fprintf(m->trace_n, " %.9g", wl.sN(a, b));
                for (int p = 0; p < kParams; ++p) std::fprintf(m->trace_n, " %.6g", m->vif[l][p]);
                std::fprintf(m->trace_n, "\n");
            }
            // the window enters the laser's ring of the last kMaxBlock windows
            WindowSums &slot = m->ring[std::size_t(l) * kMaxBlock + m->ring_next[l]];
            m->ring_next[l] = (m->ring_next[l] + 1) % kMaxBlock;
            slot = WindowSums{};
            slot.sN = wl.sN;
            slot.obs = m->window_obs[l];
            if (wl.bursts >= 2)
                for (int p = 0; p < kParams; ++p) {
                    slot.sb[p] = wl.sb[p];
                    slot.sn[p] = wl.sn[p];
                }
            for (int p = 0; p < kParams; ++p) {
                double &vif = m->vif[l][p];
                if (vif <= 0) vif = cfg.sigma_inflation * cfg.sigma_inflation;
                res[l].window_estimate[p] = NAN;
                res[l].window_sigma[p] = NAN;
                if (wl.sn[p] > 0 && wl.bursts >= 2) {
                    const double x = wl.sb[p] / wl.sn[p];
                    const double sandwich = (wl.sbb[p] - 2.0 * x * wl.sbn[p] + x * x * wl.snn[p]) /
                                            (wl.sn[p] * wl.sn[p]) * wl.bursts / (wl.bursts - 1.0);
                    const double ls = 1.0 / wl.sn[p];
                    // the pooled ratio: a running mean of the windows' ratios with the start
                    // value worth kVifPrior windows, an EWMA over vif_windows once that many are
                    // in (the start value weighted as 30 windows still held half the weight after
                    // 20 s: on clean drives the estimates scattered by 0.6-0.7 of their sigma)
                    const double gain = std::max(1.0 - beta_v, 1.0 / (++m->vif_n[l][p] + kVifPrior));
                    vif += gain * (std::max(sandwich / ls, 1.0) - vif);
                    res[l].window_estimate[p] = x * kUnit[p];
                    res[l].window_sigma[p] = std::sqrt(ls * std::max(vif, 1.0)) * kUnit[p];
                }
                // (half the gate: the extra centres bring a short laser's sigma down by up to
                // ~1.7x, and a flag on the gate itself switched them off and on every window)
                if (p == 1)
                    m->beta_short[l] = !(res[l].window_sigma[p] <= 0.5 * cfg.max_window_sigma * m->office_sigma[l][p]);
                // Blocks (design.md): the channel's estimate sums the normal equations of the
                // windows waiting in its block, this one included: one window where it resolves
                // the parameter (the block is this window), else up to block_windows
                // consecutive ones (the oldest drops out of a full block). It enters the CUSUM
                // when the block's sigma is at most max_window_sigma office sigmas; the
                // decision looks at the information (sum N), never at the estimate. The windows
                // of a step are then out of the block: no window is in two steps.
                // Blocks for beta only: delta, D and s of a laser are resolved in one window
                // wherever they are observable at all; delta of a nearly unobservable laser
                // (laser 9, 5.7 office-sigma^-2 of delta per drive) summed over blocks read
                // +4 to +6 office sigmas on a clean drive (a model error of that weak signal
                // the window gate had kept out) and turned stale
                const int kb = p == 1 ? std::max(1, std::min(kMaxBlock, cfg.block_windows)) : 1;
                int &np = m->pending[l][p];
                np = std::min(np + 1, kb);
                double sb = 0.0, sn = 0.0;
                std::uint64_t obs = 0;
                Eigen::Vector4d col_n = Eigen::Vector4d::Zero();
                for (int k = 0; k < np; ++k) {
                    const WindowSums &w = m->ring[std::size_t(l) * kMaxBlock + (m->ring_next[l] + kMaxBlock - 1 - k) % kMaxBlock];
                    sb += w.sb[p];
                    sn += w.sn[p];
                    obs += w.obs;
                    col_n += w.sN.col(p);
                }
                if (!(sn > 0)) {
                    m->ewma[l].info[p] *= alpha;
                    continue;
                }
                const double e = sb / sn * kUnit[p];
                const double sd = std::sqrt(std::max(vif, 1.0) / sn) * kUnit[p];
                const double so = m->office_sigma[l][p];
                // g_p = N~_pp / max_q |N~_pq| (<= 1) over the block: a change c e_q of any single
                // parameter q reads x_p = c N~_pq / N~_pp in channel p, so |x_p g_p| <= |c|
                double col = 0.0;
                for (int q = 0; q < kParams; ++q) col = std::max(col, std::fabs(col_n(q)) * so_int[q] * so_int[p]);
                const double npp = col_n(p) * so_int[p] * so_int[p];
                const double f = col > 0 ? std::min(1.0, npp / col) : 0.0;
                const double y = e / so * f, sy = sd / so * f;
                // a parameter enters the test only where the block resolves it: its own sigma at
                // most max_window_sigma office sigmas (not the bound's sigma, which f makes small
                // where the parameter is nearly unobservable: beta on the ground, f ~ 0.03)
                const bool enters = obs >= 20 && sy > 0 && sd <= cfg.max_window_sigma * so;
                if (m->trace) std::fprintf(m->trace, "%.3f %d %d %.6g %.6g %.4f %llu %.6g %.6g %d %d\n", m->last_time, l, p, y, sy, f,
                                           (unsigned long long)obs, e / so, sd / so, np, enters ? 1 : 0);
                if (enters) {
                    informative = true;
                    Cusum &cu = m->cusum[l];
                    cusum_step(y, sy, cfg.m0_sigma, cfg.m1_sigma, cfg.max_step, cu.up[p], cu.down[p]);
                    cusum_step(y, sy, cfg.m0_sigma, cfg.m1_sigma, INFINITY, cu.eup[p], cu.edown[p]);
                    Ewma &w = m->ewma[l];
                    const double info = alpha * w.info[p] + 1.0 / (sd * sd);
                    w.mean[p] = (alpha * w.info[p] * w.mean[p] + e / (sd * sd)) / info;
                    w.info[p] = info;
                    np = 0;
                } else {
                    m->ewma[l].info[p] *= alpha;
                }
            }
            if (informative) m->judged[l] = true;
            wl = WindowLaser{};
        }
    }
    // common mode: the ground seen as a cone z = a + b x + c y + g rho_h; g = -(common delta)
    double g = NAN, g_sd = NAN, slope_x = NAN, slope_y = NAN;
    const std::size_t ng = m->ground.size();
    if (ng >= 200) {
        Eigen::MatrixXd a(ng, 4);
        Eigen::VectorXd y(ng), w = Eigen::VectorXd::Ones(ng);
        for (std::size_t i = 0; i < ng; ++i) {
            a.row(i) << 1.0, m->ground[i](0), m->ground[i](1), m->ground[i](2);
            y(i) = m->ground[i](3);
        }
        Eigen::VectorXd x;
        Eigen::MatrixXd cov;
        double scale = cfg.range_sigma_m;
        bool ok = false;
        for (int it = 0; it < 5; ++it) {        // robust reweighting, scale from the MAD
            if (!wls(a, y, w, x, cov)) break;
            ok = true;
            Eigen::VectorXd r = (y - a * x).cwiseAbs();
            std::vector<double> sorted(r.data(), r.data() + r.size());
            std::nth_element(sorted.begin(), sorted.begin() + sorted.size() / 2, sorted.end());
            scale = std::max(1.4826 * sorted[sorted.size() / 2], 1e-3);
            // Huber first, then zero weight beyond 3 scales (what is not ground)
            for (std::size_t i = 0; i < ng; ++i)
                w(i) = it < 2 ? (r(i) <= 1.5 * scale ? 1.0 : 1.5 * scale / r(i)) : (r(i) <= 3.0 * scale ? 1.0 : 0.0);
        }
        if (ok) {
            // neighbouring ground returns share the road's own unevenness: an effective number
            // of points of one per 20 (documented in design.md)
            g = x(3);
            g_sd = std::sqrt(std::max(cov(3, 3), 0.0)) * scale * std::sqrt(20.0);
            slope_x = std::atan(x(1));
            slope_y = std::atan(x(2));
        }
    }
    if (std::isfinite(g) && g_sd > 0 && g_sd < 3.0 * cfg.office_sigma_common_delta_rad) {
        const double so = cfg.office_sigma_common_delta_rad;
        cusum_step(-g, g_sd, kCommonM0 * so, kCommonM1 * so, kCommonMaxStep, m->common_up, m->common_down);
        const double info = alpha * m->common_info + 1.0 / (g_sd * g_sd);
        m->common_mean = (alpha * m->common_info * m->common_mean + (-g) / (g_sd * g_sd)) / info;
        m->common_info = info;
        m->common_judged = true;
    } else {
        m->common_info *= alpha;
    }
    m->windows += 1;

    // publish
    bc_monitor_summary s{};
    s.state = BC_MONITOR_NO_DATA;
    s.worst_laser = BC_MONITOR_NO_LASER;
    s.worst_statistic = 0.0;
    double evidence[kMaxLasers] = {0};
    for (int l = 0; l < L; ++l)
        for (int p = 0; p < kParams; ++p)
            evidence[l] = std::max(evidence[l], std::max(m->cusum[l].eup[p], m->cusum[l].edown[p]));
    for (int l = 0; l < L; ++l) {
        bc_monitor_laser &o = res[l];
        o.laser = l;
        double stat = 0.0;
        int wp = 0, ws = 1;
        for (int p = 0; p < kParams; ++p) {
            if (m->cusum[l].up[p] > stat) { stat = m->cusum[l].up[p]; wp = p; ws = 1; }
            if (m->cusum[l].down[p] > stat) { stat = m->cusum[l].down[p]; wp = p; ws = -1; }
            o.estimate[p] = m->ewma[l].mean[p];
            o.sigma[p] = m->ewma[l].info[p] > 0 ? 1.0 / std::sqrt(m->ewma[l].info[p]) : INFINITY;
        }
        // the parameter named: of the CUSUMs within one clipped step of the largest (the clipped
        // sums of two parameters that both read a change grow alike, max_step per window: D and
        // s of a laser that sees walls at one range), the one with the most unclipped evidence
        {
            double best = -1.0;
            for (int p = 0; p < kParams; ++p)
                for (int side = 0; side < 2; ++side) {
                    const double c = side ? m->cusum[l].down[p] : m->cusum[l].up[p];
                    const double u = side ? m->cusum[l].edown[p] : m->cusum[l].eup[p];
                    if (stat > 0 && c >= stat - cfg.max_step && u > best) { best = u; wp = p; ws = side ? -1 : 1; }
                }
        }
        // Attribution: a changed laser moves the patches of the lasers next to it in elevation
        // by its share of their points (up to 1/2 next to the ends of the order); their evidence
        // is then a fraction of its own. A laser turns stale only with the largest statistic of
        // the lasers within neighbour_ranks of it (the ones whose patches it shares); otherwise
        // it stays suspect. The comparison is of the unclipped sums (the clipped ones of two
        // lasers grow alike, max_step per window, once both are well past the midpoint)
        bool leading = true;
        const int rank = m->rank_of[l], band = std::max(1, cfg.neighbour_ranks);
        for (int r = std::max(0, rank - band); r <= std::min(L - 1, rank + band); ++r)
            if (m->laser_at[r] != l && evidence[m->laser_at[r]] > evidence[l]) leading = false;
        if (stat >= cfg.h_stale && leading) m->stale[l] = true;
        o.statistic = stat;
        o.worst_parameter = wp;
        o.worst_sign = ws;
        o.observations = m->total_obs[l];
        o.state = m->judged[l] ? state_of(stat, m->stale[l], cfg) : BC_MONITOR_NO_DATA;
        if (!m->lasers[l].used) o.state = BC_MONITOR_NO_DATA;
        if (o.state == BC_MONITOR_SUSPECT) s.suspect_lasers += 1;
        if (o.state == BC_MONITOR_STALE) s.stale_lasers += 1;
        s.state = worse(s.state, o.state);
        if (o.state != BC_MONITOR_NO_DATA && (s.worst_laser == BC_MONITOR_NO_LASER || stat > s.worst_statistic)) {
            s.worst_laser = l;
            s.worst_statistic = stat;
            s.worst_parameter = wp;
        }
    }
    const double cstat = std::max(m->common_up, m->common_down);
    if (cstat >= cfg.h_stale) m->common_stale = true;
    s.common_state = m->common_judged ? state_of(cstat, m->common_stale, cfg) : BC_MONITOR_NO_DATA;
    s.state = worse(s.state, s.common_state);
    s.common_statistic = cstat;
    s.common_delta_rad = m->common_mean;
    s.common_delta_sigma_rad = m->common_info > 0 ? 1.0 / std::sqrt(m->common_info) : INFINITY;
    s.common_window_delta_rad = std::isfinite(g) ? -g : NAN;
    s.common_window_sigma_rad = g_sd;
    s.tilt_roll_rad = slope_x;
    s.tilt_pitch_rad = slope_y;
    s.time_s = m->last_time;
    s.windows = m->windows;
    s.packets_processed = m->processed;
    s.observations = m->observations;
    s.ground_points = (m->ground_points += ng);
    {
        std::lock_guard<std::mutex> guard(m->lock);
        std::memcpy(m->out, res, sizeof res);
        m->summary = s;
    }
    // next window
    m->ground.clear();
    std::fill(std::begin(m->window_obs), std::end(m->window_obs), 0);
}

// Does pkt continue the burst (the next packet of the sensor: 0.29 ms later, its first column
// one column step after the burst's last)?
bool continues(const bc_monitor *m, const Packet &pkt) {
    if (m->burst.empty()) return true;
    if (int(m->burst.size()) >= std::max(1, m->config.burst_packets)) return false;
    const Packet &last = m->burst.back();
    if (!(pkt.time_s - last.time_s < 1.5e-3) || pkt.time_s < last.time_s) return false;
    if (pkt.count == 0 || last.count == 0) return false;
    const int a0 = pkt.points[0].azimuth_cdeg, a1 = last.points[last.count - 1].azimuth_cdeg;
    const int d = ((a0 - a1) % 36000 + 36000) % 36000;
    return d < 200;      // 2 deg: the next packet, not one after a gap
}

void consume(bc_monitor *m, const Packet &pkt) {
    if (!continues(m, pkt)) process_burst(m);
    if (std::isnan(m->window_start)) m->window_start = pkt.time_s;
    if (pkt.time_s >= m->window_start + m->config.window_s) {
        process_burst(m);
        close_window(m);
        // windows follow the data time (a gap of the input closes one window, not many)
        m->window_start += m->config.window_s *
                           std::floor((pkt.time_s - m->window_start) / m->config.window_s);
    }
    m->last_time = pkt.time_s;
    m->burst.push_back(pkt);
    m->processed += 1;
}

}  // namespace

extern "C" {

void bc_monitor_default_config(bc_monitor_config *c) {
    if (!c) return;
    c->window_s = 1.0;
    c->h_suspect = 12.0;
    c->h_stale = 18.0;
    c->max_step = 3.0;
    c->sigma_inflation = 2.0;
    c->vif_windows = 30.0;
    c->max_window_sigma = 1.0;
    c->m0_sigma = 1.0;
    c->m1_sigma = 2.2;
    c->office_sigma[0] = 0.0075 * kPi / 180.0;
    c->office_sigma[1] = 0.0125 * kPi / 180.0;
    c->office_sigma[2] = 0.005;
    c->office_sigma[3] = 0.0005;
    c->office_sigma_common_delta_rad = 0.025 * kPi / 180.0;
    c->range_sigma_m = 0.015;
    c->ewma_tau_s = 20.0;
    c->azimuth_sigma_rad = 0.01 * kPi / 180.0;
    c->queue_capacity = 128;
    c->neighbour_ranks = 6;
    c->neighbour_columns = 2;
    c->neighbour_beta_rad = 4.0 * kPi / 180.0;
    c->align_azimuth = 1;
    c->burst_packets = 32;
    c->decimation = 16;
    c->centre_stride = 3;
    c->patch_outlier_sigma = 4.0;
    c->block_windows = 8;
    c->steep_centres = 1;
}

bc_status bc_monitor_create(const bc_table *table, const bc_monitor_config *config, const double *office_sigma,
                            bc_monitor **monitor) {
    if (!table || !monitor) return BC_ERR_NULL_ARGUMENT;
    *monitor = nullptr;
    bc_monitor_config cfg;
    bc_monitor_default_config(&cfg);
    if (config) cfg = *config;
    if (!(cfg.window_s > 0) || cfg.queue_capacity == 0 || !(cfg.m1_sigma > cfg.m0_sigma) || !(cfg.range_sigma_m > 0) ||
        table->laser_count == 0 || table->laser_count > kMaxLasers)
        return BC_ERR_BUFFER_TOO_SMALL;
    bc_monitor *m = new (std::nothrow) bc_monitor(cfg.queue_capacity);
    if (!m) return BC_ERR_BUFFER_TOO_SMALL;
    m->config = cfg;
    m->laser_count = table->laser_count;
    for (int l = 0; l < m->laser_count; ++l) {
        LaserConst &k = m->lasers[l];
        k.cos_d = std::cos(table->vert_correction_rad[l]);
        k.sin_d = std::sin(table->vert_correction_rad[l]);
        k.beta = table->rot_correction_rad[l];
        k.h = table->horiz_offset_m[l];
        k.s = table->dist_scale[l];
        k.d = table->dist_offset_m[l];
        k.used = !(table->flags[l] & BC_TABLE_RECORD_FLAG_DISABLED);
        for (int p = 0; p < kParams; ++p) {
            const double v = office_sigma ? office_sigma[l * kParams + p] : cfg.office_sigma[p];
            m->office_sigma[l][p] = v > 0 ? v : cfg.office_sigma[p];
        }
        m->laser_at[l] = l;
    }
    std::stable_sort(m->laser_at, m->laser_at + m->laser_count, [&](int a, int b) {
        return table->vert_correction_rad[a] < table->vert_correction_rad[b];
    });
    for (int r = 0; r < m->laser_count; ++r) m->rank_of[m->laser_at[r]] = r;
    // Each laser's neighbours: the lasers within neighbour_ranks in elevation order whose beta is
    // within neighbour_beta_rad of its own (their aligned firing is near in time); where a side
    // has fewer than kMinSideLasers of those, the next nearest in beta on that side among the ranks
    // searched, and at least kMinPatchLasers in all (the ends of the order). In the 140 tables of
    // the study about six lasers had only two within 4 deg: 9, 11, 56, 58 one on each side, 3, 32
    // and in 40 tables 53 both on one side (9 gains 22, 4.5 deg away in beta, 58 gains 45)
    {
        const int rmax = std::max(1, std::min(cfg.neighbour_ranks, m->laser_count - 1));
        const double max_dbeta = cfg.neighbour_beta_rad > 0 ? cfg.neighbour_beta_rad : INFINITY;
        m->nbr_stride = 2 * rmax;
        m->nbr_dr.assign(std::size_t(m->laser_count) * m->nbr_stride, 0);
        for (int l = 0; l < m->laser_count; ++l) {
            const int rank = m->rank_of[l];
            std::vector<std::pair<double, int>> cand;      // (|beta difference|, rank offset)
            for (int dr = -rmax; dr <= rmax; ++dr) {
                if (dr == 0 || rank + dr < 0 || rank + dr >= m->laser_count) continue;
                const int q = m->laser_at[rank + dr];
                if (!m->lasers[q].used) continue;
                cand.emplace_back(std::fabs(m->lasers[q].beta - m->lasers[l].beta), dr);
            }
            std::stable_sort(cand.begin(), cand.end());
            std::vector<int> use;
            int side[2] = {0, 0};       // below, above
            for (const auto &c : cand)
                if (c.first <= max_dbeta) {
                    use.push_back(c.second);
                    side[c.second > 0] += 1;
                }
            for (const auto &c : cand)
                if (c.first > max_dbeta && side[c.second > 0] < kMinSideLasers) {
                    use.push_back(c.second);
                    side[c.second > 0] += 1;
                }
            for (const auto &c : cand)      // (the ends of the order: one side only)
                if (int(use.size()) < kMinPatchLasers && std::find(use.begin(), use.end(), c.second) == use.end())
                    use.push_back(c.second);
            std::sort(use.begin(), use.end());
            m->nbr_count[l] = int(use.size());
            std::copy(use.begin(), use.end(), m->nbr_dr.begin() + std::ptrdiff_t(l) * m->nbr_stride);
        }
    }
    if (const char *t = std::getenv("BEAMCAL_MONITOR_TRACE")) m->trace = std::fopen(t, "w");
    if (const char *t = std::getenv("BEAMCAL_MONITOR_TRACE_N")) m->trace_n = std::fopen(t, "w");
    m->ground.reserve(4096);
    m->ring.assign(std::size_t(kMaxLasers) * kMaxBlock, WindowSums{});
    std::fill(std::begin(m->beta_short), std::end(m->beta_short), true);
    m->burst.reserve(std::size_t(std::max(1, cfg.burst_packets)));
    m->summary.state = BC_MONITOR_NO_DATA;
    m->summary.common_state = BC_MONITOR_NO_DATA;
    m->summary.worst_laser = BC_MONITOR_NO_LASER;
    for (int l = 0; l < kMaxLasers; ++l) {
        m->out[l].laser = l;
        m->out[l].state = BC_MONITOR_NO_DATA;
    }
    *monitor = m;
    return BC_OK;
}

void bc_monitor_destroy(bc_monitor *m) {
    if (!m) return;
    bc_monitor_stop(m);
    if (m->trace) std::fclose(m->trace);
    if (m->trace_n) std::fclose(m->trace_n);
    delete m;
}

int bc_monitor_push(bc_monitor *m, const bc_points *pts, double time_s) {
    if (!m || !pts || !pts->laser_id || !pts->block || !pts->azimuth_cdeg || !pts->range_raw) return 0;
    return m->queue.push([&](Packet &pkt) {
        const std::size_t n = std::min<std::size_t>(pts->count, BC_PKT_POINTS_PER_PACKET);
        pkt.time_s = time_s;
        pkt.count = std::uint32_t(n);
        for (std::size_t i = 0; i < n; ++i) {
            Point &p = pkt.points[i];
            p.x = pts->x_m[i];
            p.y = pts->y_m[i];
            p.z = pts->z_m[i];
            p.azimuth_cdeg = pts->azimuth_cdeg[i];
            p.range_raw = pts->range_raw[i];
            p.laser = pts->laser_id[i];
            p.block = pts->block[i];
        }
    }) ? 1 : 0;
}

int bc_monitor_offer(bc_monitor *m, const bc_points *pts, double time_s) {
    if (!m) return 0;
    const std::uint64_t burst = std::uint64_t(std::max(1, m->config.burst_packets));
    const std::uint64_t period = burst * std::uint64_t(std::max(1, m->config.decimation));
    const std::uint64_t k = m->offered++;
    if (k % period >= burst) return 0;
    return bc_monitor_push(m, pts, time_s);
}

size_t bc_monitor_process(bc_monitor *m, size_t max_items) {
    if (!m) return 0;
    size_t done = 0;
    while (max_items == 0 || done < max_items) {
        const Packet *pkt = m->queue.front();
        if (!pkt) break;
        consume(m, *pkt);
        m->queue.pop();
        ++done;
    }
    return done;
}

void bc_monitor_flush(bc_monitor *m) {
    if (!m || std::isnan(m->window_start)) return;
    process_burst(m);
    close_window(m);
    m->window_start = NAN;
}

bc_status bc_monitor_start(bc_monitor *m) {
    if (!m) return BC_ERR_NULL_ARGUMENT;
    if (m->running.exchange(true)) return BC_OK;
    try {
        m->thread = std::thread([m] {
#ifdef __linux__
            // the point path first: the monitor's thread runs only on time no other thread wants
            // (SCHED_IDLE; a full queue then drops and counts). At the normal priority it shared
            // a loaded core with beamcald's receive thread: p99 end-to-end 0.3 -> 4.2 ms in
            // beamcal-bench pipeline --monitor-compare at load 8 on 2 CPUs
            sched_param idle{};
            idle.sched_priority = 0;
            (void)pthread_setschedparam(pthread_self(), SCHED_IDLE, &idle);
#endif
            while (m->running.load(std::memory_order_acquire)) {
                if (bc_monitor_process(m, 256) == 0)
                    std::this_thread::sleep_for(std::chrono::milliseconds(1));
            }
            bc_monitor_process(m, 0);
        });
    } catch (...) {
        m->running = false;
        return BC_ERR_IO;
    }
    return BC_OK;
}

void bc_monitor_stop(bc_monitor *m) {
    if (!m || !m->running.exchange(false)) return;
    if (m->thread.joinable()) m->thread.join();
}

bc_status bc_monitor_get_summary(bc_monitor *m, bc_monitor_summary *s) {
    if (!m || !s) return BC_ERR_NULL_ARGUMENT;
    std::lock_guard<std::mutex> guard(m->lock);
    *s = m->summary;
    s->packets_pushed = m->queue.pushed();
    s->packets_dropped = m->queue.dropped();
    return BC_OK;
}

bc_status bc_monitor_get_laser(bc_monitor *m, int laser, bc_monitor_laser *out) {
    if (!m || !out) return BC_ERR_NULL_ARGUMENT;
    if (laser < 0 || laser >= m->laser_count) return BC_ERR_BUFFER_TOO_SMALL;
    std::lock_guard<std::mutex> guard(m->lock);
    *out = m->out[laser];
    return BC_OK;
}

int bc_monitor_laser_count(const bc_monitor *m) { return m ? m->laser_count : 0; }

const char *bc_monitor_state_name(bc_monitor_state s) {
    switch (s) {
    case BC_MONITOR_OK: return "ok";
    case BC_MONITOR_SUSPECT: return "suspect";
    case BC_MONITOR_STALE: return "stale";
    default: return "no_data";
    }
}

const char *bc_monitor_parameter_name(int p) {
    static const char *names[kParams] = {"delta", "beta", "D", "s"};
    return p >= 0 && p < kParams ? names[p] : "none";
}

bc_status bc_monitor_fit_plane(const double *xyz, size_t n, double normal[3], double centroid[3],
                               double eigenvalues[3]) {
    if (!xyz || !normal || !centroid || !eigenvalues) return BC_ERR_NULL_ARGUMENT;
    if (n < 3 || n > 4096) return BC_ERR_BUFFER_TOO_SMALL;
    std::vector<Eigen::Vector3d> pts(n);
    for (size_t i = 0; i < n; ++i) pts[i] = Eigen::Vector3d(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
    Eigen::Vector3d c, values;
    Eigen::Matrix3d vec;
    fit_plane(pts.data(), int(n), c, vec, values);
    for (int k = 0; k < 3; ++k) {
        normal[k] = vec(k, 0);
        centroid[k] = c(k);
        eigenvalues[k] = values(k);
    }
    return BC_OK;
}

bc_status bc_monitor_solve_wls(const double *a, const double *y, const double *w, size_t n, size_t k, double *x,
                               double *covariance) {
    if (!a || !y || !x) return BC_ERR_NULL_ARGUMENT;
    if (k == 0 || k > 8 || n < k) return BC_ERR_BUFFER_TOO_SMALL;
    Eigen::MatrixXd am(n, k);
    Eigen::VectorXd ym(n), wm(n);
    for (size_t i = 0; i < n; ++i) {
        for (size_t j = 0; j < k; ++j) am(i, j) = a[i * k + j];
        ym(i) = y[i];
        wm(i) = w ? w[i] : 1.0;
    }
    Eigen::VectorXd xv;
    Eigen::MatrixXd cov;
    if (!wls(am, ym, wm, xv, cov)) return BC_ERR_BUFFER_TOO_SMALL;
    for (size_t j = 0; j < k; ++j) {
        x[j] = xv(j);
        if (covariance)
            for (size_t q = 0; q < k; ++q) covariance[j * k + q] = cov(j, q);
    }
    return BC_OK;
}

static std::uint64_t can_raw(double value, double scale, std::uint64_t raw_max) {
    if (!(value > 0.0)) return 0;
    const double scaled = value / scale + 0.5;
    if (!(scaled < double(raw_max) + 1.0)) return raw_max;
    const auto raw = std::uint64_t(scaled);
    return raw > raw_max ? raw_max : raw;
}

#define BC_MON_PUT(word, prefix, raw) ((word) |= (std::uint64_t(raw) & ((std::uint64_t(1) << prefix##_BITS) - 1)) << prefix##_START)

bc_status bc_monitor_encode_can(const bc_monitor_summary *s, uint8_t counter, bc_can_frame *frame) {
    if (!s || !frame) return BC_ERR_NULL_ARGUMENT;
    std::uint64_t word = 0;
    BC_MON_PUT(word, BC_CAN_MONITOR_STATE, unsigned(s->state) & 3u);
    BC_MON_PUT(word, BC_CAN_MONITOR_COMMON_STATE, unsigned(s->common_state) & 3u);
    const unsigned worst = (s->worst_laser >= 0 && s->worst_laser < 64) ? unsigned(s->worst_laser) : BC_MONITOR_NO_LASER;
    BC_MON_PUT(word, BC_CAN_MONITOR_WORST_LASER, worst);
    const unsigned param = (s->worst_parameter >= 0 && s->worst_parameter < kParams && worst != BC_MONITOR_NO_LASER)
                               ? unsigned(s->worst_parameter) : 7u;
    BC_MON_PUT(word, BC_CAN_MONITOR_WORST_PARAMETER, param);
    BC_MON_PUT(word, BC_CAN_MONITOR_WORST_STATISTIC,
               can_raw(s->worst_statistic, BC_CAN_MONITOR_WORST_STATISTIC_SCALE, BC_CAN_MONITOR_WORST_STATISTIC_RAW_MAX));
    const double common_deg = s->common_delta_rad * 180.0 / kPi;
    BC_MON_PUT(word, BC_CAN_MONITOR_COMMON_DELTA,
               can_raw(std::fabs(common_deg), BC_CAN_MONITOR_COMMON_DELTA_SCALE, BC_CAN_MONITOR_COMMON_DELTA_RAW_MAX));
    BC_MON_PUT(word, BC_CAN_MONITOR_COMMON_DELTA_NEGATIVE, common_deg < 0 ? 1u : 0u);
    const unsigned flagged = unsigned(std::min(s->suspect_lasers + s->stale_lasers, int(BC_CAN_MONITOR_FLAGGED_LASERS_RAW_MAX)));
    BC_MON_PUT(word, BC_CAN_MONITOR_FLAGGED_LASERS, flagged);
    word |= std::uint64_t(counter & 0x0Fu) << BC_CAN_COUNTER_START;
    frame->id = BC_CAN_MONITOR_ID;
    frame->dlc = 8;
    for (int i = 0; i < 8; ++i) frame->data[i] = std::uint8_t(word >> (8 * i));
    frame->data[7] = bc_can_frame_crc(frame->id, frame->data);
    return BC_OK;
}

}  // extern "C"
