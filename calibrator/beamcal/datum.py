"""Datum of the planar self-calibration network, and numerical detection of datum defects.

The unknowns of the reduced system (planes eliminated) are ordered laser-major then scan-major:
``laser{l}.{s,D,δ,β,H,V names}`` (6 per laser) followed by ``scan{j}.{ω,φ,κ,x,y,z names}``
(6 per scan); indices are 0-based.

The network's defects are nine: the six of the site frame (a rigid motion of every pose), a common
β (all lasers, compensated by a rotation of every scan about its sensor z axis), a common V
(compensated by a shift of every scan along its sensor z axis) and the scale (s, D, H, V of all
lasers and all positions together).

- ``minimal`` (default): scan 1's pose, one laser's β and V fixed; the scale from measured
  baselines between stations (distance observations), or, without any, the mean range scale
  Σ s_l fixed at the initial (factory) value.
- ``paper`` (Glennie & Lichti 2010, Table 2): scan 1's pose, scan 2's position and laser 1's
  δ, β, H, V fixed. It over-constrains the network by four (δ and H are observable).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from .geometry import POSE_NAMES, euler_from_matrix, rotation_matrix  # noqa: F401 (re-exported)
from .model import PARAMETER_NAMES

DATUMS = ("minimal", "paper")
NULL_TOLERANCE = 1e-10   # eigenvalue / largest eigenvalue of the Jacobi-scaled normal matrix
DEFECT_NAMES = (
    "translation of the whole network along site x",
    "translation of the whole network along site y",
    "translation of the whole network along site z",
    "rotation of the whole network about site x",
    "rotation of the whole network about site y",
    "rotation of the whole network about site z",
    "common β of all lasers with a counter-rotation of every scan about its sensor z axis",
    "common V of all lasers with a shift of every scan along its sensor z axis",
    "scale: s, D, H, V of all lasers and all scan positions together",
)


class AdjustmentError(Exception):
    """The adjustment cannot be done or did not succeed; the message names the scan/plane/laser."""

    def __init__(self, message: str, result=None, plane: int = None, scan: int = None, scans=None):
        super().__init__(message)
        self.result = result
        self.scans = list(scans or ([] if scan is None else [scan]))   # every scan the message blames, worst first
        self.plane = plane       # index of the plane the message names (its cause), if one
        self.scan = scan         # index of the scan the message names, if one


def parameter_names(n_lasers: int, n_scans: int) -> list:
    return ([f"laser{l}.{p}" for l in range(n_lasers) for p in PARAMETER_NAMES]
            + [f"scan{j}.{p}" for j in range(n_scans) for p in POSE_NAMES])


@dataclasses.dataclass
class Datum:
    kind: str
    description: str
    fixed: np.ndarray              # (q,) bool: kept at the initial value
    mean_scale_lasers: Optional[np.ndarray] = None   # lasers whose Σ s is held (no baseline)
    mean_scale_value: float = 0.0
    baselines: list = dataclasses.field(default_factory=list)  # [(scans_a, scans_b, distance, sigma, label)]
    info: dict = dataclasses.field(default_factory=dict)       # datum_laser, datum_scale, datum_scan(2)
    notes: list = dataclasses.field(default_factory=list)

    @property
    def n_constraints(self) -> int:
        return 1 if self.mean_scale_lasers is not None else 0


def build_datum(kind: str, observations, laser_params: np.ndarray, laser_active: np.ndarray,
                datum_laser: Optional[int] = None) -> Datum:
    """The datum of ``kind`` for this network. laser_active: lasers with used points (the others
    are fixed at their initial values and take no part)."""
    if kind not in DATUMS:
        raise AdjustmentError(f"unknown datum {kind!r} (expected one of {', '.join(DATUMS)})")
    n_lasers, n_scans = len(laser_params), len(observations.scans)
    q = 6 * n_lasers + 6 * n_scans
    fixed = np.zeros(q, bool)
    for l in np.flatnonzero(~laser_active):
        fixed[6 * l:6 * l + 6] = True
    active = np.flatnonzero(laser_active)
    if len(active) == 0:
        raise AdjustmentError("no laser has usable planar points")
    if datum_laser is None:
        ref = int(active[0])
    else:
        ref = int(datum_laser)
        if not (0 <= ref < n_lasers) or not laser_active[ref]:
            raise AdjustmentError(f"datum laser {ref} has no usable planar points; choose another")
    pose0 = 6 * n_lasers
    fixed[pose0:pose0 + 6] = True
    names = [s.name for s in observations.scans]
    info = {"datum_laser": ref, "datum_scan": 0, "estimated_lasers": active.tolist()}
    notes = []
    if kind == "minimal":
        fixed[6 * ref + 3] = fixed[6 * ref + 5] = True
        datum = Datum(kind, "", fixed, info=info, notes=notes)
        # a station's position is that of its level scans: tilted ones turn about a hinge below
        # the origin, so their origins are not the surveyed point. A station whose level scans
        # were all removed (screening) loses its baselines, with a note.
        stations, level = {}, {}
        for j, s in enumerate(observations.scans):
            stations.setdefault(s.station or s.name, []).append(j)
            if abs(s.tilt_deg) < 1e-9:
                level.setdefault(s.station or s.name, []).append(j)
        for b in observations.baselines:
            for st in (b.station_a, b.station_b):
                if st not in stations:
                    raise AdjustmentError(f"baseline {b.station_a}–{b.station_b}: no scan is at station {st!r} "
                                          f"(stations: {', '.join(sorted(stations))})")
            if not (b.distance_m > 0 and b.sigma_m > 0):
                raise AdjustmentError(f"baseline {b.station_a}–{b.station_b}: distance and σ must be positive")
            without = [st for st in (b.station_a, b.station_b) if st not in level]
            if without:
                notes.append(f"baseline {b.station_a}–{b.station_b} not used: station {without[0]} has no level "
                             "scan (the tilted scans' origins are not the surveyed point)")
                continue
            datum.baselines.append((np.array(level[b.station_a]), np.array(level[b.station_b]),
                                    float(b.distance_m), float(b.sigma_m), f"{b.station_a}–{b.station_b}"))
        scale_txt = ""
        if datum.baselines:
            info["datum_scale"] = "baseline"
            scale_txt = ("scale from the measured baseline" + ("s " if len(datum.baselines) > 1 else " ")
                         + ", ".join(f"{lab} = {d:.4f} m ± {s * 1000:.1f} mm" for _, _, d, s, lab in datum.baselines))
        else:
            info["datum_scale"] = "mean_scale"
            datum.mean_scale_lasers = active
            datum.mean_scale_value = float(laser_params[active, 0].sum())
            scale_txt = (f"no measured baseline: the mean range scale of the {len(active)} lasers is held at its "
                         f"initial (factory) value {laser_params[active, 0].mean():.6f}, so the absolute scale "
                         "is only as good as the factory's")
            notes.append(scale_txt)
        datum.description = (f"minimal datum: scan 0 ({names[0]}) pose fixed, laser {ref} β and V fixed, {scale_txt}")
        return datum
    # paper datum
    st0 = observations.scans[0].station
    second = next((j for j, s in enumerate(observations.scans) if j > 0 and s.station and s.station != st0), None)
    if second is None:
        second = 1 if n_scans > 1 else None
    if second is None:
        raise AdjustmentError("the paper datum needs at least two scans")
    fixed[pose0 + 6 * second + 3:pose0 + 6 * second + 6] = True
    fixed[6 * ref + 2:6 * ref + 6] = True
    info.update(datum_scale="scan_position", datum_scan2=int(second))
    notes.append("paper datum: over-constrains the network by four (laser δ and H and one of the "
                 "positions are observable); expect larger point errors than with the minimal datum")
    return Datum("paper", f"paper datum (Table 2): scan 0 ({names[0]}) pose, scan {second} ({names[second]}) "
                 f"position, laser {ref} δ, β, H, V fixed", fixed, info=info, notes=notes)


def defect_patterns(laser_params: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(q, 9) linearised directions of the nine defects (DEFECT_NAMES) at these parameters."""
    n_lasers, n_scans = len(laser_params), len(poses)
    q = 6 * n_lasers + 6 * n_scans
    pat = np.zeros((q, 9))
    p0 = 6 * n_lasers
    eps = 1e-6
    rots = [rotation_matrix(*pose[:3]) for pose in poses]

    def euler_rate(j, left=None, right=None):
        r = rots[j]
        r2 = (left @ r if left is not None else r) @ (right if right is not None else np.eye(3))
        return (euler_from_matrix(r2) - euler_from_matrix(r) + np.pi) % (2 * np.pi) - np.pi

    def small_rot(axis, a):
        k = np.zeros((3, 3))
        k[[2, 0, 1][axis], [1, 2, 0][axis]] = 1.0
        k[[1, 2, 0][axis], [2, 0, 1][axis]] = -1.0
        # Rodrigues for an elementary rotation about axis
        return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)

    for j in range(n_scans):
        base = p0 + 6 * j
        t = poses[j, 3:6]
        for a in range(3):
            pat[base + 3 + a, a] = 1.0
            ra = small_rot(a, eps)
            pat[base:base + 3, 3 + a] = euler_rate(j, left=ra) / eps
            pat[base + 3:base + 6, 3 + a] = (ra @ t - t) / eps
        pat[base:base + 3, 6] = euler_rate(j, right=small_rot(2, -eps)) / eps
        pat[base + 3:base + 6, 7] = -rots[j][:, 2]
        pat[base + 3:base + 6, 8] = t
    pat[3:6 * n_lasers:6, 6] = 1.0
    pat[5:6 * n_lasers:6, 7] = 1.0
    for k in (0, 1, 4, 5):
        pat[k:6 * n_lasers:6, 8] = laser_params[:, k]
    return pat


@dataclasses.dataclass
class NullSpace:
    eigenvalues: np.ndarray      # ascending, of the scaled (and constrained) normal matrix
    vectors: np.ndarray          # (q, k) null directions in parameter units (zero on inactive rows)
    descriptions: list           # [str]
    explained: list              # [name] of DEFECT_NAMES found in the null space
    unexplained: int             # null directions not explained by the nine known defects


def null_space(normal: np.ndarray, active: np.ndarray, names: list, patterns: Optional[np.ndarray] = None,
               constraint: Optional[np.ndarray] = None, tolerance: float = NULL_TOLERANCE) -> NullSpace:
    """Null space of the reduced normal matrix restricted to the ``active`` parameters (and to
    constraint·dx = 0 if given), described in words."""
    idx = np.flatnonzero(active)
    n = normal[np.ix_(idx, idx)]
    diag = np.diag(n).copy()
    dead = diag <= 0
    scale = 1.0 / np.sqrt(np.where(dead, 1.0, diag))
    ns = n * scale[:, None] * scale[None, :]
    basis = None
    if constraint is not None:
        c = constraint[:, idx] / scale[None, :]
        _, sv, vt = np.linalg.svd(c)
        basis = vt[np.sum(sv > 1e-12 * max(sv.max(), 1e-300)):].T
        ns = basis.T @ ns @ basis
    lam, vec = np.linalg.eigh(ns)
    top = max(lam[-1], 1e-300)
    k = int(np.sum(lam < tolerance * top))
    vec = vec[:, :k]
    if basis is not None:
        vec = basis @ vec
    full = np.zeros((len(active), k))
    full[idx] = vec * scale[:, None]
    descriptions, explained = [], []
    if k == 0:
        return NullSpace(lam / top, full, descriptions, explained, 0)
    span = np.zeros((0, len(idx)))
    if patterns is not None:
        for i, name in enumerate(DEFECT_NAMES):
            p = patterns[idx, i] / scale
            if basis is not None:
                p = basis @ (basis.T @ p)
            norm = np.linalg.norm(p)
            if norm == 0:
                continue
            inside = np.linalg.norm(vec.T @ (p / norm))
            if inside > 0.99:
                explained.append(name)
                span = np.vstack([span, p / norm])
    rest = vec
    if len(span):
        qb, _ = np.linalg.qr(span.T)
        rest = vec - qb @ (qb.T @ vec)
    u, sv, _ = np.linalg.svd(rest, full_matrices=False)
    rest = u[:, sv > 1e-3]
    for name in explained:
        descriptions.append(f"defect: {name}")
    pn = None
    if patterns is not None:
        pn = patterns[idx] / scale[:, None]
        if basis is not None:
            pn = basis @ (basis.T @ pn)
        pn = pn / np.maximum(np.linalg.norm(pn, axis=0), 1e-300)
    for col in rest.T:
        if pn is not None:
            # a mixture of the known defects (e.g. common β with a rotation that keeps scan 1 fixed)
            coef, *_ = np.linalg.lstsq(pn, col, rcond=None)
            if np.linalg.norm(pn @ coef - col) < 0.05:
                big = np.argsort(-np.abs(coef))
                terms = " ".join(f"{coef[i]:+.2f}×({DEFECT_NAMES[i]})" for i in big
                                   if abs(coef[i]) > 0.2 * np.abs(coef).max())
                descriptions.append(f"defect combination: {terms}")
                continue
        order = np.argsort(-np.abs(col))[:6]
        terms = " ".join(f"{col[o]:+.2f}·{names[idx[o]]}" for o in order if abs(col[o]) > 0.05)
        descriptions.append(f"undetermined combination: {terms}")
    return NullSpace(lam / top, full, descriptions, explained, rest.shape[1])
