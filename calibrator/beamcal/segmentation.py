"""Automatic plane extraction: per-point plane labels for a calibration job without labels.

1. Per scan, in the scanner frame with the starting (factory) table: sequential RANSAC. Plane
   hypotheses are the PCA planes of the k nearest neighbours of seed returns (a subsample), scored
   by their support near the seed; the best one takes every return of the scan within a
   range-dependent distance, split into components connected in angle and log range (sparse
   scans are sampled in angle). Components with enough returns, a patch-like spread and a small
   RMS become segments.
2. Across scans: the segment planes are moved into the site frame with the manifest's prior poses
   and joined into global planes when they are coplanar within the prior poses' uncertainty and
   their points touch (coplanar but separate patches, e.g. the ceilings of two recesses, stay
   apart). A global plane needs points in at least two scans; others are dropped and counted.
3. Refinement (twice): beamcal.manifest.register_scans on the provisional labels gives better
   poses; the segments are clustered again with tighter thresholds, segments off their global
   plane are split off, and every return keeps its label only within a few factory-table RMS of
   its global plane (asymmetric: less behind it, where window glass and what is seen through gaps
   lie) and only if its neighbourhood normal is not turned from the plane (intersection lines).
4. Edges: a return next to a return of another label (or of none) in its scan's range image
   (lasers × firings) is dropped. At an intersection line the other surface's returns lie within
   the distance limits (a floor strip at a wall's foot, a reveal's side at a recess's back) and
   their neighbourhoods are not planar, so the normal test keeps them; in the hall they were three
   quarters of the wrongly labelled returns and cost more accuracy than all the rest.

The thresholds assume a survey-grade setting: an HDL-64E-class scanner, a factory table good to a
few centimetres (≈ 4 cm point-to-plane RMS, up to ≈ 0.15 m at long range), and prior poses from a
field book (station within ≈ 0.3 m, azimuth ±1–2°, tilt ±0.2°). Everything is float64 numpy.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Callable, Optional

import numpy as np

from . import geometry, model
from .observations import Observations, thin_per_group


class ExtractionError(ValueError):
    """Planes cannot be extracted from this input; the message names the scan or station."""


@dataclasses.dataclass
class ExtractionOptions:
    seed_rms_m: float = 0.05             # + seed_rms_per_m · range: max RMS of a seed neighbourhood
    seed_rms_per_m: float = 0.001
    point_offset_m: float = 0.10         # a return joins a segment within this (+ per m of range)
    point_offset_per_m: float = 0.002
    min_segment_points: int = 25
    min_segment_spread_m: float = 0.06   # √(middle eigenvalue): a patch, not a line
    segment_rms_m: float = 0.06          # + segment_rms_per_m · mean range
    segment_rms_per_m: float = 0.0015
    prior_angle_deg: float = 2.0         # segments → global planes with the coarse-registered poses
    prior_offset_m: float = 0.4
    refined_angle_deg: float = 1.0       # … and with the registered poses (ground facets differ by ~1°)
    refined_offset_m: float = 0.12
    touch_m: float = 1.0                 # segments of one plane must come this close (voxel size)
    relabel_m: float = 0.12              # final: a return keeps its label within this in front of its plane
    relabel_behind_m: float = 0.08       # … and within this behind it
    relabel_min_m: float = 0.05          # (or 3 robust σ of the plane if smaller, not below this)
    min_scan_points: int = 20            # points of a global plane in a scan for that scan to count
    min_scans: int = 2
    rounds: int = 2
    yaw_search_deg: float = 8.0          # coarse registration: heading searched within ± this …
    yaw_step_deg: float = 0.1            # … in these steps …
    yaw_kernel_deg: float = 0.7          # … by superposing wall normals with this Gaussian width
    match_angle_deg: float = 2.0         # normals within this match (attitude, position)
    tilt_prior_deg: float = 0.5
    translation_window_m: float = 0.8    # field-book position error the position step can undo
    blunder_search_deg: float = 40.0     # a heading this far off is looked for, and reported …
    blunder_ratio: float = 2.0           # … when its agreement is this many times the best nearby one
    max_position_matches: int = 20       # plane matches count as at most this many observations
    sample_per_segment: int = 400        # points per segment for the touch test
    subsample: int = 20000               # RANSAC: hypotheses scored on this many returns per scan
    neighbours: int = 20                 # local PCA of a hypothesis seed
    normal_check_min_deg: float = 10.0   # (or 3 robust σ of the plane's deviations if larger)
    normal_check_deg: float = 25.0       # a return with a planar neighbourhood turned more than
                                         # this from its plane is not on it (intersection lines)
    max_local_normal_tilt_deg: Optional[float] = None  # a plane tilted more than this against the
                                         # mean of its returns' own neighbourhood normals is taken for
                                         # two surfaces a step apart fitted as one (a car's body and
                                         # cabin sides) and dropped. Off: at 1° it also dropped real
                                         # narrow planes (edge neighbourhoods), 64 in a hall, whose
                                         # 90°-tilted scans were then left undetermined
    edge_rows: int = 2                   # a return whose neighbours in its scan's range image (within this
    edge_columns: int = 2                # many lasers above/below and firings left/right) carry another
                                         # label is dropped: at an intersection line the other surface's
                                         # returns lie within the distance limits of this plane (a floor
                                         # strip at a wall's foot), one-sided residuals that bias the
                                         # lasers that see it; 0, 0 = off
    hypotheses: int = 200                # per RANSAC round
    component_deg: float = 3.0           # inliers connected through angular cells of this size …
    component_log_range: float = 0.15    # … and of this relative range
    max_planes_per_scan: int = 200
    score_radius_m: float = 3.0          # hypotheses scored on the support within this of the seed
    score_radius_per_m: float = 0.15
    max_misses: int = 40                 # rounds without a new segment before giving up
    workers: int = 0                     # processes for the per-scan segmentation (0: one per core)


@dataclasses.dataclass
class Extraction:
    labels: np.ndarray                   # (N,) global plane index per return, −1 = none
    candidates: np.ndarray               # (N,) the same planes before the distance filters
    planes: np.ndarray                   # (P, 4) site-frame planes at the registered poses
    poses: np.ndarray                    # (S, 6) poses of the last registration
    counts: dict                         # for the log and the report

    def summary(self) -> str:
        c = self.counts
        return (f"{c['segments']} segments in {c['scans']} scans → {c['planes']} planes "
                f"({c['dropped_single_scan']} seen by one scan only dropped), "
                f"{c['points_labelled']} of {c['points']} returns labelled")


def _group_pca(points: np.ndarray, group: np.ndarray, groups: int, weight=None):
    """Per group: count, centroid (G,3), eigenvalues (G,3) ascending, eigenvectors (G,3,3)."""
    w = np.ones(len(points)) if weight is None else weight
    count = np.bincount(group, w, minlength=groups).astype(np.float64)
    mean = np.stack([np.bincount(group, w * points[:, a], groups) for a in range(3)], axis=1).astype(np.float64)
    mean /= np.maximum(count, 1e-12)[:, None]
    c = points - mean[group]
    cov = np.empty((groups, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(group, w * c[:, a] * c[:, b], groups)
    cov /= np.maximum(count, 1e-12)[:, None, None]
    cov[count <= 0] = np.eye(3)
    values, vectors = np.linalg.eigh(cov)
    return count, mean, np.clip(values, 0, None), vectors


FIT_POINTS_PER_PLANE = 20000    # the relabelling's plane fits use about this many returns a plane


def _label_pca(points: np.ndarray, label: np.ndarray, groups: int, cap: int = FIT_POINTS_PER_PLANE):
    """_group_pca of the returns with label ≥ 0, on about ``cap`` of each label's returns (a
    deterministic hash of the row picks them with probability cap / count): a plane's fit from
    2·10⁴ returns is as good as from its millions for the distance tests it serves, at a fraction
    of the cost. The counts returned are those of every labelled return."""
    count = np.bincount(label[label >= 0], minlength=groups).astype(np.float64)
    pick = thin_per_group(label, cap)
    _, mean, values, vectors = _group_pca(points[pick], label[pick], groups)
    return count, mean, values, vectors


def _oriented(normal, centroid):
    """Normals turned towards the origin of their frame (the scanner): n·c < 0, d > 0."""
    d = -np.einsum("ij,ij->i", normal, centroid)
    flip = d < 0
    normal = np.where(flip[:, None], -normal, normal)
    return normal, np.abs(d)


# ----------------------------------------------------------------------------- one scan

@dataclasses.dataclass
class ScanSegments:
    segment: np.ndarray      # (n,) segment index per return of the scan, −1 = none
    normal: np.ndarray       # (G, 3) scanner frame, towards the scanner
    d: np.ndarray            # (G,)
    count: np.ndarray        # (G,)
    rms: np.ndarray          # (G,)
    local_normal: Optional[np.ndarray] = None   # (n, 3) PCA normal of each return's neighbourhood
    local_planar: Optional[np.ndarray] = None   # (n,) that neighbourhood is planar


def _empty_segments(n: int) -> ScanSegments:
    return ScanSegments(np.full(n, -1, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64),
                        np.zeros(0), np.zeros((n, 3)), np.zeros(n, bool))


def _components(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Connected components of points through occupied voxels (26-neighbourhood)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    v = np.floor(points / voxel_m).astype(np.int64)
    v -= v.min(axis=0) - 1
    dims = v.max(axis=0) + 2
    key = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    keys, inverse = np.unique(key, return_inverse=True)
    a_list, b_list = [], []
    for dx in (0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) <= (0, 0, 0):
                    continue
                other = keys + (dx * dims[1] + dy) * dims[2] + dz
                at = np.searchsorted(keys, other)
                at = np.minimum(at, len(keys) - 1)
                hit = keys[at] == other
                a_list.append(np.flatnonzero(hit))
                b_list.append(at[hit])
    a, b = np.concatenate(a_list), np.concatenate(b_list)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(keys), len(keys)))
    _, label = connected_components(graph, directed=False)
    return label[inverse]


def _polar_cells(points: np.ndarray, opt) -> np.ndarray:
    """Scanner-frame points in units of the connectivity cells: azimuth and elevation in
    component_deg, log range in component_log_range (sparse scans are sampled in angle, so
    connectivity is angular; a planar patch at grazing incidence spans ranges)."""
    r = np.linalg.norm(points, axis=1)
    az = np.arctan2(points[:, 0], points[:, 1])
    el = np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-9), -1, 1))
    step = math.radians(opt.component_deg)
    return np.c_[az / step, el / step, np.log(np.maximum(r, 1e-3)) / opt.component_log_range]


def _plane_lsq(points: np.ndarray):
    mean = points.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((points - mean).T, bias=True))
    n = vec[:, 0]
    d = -n @ mean
    if d < 0:
        n, d = -n, -d
    return n, d


def segment_scan(points: np.ndarray, options: Optional[ExtractionOptions] = None, seed: int = 0,
                 trace: Optional[list] = None) -> ScanSegments:
    """Planar segments of one scan (scanner-frame points of the starting table) by sequential
    RANSAC: plane hypotheses from local PCA on a subsample, scored on the subsample, inliers taken
    from the whole cloud and split into spatially connected components."""
    from scipy.spatial import cKDTree
    opt = options or ExtractionOptions()
    n = len(points)
    rng_m = np.linalg.norm(points, axis=1) if n else np.zeros(0)
    finite = np.all(np.isfinite(points), axis=1) & (rng_m > 0.1) if n else np.zeros(0, bool)
    if np.count_nonzero(finite) < opt.min_segment_points:
        return _empty_segments(n)
    rng = np.random.default_rng(seed)
    idx_ok = np.flatnonzero(finite)
    sub = idx_ok if len(idx_ok) <= opt.subsample else np.sort(rng.choice(idx_ok, opt.subsample, replace=False))
    sp = points[sub]
    k = min(opt.neighbours, len(sub))
    tree = cKDTree(sp)
    _, nb = tree.query(sp, k=k, workers=-1)
    nb = nb.reshape(len(sub), k)
    local = sp[nb]                                            # (M, k, 3)
    mean = local.mean(axis=1)
    c = local - mean[:, None, :]
    cov = np.einsum("mki,mkj->mij", c, c) / k
    val, vec = np.linalg.eigh(cov)
    val = np.clip(val, 0, None)
    seed_ok = (np.sqrt(val[:, 0]) < opt.seed_rms_m + opt.seed_rms_per_m * rng_m[sub]) & \
        (val[:, 0] < 0.1 * val[:, 1])
    h_normal, h_d = _oriented(vec[:, :, 0], mean)
    sub_planar = seed_ok.copy()
    tol_full = opt.point_offset_m + opt.point_offset_per_m * rng_m
    tol_sub = tol_full[sub]
    scale = len(idx_ok) / len(sub)
    pool_sub = np.ones(len(sub), bool)
    pool = finite.copy()
    segment = np.full(n, -1, np.int64)
    normals, ds, counts, rmss = [], [], [], []
    position = np.full(n, -1, np.int64)
    position[sub] = np.arange(len(sub))
    misses = 0
    for _ in range(opt.max_planes_per_scan * 3):
        cand = np.flatnonzero(seed_ok & pool_sub)
        if len(cand) == 0 or np.count_nonzero(pool_sub) * scale < opt.min_segment_points:
            break
        pick = cand if len(cand) <= opt.hypotheses else rng.choice(cand, opt.hypotheses, replace=False)
        live = np.flatnonzero(pool_sub)
        dist = np.abs(sp[live] @ h_normal[pick].T + h_d[pick][None, :])   # (L, H)
        # score only the support near the seed: a far-reaching plane through scattered leftovers
        # must not win over a compact patch
        radius = opt.score_radius_m + opt.score_radius_per_m * rng_m[sub][pick]
        near = (np.einsum("li,li->l", sp[live], sp[live])[:, None] - 2 * sp[live] @ sp[pick].T
                + np.einsum("hi,hi->h", sp[pick], sp[pick])[None, :]) < radius[None, :] ** 2
        score = np.count_nonzero((dist < tol_sub[live][:, None]) & near, axis=0)
        best = int(np.argmax(score))
        if score[best] * scale < opt.min_segment_points:
            break
        nrm, d0 = h_normal[pick[best]], h_d[pick[best]]
        for _ in range(2):      # least squares on the subsample inliers
            inl = live[np.abs(sp[live] @ nrm + d0) < tol_sub[live]]
            if len(inl) < 3:
                break
            nrm, d0 = _plane_lsq(sp[inl])
        cand_full = np.flatnonzero(pool)
        inliers = cand_full[np.abs(points[cand_full] @ nrm + d0) < tol_full[cand_full]]
        found = False
        if len(inliers) >= opt.min_segment_points:
            comp = _components(_polar_cells(points[inliers], opt), 1.0)
            sizes = np.bincount(comp)
            for cidx in np.flatnonzero(sizes >= opt.min_segment_points):
                members = inliers[comp == cidx]
                nn, dd = _plane_lsq(points[members])
                res = points[members] @ nn + dd
                keep = np.abs(res) < tol_full[members]
                members = members[keep]
                if len(members) < opt.min_segment_points:
                    continue
                nn, dd = _plane_lsq(points[members])
                cen = points[members] - points[members].mean(axis=0)
                ev = np.linalg.eigvalsh(np.cov(cen.T, bias=True))
                rms = math.sqrt(max(ev[0], 0.0))
                limit = opt.segment_rms_m + opt.segment_rms_per_m * float(np.mean(rng_m[members]))
                if math.sqrt(max(ev[1], 0.0)) < opt.min_segment_spread_m or rms > limit:
                    continue
                segment[members] = len(counts)
                normals.append(nn)
                ds.append(dd)
                counts.append(len(members))
                rmss.append(rms)
                pool[members] = False
                found = True
        # the hypothesis' seed neighbourhood never seeds again; taken points leave the pool
        pool_sub &= pool[sub]
        seed_ok[nb[pick[best]]] = False
        seed_ok[pick[best]] = False
        if trace is not None:
            trace.append((int(sub[pick[best]]), int(score[best]), len(inliers), found))
        misses = 0 if found else misses + 1
        if misses >= opt.max_misses or len(counts) >= opt.max_planes_per_scan:
            break
    if not counts:
        return _empty_segments(n)
    # every return gets the neighbourhood normal of its nearest subsample point (the subsample's
    # neighbourhoods span several lasers; a dense scan's own k nearest often lie on one or two)
    l_normal = np.zeros((n, 3))
    l_planar = np.zeros(n, bool)
    if len(sub) == len(idx_ok):
        nearest = np.arange(len(sub))
    else:
        _, nearest = tree.query(points[idx_ok], k=1, workers=-1)
    l_normal[idx_ok if len(sub) != len(idx_ok) else sub] = vec[nearest, :, 0]
    l_planar[idx_ok if len(sub) != len(idx_ok) else sub] = sub_planar[nearest]
    return ScanSegments(segment=segment, normal=np.array(normals), d=np.array(ds),
                        count=np.array(counts, np.int64), rms=np.array(rmss),
                        local_normal=l_normal, local_planar=l_planar)


# ----------------------------------------------------------------------------- across scans

def _small_rotation(w) -> np.ndarray:
    """Rotation matrix of the rotation vector w (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    k = np.asarray(w) / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def _set_rotation(poses, j, rot) -> None:
    """poses[j] angles from rot, on the branch of the current angles (κ = 270°, not −90°)."""
    angles = geometry.euler_from_matrix(rot)
    poses[j, :3] = poses[j, :3] + (angles - poses[j, :3] + math.pi) % (2 * math.pi) - math.pi


def _coarse_registration(seg_normal, seg_d, seg_scan, seg_count, prior, opt):
    """Poses of the scans from their segment planes alone, starting at the field book's.

    Rotation and translation are found apart, which keeps repeated structure (a row of identical
    columns, parallel walls) from confusing them: a rotation moves every normal, a translation
    none, and parallel planes share a normal whatever their offsets.
    1. Heading: per scan, the rotation about the vertical (within ± yaw_search_deg) that best
       superposes its non-horizontal segment normals on the other scans' (a Gaussian kernel of
       yaw_kernel_deg on the angle between normals, weighted by returns): only the directions of
       walls count, so parallel walls and columns agree at the right heading and nowhere else
       within a few degrees.
    2. Attitude: a small rotation per scan that turns its normals onto the weighted mean of the
       other scans' normals within match_angle_deg (tilt and heading together).
    3. Position: per scan, a translation that brings its planes' offsets onto the other scans'
       parallel planes, by reweighted least squares with a window that shrinks from
       translation_window_m (the field book's position error) to a decimetre, regularised
       towards the field book's position.
    Each step sweeps the scans three times (each scan against the others' current poses), then
    removes the mean correction over all scans: the scans agree with each other, and their common
    frame stays the field book's, whose errors average out. Before all that, a scan whose normals
    agree far better with the others at a heading beyond ± yaw_search_deg (within ±
    blunder_search_deg) is reported: its field-book azimuth is wrong by that much. Returns (poses,
    heading correction per scan [deg], {scan: heading [deg] of a suspected blunder})."""
    poses = np.array(prior, dtype=np.float64, copy=True)
    S = len(poses)
    weight = np.minimum(np.asarray(seg_count, np.float64), 20000.0)
    kernel = math.radians(opt.yaw_kernel_deg)
    grid = np.radians(np.arange(-opt.yaw_search_deg, opt.yaw_search_deg + 1e-9, opt.yaw_step_deg))
    cos_match = math.cos(math.radians(opt.match_angle_deg))
    start_kappa = poses[:, 2].copy()

    def site():
        return _site_planes(seg_normal, seg_d, seg_scan, poses)

    def heading_score(j, search):
        """Agreement of scan j's wall normals with the other scans' for each heading step."""
        n_site, _ = site()
        mine, others = seg_scan == j, seg_scan != j
        if not mine.any() or not others.any():
            return None
        a, b = n_site[mine], n_site[others]
        wa, wb = weight[mine], weight[others]
        ha, hb = np.hypot(a[:, 0], a[:, 1]), np.hypot(b[:, 0], b[:, 1])
        keep_a, keep_b = ha > 0.3, hb > 0.3
        if not keep_a.any() or not keep_b.any():
            return None
        az_a = np.arctan2(a[keep_a, 1], a[keep_a, 0])
        az_b = np.arctan2(b[keep_b, 1], b[keep_b, 0])
        el_a, el_b = np.arctan2(a[keep_a, 2], ha[keep_a]), np.arctan2(b[keep_b, 2], hb[keep_b])
        d_el = el_a[:, None] - el_b[None, :]
        shift = (az_b[None, :] - az_a[:, None] + math.pi) % (2 * math.pi) - math.pi
        near = (np.abs(d_el) < 3 * kernel) & (np.abs(shift) < search[-1] + 3 * kernel)
        ia, ib = np.nonzero(near)
        if not len(ia):
            return None
        pair_w = wa[keep_a][ia] * wb[keep_b][ib] * np.exp(-0.5 * (d_el[ia, ib] / kernel) ** 2)
        scale = np.cos(el_a[ia])
        return np.exp(-0.5 * ((search[:, None] - shift[ia, ib][None, :]) * scale[None, :] / kernel) ** 2) @ pair_w

    # 0. gross field-book heading errors: a much better agreement far outside the search range
    wide = np.radians(np.arange(-opt.blunder_search_deg, opt.blunder_search_deg + 1e-9, 0.25))
    blunders = {}
    for j in range(S):
        score = heading_score(j, wide)
        if score is None:
            continue
        inside = np.abs(wide) <= grid[-1]
        best_out = int(np.argmax(np.where(inside, -np.inf, score)))
        if score[best_out] > opt.blunder_ratio * max(score[inside].max(), 1e-300):
            blunders[j] = math.degrees(wide[best_out])

    # 1. heading
    for _ in range(3):
        for j in range(S):
            score = heading_score(j, grid)
            if score is None:
                continue
            best = int(np.argmax(score))
            if 0 < best < len(grid) - 1:         # parabolic refinement of the peak
                y0, y1, y2 = score[best - 1:best + 2]
                denom = y0 - 2 * y1 + y2
                step = grid[best] + (0.5 * (y0 - y2) / denom * opt.yaw_step_deg * math.pi / 180 if denom < 0 else 0.0)
            else:
                step = grid[best]
            rot = geometry.rotation_matrix(0.0, 0.0, step) @ geometry.rotation_matrix(*poses[j, :3])
            _set_rotation(poses, j, rot)
    mean_turn = np.mean((poses[:, 2] - start_kappa + math.pi) % (2 * math.pi) - math.pi)
    for j in range(S):
        _set_rotation(poses, j, geometry.rotation_matrix(0.0, 0.0, -mean_turn) @ geometry.rotation_matrix(*poses[j, :3]))
    heading = np.degrees((poses[:, 2] - start_kappa + math.pi) % (2 * math.pi) - math.pi)

    # 2. attitude: small rotations onto the other scans' matched normals
    tilt_prior = math.radians(opt.tilt_prior_deg)
    for _ in range(3):
        turns = np.zeros((S, 3))
        for j in range(S):
            n_site, _ = site()
            mine, others = seg_scan == j, seg_scan != j
            if not mine.any() or not others.any():
                continue
            a, b, wb = n_site[mine], n_site[others], weight[others]
            cos = a @ b.T
            match = cos > cos_match
            has = match.any(axis=1)
            if np.count_nonzero(has) < 2:
                continue
            target = (match * wb[None, :]) @ b
            target = target[has] / np.linalg.norm(target[has], axis=1, keepdims=True)
            n, w = a[has], weight[mine][has]
            # target − n ≈ ω × n = −[n]× ω
            cross = np.zeros((len(n), 3, 3))
            cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -n[:, 2], n[:, 1], -n[:, 0]
            cross -= np.transpose(cross, (0, 2, 1))
            a_mat = -cross.reshape(-1, 3)
            rhs = (target - n).reshape(-1)
            ww = np.repeat(w, 3)
            normal = (a_mat * ww[:, None]).T @ a_mat + np.eye(3) * (ww.sum() * 1e-4 / tilt_prior ** 2 * 1e-6)
            omega = np.linalg.solve(normal, (a_mat * ww[:, None]).T @ rhs)
            turns[j] = omega
            _set_rotation(poses, j, _small_rotation(omega) @ geometry.rotation_matrix(*poses[j, :3]))
    # 3. position
    start_t = poses[:, 3:].copy()
    windows = np.geomspace(opt.translation_window_m, 0.1, 4)
    for window in windows:
        for _ in range(2):
            for j in range(S):
                n_site, d_site = site()
                mine, others = seg_scan == j, seg_scan != j
                if not mine.any() or not others.any():
                    continue
                a, da, wa = n_site[mine], d_site[mine], weight[mine]
                b, db, wb = n_site[others], d_site[others], weight[others]
                ia, ib = np.nonzero(a @ b.T > cos_match)
                if len(ia) < 3:
                    continue
                # a shift δ of scan j changes its offsets by −n·δ: want da − n·δ = db
                nn, gap = a[ia], da[ia] - db[ib]
                pair_w = np.sqrt(wa[ia] * wb[ib]) * np.exp(-0.5 * (gap / window) ** 2)
                pair_w[np.abs(gap) > 3 * window] = 0.0
                if pair_w.sum() <= 0:
                    continue
                # the matches count as at most max_position_matches observations of σ = window/2,
                # against the field book's position (σ translation_window_m / 2): a direction
                # few planes fix, or fix ambiguously, stays near the field book
                effective = min(len(np.unique(ia[pair_w > 0])), opt.max_position_matches)
                pair_w *= effective / pair_w.sum() / (0.5 * window) ** 2
                m = (nn * pair_w[:, None]).T @ nn
                prior_w = 1.0 / (0.5 * opt.translation_window_m) ** 2
                offset = poses[j, 3:] - start_t[j]
                delta = np.linalg.solve(m + prior_w * np.eye(3), (nn * pair_w[:, None]).T @ gap - prior_w * offset)
                length = float(np.linalg.norm(delta))
                if length > window:
                    delta *= window / length
                poses[j, 3:] += delta
    poses[:, 3:] -= (poses[:, 3:] - start_t).mean(axis=0)
    return poses, heading, blunders


def _site_planes(seg_normal, seg_d, seg_scan, poses):
    """Scanner-frame segment planes n·l + d = 0 → site frame with the poses."""
    rot = np.stack([geometry.rotation_matrix(*p[:3]) for p in poses])
    n = np.einsum("sij,sj->si", rot[seg_scan], seg_normal)
    d = seg_d - np.einsum("si,si->s", n, poses[seg_scan, 3:])
    return n, d


def _touching_pairs(site_points, seg_of_point, voxel_m):
    """Segment pairs whose (sampled) points share a voxel or neighbouring voxels."""
    if len(site_points) == 0:
        return np.zeros((0, 2), np.int64)
    v = np.floor(site_points / voxel_m).astype(np.int64)
    v -= v.min(axis=0)
    dims = v.max(axis=0) + 3
    key = ((v[:, 0] + 1) * dims[1] + (v[:, 1] + 1)) * dims[2] + (v[:, 2] + 1)
    # unique (voxel, segment) pairs through one int64 key: np.unique(axis=0) is ~10× slower
    n_seg = int(seg_of_point.max()) + 1
    joint = np.unique(key * n_seg + seg_of_point)
    base = np.stack([joint // n_seg, joint % n_seg], axis=1)
    offsets = np.array([(a * dims[1] + b) * dims[2] + c for a in (-1, 0, 1) for b in (-1, 0, 1)
                        for c in (-1, 0, 1)])
    grown_key = (base[:, 0][:, None] + offsets[None, :]).reshape(-1)
    grown_seg = np.repeat(base[:, 1], len(offsets))
    order = np.argsort(base[:, 0], kind="stable")
    keys, segs = base[order, 0], base[order, 1]
    lo = np.searchsorted(keys, grown_key, "left")
    hi = np.searchsorted(keys, grown_key, "right")
    many = hi - lo
    take = many > 0
    a = np.repeat(grown_seg[take], many[take])
    starts = np.repeat(lo[take], many[take])
    within = np.arange(len(starts)) - np.repeat(np.cumsum(many[take]) - many[take], many[take])
    b = segs[starts + within]
    low, high = np.minimum(a, b), np.maximum(a, b)
    pair_key = np.unique((low * n_seg + high)[low != high])
    return np.stack([pair_key // n_seg, pair_key % n_seg], axis=1)


def _moments(points, group, groups):
    """Per group: count, sum (G,3), sum of outer products (G,3,3)."""
    cnt = np.bincount(group, minlength=groups).astype(np.float64)
    s1 = np.stack([np.bincount(group, points[:, a], groups) for a in range(3)], axis=1).astype(np.float64)
    s2 = np.empty((groups, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s2[:, a, b] = s2[:, b, a] = np.bincount(group, points[:, a] * points[:, b], groups)
    return cnt, s1, s2


def cluster_segments(normal, moments, pairs, angle_deg, offset_m):
    """Connected components of touching segment pairs that one plane explains: the plane fitted
    to both segments' points is within angle_deg of each segment's own plane and each segment's
    mean lies within offset_m of it. Returns the cluster index per segment."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    G = len(normal)
    if G == 0:
        return np.zeros(0, np.int64)
    cnt, s1, s2 = moments
    own_mean = s1 / np.maximum(cnt, 1)[:, None]
    own_cov = s2 / np.maximum(cnt, 1)[:, None, None] - np.einsum("pi,pj->pij", own_mean, own_mean)
    own_val = np.clip(np.linalg.eigvalsh(own_cov), 0, None)
    own_rms = np.sqrt(own_val[:, 0])
    # normal uncertainty of a narrow or small segment [deg]
    sigma_deg = np.degrees(own_rms / np.maximum(np.sqrt(own_val[:, 1] * np.maximum(cnt, 1)), 1e-9))
    angle_limit = np.minimum(angle_deg + 3 * sigma_deg, 20.0)
    a, b = pairs[:, 0], pairs[:, 1]
    cos_ab = np.einsum("ij,ij->i", normal[a], normal[b])
    close = cos_ab > np.cos(np.radians(angle_limit[a] + angle_limit[b]))
    a, b = a[close], b[close]
    n = cnt[a] + cnt[b]
    mean = (s1[a] + s1[b]) / n[:, None]
    cov = (s2[a] + s2[b]) / n[:, None, None] - np.einsum("pi,pj->pij", mean, mean)
    _, vec = np.linalg.eigh(cov)
    joint = vec[:, :, 0]

    def fits(x):
        off = np.abs(np.einsum("ij,ij->i", joint, own_mean[x] - mean))
        second = np.einsum("pi,pij,pj->p", joint, s2[x] / cnt[x][:, None, None], joint)
        nm = np.einsum("ij,ij->i", joint, mean)
        rms = np.sqrt(np.clip(second - 2 * nm * np.einsum("ij,ij->i", joint, own_mean[x]) + nm ** 2, 0, None))
        angle = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", joint, normal[x])), 0, 1)))
        return (off < offset_m) & (rms < own_rms[x] + offset_m) & (angle < angle_limit[x])
    ok = fits(a) & fits(b)
    graph = coo_matrix((np.ones(int(np.count_nonzero(ok))), (a[ok], b[ok])), shape=(G, G))
    _, label = connected_components(graph, directed=False)
    return label.astype(np.int64)


def _check_stations(manifest_like, scans):
    """Automatic extraction places the scans with the manifest's station coordinates."""
    stations = getattr(manifest_like, "stations", None) or {}
    missing = [s for s in scans if s.station not in stations]
    if missing:
        s = missing[0]
        more = f" (and {len(missing) - 1} more scans)" if len(missing) > 1 else ""
        raise ExtractionError(
            f"scan {s.name}: station {s.station!r} has no approximate position in the manifest{more}; "
            "automatic plane extraction needs approximate station coordinates (stations: NAME: "
            "{x_m, y_m, z_m}, within ≈ 0.5 m) — add them or pass --labels DIR")


def _segment_one(args):
    points, opt, seed = args
    return segment_scan(points, options=opt, seed=seed)


def _segment_scans(local, order, bounds, opt):
    """segment_scan of every scan, in scan order; on opt.workers processes (each scan is
    segmented with its own seed, so the result does not depend on how many)."""
    jobs = ((local[order[bounds[j]:bounds[j + 1]]], opt, j) for j in range(len(bounds) - 1))
    workers = min(opt.workers or len(os.sched_getaffinity(0)), len(bounds) - 1)
    if workers <= 1 or len(local) < 1_000_000:     # starting the processes costs about a second
        yield from map(_segment_one, jobs)
        return
    import concurrent.futures
    import multiprocessing
    # fork: spawn would re-run a caller's script without a __main__ guard (OpenBLAS is fork-safe)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        yield from pool.map(_segment_one, jobs)


def extract_planes(observations: Observations, table: model.CalibrationTable, prior: np.ndarray,
                   options: Optional[ExtractionOptions] = None, manifest=None,
                   progress: Optional[Callable[[str], None]] = None) -> Extraction:
    """Per-return plane labels (−1 = none) for every return of ``observations``.

    ``prior``: (S, 6) approximate poses (beamcal.manifest.prior_poses). If ``manifest`` is given,
    every scan's station must have approximate coordinates there (ExtractionError otherwise)."""
    from . import manifest as manifest_io
    say = progress or (lambda message: None)
    opt = options or ExtractionOptions()
    scans = observations.scans
    S = len(scans)
    if manifest is not None:
        _check_stations(manifest, scans)
    prior = np.asarray(prior, dtype=np.float64)
    if prior.shape != (S, 6) or not np.all(np.isfinite(prior)):
        raise ExtractionError(f"prior poses: expected finite ({S}, 6), got shape {prior.shape}")
    N = len(observations)
    laser = np.asarray(observations.laser, np.int64)
    if N and (laser.min() < 0 or laser.max() >= table.laser_count):
        raise ExtractionError(f"laser {int(laser.max())} in the scans but the table has {table.laser_count} lasers")
    with np.errstate(invalid="ignore", over="ignore"):
        local = model.table_points(table, laser, observations.range_m, observations.encoder_rad)
    scan_of = np.asarray(observations.scan, np.int64)

    # 1. segments per scan
    seg_global = np.full(N, -1, np.int64)
    local_normal = np.zeros((N, 3))
    local_planar = np.zeros(N, bool)
    normals, ds, counts, seg_scan, per_scan, skipped = [], [], [], [], [], []
    offset = 0
    order = np.argsort(scan_of, kind="stable")
    bounds = np.searchsorted(scan_of[order], np.arange(S + 1))
    for j, segs in enumerate(_segment_scans(local, order, bounds, opt)):
        idx = order[bounds[j]:bounds[j + 1]]
        G = len(segs.count)
        per_scan.append(G)
        if segs.local_normal is not None:
            local_normal[idx] = segs.local_normal
            local_planar[idx] = segs.local_planar
        if G == 0:
            skipped.append(scans[j].name)
            say(f"  scan {j + 1}/{S} {scans[j].name}: no planar segments in {len(idx)} returns (skipped)")
            continue
        seg_global[idx] = np.where(segs.segment >= 0, segs.segment + offset, -1)
        normals.append(segs.normal)
        ds.append(segs.d)
        counts.append(segs.count)
        seg_scan.append(np.full(G, j, np.int64))
        offset += G
        say(f"  scan {j + 1}/{S} {scans[j].name}: {G} planar segments, "
            f"{int(np.count_nonzero(segs.segment >= 0))} of {len(idx)} returns")
    counts_out = {"scans": S, "points": int(N), "segments": int(offset),
                  "segments_per_scan": {scans[j].name: int(per_scan[j]) for j in range(S)},
                  "scans_without_segments": skipped}
    if offset == 0:
        raise ExtractionError("no planar segments in any scan: nothing to calibrate on")
    seg_normal = np.concatenate(normals)
    seg_d = np.concatenate(ds)
    seg_scan = np.concatenate(seg_scan)

    # a fixed sample of every segment's points for the touch test
    rng = np.random.default_rng(0)
    labelled_idx = np.flatnonzero(seg_global >= 0)
    shuffled = labelled_idx[rng.permutation(len(labelled_idx))]
    s_of = seg_global[shuffled]
    first = np.argsort(s_of, kind="stable")
    s_sorted = s_of[first]
    rank = np.arange(len(s_sorted)) - np.searchsorted(s_sorted, s_sorted)
    sample = shuffled[first][rank < opt.sample_per_segment]

    seg_count = np.concatenate(counts).astype(np.float64)
    poses, yaw_deg, blunders = _coarse_registration(seg_normal, seg_d, seg_scan, seg_count, prior, opt)
    if blunders:
        raise ExtractionError(
            "the field book's azimuth is wrong for " + ", ".join(
                f"scan {scans[j].name} (its planes agree with the other scans' at {value:+.1f}° from it)"
                for j, value in sorted(blunders.items()))
            + f": correct azimuth_deg in the manifest (the extraction corrects up to ±{opt.yaw_search_deg:g}°)")
    moved = {scans[j].name: round(float(yaw_deg[j]), 2) for j in range(S) if abs(yaw_deg[j]) >= 0.005}
    counts_out["prior_azimuth_corrections_deg"] = moved
    if moved:
        say("  prior azimuths corrected by plane agreement: "
            + ", ".join(f"{name} {value:+.2f}°" for name, value in moved.items()))
    start_poses = poses.copy()
    labels = np.full(N, -1, np.int64)
    candidates = labels.copy()
    planes = np.zeros((0, 4))
    dropped_single = 0
    registration_rms = None
    # (labelling a thinned subset in the rounds that only feed the registration was tried: the
    # registration on it was worse, up to 0.36 m point-to-plane RMS on the yard, instead of 0.07)
    labelled = seg_global >= 0
    segment_info = (seg_normal, seg_d, seg_scan, _moments(local[labelled], seg_global[labelled], offset))
    for round_ in range(opt.rounds + 1):
        refined = round_ > 0
        labels, planes, dropped_single, dropped_small, candidates, dropped_tilted = _label_round(
            local, local_normal, local_planar, seg_global, scan_of, (order, bounds), sample, poses, segment_info,
            refined, opt)
        say(f"  round {round_ + 1}: {len(planes)} planes over ≥ {opt.min_scans} scans, "
            f"{dropped_single} seen by one scan only dropped"
            + (f", {dropped_tilted} tilted against their returns' own normals (surfaces a step apart) dropped"
               if dropped_tilted else "")
            + f", {int(np.count_nonzero(labels >= 0))} returns labelled"
            + (f", point-to-plane RMS {registration_rms_text}" if refined else ""))
        if round_ == opt.rounds or len(planes) == 0:
            break
        provisional = observations.subset(labels >= 0)
        provisional.plane = labels[labels >= 0]
        try:
            poses, registration_rms = manifest_io.register_scans(provisional, table, start_poses)
        except (np.linalg.LinAlgError, ValueError) as error:
            say(f"  registration on the extracted planes failed ({error}); keeping the prior poses")
            break
        registration_rms_text = f"{np.nanmin(registration_rms):.3f} … {np.nanmax(registration_rms):.3f} m"
    edge = label_edges(candidates, observations, table, opt.edge_rows, opt.edge_columns)
    labels, candidates, planes, edge_dropped = _without(edge, labels, candidates, planes, scan_of, S, opt)
    say(f"  {int(np.count_nonzero(edge))} returns at the edges of their plane in the range image dropped"
        + (f", and with them {edge_dropped} plane(s) no longer seen by {opt.min_scans} scans" if edge_dropped else ""))
    counts_out.update({"planes": int(len(planes)), "dropped_single_scan": int(dropped_single),
                       "dropped_at_edges": int(np.count_nonzero(edge)),
                       "dropped_too_few_points": int(dropped_small),
                       "dropped_tilted": int(dropped_tilted),
                       "points_labelled": int(np.count_nonzero(labels >= 0)),
                       "points_per_scan": dict(zip((scan.name for scan in scans), map(int, np.bincount(
                           scan_of[labels >= 0], minlength=S))))})
    if registration_rms is not None:
        counts_out["registration_rms_m"] = [float(x) for x in registration_rms]
    return Extraction(labels=labels, candidates=candidates, planes=planes, poses=poses, counts=counts_out)


def _without(drop, labels, candidates, planes, scan_of, S, opt):
    """Labels and candidates without the returns ``drop``; the planes that are then seen by fewer
    than min_scans scans (min_scan_points each) go too, and a plane's returns in a scan where it
    keeps fewer than min_scan_points. Returns (labels, candidates, planes, planes dropped)."""
    labels = np.where(drop, -1, labels)
    candidates = np.where(drop, -1, candidates)
    P = len(planes)
    lab = labels >= 0
    per_scan = np.bincount(labels[lab] * S + scan_of[lab], minlength=P * S).reshape(P, S)
    enough = per_scan >= opt.min_scan_points
    keep = np.count_nonzero(enough, axis=1) >= opt.min_scans
    new_index = np.where(keep, np.cumsum(keep) - 1, -1)

    def renumber(values):
        on = values >= 0
        ok = on.copy()
        ok[on] = keep[values[on]] & enough[values[on], scan_of[on]]
        return np.where(ok, new_index[np.maximum(values, 0)], -1)
    return renumber(labels), renumber(candidates), planes[keep], int(np.count_nonzero(~keep))


def label_edges(labels: np.ndarray, observations: Observations, table: model.CalibrationTable,
                rows: int = 1, columns: int = 2) -> np.ndarray:
    """True for the labelled returns next to a return with another label (−1 included) in their
    scan's range image: lasers ordered by vertical angle × firings in azimuth (encoder − β, in
    steps of the scan's firing spacing), one image per revolution. Empty cells (no return) do
    not count, so a plane's border with the sky or with glass keeps its returns."""
    N = len(labels)
    edge = np.zeros(N, bool)
    if N == 0 or (rows <= 0 and columns <= 0):
        return edge
    laser = np.asarray(observations.laser, np.int64)
    row_of = np.empty(table.laser_count, np.int64)
    row_of[np.argsort(table.vert_correction_rad, kind="stable")] = np.arange(table.laser_count)
    scan = np.asarray(observations.scan, np.int64)
    enc = np.asarray(observations.encoder_rad, np.float64)
    for j in range(len(observations.scans)):
        idx = np.flatnonzero(scan == j)          # capture order
        if len(idx) < 2:
            continue
        e = enc[idx]
        rev = np.r_[0, np.cumsum(np.diff(e) < -math.pi)]
        # firing spacing: the median step of one laser's encoder angle within a revolution
        ref = laser[idx] == np.bincount(laser[idx]).argmax()
        steps = np.diff(e[ref])
        steps = steps[steps > 0]                 # (not the revolution wraps)
        if not len(steps):
            continue
        spacing = float(np.median(steps))
        n_col = max(1, int(round(2 * math.pi / spacing)))
        az = np.mod(e - table.rot_correction_rad[laser[idx]], 2 * math.pi)
        col = np.minimum((az / spacing).astype(np.int64), n_col - 1)
        row = row_of[laser[idx]]
        R, L = int(rev.max()) + 1, table.laser_count
        image = np.full((R, L + 2 * rows, n_col), -2, np.int64)     # −2: no return
        image[rev, row + rows, col] = labels[idx]
        own = labels[idx]
        hit = np.zeros(len(idx), bool)
        for dr in range(-rows, rows + 1):
            for dc in range(-columns, columns + 1):
                if dr == 0 and dc == 0:
                    continue
                other = image[rev, row + rows + dr, (col + dc) % n_col]
                hit |= (other != -2) & (other != own)
        edge[idx] = hit & (own >= 0)
    return edge


def _local_normal_tilt(point_normal, point_planar, labels, planes):
    """Per plane: the angle [deg] between its fitted normal and the mean of its returns' own
    neighbourhood normals (those with a planar neighbourhood, signs aligned). A real plane's
    returns agree with it; two parallel surfaces a step apart joined into one plane (a car's body
    and cabin sides, a wall and a niche's back) are fitted by a plane tilted against both."""
    P = len(planes)
    use = (labels >= 0) & point_planar
    k = labels[use]
    pn = point_normal[use]
    pn = pn * np.sign(np.einsum("ij,ij->i", pn, planes[k, :3]))[:, None]
    mean = np.stack([np.bincount(k, pn[:, a], P) for a in range(3)], axis=1)
    norm = np.linalg.norm(mean, axis=1)
    cos = np.einsum("ij,ij->i", mean, planes[:, :3]) / np.maximum(norm, 1e-12)
    return np.where(norm > 0, np.degrees(np.arccos(np.clip(cos, -1, 1))), np.nan)


def _to_site(local: np.ndarray, order: np.ndarray, bounds: np.ndarray, poses: np.ndarray, rotate_only=False):
    """Site-frame coordinates (or directions, rotate_only) of every row of local with its scan's
    pose; order/bounds: the rows sorted by scan and each scan's slice of them."""
    out = np.empty_like(local)
    for j in range(len(poses)):
        mine = order[bounds[j]:bounds[j + 1]]
        rot = geometry.rotation_matrix(*poses[j, :3])
        out[mine] = local[mine] @ rot.T + (0.0 if rotate_only else poses[j, 3:6])
    return out


def _site_moments(local_moments, seg_scan, poses):
    """Segment moments (count, Σp, Σppᵀ) in the site frame from the scanner-frame ones: each
    segment lies in one scan, p_site = R·p + t."""
    cnt, s1, s2 = local_moments
    rot = np.stack([geometry.rotation_matrix(*p[:3]) for p in poses])[seg_scan]
    t = poses[seg_scan, 3:6]
    rs1 = np.einsum("gij,gj->gi", rot, s1)
    s2_site = (np.einsum("gij,gjk,glk->gil", rot, s2, rot) + np.einsum("gi,gj->gij", rs1, t)
               + np.einsum("gi,gj->gij", t, rs1) + cnt[:, None, None] * np.einsum("gi,gj->gij", t, t))
    return cnt, rs1 + cnt[:, None] * t, s2_site


def _label_round(local, local_normal, local_planar, seg_global, scan_of, scan_rows, sample, poses, segments,
                 refined, opt):
    """One labelling of every return with the poses: segments clustered into global planes,
    planes refitted, labels filtered (_finish). scan_rows: (order, bounds) of the rows by scan."""
    seg_normal, seg_d, seg_scan, local_moments = segments
    site = _to_site(local, *scan_rows, poses)
    site_normal = _to_site(local_normal, *scan_rows, poses, rotate_only=True)
    n_site, _ = _site_planes(seg_normal, seg_d, seg_scan, poses)
    pts_lab = seg_global >= 0
    moments = _site_moments(local_moments, seg_scan, poses)
    pairs = _touching_pairs(site[sample], seg_global[sample], opt.touch_m)
    angle = opt.refined_angle_deg if refined else opt.prior_angle_deg
    off = opt.refined_offset_m if refined else opt.prior_offset_m
    cluster = cluster_segments(n_site, moments, pairs, angle, off)
    point_cluster = np.where(pts_lab, cluster[np.maximum(seg_global, 0)], -1)
    if refined:
        point_cluster = _split_off_plane(site, point_cluster, seg_global, cluster, opt)
    return _finish(site, point_cluster, scan_of, len(poses), opt, poses[:, 3:], site_normal, local_planar)


def _split_off_plane(site, point_cluster, seg_global, cluster, opt):
    """Segments whose points lie off their cluster's plane (|mean offset| above the refined
    offset: e.g. glass behind a facade) become clusters of their own."""
    point_cluster = point_cluster.copy()
    K = int(cluster.max()) + 1 if len(cluster) else 0
    lab = point_cluster >= 0
    for _ in range(2):
        cnt, mean, _, vec = _label_pca(site, np.where(lab, point_cluster, -1), K)
        normal = vec[:, :, 0]
        d = -np.einsum("ij,ij->i", normal, mean)
        dist = np.einsum("ij,ij->i", site[lab], normal[point_cluster[lab]]) + d[point_cluster[lab]]
        seg = seg_global[lab]
        G = len(cluster)
        seg_cnt = np.bincount(seg, minlength=G)
        seg_off = np.bincount(seg, dist, minlength=G) / np.maximum(seg_cnt, 1)
        off = (seg_cnt > 0) & (np.abs(seg_off) > opt.refined_offset_m)
        if not np.any(off):
            break
        # each split-off segment gets a new cluster; coplanar neighbours among them re-join later
        new_id = np.full(G, -1, np.int64)
        new_id[off] = K + np.arange(int(np.count_nonzero(off)))
        K += int(np.count_nonzero(off))
        moved = lab.copy()
        moved[lab] = off[seg]
        point_cluster[moved] = new_id[seg_global[moved]]
    return point_cluster


def _finish(site, point_cluster, scan_of, S, opt, origins=None, point_normal=None, point_planar=None):
    """Final labels: planes refitted, returns beyond relabel_m in front of their plane (towards
    the scanners at ``origins``, (S, 3)) or beyond relabel_behind_m behind it (glass behind a
    facade, what is seen through gaps) dropped; planes seen by fewer than min_scans scans (with
    min_scan_points each) dropped and counted; renumbered 0..P-1."""
    lab = point_cluster >= 0
    K = int(point_cluster.max()) + 1 if np.any(lab) else 0
    if K == 0:
        none = np.full(len(point_cluster), -1, np.int64)
        return none, np.zeros((0, 4)), 0, 0, none.copy(), 0
    label = point_cluster.copy()
    member = point_cluster >= 0
    k = point_cluster[member]
    stride = max(1, len(k) // 500000)
    for _ in range(2):
        lab = label >= 0
        cnt, mean, _, vec = _label_pca(site, label, K)
        normal = vec[:, :, 0]
        d = -np.einsum("ij,ij->i", normal, mean)
        signed = np.einsum("ij,ij->i", site[member], normal[k]) + d[k]
        if origins is not None:
            side = np.einsum("ij,ij->i", origins[scan_of[member]], normal[k]) + d[k]
            facing = np.bincount(k, np.sign(side), minlength=K)
            signed = signed * np.where(facing[k] < 0, -1.0, 1.0)
            # per plane: 3 robust σ of its current members, within the fixed limits
            cur = np.flatnonzero(label[member] >= 0)[::stride]     # medians from a subsample
            order = np.lexsort((np.abs(signed[cur]), k[cur]))
            kk, aa = k[cur][order], np.abs(signed[cur])[order]
            start = np.searchsorted(kk, np.arange(K))
            size = np.bincount(kk, minlength=K)
            median = np.where(size > 0, aa[np.minimum(start + size // 2, max(len(aa) - 1, 0))] if len(aa) else 0, np.inf)
            front = np.clip(3 * 1.4826 * median, opt.relabel_min_m, opt.relabel_m)
            ok = (signed < front[k]) & (signed > -np.minimum(front[k], opt.relabel_behind_m))
        else:
            ok = np.abs(signed) < opt.relabel_m
        if point_normal is not None:
            # per plane: 3 robust σ of its members' neighbourhood-normal deviation, within
            # normal_check_min_deg … normal_check_deg
            dev = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", point_normal[member], normal[k])), 0, 1)))
            planar_m = point_planar[member]
            limit_deg = np.full(K, opt.normal_check_deg)
            if np.any(planar_m):
                kk, dd = k[planar_m][::stride], dev[planar_m][::stride]
                order = np.lexsort((dd, kk))
                kk, dd = kk[order], dd[order]
                start = np.searchsorted(kk, np.arange(K))
                size = np.bincount(kk, minlength=K)
                med = np.where(size > 0, dd[np.minimum(start + size // 2, len(dd) - 1)], opt.normal_check_deg)
                limit_deg = np.clip(3 * 1.4826 * med, opt.normal_check_min_deg, opt.normal_check_deg)
            normal_ok = ~(planar_m & (dev > limit_deg[k]))
            ok &= normal_ok
        else:
            normal_ok = np.ones(len(k), bool)
        label = np.full(len(point_cluster), -1, np.int64)
        label[member] = np.where(ok, k, -1)
    lab = label >= 0
    per_scan = np.bincount(label[lab] * S + scan_of[lab], minlength=K * S).reshape(K, S)
    scans_seen = np.count_nonzero(per_scan >= opt.min_scan_points, axis=1)
    present = per_scan.sum(axis=1) > 0
    single = present & (scans_seen == 1)
    small = present & (scans_seen == 0)
    keep = present & (scans_seen >= opt.min_scans)
    tilted = np.zeros(K, bool)
    if point_normal is not None and opt.max_local_normal_tilt_deg is not None:
        tilt = _local_normal_tilt(point_normal, point_planar, label, np.c_[normal, d])
        tilted = keep & (tilt > opt.max_local_normal_tilt_deg)
        keep &= ~tilted
    # points of a kept plane in a scan where it has too few of them are dropped too
    enough = per_scan >= opt.min_scan_points
    ok = lab.copy()
    ok[lab] = keep[label[lab]] & enough[label[lab], scan_of[lab]]
    new_index = np.cumsum(keep) - 1
    out = np.where(ok, new_index[np.maximum(label, 0)], -1).astype(np.int64)
    cnt, mean, _, vec = _label_pca(site, np.where(ok, out, -1), int(np.count_nonzero(keep)))
    normal = vec[:, :, 0]
    planes = np.c_[normal, -np.einsum("ij,ij->i", normal, mean)] if len(cnt) else np.zeros((0, 4))
    # candidates: members of a kept plane with an agreeing neighbourhood normal, whatever their
    # distance (the caller may select on distance again with a better table)
    candidates = np.full(len(point_cluster), -1, np.int64)
    cand = keep[k] & normal_ok
    candidates[np.flatnonzero(member)[cand]] = new_index[k[cand]]
    return (out, planes, int(np.count_nonzero(single)), int(np.count_nonzero(small)), candidates,
            int(np.count_nonzero(tilted)))
