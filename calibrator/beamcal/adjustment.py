"""Planar-feature self-calibration: the iterated Gauss-Helmert adjustment (paper section 3).

Condition per point (laser l, scan j, plane k):  f = n_k·(R_j·l(R, ε; laser l) + t_j) + d_k = 0,
two observations per point (R, ε) with a-priori σ, unknowns: 6 per laser, 6 per scan, 4 per plane
with the constraint |n_k| = 1 (solved in the tangent space of each normal, which is the same
constrained solution; counts are reported the paper's way, u with 4 per plane and c = P).

Gauss-Helmert iteration: linearise at the adjusted observations l0 = l + v and current x0,

    A·dx + B·v + w = 0,   w = f(x0, l0) + B·(l − l0),

each condition has its own two observations, so the equivalent weight is the scalar
W_i = 1 / (B_i·Q_i·B_iᵀ). The normal equations are accumulated per (laser, scan, plane) group:
within a group every column of A is linear in z = (r·sinθ, r·cosθ, r, sinθ, cosθ, 1) (r = s·R + D,
θ = ε − β), so a point costs its condition, B and the 18 distinct weighted monomials of z·zᵀ, and
the group's 15 × 15 block is C_gᵀ·(Σ W·z·zᵀ)·C_g (_Solver.group_tables). The plane blocks (3×3 each) are eliminated by Schur complement, and the reduced laser+pose system
(dense, 6L + 6S, whose inverse is the wanted covariance anyway) is solved with the datum.
Then k = −W·(A·dx + w), v = Q·Bᵀ·k. Cost per iteration is linear in the number of points.
Large jobs take their first (large) steps on a stratified subsample and carry the observation
corrections over before iterating on all points.

Incidence: by default all points are kept and the range σ grows as 1/cos α beyond 65° (the
paper's finding, and the simulator's noise model). Rejecting > 65° (max_incidence_deg=65) drops
nearly all ground points of level scans on the default site and leaves their height
undetermined; the weak-parameter check then refuses the adjustment with the scan named.

Checks before and during the adjustment raise AdjustmentError naming the plane / scan / laser:
too few points on a plane, a plane seen by one scan, a scan with too few planar points or fewer
than three planes, a datum that leaves a null space (described in words), parameters the network
does not determine (σ above WEAK_SIGMA), non-convergence (the partial result is attached).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Optional

import numpy as np

from . import datum as datum_mod
from . import jacobians as jac
from .datum import AdjustmentError
from .model import CalibrationTable, table_points
from .observations import AdjustmentResult, Observations, every_kth_per_group, stable_argsort

__all__ = ["AdjustmentOptions", "AdjustmentError", "adjust", "initial_planes_from_points", "misclosures",
           "incidence_angles", "site_points"]

NG = 15  # columns per point: 6 laser, 6 pose, 3 plane (tangent a, b and d)
#: a-priori σ (σ0 = 1) above which a parameter counts as not determined by the network
WEAK_SIGMA = {"dist_scale": 0.01, "dist_offset_m": 0.1, "vert_correction_rad": math.radians(0.5),
              "rot_correction_rad": math.radians(0.5), "horiz_offset_m": 0.1, "vert_offset_m": 0.1,
              "omega_rad": math.radians(0.5), "phi_rad": math.radians(0.5), "kappa_rad": math.radians(0.5),
              "x_m": 0.1, "y_m": 0.1, "z_m": 0.1}


@dataclasses.dataclass
class AdjustmentOptions:
    range_sigma_m: float = 0.015
    encoder_sigma_rad: float = math.radians(0.026)
    datum: str = "minimal"                 # "minimal" | "paper"
    datum_laser: Optional[int] = None      # laser whose β, V (paper: δ, β, H, V) are fixed; None = first used
    # Incidence: by default every point is kept and the range σ grows as 1/cos α beyond the 65°
    # knee (the paper's finding). Rejecting > 65° (max_incidence_deg=65, the paper's choice and
    # `calibrate.py run --paper-incidence`) drops most floor and ground points of level scans,
    # which can leave their height undetermined on many sites (caught by the weak-parameter check);
    # tools/site_study.py and tools/accuracy_study.py compare both.
    max_incidence_deg: Optional[float] = None   # reject points above; None = keep all
    incidence_weighting: bool = True       # range σ·max(1, cos(knee)/cos α)
    incidence_knee_deg: float = 65.0
    weak_parameter_check: bool = True      # refuse parameters the network cannot determine (WEAK_SIGMA)
    robust: Optional[str] = None           # None | "huber"
    huber_k: float = 2.0                   # in robust σ units (MAD of the normalised misclosures)
    robust_reject_sigma: Optional[float] = 6.0   # with robust: weight 0 beyond this many robust σ
    # IRLS weights are updated at most this often, then frozen while the steps converge: returns
    # near the rejection limit otherwise flip in and out and the steps never settle
    robust_max_updates: int = 5
    estimate_variance_components: bool = False
    max_iterations: int = 30
    tolerance: float = 5e-3                # converged when every |dx| < tolerance·σ(x)
    vce_tolerance: float = 0.01            # variance-component factors within 1 ± this
    max_vce_rounds: int = 40
    min_points_per_plane: int = 20
    min_points_per_scan: int = 100
    raise_on_nonconvergence: bool = True
    chunk_points: int = 65536               # points per pass of the kernel (temporaries stay in the cache)
    coarse_points: int = 125000            # large jobs start on a subsample of this size (0 = off)
    max_points_per_group: Optional[int] = None   # thin (plane, scan, laser) groups to about this many
    # the initial values are an adjusted solution of (nearly) this network, e.g. after a screening
    # removed a few groups: no coarse subsample, the observation corrections start from that
    # solution's, and the robust weights from its misclosures instead of 1 (unit weights would
    # first pull the solution to the outliers)
    warm_start: bool = False
    # stop once the coarse subsample has converged (large jobs only): a preliminary solution for a
    # caller that selects points again and adjusts once more (the pipeline's reselect); its
    # covariance and variance factor are the subsample's, its misclosures cover every point
    preliminary: bool = False
    observation_corrections: bool = True   # False: plain weighted LSQ on the conditions (comparison only)
    progress: Optional[Callable[[str], None]] = None


# --- helpers usable without an adjustment -------------------------------------------------

#: rows per pass of the helpers that go over every return (temporaries that stay in the cache)
CHUNK_ROWS = 262144


def _by_scan(scan: np.ndarray, n_scans: int):
    """(order, bounds): the positions of ``scan`` in scan order (None if it is in scan order
    already, as loaded returns are) and the n_scans + 1 bounds of each scan's run in that order."""
    order = None
    if len(scan) > 1 and np.any(scan[1:] < scan[:-1]):
        order = stable_argsort(scan)
        scan = scan[order]
    return order, np.searchsorted(scan, np.arange(n_scans + 1))


def _points_by_scan(observations: Observations, table: CalibrationTable, poses: np.ndarray, sel: np.ndarray):
    """(rows, points): the rows ``sel`` in scan order and their site-frame points (len(sel), 3),
    scan by scan (one pass over the rows, no mask over all observations per scan)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    order, bounds = _by_scan(observations.scan[sel], len(poses))
    if order is not None:
        sel = sel[order]
    if bounds[0] != 0 or bounds[-1] != len(sel):
        raise IndexError(f"observations of scans outside 0..{len(poses) - 1} (the poses given)")
    rot, _ = jac.rotations(poses)
    out = np.empty((len(sel), 3))
    for j in np.flatnonzero(np.diff(bounds)):
        rows = sel[bounds[j]:bounds[j + 1]]
        l = table_points(table, observations.laser[rows], observations.range_m[rows], observations.encoder_rad[rows])
        # R·l + t column by column: a (n, 3) @ (3, 3) product goes to BLAS, several times slower
        seg = out[bounds[j]:bounds[j + 1]]
        for k in range(3):
            np.multiply(l[:, 0], rot[j, k, 0], out=seg[:, k])
            seg[:, k] += l[:, 1] * rot[j, k, 1]
            seg[:, k] += l[:, 2] * rot[j, k, 2]
            seg[:, k] += poses[j, 3 + k]
    return sel, out


def site_points(observations: Observations, table: CalibrationTable, poses: np.ndarray,
                mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Site-frame points (N, 3) of the observations (NaN outside mask), the table's own model."""
    n = len(observations)
    out = np.full((n, 3), np.nan)
    sel = np.arange(n) if mask is None else np.flatnonzero(mask)
    if len(sel):
        sel, pts = _points_by_scan(observations, table, poses, sel)
        out[sel] = pts
    return out


def _fit_planes(points: np.ndarray, label: np.ndarray, n_planes: int) -> np.ndarray:
    """fit_planes on rows that are all labelled (label ≥ 0) and finite: centroids, then the
    centred second moments, both summed over chunks of rows (temporaries that stay small)."""
    cnt = np.bincount(label, minlength=n_planes).astype(float)
    chunks = [slice(c0, c0 + CHUNK_ROWS) for c0 in range(0, len(label), CHUNK_ROWS)]
    total = np.zeros((3, n_planes))
    for sl in chunks:
        for k in range(3):
            total[k] += np.bincount(label[sl], points[sl, k], n_planes)
    centre = total / np.maximum(cnt, 1)                          # (3, P)
    cov = np.zeros((n_planes, 3, 3))
    for sl in chunks:
        lab = label[sl]
        d = [points[sl, k] - centre[k][lab] for k in range(3)]
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] += np.bincount(lab, d[a] * d[b], n_planes)
    for a in range(3):
        for b in range(a):
            cov[:, a, b] = cov[:, b, a]
    c = centre.T
    good = cnt >= 3
    out = np.full((n_planes, 4), np.nan)
    if np.any(good):
        _, vec = np.linalg.eigh(cov[good])
        normal = vec[:, :, 0]
        out[good, :3] = normal
        out[good, 3] = -np.einsum("pi,pi->p", normal, c[good])
    return out


def _finite(points: np.ndarray, label: np.ndarray):
    """The rows of (points, label) with finite points (no copy when all are)."""
    ok = _finite_rows(points)
    return (points, label) if ok.all() else (points[ok], label[ok])


def _finite_rows(points: np.ndarray) -> np.ndarray:
    return np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])


def fit_planes(points: np.ndarray, label: np.ndarray, n_planes: int) -> np.ndarray:
    """Least-squares planes (P, 4) per label (NaN rows for labels with < 3 points)."""
    ok = np.flatnonzero((label >= 0) & _finite_rows(points))
    return _fit_planes(points[ok], label[ok], n_planes)


#: starting planes are fitted to at most this many returns of each (scan, plane) group (every
#: k-th): they only start the iterations, and a 10 M-return job refits them several times
INITIAL_PLANE_POINTS_PER_GROUP = 20000


def initial_planes_from_points(observations: Observations, table: CalibrationTable, poses: np.ndarray,
                               mask: Optional[np.ndarray] = None, n_planes: Optional[int] = None,
                               max_points_per_group: Optional[int] = INITIAL_PLANE_POINTS_PER_GROUP) -> np.ndarray:
    """Plane (n, d) per label fitted to the points of the initial table and poses (NaN if < 3),
    on every k-th return of the (scan, plane) groups above max_points_per_group (None: all)."""
    label = observations.plane
    if n_planes is None:
        n_planes = int(label.max()) + 1 if np.any(label >= 0) else 0
    keep = label >= 0 if mask is None else (mask & (label >= 0))
    idx = np.flatnonzero(keep)
    if max_points_per_group is not None and len(idx) > max_points_per_group:
        key = observations.scan[idx].astype(np.int64) * max(n_planes, 1) + label[idx]
        idx = idx[every_kth_per_group(key, max_points_per_group)]
    idx, pts = _points_by_scan(observations, table, poses, idx)
    return _fit_planes(*_finite(pts, label[idx]), n_planes)


def misclosures(observations: Observations, table: CalibrationTable, poses: np.ndarray,
                planes: Optional[np.ndarray] = None, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Point-to-plane distance per observation (NaN if unlabelled); planes refitted if None."""
    label = observations.plane
    keep = label >= 0 if mask is None else (mask & (label >= 0))
    out = np.full(len(observations), np.nan)
    sel = np.flatnonzero(keep)
    if not len(sel):
        return out
    sel, pts = _points_by_scan(observations, table, poses, sel)
    lab = label[sel]
    if planes is None:
        planes = _fit_planes(*_finite(pts, lab), int(label.max()) + 1)
    pl = np.ascontiguousarray(np.asarray(planes, dtype=np.float64).T)
    out[sel] = pts[:, 0] * pl[0][lab] + pts[:, 1] * pl[1][lab] + pts[:, 2] * pl[2][lab] + pl[3][lab]
    return out


def incidence_angles(observations: Observations, table: CalibrationTable, poses: np.ndarray,
                     planes: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Angle between each beam and its plane's normal [rad] (NaN if unlabelled)."""
    label = observations.plane
    keep = (label >= 0) if mask is None else (mask & (label >= 0))
    planes = np.asarray(planes, dtype=np.float64)
    finite = np.isfinite(planes).all(axis=1)
    keep &= finite[np.maximum(label, 0)]
    sel = np.flatnonzero(keep)
    out = np.full(len(observations), np.nan)
    if len(sel):
        rot, _ = jac.rotations(poses)
        m = np.einsum("sji,pj->spi", rot, np.nan_to_num(planes[:, :3])).reshape(-1, 3)
        mx, my, mz = (np.ascontiguousarray(m[:, k]) for k in range(3))
        cos_d, sin_d = np.cos(table.vert_correction_rad), np.sin(table.vert_correction_rad)
        for c0 in range(0, len(sel), CHUNK_ROWS):
            rows = sel[c0:c0 + CHUNK_ROWS]
            laser = observations.laser[rows]
            theta = observations.encoder_rad[rows] - table.rot_correction_rad[laser]
            pair = observations.scan[rows] * len(planes) + label[rows]
            cos_inc = np.abs(cos_d[laser] * (mx[pair] * np.sin(theta) + my[pair] * np.cos(theta))
                             + mz[pair] * sin_d[laser])
            out[rows] = np.arccos(np.clip(cos_inc, 0.0, 1.0))
    return out


# --- the adjustment ------------------------------------------------------------------------

def _scan_name(obs, j):
    return f"scan {j} ({obs.scans[j].name!r})" if obs.scans[j].name else f"scan {j}"


def _check_structure(obs, labelled, used, n_planes, opt, inc_rejected):
    plane, scan = obs.plane, obs.scan
    n_lab = np.bincount(plane[labelled], minlength=n_planes)
    n_used = np.bincount(plane[used], minlength=n_planes)
    n_rej = np.bincount(plane[labelled & inc_rejected], minlength=n_planes)
    for k in np.flatnonzero((n_lab > 0) & (n_used < opt.min_points_per_plane)):
        why = f"; {n_rej[k]} rejected by incidence > {opt.max_incidence_deg:g}°" if n_rej[k] else ""
        raise AdjustmentError(f"plane {k} has only {n_used[k]} usable points of {n_lab[k]} labelled{why} "
                              f"(at least {opt.min_points_per_plane} needed): drop its labels or relax the limits",
                              plane=int(k))
    # the (plane, scan) pairs that have points, in order (a bincount: no sort of the points)
    pairs = np.flatnonzero(np.bincount(plane[used] * len(obs.scans) + scan[used],
                                       minlength=n_planes * len(obs.scans)))
    scans_per_plane = np.bincount(pairs // len(obs.scans), minlength=n_planes)
    for k in np.flatnonzero((n_used > 0) & (scans_per_plane < 2)):
        j = int(pairs[pairs // len(obs.scans) == k][0] % len(obs.scans))
        raise AdjustmentError(f"plane {k} is seen by {_scan_name(obs, j)} only; a plane must be seen by at "
                              "least two scans to tie them (drop its labels or add a scan that sees it)", plane=int(k))
    n_scan = np.bincount(scan[used], minlength=len(obs.scans))
    for j in np.flatnonzero(n_scan < opt.min_points_per_scan):
        raise AdjustmentError(f"{_scan_name(obs, j)} has only {n_scan[j]} usable planar points "
                              f"(at least {opt.min_points_per_scan} needed)", scan=int(j))
    planes_per_scan = np.bincount(pairs % len(obs.scans), minlength=len(obs.scans))
    for j in np.flatnonzero(planes_per_scan < 3):
        raise AdjustmentError(f"{_scan_name(obs, j)} sees only {planes_per_scan[j]} labelled plane(s); at least 3 "
                              "non-parallel planes are needed to fix its pose", scan=int(j))


#: z = (r·sinθ, r·cosθ, r, sinθ, cosθ, 1): the index of z_i·z_j among the 18 distinct monomials
#: of _moments (r²·{s², sc, c², s, c, 1}, r·{…}, {…} for s = sinθ, c = cosθ)
_MOMENT_OF_ZZ = np.array([[0, 1, 3, 6, 7, 9],
                          [1, 2, 4, 7, 8, 10],
                          [3, 4, 5, 9, 10, 11],
                          [6, 7, 9, 12, 13, 15],
                          [7, 8, 10, 13, 14, 16],
                          [9, 10, 11, 15, 16, 17]])


def _moments(out, weight, w, r, st, ct):
    """Per point into the rows of out (18, n) or (24, n): weight × the 18 distinct monomials of
    z·zᵀ (see _MOMENT_OF_ZZ) and, with w, weight·w·z (6 more rows)."""
    np.multiply(weight, st, out=out[15])
    np.multiply(weight, ct, out=out[16])
    out[17] = weight
    np.multiply(out[15], st, out=out[12])
    np.multiply(out[15], ct, out=out[13])
    np.multiply(out[16], ct, out=out[14])
    np.multiply(out[12:18], r, out=out[6:12])
    np.multiply(out[6:12], r, out=out[0:6])
    if w is not None:
        np.multiply(weight, w, out=out[23])
        np.multiply(out[23], st, out=out[21])
        np.multiply(out[23], ct, out=out[22])
        np.multiply(out[21:24], r, out=out[18:21])


#: |turn| up to which _turned's series are exact in float64 (next terms below 1e-20)
TURN_SERIES_MAX_RAD = 0.02


def _turned(sin0, cos0, turn):
    """sin and cos of θ0 + turn from those of θ0, for |turn| ≤ TURN_SERIES_MAX_RAD by the
    series of sin and cos of the turn to the 7th and 6th power; (None, None) if a turn is larger."""
    if len(turn) and float(np.max(np.abs(turn))) > TURN_SERIES_MAX_RAD:
        return None, None
    t2 = turn * turn
    sin_t = 1.0 - t2 * (1.0 / 42.0)
    sin_t *= t2 * (1.0 / 20.0)
    np.subtract(1.0, sin_t, out=sin_t)
    sin_t *= t2 * (1.0 / 6.0)
    np.subtract(1.0, sin_t, out=sin_t)
    sin_t *= turn
    cos_t = 1.0 - t2 * (1.0 / 30.0)
    cos_t *= t2 * (1.0 / 12.0)
    np.subtract(1.0, cos_t, out=cos_t)
    cos_t *= t2 * 0.5
    np.subtract(1.0, cos_t, out=cos_t)
    return sin0 * cos_t + cos0 * sin_t, cos0 * cos_t - sin0 * sin_t


class _Solver:
    """State of one Gauss-Helmert adjustment on the used points (sorted by group)."""

    def __init__(self, obs, idx, params, poses, planes, datum, opt, range_var_factor):
        self.opt = opt
        self.L, self.S, self.P = len(params), len(obs.scans), len(planes)
        self.q = 6 * self.L + 6 * self.S
        self.params, self.poses, self.planes = params, poses, planes
        self.datum = datum
        key = (obs.plane[idx].astype(np.int64) * self.S + obs.scan[idx]) * self.L + obs.laser[idx]
        order = stable_argsort(key)
        self.idx = idx[order]
        key = key[order]
        first = np.r_[True, key[1:] != key[:-1]] if len(key) else np.zeros(0, bool)
        gkeys = key[first]
        self.gid = (np.cumsum(first) - 1).astype(np.intp)
        self.G = len(gkeys)
        self.g_laser = (gkeys % self.L).astype(np.intp)
        self.g_scan = ((gkeys // self.L) % self.S).astype(np.intp)
        self.g_plane = (gkeys // (self.L * self.S)).astype(np.intp)
        self.laser = obs.laser[self.idx].astype(np.intp)
        self.scan = obs.scan[self.idx].astype(np.intp)
        self.plane = obs.plane[self.idx].astype(np.intp)
        self.range_m = obs.range_m[self.idx].astype(np.float64)
        self.enc = obs.encoder_rad[self.idx].astype(np.float64)
        # sin, cos of θ = ε − β at the starting β: each pass turns them by the small angle
        # v_ε − (β − β_start) (a few multiply-adds per point instead of two sines)
        self.beta_start = params[:, 3].copy()
        theta = self.enc - self.beta_start[obs.laser[self.idx]]
        self.sin_start, self.cos_start = np.sin(theta), np.cos(theta)
        del theta
        self.rvf = range_var_factor[self.idx]
        n = len(self.idx)
        self.v_r = np.zeros(n)
        self.v_e = np.zeros(n)
        self.rw = np.ones(n)
        # per point, set by accumulate: the point basis z = (r·sinθ, r·cosθ, r, sinθ, cosθ, 1) is
        # kept as r, sinθ, cosθ; w, W, B, the range share of B·Q·Bᵀ and B·Q·Bᵀ itself
        self.r = np.empty(n)
        self.st = np.empty(n)
        self.ct = np.empty(n)
        self.w = np.empty(n)
        self.W = np.empty(n)
        self.b0 = np.empty(n)         # ∂f/∂R
        self.b1 = np.empty(n)         # ∂f/∂ε
        self.c_r = np.empty(n)
        self.qq = np.empty(n)
        # A·dx + w of the last step, and two scratch rows: every pass over the points writes into
        # these (fresh arrays of millions of rows cost page faults, i.e. system time, each time)
        self.e = np.empty(n)
        self.scratch = (np.empty(n), np.empty(n))
        self._moment_rows = None
        self.var_r = opt.range_sigma_m ** 2
        self.var_e = opt.encoder_sigma_rad ** 2
        # column indices per group: laser and pose columns into x (q), plane columns into p (3P)
        self.cols_x = np.concatenate([6 * self.g_laser[:, None] + np.arange(6),
                                      6 * self.L + 6 * self.g_scan[:, None] + np.arange(6)], axis=1)
        self.cols_p = 3 * self.g_plane[:, None] + np.arange(3)
        self.seg_start = np.flatnonzero(first)
        # the chunks' group segments (the points are sorted by group, so every group is one run
        # of points): fixed for the solver, used by every pass over the points
        self.chunks = []
        for c0 in range(0, n, opt.chunk_points):
            c1 = min(n, c0 + opt.chunk_points)
            gid = self.gid[c0:c1]
            start = np.flatnonzero(np.r_[True, gid[1:] != gid[:-1]])
            self.chunks.append((slice(c0, c1), gid[start], start, np.diff(np.r_[start, c1 - c0])))
        self._flat_index = None

    def group_tables(self):
        """Per group (laser, scan, plane): C_g (6 × 15), the map from the point basis
        z = (r·sinθ, r·cosθ, r, sinθ, cosθ, 1) to the 15 columns of A (r = s·R + D, θ = ε − β at
        the adjusted observations; every column is linear in z with coefficients constant in the
        group), and the coefficients (9, G) of the point kernel (_point_terms)."""
        self.tangent = jac.tangent_basis(self.planes[:, :3])
        tab = jac.pair_tables(self.poses, self.planes, self.tangent)
        pair = self.g_scan * self.P + self.g_plane
        G = self.G
        # T_g (9 → 15) from y = (m·∂l/∂s, ∂D, ∂δ, ∂β, ∂H, l_x, l_y, l_z, 1): the five laser columns
        # are y itself, the pose and plane columns linear in l
        t = np.zeros((G, 9, NG))
        t[:, np.arange(5), np.arange(5)] = 1.0
        m = tab.m[pair]
        t[:, 8, 5] = m[:, 2]
        t[:, 5:8, 6:9] = np.transpose(tab.dm[pair], (0, 2, 1))
        t[:, 8, 9:12] = self.planes[self.g_plane, :3]
        t[:, 5:8, 12:14] = np.transpose(tab.te[pair], (0, 2, 1))
        t[:, 8, 12:14] = tab.te0[pair]
        t[:, 8, 14] = 1.0
        # K_g (6 → 9): y = z·K_g (jacobians.point_partials, written in z)
        s, d_off, delta, h, v = (self.params[self.g_laser, k] for k in (0, 1, 2, 4, 5))
        cd, sd = np.cos(delta), np.sin(delta)
        mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
        k = np.zeros((G, 6, 9))
        mu = np.stack([cd * mx, cd * my, mz * sd], 1)          # m·u = mu·(sinθ, cosθ, 1)
        k[:, 0:3, 0] = mu / s[:, None]                          # R·m·u, R = (r − D)/s
        k[:, 3:6, 0] = -mu * (d_off / s)[:, None]
        k[:, 3:6, 1] = mu                                       # m·u
        k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = -sd * mx, -sd * my, mz * cd
        k[:, 0, 3], k[:, 1, 3], k[:, 3, 3], k[:, 4, 3] = cd * my, -cd * mx, -h * mx, -h * my   # −m·∂l/∂θ
        k[:, 3, 4], k[:, 4, 4] = my, -mx
        k[:, 0, 5], k[:, 4, 5] = cd, -h                         # l_x
        k[:, 1, 6], k[:, 3, 6] = cd, h                          # l_y
        k[:, 2, 7], k[:, 5, 7] = sd, v                          # l_z
        k[:, 5, 8] = 1.0
        self.C = k @ t
        beta = self.params[self.g_laser, 3]
        self.coef = np.stack([s, d_off, beta, cd * mx, cd * my, mz * sd, h * mx, h * my, mz * v + tab.c0[pair],
                              beta - self.beta_start[self.g_laser]])

    def _point_terms(self, chunk, corrected: bool):
        """For one chunk: f, ∂f/∂R, ∂f/∂ε and r, sinθ, cosθ at the current unknowns and the
        observations l + v (corrected) or l (a handful of multiply-adds per point; the group's
        coefficients are repeated along its run of points)."""
        sl, ids, _, counts = chunk
        s, d_off, beta, cmx, cmy, mzsd, hmx, hmy, k0, d_beta = np.repeat(self.coef[:, ids], counts, axis=1)
        rng = self.range_m[sl] + self.v_r[sl] if corrected else self.range_m[sl]
        turn = self.v_e[sl] - d_beta if corrected else -d_beta
        st, ct = _turned(self.sin_start[sl], self.cos_start[sl], turn)
        if st is None:              # a turn too large for the series: θ itself
            theta = (self.enc[sl] + self.v_e[sl] if corrected else self.enc[sl]) - beta
            st, ct = np.sin(theta), np.cos(theta)
        r = s * rng + d_off
        mu = cmx * st + cmy * ct + mzsd                        # m·u (beam direction)
        f = r * mu + hmy * st - hmx * ct + k0                  # m·l + n·t + d
        mt = r * (cmx * ct - cmy * st) + hmx * st + hmy * ct   # m·∂l/∂θ
        return f, s * mu, mt, r, st, ct

    # one pass: linearise, misclosures, weights, accumulated normal blocks
    def accumulate(self, with_components: bool):
        """Per group Σ W·aᵀa (15 × 15) and Σ W·w·a (15), from the 18 distinct weighted moments
        of z per group (z·zᵀ has 36 entries but only 18 distinct monomials in r, sinθ, cosθ),
        transformed by C_g; with_components also the range-share-weighted Σ c_r·W·aᵀa."""
        self.group_tables()
        n_mom = 24 + (18 if with_components else 0)
        mom = np.zeros((self.G, n_mom))
        for chunk in self.chunks:
            sl, ids, start, _ = chunk
            f, b0, b1, r, st, ct = self._point_terms(chunk, True)
            w = f - b0 * self.v_r[sl] - b1 * self.v_e[sl]
            qr = self.var_r * self.rvf[sl] * b0 ** 2
            qq = qr + self.var_e * b1 ** 2
            W = self.rw[sl] / qq
            self.w[sl], self.W[sl], self.c_r[sl], self.qq[sl] = w, W, qr / qq, qq
            self.b0[sl], self.b1[sl] = b0, b1
            self.r[sl], self.st[sl], self.ct[sl] = r, st, ct
            x = self._moments_buffer(n_mom)[:, :len(w)]
            _moments(x[:24], W, w, r, st, ct)
            if with_components:
                _moments(x[24:], W * self.c_r[sl], None, r, st, ct)
            mom[ids] += np.add.reduceat(x, start, axis=1).T
        m = self._expand(mom[:, :18])
        rhs = np.einsum("gzi,gz->gi", self.C, mom[:, 18:24])
        mr = self._expand(mom[:, 24:]) if with_components else None
        return m, rhs, mr

    def _moments_buffer(self, rows: int) -> np.ndarray:
        """(rows, chunk) scratch for the per-point moments, kept between chunks and iterations."""
        if self._moment_rows is None or len(self._moment_rows) < rows:
            self._moment_rows = np.empty((rows, min(len(self.idx), self.opt.chunk_points)))
        return self._moment_rows[:rows]

    def start_misclosures(self) -> np.ndarray:
        """Misclosure of every point at the current unknowns and v = 0 (and qq, its variance, as
        accumulate sets it)."""
        self.group_tables()
        out = np.empty(len(self.idx))
        for chunk in self.chunks:
            sl = chunk[0]
            f, b0, b1, _, _, _ = self._point_terms(chunk, False)
            self.qq[sl] = self.var_r * self.rvf[sl] * b0 ** 2 + self.var_e * b1 ** 2
            out[sl] = f
        return out

    def init_corrections(self, passes: int = 1):
        """Observation corrections for the current unknowns (dx = 0 steps of the GH iteration):
        v = −Q·Bᵀ·(B·Q·Bᵀ)⁻¹·w, so that a switch from the coarse subsample does not restart at v = 0."""
        self.group_tables()
        for _ in range(passes):
            for chunk in self.chunks:
                sl = chunk[0]
                f, b0, b1, _, _, _ = self._point_terms(chunk, True)
                w = f - b0 * self.v_r[sl] - b1 * self.v_e[sl]
                qr = self.var_r * self.rvf[sl] * b0
                k = -w / (qr * b0 + self.var_e * b1 ** 2)
                self.v_r[sl] = qr * k
                self.v_e[sl] = self.var_e * b1 * k

    def _expand(self, mom):
        """C_gᵀ·M_g·C_g per group, M_g = Σ W·z·zᵀ (6 × 6) from its 18 distinct moments."""
        return np.einsum("gzi,gzy,gyj->gij", self.C, mom[:, _MOMENT_OF_ZZ], self.C, optimize=True)

    def misclosure_after_step(self, dx, dp):
        """A·dx + w per point, with A·dx = z·(C_g·dx_g)."""
        dxg = np.concatenate([dx[self.cols_x], dp[self.g_plane]], axis=1)
        cdx = np.einsum("gzi,gi->zg", self.C, dxg)              # (6, G)
        out = self.e
        for sl, ids, _, counts in self.chunks:
            k = np.repeat(cdx[:, ids], counts, axis=1)
            out[sl] = (self.r[sl] * (k[0] * self.st[sl] + k[1] * self.ct[sl] + k[2])
                       + k[3] * self.st[sl] + k[4] * self.ct[sl] + k[5] + self.w[sl])
        return out

    def assemble(self, m):
        q, P3 = self.q, 3 * self.P
        if self._flat_index is None:
            # where each group's blocks go in N_xx, N_xp and the plane blocks: fixed per solver
            cx, cp = self.cols_x, self.cols_p
            self._flat_index = ((cx[:, :, None] * q + cx[:, None, :]).ravel(),
                                (cx[:, :, None] * P3 + cp[:, None, :]).ravel(),
                                (self.g_plane[:, None] * 9 + np.arange(9)).ravel())
        ixx, ixp, ipp = self._flat_index
        nxx = np.bincount(ixx, m[:, :12, :12].ravel(), minlength=q * q).reshape(q, q)
        nxp = np.bincount(ixp, m[:, :12, 12:].ravel(), minlength=q * P3).reshape(q, P3)
        npp = np.bincount(ipp, m[:, 12:, 12:].ravel(), minlength=self.P * 9).reshape(self.P, 3, 3)
        return nxx, nxp, npp

    def assemble_rhs(self, rhs):
        bx = np.bincount(self.cols_x.ravel(), rhs[:, :12].ravel(), minlength=self.q)
        bp = np.bincount(self.cols_p.ravel(), rhs[:, 12:].ravel(), minlength=3 * self.P).reshape(self.P, 3)
        return bx, bp

    def baseline_terms(self):
        """Normal-equation terms of the baseline distance observations (on scan positions)."""
        nb = np.zeros((self.q, self.q))
        bb = np.zeros(self.q)
        rows = []
        p0 = 6 * self.L
        for sa, sb, dist, sigma, label in self.datum.baselines:
            ta, tb = self.poses[sa, 3:6].mean(0), self.poses[sb, 3:6].mean(0)
            diff = tb - ta
            rho = float(np.linalg.norm(diff))
            u = diff / rho
            a = np.zeros(self.q)
            for j in sa:
                a[p0 + 6 * j + 3:p0 + 6 * j + 6] -= u / len(sa)
            for j in sb:
                a[p0 + 6 * j + 3:p0 + 6 * j + 6] += u / len(sb)
            wb = 1.0 / sigma ** 2
            nb += wb * np.outer(a, a)
            bb += wb * a * (rho - dist)
            rows.append((a, rho - dist, wb, label))
        return nb, bb, rows

    def constraint(self):
        if self.datum.mean_scale_lasers is None:
            return None, None
        c = np.zeros((1, self.q))
        c[0, 6 * self.datum.mean_scale_lasers] = 1.0
        rhs = np.array([self.datum.mean_scale_value - self.params[self.datum.mean_scale_lasers, 0].sum()])
        return c, rhs


def _coarse_solver(full, obs, dat, opt, rvf):
    """A solver on a stratified subsample (every k-th point of every group) for the first, large
    steps from the factory values; None for small jobs."""
    n = len(full.idx)
    if not opt.coarse_points or n < 3 * opt.coarse_points:
        return None
    k = n // opt.coarse_points
    start = np.r_[0, np.flatnonzero(full.gid[1:] != full.gid[:-1]) + 1]
    rank = np.arange(n) - np.repeat(start, np.diff(np.r_[start, n]))
    sel = np.sort(full.idx[rank % k == 0])
    return _Solver(obs, sel, full.params, full.poses, full.planes, dat, opt, rvf)


def _check_weak(sig, fidx, names, obs, opt):
    limit = np.array([WEAK_SIGMA[names[i].split(".", 1)[1]] for i in fidx])
    bad = np.flatnonzero(sig > limit)
    if not len(bad):
        return
    worst = bad[np.argsort(-(sig[bad] / limit[bad]))][:4]
    # scans' poses only: the worst scan is named (the pipeline may remove it, a few at most); a
    # weak laser parameter names none: removing scans would not mend it
    weak_entities = {names[fidx[k]].split(".", 1)[0] for k in bad}
    first = names[fidx[worst[0]]].split(".", 1)[0]
    scans_only = all(w.startswith("scan") for w in weak_entities)
    worst_scan = int(first[4:]) if scans_only else None
    ranked = bad[np.argsort(-(sig[bad] / limit[bad]))]
    weak_scans = list(dict.fromkeys(int(names[fidx[k]].split(".", 1)[0][4:]) for k in ranked)) if scans_only else []
    parts = []
    for k in worst:
        who, what = names[fidx[k]].split(".", 1)
        if who.startswith("scan"):
            who = _scan_name(obs, int(who[4:]))
        else:
            who = f"laser {who[5:]}"
        parts.append(f"{who} {what} (σ = {sig[k]:.3g}, limit {limit[k]:.3g})")
    hint = (" With incidence rejection > %g° most ground points of level scans are dropped;"
            " try keeping them (calibrate.py run without --paper-incidence)." % opt.max_incidence_deg
            if opt.max_incidence_deg is not None and opt.max_incidence_deg <= 70 else "")
    raise AdjustmentError(f"the network does not determine {len(bad)} parameter(s): " + "; ".join(parts)
                          + ". The scans need points on more (and differently oriented) planes." + hint,
                          scan=worst_scan, scans=weak_scans)


def _reduce(nxx, nxp, npp, bx, bp, P, active_planes):
    npp[~active_planes] = np.eye(3)       # planes without points take no part (dp = 0)
    cond = np.linalg.cond(npp)
    bad = np.flatnonzero(~np.isfinite(cond) | (cond > 1e12))
    if len(bad):
        raise AdjustmentError(f"plane {int(bad[0])}: its points do not determine the plane (they are (nearly) "
                              "collinear or from a single laser line); drop its labels", plane=int(bad[0]))
    inv = np.linalg.inv(npp)
    q = len(nxx)
    z = np.einsum("pij,qpj->qpi", inv, nxp.reshape(q, P, 3)).reshape(q, 3 * P)   # Nxp·Npp⁻¹
    nred = nxx - z @ nxp.T
    bred = bx - z @ bp.ravel()
    return nred, bred, inv, z


@dataclasses.dataclass
class _Selection:
    """Phase 2 of adjust(): which returns take part, and with which a-priori weights."""
    params: np.ndarray           # (L, 6) starting laser parameters
    poses: np.ndarray            # (S, 6) starting poses
    planes: np.ndarray           # (P, 4) starting planes, unit normals
    labelled: np.ndarray         # (N,) bool: a plane label, an enabled laser, a finite observation
    rejected: np.ndarray         # (N,) bool: labelled but beyond max_incidence_deg
    used: np.ndarray             # (N,) bool: labelled and not rejected
    range_var_factor: np.ndarray  # (N,) range variance factor of the incidence weighting
    n_planes: int


def _check_inputs(obs, initial_table, initial_poses, opt) -> np.ndarray:
    """Phase 1: options and array shapes; returns the initial poses as an (S, 6) copy."""
    n_obs, n_scans, n_lasers = len(obs), len(obs.scans), initial_table.laser_count
    if opt.datum not in datum_mod.DATUMS:
        raise AdjustmentError(f"unknown datum {opt.datum!r} (expected one of {', '.join(datum_mod.DATUMS)})")
    if opt.robust not in (None, "huber"):
        raise AdjustmentError(f"unknown robust method {opt.robust!r} (expected None or 'huber')")
    if not (opt.range_sigma_m > 0 and opt.encoder_sigma_rad > 0):
        raise AdjustmentError("the a-priori σ of range and encoder must be positive")
    if n_scans == 0 or n_obs == 0:
        raise AdjustmentError("no observations")
    if initial_poses is None:
        raise AdjustmentError("initial poses are needed (rough station, azimuth and tilt per scan will do)")
    poses = np.array(initial_poses, dtype=np.float64).reshape(-1, 6).copy()
    if len(poses) != n_scans:
        raise AdjustmentError(f"{len(poses)} initial poses for {n_scans} scans")
    for name, arr in (("scan", obs.scan), ("laser", obs.laser), ("plane", obs.plane)):
        if len(arr) != n_obs:
            raise AdjustmentError(f"observations: {name} has {len(arr)} entries for {n_obs} ranges")
    if np.any((obs.scan < 0) | (obs.scan >= n_scans)):
        raise AdjustmentError(f"observations: scan index outside 0..{n_scans - 1}")
    if np.any((obs.laser < 0) | (obs.laser >= n_lasers)):
        raise AdjustmentError(f"observations: laser index outside 0..{n_lasers - 1} of the initial table")
    return poses


def _select_points(obs, initial_table, poses, initial_planes, opt) -> _Selection:
    """Phase 2: labelled returns, starting planes, incidence rejection and weighting."""
    labelled = ((obs.plane >= 0) & ~initial_table.disabled[obs.laser] & np.isfinite(obs.range_m)
                & (obs.range_m > 0) & np.isfinite(obs.encoder_rad))
    if not np.any(labelled):
        raise AdjustmentError("no observation carries a plane label")
    n_planes = int(obs.plane[labelled].max()) + 1
    if initial_planes is None:
        planes = initial_planes_from_points(obs, initial_table.as_eq1(), poses, labelled, n_planes)
    else:
        planes = np.array(initial_planes, dtype=np.float64).reshape(-1, 4).copy()
        if len(planes) < n_planes:
            raise AdjustmentError(f"{len(planes)} initial planes but labels up to {n_planes - 1}")
        n_planes = len(planes)
    seen = np.bincount(obs.plane[labelled], minlength=n_planes) > 0
    bad = np.flatnonzero(seen & ~np.all(np.isfinite(planes), axis=1))
    if len(bad):
        raise AdjustmentError(f"plane {bad[0]}: no initial plane could be fitted (fewer than 3 points)")
    planes[~seen] = [0.0, 0.0, 1.0, 0.0]
    planes /= np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    inc0 = incidence_angles(obs, initial_table.as_eq1(), poses, planes, labelled)
    rejected = np.zeros(len(obs), bool)
    if opt.max_incidence_deg is not None:
        rejected = labelled & (inc0 > math.radians(opt.max_incidence_deg))
    rvf = np.ones(len(obs))
    if opt.incidence_weighting:
        knee = math.cos(math.radians(opt.incidence_knee_deg))
        rvf = np.maximum(1.0, knee / np.maximum(np.cos(np.nan_to_num(inc0)), 1e-3)) ** 2
    used = labelled & ~rejected
    if opt.max_points_per_group:
        used &= _thin_groups(obs, used, opt.max_points_per_group)
    return _Selection(params=initial_table.parameters().copy(), poses=poses, planes=planes, labelled=labelled,
                      rejected=rejected, used=used, range_var_factor=rvf, n_planes=n_planes)


def _thin_groups(obs, used, cap: int) -> np.ndarray:
    """Every k-th return of each (plane, scan, laser) group with more than ``cap`` (k so that
    about cap remain): a group's neighbouring returns share its model errors, so beyond a few
    hundred they add weight, not information, and one large surface would dominate the rest."""
    idx = np.flatnonzero(used)
    S, L = len(obs.scans), int(obs.laser.max()) + 1 if len(obs) else 1
    key = (obs.plane[idx].astype(np.int64) * S + obs.scan[idx]) * L + obs.laser[idx]
    keep = np.zeros(len(obs), bool)
    keep[idx[every_kth_per_group(key, cap)]] = True
    return keep


@dataclasses.dataclass
class _Step:
    """Phase 3: one linearised Gauss-Helmert step."""
    dx: np.ndarray               # (q,) laser and pose corrections
    dp: np.ndarray               # (P, 3) plane corrections in the tangent space
    e: np.ndarray                # (n,) A·dx + w per used point
    omega: float                 # vᵀPv (+ baselines)
    qxx: np.ndarray              # (q, q) cofactor matrix of the free unknowns (zeros elsewhere)
    reduced: tuple               # (N_red without baselines, params, poses) at this linearisation
    blocks: tuple                # (z, N_pp⁻¹, mr, N_xx without baselines, N_xp, N_pp) for the VCE
    null_check: Optional[object] = None


def _gh_step(solver, active_planes, fidx, free, active_x, names, with_components, check_datum) -> _Step:
    """Accumulate, reduce (planes by Schur complement), solve with the datum, and set the
    observation corrections v of this linearisation on the solver."""
    m, rhs, mr = solver.accumulate(with_components)
    nxx, nxp, npp = solver.assemble(m)
    bx, bp = solver.assemble_rhs(rhs)
    nb, bb, brows = solver.baseline_terms()
    nxx += nb
    bx += bb
    nred, bred, npp_inv, z = _reduce(nxx, nxp, npp, bx, bp, solver.P, active_planes)
    cmat, crhs = solver.constraint()
    reduced = (nred - nb, solver.params.copy(), solver.poses.copy())
    check = None
    if check_datum:
        pats = datum_mod.defect_patterns(solver.params, solver.poses)
        check = datum_mod.null_space(nred, free & active_x, names, pats, None if cmat is None else cmat)
        if check.vectors.shape[1]:
            raise AdjustmentError(f"the datum ({solver.opt.datum}) leaves the network singular: "
                                  + "; ".join(check.descriptions))
    nf = len(fidx)
    kmat = nred[np.ix_(fidx, fidx)]
    rhs_f = -bred[fidx]
    if cmat is not None:
        cf = cmat[:, fidx]
        kmat = np.block([[kmat, cf.T], [cf, np.zeros((len(cf), len(cf)))]])
        rhs_f = np.concatenate([rhs_f, crhs])
    try:
        kinv = np.linalg.inv(kmat)
    except np.linalg.LinAlgError as error:
        raise AdjustmentError(f"the reduced normal equations are singular ({error}); check the datum") from None
    sol = kinv @ rhs_f
    q = solver.q
    dx = np.zeros(q)
    dx[fidx] = sol[:nf]
    qxx = np.zeros((q, q))
    qxx[np.ix_(fidx, fidx)] = kinv[:nf, :nf]
    dp = -np.einsum("pij,pj->pi", npp_inv, bp + (nxp.T @ dx).reshape(solver.P, 3))
    e = solver.misclosure_after_step(dx, dp)
    # k = −W·e, v = Q·Bᵀ·k, Ω = Σ W·e², in place (the same operations in the same order)
    k, e2 = solver.scratch
    np.multiply(solver.W, e, out=k)
    np.negative(k, out=k)
    np.multiply(solver.rvf, solver.var_r, out=solver.v_r)
    solver.v_r *= solver.b0
    solver.v_r *= k
    np.multiply(solver.b1, solver.var_e, out=solver.v_e)
    solver.v_e *= k
    if not solver.opt.observation_corrections:
        # the naive alternative: linearise at the raw observations every time (not Gauss-Helmert)
        solver.v_r[:] = 0.0
        solver.v_e[:] = 0.0
    np.multiply(e, e, out=e2)
    e2 *= solver.W
    omega = float(np.sum(e2)) + sum(wb * (a @ dx + mis) ** 2 for a, mis, wb, _ in brows)
    return _Step(dx=dx, dp=dp, e=e, omega=omega, qxx=qxx, reduced=reduced,
                 blocks=(z, npp_inv, mr, nxx - nb, nxp, npp), null_check=check)


def _apply_step(solver, step, n_lasers, n_scans):
    """Unknowns += the step; plane normals stay unit vectors."""
    solver.params += step.dx[:6 * n_lasers].reshape(n_lasers, 6)
    solver.poses += step.dx[6 * n_lasers:].reshape(n_scans, 6)
    nn = solver.planes[:, :3] + np.einsum("pa,pai->pi", step.dp[:, :2], solver.tangent)
    dd = solver.planes[:, 3] + step.dp[:, 2]
    norm = np.linalg.norm(nn, axis=1)
    solver.planes[:, :3] = nn / norm[:, None]
    solver.planes[:, 3] = dd / norm


def _robust_weights(solver, e, opt) -> float:
    """Phase 4: Huber weights from the normalised misclosures (MAD scale), weight 0 beyond
    robust_reject_sigma; returns the largest change of a weight."""
    az, new = solver.scratch                      # |zn| and the new weights, in place
    np.sqrt(solver.qq, out=az)
    np.divide(e, az, out=az)
    np.abs(az, out=az)
    np.copyto(new, az)
    scale = 1.4826 * float(np.median(new, overwrite_input=True))
    np.maximum(az, 1e-300, out=new)
    np.divide(opt.huber_k * scale, new, out=new)
    np.minimum(new, 1.0, out=new)
    if opt.robust_reject_sigma is not None:
        new[az > opt.robust_reject_sigma * scale] = 0.0
    np.subtract(new, solver.rw, out=az)
    changed = float(np.max(np.abs(az, out=az)))
    # the old weights' row becomes scratch
    solver.rw, solver.scratch = new, (solver.rw, solver.scratch[0])
    return changed


def adjust(observations: Observations, initial_table: CalibrationTable, initial_poses: Optional[np.ndarray],
           initial_planes: Optional[np.ndarray] = None, options: Optional[AdjustmentOptions] = None) -> AdjustmentResult:
    """Adjust laser parameters, poses and planes; see the module docstring and AdjustmentOptions.

    Phases: input checks (_check_inputs), point selection (_select_points), structure and datum
    checks, then iterations of one Gauss-Helmert step (_gh_step, _apply_step) with robust weights
    (_robust_weights) and variance components (_variance_components), and the result (_result)."""
    opt = options or AdjustmentOptions()
    say = opt.progress or (lambda message: None)
    log = []

    def note(message):
        log.append(message)
        say(message)

    t_start = time.perf_counter()
    obs = observations
    n_scans, n_lasers = len(obs.scans), initial_table.laser_count
    poses = _check_inputs(obs, initial_table, initial_poses, opt)
    if initial_table.model != "eq1" and np.any(initial_table.two_point):
        note("initial table is a factory two-point table: its near-range terms are dropped, "
             "s, D, δ, β, H, V start the Eq. (1) adjustment")
    sel = _select_points(obs, initial_table, poses, initial_planes, opt)
    params, planes, labelled, rejected, used, rvf = (sel.params, sel.planes, sel.labelled, sel.rejected,
                                                     sel.used, sel.range_var_factor)
    n_planes = sel.n_planes
    _check_structure(obs, labelled, used, n_planes, opt, rejected)
    active_planes = np.bincount(obs.plane[used], minlength=n_planes) > 0
    laser_active = np.bincount(obs.laser[used], minlength=n_lasers) > 0
    for l in np.flatnonzero(~laser_active & ~initial_table.disabled):
        note(f"laser {l} has no usable planar points: its parameters stay at the initial values")
    dat = datum_mod.build_datum(opt.datum, obs, params, laser_active, opt.datum_laser)
    note(dat.description)
    for line in dat.notes:
        note(line)
    names = datum_mod.parameter_names(n_lasers, n_scans)
    idx = np.flatnonzero(used)
    solver = _Solver(obs, idx, params, poses, planes, dat, opt, rvf)
    q = solver.q
    free = ~dat.fixed
    fidx = np.flatnonzero(free)
    active_x = np.ones(q, bool)
    for l in np.flatnonzero(~laser_active):
        active_x[6 * l:6 * l + 6] = False
    n_points = len(idx)
    n_pl = int(active_planes.sum())
    n_b = len(dat.baselines)
    u = len(fidx) + 4 * n_pl
    c = n_pl + dat.n_constraints
    m_cond = n_points + n_b
    counts = {"m": m_cond, "n": 2 * n_points + n_b, "u": u, "c": c, "r": m_cond - u + c,
              "points": n_points, "planes": n_pl, "scans": n_scans, "lasers": int(laser_active.sum()),
              "baselines": n_b, "labelled": int(labelled.sum()), "rejected_incidence": int(rejected.sum()),
              "downweighted": 0, "fixed_parameters": [names[i] for i in np.flatnonzero(dat.fixed & active_x)],
              **dat.info}
    if opt.datum == "paper":
        u_paper = 6 * (n_scans - 1) - 3 + 6 * (counts["lasers"] - 1) + 2 + 4 * n_pl
        counts["u_table2"] = u_paper
        note(f"Table 2: m = I = {n_points}, u = 6(S−1) − 3 + 6(L−1) + 2 + 4P = 6·{n_scans - 1} − 3 + "
             f"6·{counts['lasers'] - 1} + 2 + 4·{n_pl} = {u_paper}, n = 2I = {2 * n_points}, c = P = {n_pl}, "
             f"r = I − u + c = {n_points - u_paper + n_pl}")
        if u_paper != u:
            raise AdjustmentError(f"internal: paper datum has {u} unknowns, Table 2 says {u_paper}")
    if counts["r"] <= 0:
        raise AdjustmentError(f"no redundancy: {m_cond} conditions for {u - c} free unknowns")
    note(f"{n_points} points on {n_pl} planes, {n_scans} scans, {counts['lasers']} lasers; "
         f"{counts['rejected_incidence']} rejected by incidence; u = {u}, c = {c}, r = {counts['r']}")

    defects = []
    converged = False
    robust_on = False
    robust_updates = 0
    vce_rounds = 0
    vce_on = False
    variance_components = None
    it = 0
    qxx_full = np.zeros((q, q))
    step_sigma = float("inf")
    omega = float("nan")
    it_round = 0
    full = solver
    coarse = None if opt.warm_start else _coarse_solver(full, obs, dat, opt, rvf)
    if opt.warm_start:
        # the warm solution's observation corrections too: from v = 0 (another linearisation
        # point) the first step went tens of σ away and the second came back
        solver.init_corrections()
    if opt.warm_start and opt.robust == "huber":
        _robust_weights(solver, solver.start_misclosures(), opt)
        robust_on, robust_updates = True, 1
        note("warm start: robust weights from the starting misclosures")
    if coarse is not None:
        solver = coarse
        note(f"coarse iterations on {len(coarse.idx)} of the {n_points} points (every group kept) until "
             "the steps are below 1σ")
    last_n = None
    coarse_updates = 0
    r_final = counts["r"]        # the coarse subsample's in a preliminary adjustment
    while it_round < opt.max_iterations:
        it += 1
        it_round += 1
        is_coarse = solver is coarse
        step = _gh_step(solver, active_planes, fidx, free, active_x, names, opt.estimate_variance_components,
                        check_datum=(it == 1))
        if step.null_check is not None:
            counts["smallest_scaled_eigenvalues"] = step.null_check.eigenvalues[:5].tolist()
        last_n = step.reduced
        qxx_full = step.qxx
        omega = step.omega
        if not np.isfinite(omega):
            raise AdjustmentError(f"iteration {it}: the adjustment diverged (non-finite residuals)")
        sig = np.sqrt(np.maximum(np.diag(qxx_full)[fidx], 1e-300))
        # in units of the a-posteriori σ: invariant to a joint scaling of the a-priori σ
        r_now = counts["r"] if not is_coarse else max(len(solver.idx) - (counts["u"] - counts["c"]), 1)
        s0 = math.sqrt(max(omega / r_now, 1e-300))
        if opt.weak_parameter_check and not is_coarse:
            _check_weak(sig * s0, fidx, names, obs, opt)
        step_sigma = float(np.max(np.abs(step.dx[fidx]) / (sig * s0))) if len(fidx) else 0.0
        _apply_step(solver, step, n_lasers, n_scans)
        if is_coarse:
            note(f"iteration {it} (coarse): max step {step_sigma:.3g}σ, variance factor {omega / r_now:.4f}")
            # the robust weights settle on the subsample too, so the full points start from the
            # outlier-free solution (the full steps are the expensive ones)
            coarse_settled = True
            if opt.robust == "huber" and (step_sigma < 1.0 or it >= 3) and coarse_updates < opt.robust_max_updates:
                coarse_settled = _robust_weights(solver, step.e, opt) < 1e-2
                coarse_updates += 1
            if step_sigma < 1.0 and coarse_settled and opt.weak_parameter_check:
                # σ/√k bounds the full points' σ from below (every group keeps at least 1/k of its
                # points, so 1/k of its information): a parameter undetermined here is
                # undetermined with every point too, refused before the expensive full steps
                _check_weak(sig * s0 / math.sqrt(n_points // opt.coarse_points), fidx, names, obs, opt)
            if opt.preliminary and step_sigma < 1.0 and coarse_settled:
                converged = True
                r_final = r_now
                break
            if (step_sigma < 1.0 and coarse_settled) or it >= 15:
                solver = full
                solver.init_corrections()
                it_round = 0
                if opt.robust == "huber" and coarse_updates:
                    _robust_weights(solver, solver.start_misclosures(), opt)
                    robust_on, robust_updates = True, 1
            continue
        vf = omega / counts["r"]
        note(f"iteration {it}: max step {step_sigma:.3g}σ, variance factor {vf:.4f}")
        weights_changed = 0.0
        if opt.robust == "huber" and (robust_on or step_sigma < 1.0 or it >= 3):
            robust_on = True
            if robust_updates < opt.robust_max_updates:
                weights_changed = _robust_weights(solver, step.e, opt)
                robust_updates += 1
        weights_settled = weights_changed < 1e-2 or robust_updates >= opt.robust_max_updates
        done = step_sigma < opt.tolerance and (opt.robust is None or (robust_on and weights_settled))
        # variance components: once the adjustment has settled, re-estimate at every iteration
        vce_on = vce_on or (opt.estimate_variance_components and step_sigma < 1.0)
        if vce_on:
            fr, fe, rr, re = _variance_components(solver, qxx_full, *step.blocks)
            vce_rounds += 1
            note(f"variance components (round {vce_rounds}): range factor {fr:.4f} (r = {rr:.1f}), "
                 f"encoder factor {fe:.4f} (r = {re:.1f}) → σ_R = {math.sqrt(solver.var_r * fr) * 1000:.2f} mm, "
                 f"σ_ε = {math.degrees(math.sqrt(solver.var_e * fe)):.4f}°")
            variance_components = {"range_m": math.sqrt(solver.var_r * fr),
                                   "encoder_rad": math.sqrt(solver.var_e * fe),
                                   "range_redundancy": rr, "encoder_redundancy": re, "rounds": vce_rounds}
            if max(abs(fr - 1), abs(fe - 1)) > opt.vce_tolerance and vce_rounds < opt.max_vce_rounds:
                solver.var_r *= fr
                solver.var_e *= fe
                done = False
                it_round = 0   # each re-weighting gets its own iteration budget
        if done:
            converged = True
            break
    solver = full
    if converged:
        # the scale defect is exact only where the conditions hold: at the GH solution (x̂, l + v̂)
        n_last, p_last, q_last = last_n
        ns = datum_mod.null_space(n_last, active_x, names, datum_mod.defect_patterns(p_last, q_last))
        defects = [f"{ns.vectors.shape[1]} datum defect(s) found numerically in the network "
                   f"(null space of the reduced normal matrix without any datum)"] + ns.descriptions
        for line in defects:
            note(line)
    elapsed = time.perf_counter() - t_start
    vf = omega / r_final
    preliminary = r_final != counts["r"]
    note(f"{'converged' if converged else 'NOT converged'} after {it} iterations, {elapsed:.2f} s, "
         f"variance factor {vf:.4f}" + (" (preliminary: the coarse subsample only)" if preliminary else ""))
    counts["preliminary"] = preliminary
    counts["iterations"] = it
    counts["seconds"] = elapsed
    counts["omega"] = omega
    result = _result(obs, solver, initial_table, names, counts, qxx_full, vf, labelled, used, converged, it,
                     dat, defects, variance_components, log, opt)
    if not converged and opt.raise_on_nonconvergence:
        raise AdjustmentError(f"the adjustment did not converge in {it} iterations (last step {step_sigma:.3g}σ "
                              f"of the parameters); check the initial poses and the plane labels", result)
    return result


def _result(obs, solver, initial_table, names, counts, qxx, vf, labelled, used, converged, iterations,
            dat, defects, variance_components, log, opt) -> AdjustmentResult:
    """Phase 5: the adjusted table, covariance, residuals and misclosures in the caller's order."""
    n_obs = len(obs)
    table = initial_table.as_eq1().with_parameters(solver.params)
    table.variance_factor = float(vf)
    cov = vf * qxx
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(np.outer(sd, sd) > 0, cov / np.outer(sd, sd), 0.0)
    weight = np.zeros(n_obs)
    weight[solver.idx] = solver.rw
    res_r = np.full(n_obs, np.nan)
    res_e = np.full(n_obs, np.nan)
    res_r[solver.idx] = solver.v_r
    res_e[solver.idx] = solver.v_e
    counts["downweighted"] = int(np.sum(solver.rw < 1.0)) if opt.robust else 0
    counts["rejected_robust"] = int(np.sum(solver.rw == 0.0)) if opt.robust else 0
    mis_before = misclosures(obs, initial_table, solver.poses, None, labelled)
    mis_after = misclosures(obs, table, solver.poses, solver.planes, labelled)
    inc = incidence_angles(obs, table, solver.poses, solver.planes, labelled)
    return AdjustmentResult(
        table=table, poses=solver.poses.copy(), planes=solver.planes.copy(), variance_factor=float(vf),
        redundancy=int(counts["r"]), counts=counts, iterations=iterations, converged=converged,
        parameter_names=names, covariance=cov, correlation=corr, used=used, weight=weight,
        residual_range_m=res_r, residual_encoder_rad=res_e, misclosure_before_m=mis_before,
        misclosure_after_m=mis_after, incidence_rad=inc, datum=dat.description, datum_defects=defects,
        variance_components=variance_components, log=log)


def _variance_components(solver, qxx, z, npp_inv, mr, nxx_points, nxp, npp):
    """Factors σ̂²/σ² for range and encoder (Förstner): Ω_c / r_c with r_c the sum of the redundancy
    numbers of component c, r_c = Σ_i c_i − tr(Q·N_c), c_i = σ_c²·b_c²/(B Q Bᵀ)_i the component's share
    of condition i and N_c the normal matrix accumulated with weights c_i·W_i."""
    nr_xx, nr_xp, nr_pp = solver.assemble(mr)
    qxp = -qxx @ z                                    # Q_xp = −Q_xx·N_xp·N_pp⁻¹
    zb = z.reshape(len(z), solver.P, 3)
    # diagonal plane blocks of Q_pp = N_pp⁻¹ + (N_pp⁻¹ N_px) Q_xx (N_xp N_pp⁻¹)
    qpp = npp_inv + np.einsum("xpi,xy,ypj->pij", zb, qxx, zb, optimize=True)
    tr_r = float(np.sum(qxx * nr_xx) + 2 * np.sum(qxp * nr_xp) + np.sum(qpp * nr_pp))
    tr_all = float(np.sum(qxx * nxx_points) + 2 * np.sum(qxp * nxp) + np.sum(qpp * npp))
    r_r = float(np.sum(solver.c_r) - tr_r)
    r_e = float(np.sum(1.0 - solver.c_r) - (tr_all - tr_r))
    om_r = float(np.sum(solver.rw * solver.v_r ** 2 / (solver.var_r * solver.rvf)))
    om_e = float(np.sum(solver.rw * solver.v_e ** 2 / solver.var_e))
    return om_r / r_r, om_e / r_e, r_r, r_e
