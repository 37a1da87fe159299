"""The calibration pipeline as a library call: a loaded job in, an adjusted network out.

    outcome = calibrate_job(job, factory, PipelineOptions(...), progress=print)

Steps (each a function of its own, so tools and tests call them without the command line):

1. ``extract``     — planes found automatically when the job has no labels (beamcal.segmentation);
2. ``initialise``  — poses registered on the labelled planes with the starting table, planes fitted,
                     planes the adjustment cannot use dropped with the reason;
3. ``adjust``      — the Gauss-Helmert adjustment (beamcal.adjustment);
4. ``reselect``    — with extracted planes: the returns selected again about the adjusted planes with
                     the adjusted table (the factory-table selection is biased), adjusted again;
5. ``screen``      — the adjusted network is tested (convergence, σ̂0², scans that moved far from
                     their registration, per scan-and-plane misclosure tests); inconsistent
                     scan-plane associations, planes or scans are removed and the network adjusted
                     again, each removal reported with its reason. If no consistent network
                     remains, PipelineError names the scans and says what to capture instead.

The command line (beamcal.commands.run) keeps only arguments, files, progress and the report.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Optional

import numpy as np

from . import adjustment as adjustment_mod
from . import manifest as manifest_io
from . import observations as observations_mod
from .model import CalibrationTable
from .observations import Observations

#: after a first adjustment on extracted planes, returns beyond this many robust σ of their
#: adjusted plane are dropped (never closer than CLEAN_MIN_M)
CLEAN_SIGMAS = 4.0
CLEAN_PASSES = 1
CLEAN_MIN_M = 0.02
CLEAN_GROUP_POINTS = 50

#: a scan that moves more than this from its plane registration is suspect (its planes do not
#: fix it, or they are associated wrongly)
MAX_POSE_SHIFT_M = 0.5
MAX_POSE_TURN_DEG = 2.0

#: a scan that moves more than this from its registration fails the screening (it is removed)
SCREEN_POSE_SHIFT_M = 2.0
SCREEN_POSE_TURN_DEG = 8.0

#: σ above which an estimate is reported as weakly determined (a near-singular network)
WEAK_SIGMA = {"dist_scale": 1e-3, "dist_offset_m": 0.02, "vert_correction_rad": math.radians(0.05),
              "rot_correction_rad": math.radians(0.05), "horiz_offset_m": 0.02, "vert_offset_m": 0.02,
              "x_m": 0.05, "y_m": 0.05, "z_m": 0.05, "omega_rad": math.radians(0.1),
              "phi_rad": math.radians(0.1), "kappa_rad": math.radians(0.1)}


class PipelineError(ValueError):
    """No calibration can be had from this job; the message names the scans or planes and says
    what to do (capture, field book, labels)."""


class PipelineInputError(PipelineError):
    """The job's input cannot be used as given (field book, scans): fix the input, then run again."""


@dataclasses.dataclass
class ScreeningOptions:
    """Tests on the adjusted network (step 5). A scan-plane group is inconsistent when its mean
    misclosure is both large in metres and significant; the significance uses an effective
    number of points capped at ``group_points_cap`` (neighbouring returns share model errors, so
    10⁴ returns of one wall are not 10⁴ independent tests)."""
    enabled: bool = True
    max_rounds: int = 5
    # σ̂0² outside this: screen the network, and refuse the table if the screening cannot mend it
    # (the a-priori σ describe the HDL-64E S2; for another noise level --variance-components)
    variance_factor_range: tuple = (0.8, 1.2)
    group_bias_m: float = 0.01                  # |mean misclosure| of a scan-plane group above …
    group_bias_sigmas: float = 6.0              # … and above this many σ of its mean …
    group_points_cap: int = 50                  # … with at most this many effective points
    group_spread_ratio: float = 3.0             # or its robust σ this many times the network's …
    group_spread_points: int = 200              # … over at least this many returns (small groups at
                                                # plane edges are noisy, and Huber handles them)
    min_group_points: int = 20
    plane_fraction: float = 0.5                 # a plane inconsistent in more of its scans: dropped
    cell_m: float = 3.0                         # planarity: mean misclosure per cell of this size
    cell_min_m: float = 0.3                     # (a quarter of a narrow plane's width if smaller, not
                                                # below this: a car's body and cabin sides joined) …
    cell_bias_m: float = 0.008                  # … above this (and cell_bias_sigmas σ of its mean) …
    cell_bias_sigmas: float = 6.0
    cell_fraction: float = 0.1                  # … in more than this share of a plane's cells
    min_cell_points: int = 30
    hinge_min_share: float = 0.1                # hinge test: planes with this share of the network's returns …
    hinge_min_gain: float = 0.02                # … split along a line when a fold there explains this share of
                                                # their centred misclosures' sum of squares …
    hinge_min_slope_rad: float = 0.0005         # … with a slope change of at least this (0.03°) …
    hinge_min_side: float = 0.1                 # … and this share of the plane's returns on either side
    hinge_points: int = 30000                   # returns the test fits (a hash-thinned subset)
    step_min_gain: float = 0.25                 # step test: a plane whose centred misclosures are explained
                                                # this much by a step across a line …
    step_min_m: float = 0.02                    # … of at least this (two parallel surfaces joined) …
    step_min_side: float = 0.1                  # … with this share of its returns on either side is split
    step_min_points: int = 500                  # (planes with fewer used returns are not tested)
    step_points: int = 10000                    # returns the test fits (a hash-thinned subset)
    step_split: bool = False                    # split such a plane at the step instead of dropping it
    motion_m: float = 0.01                      # a plane that moves this much between revolutions
    baseline_sigmas: float = 5.0                # a surveyed distance missed by more than this many σ …
    baseline_misfit_m: float = 0.001            # … and more than this
    scan_fraction: float = 0.5                  # a scan inconsistent on more of its planes: dropped


@dataclasses.dataclass
class PipelineOptions:
    adjustment: adjustment_mod.AdjustmentOptions = dataclasses.field(
        default_factory=adjustment_mod.AdjustmentOptions)
    extract: bool = False                  # planes from beamcal.segmentation instead of labels
    strict_planes: bool = False            # refuse unusable planes instead of dropping them
    min_planar_points: int = manifest_io.MIN_PLANAR_POINTS
    reselect_passes: int = CLEAN_PASSES
    screening: ScreeningOptions = dataclasses.field(default_factory=ScreeningOptions)


@dataclasses.dataclass
class Removal:
    """One thing the screening took out of the network, and why."""
    kind: str                  # "association" (a scan's points on a plane), "plane", "scan" or
                               # "split" (a plane that is not planar, split into planar parts)
    scan: Optional[str]
    plane: Optional[int]       # the plane's id in the job (label or extraction numbering)
    reason: str

    def text(self) -> str:
        if self.kind == "split":
            return f"plane {self.plane}: {self.reason}"
        if self.kind == "association":
            return f"scan {self.scan} on plane {self.plane}: {self.reason}"
        if self.kind == "plane":
            return f"plane {self.plane}: {self.reason}"
        return f"scan {self.scan}: {self.reason}"


@dataclasses.dataclass
class CalibrationOutcome:
    """What the pipeline produced; ``result`` is None only when the adjustment raised (``error``)."""
    result: Optional[object]               # beamcal.observations.AdjustmentResult
    observations: Observations             # the returns of the final adjustment
    plane_ids: np.ndarray                  # job id of each plane index of ``observations``
    initial_table: CalibrationTable        # eq1 start of the adjustment
    initial_poses: np.ndarray              # (S, 6) registered poses of the final network's scans
    registration_rms_m: np.ndarray         # (S,) point-to-plane RMS of the registration
    dropped_planes: list                   # [(plane id, reason)] unusable before the adjustment
    removals: list                         # [Removal] made by the screening
    extraction: Optional[dict]             # counts of the automatic extraction (None with labels)
    warnings: list                         # [str] weak geometry of the final network
    health: dict                           # the final network's screening statistics
    error: Optional[str] = None

    @property
    def ok(self) -> bool:
        return self.result is not None and bool(self.result.converged) and self.error is None


# ----------------------------------------------------------------------------- step 1: extract

def extract(job, factory: CalibrationTable, prior: np.ndarray, manifest=None,
            min_planar_points: int = manifest_io.MIN_PLANAR_POINTS, say=None):
    """Label the job's returns with beamcal.segmentation (in place: job.observations keeps the
    labelled returns). Returns (extraction counts, candidate returns of the extracted planes)."""
    from . import segmentation
    say = say or (lambda message: None)
    say("automatic plane extraction (no labels given)")
    start = time.monotonic()
    obs = job.observations
    try:
        found = segmentation.extract_planes(obs, factory, prior, manifest=manifest, progress=say)
    except segmentation.ExtractionError as error:
        raise PipelineInputError(f"automatic plane extraction: {error}") from None
    seconds = time.monotonic() - start
    say(f"extraction: {found.summary()} in {seconds:.1f} s")
    labels = found.labels
    thin = []
    for j, load in enumerate(job.loads):
        mine = labels[obs.scan == j]
        load.labelled = int(np.count_nonzero(mine >= 0))
        load.planes = int(len(np.unique(mine[mine >= 0])))
        if load.labelled < min_planar_points:
            thin.append(load)
            labels[obs.scan == j] = -1       # removed with its reason once the network is built
            say(f"warning: scan {load.name}: automatic plane extraction found only {load.labelled} points on "
                f"planes shared with other scans (at least {min_planar_points} needed)")
    if len(job.loads) - len(thin) < 2:
        raise PipelineInputError(
            "automatic plane extraction found planes shared between scans in fewer than two scans ("
            + ", ".join(f"{load.name}: {load.labelled} points" for load in thin[:6])
            + (" …" if len(thin) > 6 else "") + "); check the stations, azimuths and tilts in the manifest, "
            "make sure every scan sees at least three large planes that other scans see too, or pass --labels DIR")
    obs.plane = labels
    job.observations = obs.subset(labels >= 0)
    job.plane_ids = np.arange(len(found.planes))
    job.extracted = True
    counts = dict(found.counts)
    counts["seconds"] = round(seconds, 2)
    candidates = obs.subset(found.candidates >= 0)
    candidates.plane = found.candidates[found.candidates >= 0]
    counts["_poses"] = found.poses
    return counts, candidates


# ----------------------------------------------------------------------------- step 2: initialise

def initial_planes(obs: Observations, table: CalibrationTable, poses: np.ndarray) -> np.ndarray:
    return np.asarray(adjustment_mod.initial_planes_from_points(obs, table, poses), dtype=np.float64)


def drop_weak_planes(obs, plane_ids, planes, table, poses, max_incidence_deg, min_points, say=None):
    """Relabel (−1) the points of planes the adjustment cannot use — fewer than min_points below
    the incidence limit, or seen by one scan only — and renumber; each is reported to ``say``.
    Returns (obs, plane_ids, planes, [(plane id, reason)])."""
    dropped = []
    labelled = obs.plane >= 0
    incidence = adjustment_mod.incidence_angles(obs, table, poses, planes, labelled)
    usable = labelled & (np.isfinite(incidence) & (incidence <= math.radians(max_incidence_deg))
                         if max_incidence_deg is not None else True)
    n_planes = len(planes)
    S = len(obs.scans)
    while True:
        n_used = np.bincount(obs.plane[usable], minlength=n_planes)
        pairs = np.unique(obs.plane[usable] * S + obs.scan[usable])
        scans_per_plane = np.bincount(pairs // S, minlength=n_planes)
        present = np.bincount(obs.plane[labelled], minlength=n_planes) > 0
        weak = present & ((n_used < min_points) | (scans_per_plane < 2))
        if not np.any(weak):
            break
        for k in np.flatnonzero(weak):
            if n_used[k] < min_points:
                limit = f" ≤ {max_incidence_deg:g}°" if max_incidence_deg is not None else ""
                reason = (f"only {n_used[k]} of its {int(np.count_nonzero(obs.plane == k))} points are usable"
                          f"{' (incidence' + limit + ')' if limit else ''} (at least {min_points} needed)")
            else:
                j = int(pairs[pairs // S == k][0] % S)
                reason = f"seen by scan {obs.scans[j].name} only (a plane must tie at least two scans)"
            dropped.append((int(plane_ids[k]), reason))
        kill = weak[np.maximum(obs.plane, 0)] & labelled
        labelled &= ~kill
        usable &= ~kill
    for plane_id, reason in dropped if say is not None else ():
        say(f"warning: plane {plane_id} dropped: {reason}")
    if not dropped:
        return obs, plane_ids, planes, dropped
    return (*_renumber_planes(obs.subset(labelled), plane_ids, planes), dropped)


def _renumber_planes(obs, plane_ids, planes=None):
    """Planes numbered 0..P−1 over those that still have points (in place on obs.plane)."""
    n_planes = len(plane_ids)
    keep = np.bincount(obs.plane[obs.plane >= 0], minlength=n_planes) > 0
    new_index = np.cumsum(keep) - 1
    obs.plane = np.where(obs.plane >= 0, new_index[np.maximum(obs.plane, 0)], -1)
    plane_ids = np.asarray(plane_ids)[keep]
    return (obs, plane_ids) if planes is None else (obs, plane_ids, planes[keep])


def initialise(obs, plane_ids, start_table, factory, prior, options: PipelineOptions, say=None,
               max_shift_m=None):
    """Poses registered on the labelled planes with the factory table, planes fitted, unusable
    planes dropped. Returns (obs, plane_ids, poses0, planes0, registration rms, dropped)."""
    say = say or (lambda message: None)
    poses0, rms = manifest_io.register_scans(obs, factory, prior, progress=say, max_shift_m=max_shift_m)
    say(f"plane registration: point-to-plane RMS per scan {np.nanmin(rms):.4f} … {np.nanmax(rms):.4f} m "
        "(factory table)")
    planes0 = initial_planes(obs, start_table, poses0)
    say(f"{len(planes0)} initial planes fitted")
    dropped = []
    if not options.strict_planes:
        obs, plane_ids, planes0, dropped = drop_weak_planes(
            obs, plane_ids, planes0, start_table, poses0, options.adjustment.max_incidence_deg,
            options.adjustment.min_points_per_plane, say)
        if dropped:
            say(f"{len(planes0)} planes kept, {len(obs)} labelled points")
    return obs, plane_ids, poses0, planes0, np.asarray(rms, dtype=np.float64), dropped


def drop_thin_scans(obs, plane_ids, poses0, rms, min_planes: int, min_points: int, say=None):
    """Scans that share fewer than ``min_planes`` planes (with ``min_points`` returns each) with
    the other scans cannot be placed: they are removed, with the reason, rather than failing the
    whole job. Returns (obs, plane_ids, poses0, rms, [Removal], scan_index) with scan_index
    mapping the input's scans to the output's (−1: removed)."""
    say = say or (lambda message: None)
    removals = []
    scan_index = np.arange(len(obs.scans))
    while True:
        S, P = len(obs.scans), len(plane_ids)
        lab = obs.plane >= 0
        per = np.bincount(obs.scan[lab] * P + obs.plane[lab], minlength=S * P).reshape(S, P)
        planes_per_scan = np.count_nonzero(per >= min_points, axis=1)
        thin = np.flatnonzero(planes_per_scan < min_planes)
        if not len(thin):
            return obs, plane_ids, poses0, rms, removals, scan_index
        if S - len(thin) < 2:
            raise PipelineError(
                "fewer than two scans see at least three planes shared with another scan ("
                + ", ".join(f"{obs.scans[j].name}: {planes_per_scan[j]}" for j in range(S))
                + "). Capture scans of a site with large planes in several directions (floor or ground, walls "
                  "in two directions, a ceiling or slope) from several stations and tilts")
        for j in thin:
            removal = Removal("scan", obs.scans[j].name, None,
                              f"shares only {planes_per_scan[j]} plane(s) of ≥ {min_points} returns with the other "
                              f"scans (≥ {min_planes} non-parallel ones fix a pose): check its field-book entry "
                              "(station, azimuth, tilt) or capture it again")
            say(f"removed {removal.text()}")
            removals.append(removal)
        obs, poses0, plane_ids, index = drop_from_network(obs, poses0, plane_ids, list(map(int, thin)), [], [])
        rms = rms[index >= 0]
        scan_index = np.where(scan_index >= 0, index[np.maximum(scan_index, 0)], -1)


# ----------------------------------------------------------------------------- step 3: adjust

def label_planes(message: str, plane_ids) -> str:
    """'plane 5' of the adjustment (renumbered index) → 'plane 5 (label 7)' when they differ."""
    import re
    ids = np.asarray(plane_ids)

    def sub(m):
        k = int(m.group(1))
        return f"plane {k} (label {ids[k]})" if k < len(ids) and ids[k] != k else m.group(0)
    return re.sub(r"\bplane (\d+)", sub, message)


def adjust(obs, start_table, poses0, planes0, options: adjustment_mod.AdjustmentOptions, plane_ids, say=None):
    """One adjustment; raises PipelineError (planes named by their job ids) if it fails outright.
    A non-converged adjustment is returned (options.raise_on_nonconvergence is forced off)."""
    say = say or (lambda message: None)
    options = dataclasses.replace(options, raise_on_nonconvergence=False)
    try:
        result = adjustment_mod.adjust(obs, start_table, poses0, planes0, options)
    except adjustment_mod.AdjustmentError as error:
        failure = PipelineError(f"adjustment failed: {label_planes(str(error), plane_ids)}")
        failure.plane, failure.scan, failure.scans = error.plane, error.scan, error.scans
        raise failure from None
    say(f"{result.iterations} iterations, converged {result.converged}, "
        f"variance factor {result.variance_factor:.4f}, redundancy {result.redundancy}")
    return result


def adjust_dropping(obs, start_table, poses0, plane_ids, options: PipelineOptions, removals, say=None,
                    max_drops: int = 10, warm=None, dropped=None):
    """adjust() on planes fitted afresh; a plane or scan the adjustment refuses (degenerate points,
    a scan left with too few planes) is removed with the reason and the adjustment run again.
    Returns (result, obs, poses0, plane_ids, planes0, scan_index), scan_index mapping the input's
    scans to the output's (−1: removed). ``warm`` = (table, poses aligned with obs.scans) of an
    earlier adjustment of this network starts the iterations there (the same datum values, so
    the same solution, in fewer iterations); poses0 stay the registration's. With ``warm``, the
    planes that have too few usable points at the warm start's incidences are dropped first, all
    at once (appended to ``dropped``), instead of one refused adjustment each."""
    say = say or (lambda message: None)
    adj = options.adjustment if warm is None else dataclasses.replace(options.adjustment, warm_start=True)
    scan_index = np.arange(len(obs.scans))
    for _ in range(max_drops + 1):
        table, poses = (start_table, poses0) if warm is None else (warm[0], warm[1][scan_index >= 0])
        planes0 = initial_planes(obs, table, poses)
        if warm is not None and not options.strict_planes:
            obs, plane_ids, planes0, weak = drop_weak_planes(obs, plane_ids, planes0, table, poses,
                                                             adj.max_incidence_deg, adj.min_points_per_plane, say)
            if dropped is not None:
                dropped += weak
        try:
            result = adjust(obs, table, poses, planes0, adj, plane_ids, say)
            if warm is not None:
                # the report's "before" is the starting (factory) table's, not the warm start's
                labelled = (obs.plane >= 0) & ~start_table.disabled[obs.laser]
                result.misclosure_before_m = adjustment_mod.misclosures(obs, start_table, result.poses, None,
                                                                        labelled)
            return result, obs, poses0, plane_ids, planes0, scan_index
        except PipelineError as error:
            if options.strict_planes or (error.plane is None and error.scan is None) or \
                    (error.plane is None and len(obs.scans) <= 2):
                raise
            reason = str(error).split(": ", 1)[-1]
            removed_scans = sum(1 for r in removals if r.kind == "scan")
            # a quarter of the campaign's scans (those left plus those removed so far, here or in
            # an earlier step), not of what is left: each re-adjustment would shrink it
            room = max(2, (int(np.count_nonzero(scan_index >= 0)) + removed_scans) // 4) - removed_scans
            if error.plane is None and room < 1:
                raise PipelineError(f"{error}; {removed_scans} scan(s) were removed already, "
                                    "so the network itself is too weak. " + _no_network_message(removals, None))
            if error.plane is not None:
                found = [Removal("plane", None, int(plane_ids[error.plane]), reason)]
                obs, poses0, plane_ids, index = drop_from_network(obs, poses0, plane_ids, [], [], [error.plane])
            else:
                # every scan the refusal names at once (one adjustment each would cost minutes)
                weak = (error.scans or [error.scan])[:room]
                found = [Removal("scan", obs.scans[j].name, None, reason) for j in weak]
                obs, poses0, plane_ids, index = drop_from_network(obs, poses0, plane_ids, sorted(weak), [], [])
            scan_index = np.where(scan_index >= 0, index[np.maximum(scan_index, 0)], -1)
            for removal in found:
                say(f"removed {removal.text()}")
            removals.extend(found)
            planes0 = initial_planes(obs, start_table, poses0)
            obs, plane_ids, planes0, _ = drop_weak_planes(obs, plane_ids, planes0, start_table, poses0,
                                                          adj.max_incidence_deg, adj.min_points_per_plane)
    raise PipelineError(f"the adjustment refused {max_drops} planes or scans in a row; "
                        + _no_network_message(removals, None))


# ----------------------------------------------------------------------------- step 4: reselect

def clean_limit(result) -> float:
    """CLEAN_SIGMAS robust σ of the adjusted table's misclosures [m] (at least CLEAN_MIN_M)."""
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    used = np.asarray(result.used, bool) & np.isfinite(mis)
    if not np.any(used):
        return math.inf
    return max(CLEAN_SIGMAS * 1.4826 * float(np.median(np.abs(mis[used]))), CLEAN_MIN_M)


def clean_limits(obs: Observations, result, n_planes: int, max_spread_ratio: Optional[float] = None) -> np.ndarray:
    """Per (scan, plane) group (S·P,): CLEAN_SIGMAS robust σ of the misclosures of the group's
    returns in the adjustment (``obs``), at least CLEAN_MIN_M; clean_limit() for groups of fewer
    than CLEAN_GROUP_POINTS returns. The misclosure's σ differs by a factor of several between
    groups — 15 mm on a wall seen square on, 6 mm on ground beyond 65° incidence, more at 100 m
    where the encoder's noise adds — so one pooled limit cut the square-on walls at ≈ 2 of their
    own σ, and that truncation about a first solution holds its errors (yard seed 1: 3.4 mm end
    to end at 4 pooled σ, 1.7 at 8). A group whose robust σ exceeds ``max_spread_ratio`` times the
    pooled one (what the screening's spread test takes for mixed surfaces) gets the pooled limit:
    its spread is not noise, and a limit that wide kept the mix for the screening to find, one
    group per plane and round."""
    S = len(obs.scans)
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    use = np.asarray(result.used, bool) & np.isfinite(mis) & (np.asarray(result.weight) > 0) & (obs.plane >= 0)
    g = obs.scan[use] * n_planes + obs.plane[use]
    count = np.bincount(g, minlength=S * n_planes)
    sigma = 1.4826 * group_medians(np.abs(mis[use]), g, S * n_planes)
    limit = np.maximum(CLEAN_SIGMAS * sigma, CLEAN_MIN_M)
    own = count >= CLEAN_GROUP_POINTS
    if max_spread_ratio is not None and np.any(use):
        own &= ~(sigma > max_spread_ratio * 1.4826 * float(np.median(np.abs(mis[use]))))
    return np.where(own, limit, clean_limit(result))


def reselect(candidates, plane_ids, result, obs=None, max_spread_ratio: Optional[float] = None):
    """The candidate returns of the kept planes within the clean limit of their adjusted plane,
    with the adjusted table and poses (same scans as the adjustment): per (scan, plane) group of
    the adjustment ``obs`` (clean_limits) if given, else clean_limit(). Returns (observations
    renumbered 0..P−1, plane ids, counts)."""
    kept_ids = np.asarray(plane_ids)
    pool = candidates.subset(np.isin(candidates.plane, kept_ids))
    pool.plane = np.searchsorted(kept_ids, pool.plane)
    mis = adjustment_mod.misclosures(pool, result.table, result.poses, result.planes)
    limit = clean_limit(result)
    if obs is not None:
        per_group = clean_limits(obs, result, len(kept_ids), max_spread_ratio)[pool.scan * len(kept_ids)
                                                                               + pool.plane]
    else:
        per_group = limit
    keep = np.isfinite(mis) & (np.abs(mis) <= per_group)
    obs = pool.subset(keep)
    obs, ids = _renumber_planes(obs, kept_ids)
    return obs, ids, {"candidates": len(pool), "reselected": int(np.count_nonzero(keep)), "limit_m": limit,
                      "group_limits_m": (float(np.min(per_group)), float(np.median(per_group)),
                                         float(np.max(per_group))) if len(pool) else None}


# ----------------------------------------------------------------------------- step 5: screen

def _robust_sigma(values: np.ndarray) -> float:
    """1.4826 × the median absolute deviation from the median (σ of a normal sample)."""
    return 1.4826 * float(np.median(np.abs(values - np.median(values)))) if len(values) else float("nan")


def group_medians(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Per group 0..n_groups−1 the (upper) median of its non-negative values, NaN where empty.
    One float sort of group + value/scale (a lexsort of millions of rows is many times slower)."""
    values = np.asarray(values, np.float64)
    group = np.asarray(group, np.int64)
    out = np.full(n_groups, np.nan)
    if not len(values):
        return out
    top = float(values.max())
    scale = top * (1.0 + 1e-9) if top > 0 else 1.0
    order = np.argsort(group + values / scale)
    ordered = values[order]
    size = np.bincount(group, minlength=n_groups)
    start = np.cumsum(size) - size
    present = size > 0
    out[present] = ordered[start[present] + size[present] // 2]
    return out


def _in_plane_axes(normals: np.ndarray) -> tuple:
    """Unit axes (u, v) in planes of normals (N, 3): u horizontal (x for horizontal planes), v = n × u."""
    up = np.where(np.abs(normals[:, 2:3]) > 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
    u = np.cross(up, normals)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def group_statistics(obs: Observations, result, options: ScreeningOptions) -> dict:
    """Per (scan, plane) group of the used returns: count, mean and robust σ of the misclosure
    after the adjustment, and the network's robust σ. Arrays are (S, P)."""
    S, P = len(obs.scans), len(result.planes)
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    use = np.asarray(result.used, bool) & np.isfinite(mis) & (np.asarray(result.weight) > 0) & (obs.plane >= 0)
    g = obs.scan[use] * P + obs.plane[use]
    m = mis[use]
    count = np.bincount(g, minlength=S * P).astype(np.float64)
    mean = np.bincount(g, m, minlength=S * P) / np.maximum(count, 1)
    # robust σ per group: 1.4826 × median |m − mean|
    spread = 1.4826 * group_medians(np.abs(m - mean[g]), g, S * P)
    sigma = _robust_sigma(m)
    n_eff = np.minimum(count, options.group_points_cap)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.abs(mean) / (np.maximum(spread, sigma) / np.sqrt(np.maximum(n_eff, 1)))
    present = count >= options.min_group_points
    bad = present & (((np.abs(mean) > options.group_bias_m) & (t > options.group_bias_sigmas))
                     | ((spread > options.group_spread_ratio * sigma) & (count >= options.group_spread_points)))
    return {"count": count.reshape(S, P), "mean_m": mean.reshape(S, P), "spread_m": spread.reshape(S, P),
            "t": t.reshape(S, P), "present": present.reshape(S, P), "bad": bad.reshape(S, P),
            "sigma_m": sigma}


def cell_sizes(uv: np.ndarray, plane: np.ndarray, n_planes: int, options: ScreeningOptions) -> np.ndarray:
    """Planarity cell size per plane [m]: cell_m, or a quarter of the plane's width (5–95 % range
    of its points' in-plane coordinates uv (N, 2) across its narrower axis) if that is smaller,
    not below cell_min_m. A narrow plane (a car side, a sill) needs cells across its width to show
    two parallel surfaces joined into one."""
    size = np.full(n_planes, float(options.cell_m))
    if not len(plane):
        return size
    order = np.argsort(plane, kind="stable")
    starts = np.searchsorted(plane[order], np.arange(n_planes + 1))
    for k in range(n_planes):
        mine = order[starts[k]:starts[k + 1]]
        if len(mine) < 2:
            continue
        lo, hi = np.percentile(uv[mine], [5.0, 95.0], axis=0)
        width = float(np.min(hi - lo))
        size[k] = min(options.cell_m, max(options.cell_min_m, width / 4.0))
    return size


def planarity(obs: Observations, result, options: ScreeningOptions) -> dict:
    """Per plane: the share of its cells (cell_m squares in the plane) whose mean misclosure is
    both large and significant. A fold (ground facets of different slope joined into one plane)
    or two parallel surfaces joined leave whole regions off the adjusted plane, which per-point
    tests and Huber weights do not see. Returns {"bad_share": (P,), "worst_m": (P,)}."""
    P = len(result.planes)
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    use = np.asarray(result.used, bool) & np.isfinite(mis) & (np.asarray(result.weight) > 0) & (obs.plane >= 0)
    idx = np.flatnonzero(use)
    share, worst = np.zeros(P), np.zeros(P)
    if not len(idx):
        return {"bad_share": share, "worst_m": worst}
    pts = adjustment_mod.site_points(obs.subset(use), result.table, result.poses)
    plane = obs.plane[idx]
    n = result.planes[plane, :3]
    u, v = _in_plane_axes(n)
    pu, pv = np.einsum("ij,ij->i", pts, u), np.einsum("ij,ij->i", pts, v)
    size = cell_sizes(np.c_[pu, pv], plane, P, options)[plane]
    cu = np.floor(pu / size).astype(np.int64)
    cv = np.floor(pv / size).astype(np.int64)
    cu -= cu.min()
    cv -= cv.min()
    key = (plane * (cu.max() + 1) + cu) * (cv.max() + 1) + cv
    cells, inverse = np.unique(key, return_inverse=True)
    inverse = inverse.ravel()
    m = mis[idx]
    count = np.bincount(inverse).astype(np.float64)
    mean = np.bincount(inverse, m) / count
    sigma = _robust_sigma(m)
    n_eff = np.minimum(count, options.group_points_cap)
    bad = (count >= options.min_cell_points) & (np.abs(mean) > options.cell_bias_m) & \
        (np.abs(mean) > options.cell_bias_sigmas * sigma / np.sqrt(n_eff))
    cell_plane = plane[np.unique(inverse, return_index=True)[1]]
    present = count >= options.min_cell_points
    n_cells = np.bincount(cell_plane[present], minlength=P)
    share = np.bincount(cell_plane[bad], minlength=P) / np.maximum(n_cells, 1)
    share[n_cells < 4] = 0.0      # a plane of a few cells cannot show a fold apart from its tilt
    np.maximum.at(worst, cell_plane[present], np.abs(mean[present]))
    return {"bad_share": share, "worst_m": worst}


def _centring(group: np.ndarray, scan: np.ndarray, uv_from_station: np.ndarray):
    """The projection that removes from per-return values (N,) or (N, T) their mean per
    (scan, laser) group and a linear trend over the plane per scan: what a laser's δ, D and V
    errors (an offset along the normal, on a plane seen at a narrow band of ranges) and a scan's
    tilt (a linear trend) put into the misclosures. What survives is the plane's own shape."""
    import scipy.sparse as sparse
    groups = np.unique(group, return_inverse=True)[1].ravel()
    n = len(groups)
    member = sparse.csr_matrix((np.ones(n), (np.arange(n), groups)), shape=(n, int(groups.max()) + 1))
    mean_of = sparse.diags(1.0 / np.maximum(np.bincount(groups), 1)) @ member.T.tocsr()
    order = np.argsort(scan, kind="stable")
    bounds = np.searchsorted(scan[order], np.unique(scan))
    bases = []
    for rows in np.split(order, bounds[1:]):
        if len(rows) > 2:
            bases.append((rows, np.linalg.qr(uv_from_station[rows])[0]))

    def centre(values):
        out = values - member @ (mean_of @ values)
        for rows, q in bases:
            out[rows] -= q @ (q.T @ out[rows])
        return out
    return centre


def _line_search(uv, m, centre, regressor, min_side):
    """The line in a plane (direction over 180° in 5° steps, 41 offsets between the min_side and
    1 − min_side quantiles, then ±4° × ±1 offset step around the best) whose regressor
    ``regressor(s, offsets)`` (s the signed distance across the line, (N, T) out), centred by
    ``centre``, explains most of the centred values m. Returns (share of m·m explained, its
    coefficient, angle [rad], offset [m]) or None."""
    base = float(m @ m)
    if not base > 0:
        return None

    def search(angles, offsets_of):
        """Best (gain, coefficient, angle, offset) over the candidate lines, one matrix per angle."""
        top = (0.0, 0.0, 0.0, 0.0)
        for angle in angles:
            s = uv @ np.array([math.cos(angle), math.sin(angle)])
            offsets = offsets_of(angle, s)
            e = centre(regressor(s, offsets))
            den = np.einsum("ij,ij->j", e, e)
            dot = e.T @ m
            with np.errstate(invalid="ignore", divide="ignore"):
                slope = np.where(den > 0, dot / den, 0.0)
            g = slope * dot / base
            i = int(np.argmax(g))
            if g[i] > top[0]:
                top = (float(g[i]), float(slope[i]), float(angle), float(offsets[i]))
        return top

    def spread(angle, s):
        lo, hi = np.percentile(s, [100 * min_side, 100 * (1 - min_side)])
        return np.linspace(lo, hi, 41)
    best = search(np.radians(np.arange(0.0, 180.0, 5.0)), spread)
    if best[0] <= 0:
        return None
    a0, t0 = best[2], best[3]
    coarse = spread(a0, uv @ np.array([math.cos(a0), math.sin(a0)]))
    step = float(coarse[1] - coarse[0]) or 1.0
    return max(best, search(a0 + np.radians(np.arange(-4.0, 4.5, 1.0)),
                            lambda angle, s: t0 + step * np.linspace(-1.0, 1.0, 9)))


def _plane_sample(obs: Observations, result, k: int, min_points: int, points: int):
    """The used returns of plane k (None if fewer than min_points), thinned by a fixed hash to
    about ``points``: (their observations, site (u, v) in the plane's axes, u, v, (u, v) from
    their scan's station, their misclosures after the adjustment)."""
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    on = (obs.plane == k) & np.isfinite(mis) & np.asarray(result.used, bool) & (np.asarray(result.weight) > 0)
    if np.count_nonzero(on) < min_points:
        return None
    keep = on & observations_mod.thin_per_group(np.where(on, 0, -1), points)
    sub = obs.subset(keep)
    pts = adjustment_mod.site_points(sub, result.table, result.poses)
    (u,), (v,) = _in_plane_axes(result.planes[k, :3][None, :])
    uv = np.c_[pts @ u, pts @ v]
    station = result.poses[sub.scan, 3:6]
    return sub, uv, u, v, uv - np.c_[station @ u, station @ v], mis[keep]


def hinge_test(obs: Observations, result, k: int, options: ScreeningOptions):
    """Whether plane k is two planes meeting along a line (ground facets of slightly different
    slope joined). The adjustment bends the lasers to make such a plane flat — a fold near the
    stations reads as a common vertical-angle error, since the height it adds grows with range —
    so neither the misclosures per cell nor those per scan show it. What the lasers and poses
    cannot absorb is a kink: the misclosures, with each (scan, laser) group's mean and each scan's
    linear trend removed, are regressed on |s − t| (s the signed distance across a candidate line
    at offset t, direction searched over 180°). Returns None, or a dict with the best line (unit
    normal in the plane's (u, v) axes, offset t [m]), its slope change [rad], the share of the sum
    of squares it explains and whether it is ``found``; when the gain and slope pass, also the
    rows of plane k in obs (``rows``) and their side of the line (``side``, True: s > t)."""
    sample = _plane_sample(obs, result, k, 1000, options.hinge_points)
    if sample is None:
        return None
    sub, uv, u, v, uv_station, mis = sample
    centre = _centring(sub.scan * 1000 + sub.laser, sub.scan, uv_station)
    m = centre(mis)
    best = _line_search(uv, m, centre, lambda s, t: np.abs(s[:, None] - t[None, :]), options.hinge_min_side)
    if best is None:
        return None
    g, slope, angle, offset = best
    line = np.array([math.cos(angle), math.sin(angle)])
    out = {"found": False, "line": line, "offset_m": float(offset), "slope_rad": float(slope), "gain": float(g)}
    if g < options.hinge_min_gain or abs(slope) < options.hinge_min_slope_rad:
        return out
    everyone = np.flatnonzero(obs.plane == k)
    all_pts = adjustment_mod.site_points(obs.subset(everyone), result.table, result.poses)
    side = (np.c_[all_pts @ u, all_pts @ v] @ line) > offset
    share = float(np.mean(side))
    out.update(found=options.hinge_min_side <= share <= 1 - options.hinge_min_side, rows=everyone, side=side)
    return out


def step_test(obs: Observations, result, k: int, options: ScreeningOptions):
    """Whether plane k is two parallel surfaces a step apart joined into one (a car's body and
    cabin sides 10 cm apart): the plane fitted through both leans against each, and its
    misclosures are a two-level sawtooth across the step line, which a (scan, laser) group's
    offset can only partly absorb (a laser sees the step at another place from every station).
    The misclosures, with each scan's mean and linear trend over the plane removed, are regressed
    on the step H(s − t) over candidate lines (as hinge_test). Returns None, or a dict with the
    line (unit normal in the plane's (u, v) axes, offset t [m]), the step [m], the share of the
    sum of squares it explains and whether it is ``found`` (share ≥ step_min_gain and above the
    share the best fold |s − t| explains, step ≥ step_min_m, step_min_side of the returns on either
    side); then also the rows of plane k in
    obs (``rows``), their side (``side``) and whether they are farther than the step's size from
    the line (``clear``: the returns at the step itself belong to neither surface)."""
    sample = _plane_sample(obs, result, k, options.step_min_points, options.step_points)
    if sample is None:
        return None
    sub, uv, u, v, uv_station, mis = sample
    # per scan: its mean and linear trend (the constant among the columns: an exact projection)
    centre = _centring(sub.scan, sub.scan, np.c_[np.ones(len(uv)), uv_station])
    m = centre(mis)
    best = _line_search(uv, m, centre, lambda s, t: (s[:, None] > t[None, :]).astype(np.float64),
                        options.step_min_side)
    if best is None:
        return None
    g, step, angle, offset = best
    line = np.array([math.cos(angle), math.sin(angle)])
    out = {"found": False, "line": line, "offset_m": float(offset), "step_m": float(step), "gain": float(g)}
    if g < options.step_min_gain or abs(step) < options.step_min_m:
        return out
    # a fold (two slopes meeting along a line) leaves a step-like sawtooth too: a step it is only
    # if it explains more than the best fold does
    fold = _line_search(uv, m, centre, lambda s, t: np.abs(s[:, None] - t[None, :]), options.step_min_side)
    out["fold_gain"] = float(fold[0]) if fold is not None else 0.0
    if out["fold_gain"] >= g:
        return out
    everyone = np.flatnonzero(obs.plane == k)
    all_pts = adjustment_mod.site_points(obs.subset(everyone), result.table, result.poses)
    s_all = np.c_[all_pts @ u, all_pts @ v] @ line - offset
    side = s_all > 0
    share = float(np.mean(side))
    out.update(found=options.step_min_side <= share <= 1 - options.step_min_side, rows=everyone, side=side,
               clear=np.abs(s_all) > abs(step))
    return out


def split_stepped(obs, plane_ids, steps: dict):
    """Planes split at their step lines (step_test): the returns beyond the line get a new plane
    id, those within the step's size of the line none. Returns (obs, plane_ids)."""
    if not steps:
        return obs, plane_ids
    obs = obs.subset(np.ones(len(obs), bool))
    for k, step in steps.items():
        obs.plane[step["rows"][~step["clear"]]] = -1
    obs, plane_ids = split_hinged(obs, plane_ids, {k: dict(step, rows=step["rows"][step["clear"]],
                                                            side=step["side"][step["clear"]])
                                                    for k, step in steps.items()})
    return _renumber_planes(obs.subset(obs.plane >= 0), plane_ids)


def split_hinged(obs, plane_ids, hinges: dict):
    """Planes split along their fold lines (hinge_test): the returns beyond the line get a new
    plane id. Returns (obs, plane_ids)."""
    if not hinges:
        return obs, plane_ids
    obs = obs.subset(np.ones(len(obs), bool))
    plane_ids = np.asarray(plane_ids)
    next_id = int(plane_ids.max()) + 1
    extra = []
    for k, hinge in sorted(hinges.items()):
        obs.plane[hinge["rows"][hinge["side"]]] = len(plane_ids) + len(extra)
        extra.append(next_id)
        next_id += 1
    return _renumber_planes(obs, np.r_[plane_ids, extra])


def split_folded(obs, result, plane_ids, folded, options: ScreeningOptions, max_parts: int = 4):
    """Folded planes split into planar parts: RANSAC over each plane's cells (cell_m squares) for
    linear trends of the misclosure over the plane (a + b·u + c·v: one planar part each), cells
    assigned to the part they fit within cell_bias_m, points of unfitted cells unlabelled. The
    largest part keeps the plane's id, the others get new ids. Returns (obs, plane_ids)."""
    if not len(folded):
        return obs, plane_ids
    obs = obs.subset(np.ones(len(obs), bool))
    plane_ids = np.asarray(plane_ids).copy()
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    rng = np.random.default_rng(0)
    next_id = int(plane_ids.max()) + 1 if len(plane_ids) else 0
    new_ids = []
    for k in folded:
        idx = np.flatnonzero((obs.plane == k) & np.isfinite(mis))
        if len(idx) < 3 * options.min_cell_points:
            continue
        pts = adjustment_mod.site_points(obs.subset(idx), result.table, result.poses)
        n = result.planes[k, :3]
        (u,), (v,) = _in_plane_axes(n[None, :])
        uv = np.c_[pts @ u, pts @ v]
        cell_key = np.floor(uv / cell_sizes(uv, np.zeros(len(uv), np.int64), 1, options)[0]).astype(np.int64)
        cells, inverse = np.unique(cell_key, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        count = np.bincount(inverse).astype(np.float64)
        centre = np.stack([np.bincount(inverse, uv[:, a]) / count for a in range(2)], axis=1)
        mean = np.bincount(inverse, mis[idx]) / count
        design = np.c_[np.ones(len(cells)), centre]
        part = np.full(len(cells), -1)
        usable = count >= options.min_cell_points
        for p_index in range(max_parts):
            free = np.flatnonzero(usable & (part < 0))
            if len(free) < 3 or count[free].sum() < 0.1 * count[usable].sum():
                break
            best, best_in = -1.0, None
            for _ in range(200):
                pick = rng.choice(free, 3, replace=False)
                try:
                    coef = np.linalg.solve(design[pick], mean[pick])
                except np.linalg.LinAlgError:
                    continue
                inl = free[np.abs(design[free] @ coef - mean[free]) < options.cell_bias_m / 2]
                score = count[inl].sum()
                if score > best:
                    best, best_in = score, inl
            if best_in is None or len(best_in) < 3:
                break
            part[best_in] = p_index
        if (part >= 0).sum() == 0:
            continue
        sizes = np.bincount(part[part >= 0], weights=count[part >= 0])
        order = np.argsort(-sizes)
        label_of_part = {int(order[0]): int(k)}
        for extra in order[1:]:
            label_of_part[int(extra)] = len(plane_ids) + len(new_ids)
            new_ids.append(next_id)
            next_id += 1
        point_part = part[inverse]
        labels = np.array([label_of_part.get(int(q), -1) for q in point_part]) if len(point_part) else point_part
        obs.plane[idx] = labels
    if new_ids:
        plane_ids = np.r_[plane_ids, new_ids]
    obs = obs.subset(obs.plane >= 0)
    return _renumber_planes(obs, plane_ids)


def revolution_index(obs: Observations) -> np.ndarray:
    """Revolution of every return within its scan (0, 1, …), from the wraps of the encoder angle in
    capture order (the returns keep the order of their pcap)."""
    rev = np.zeros(len(obs), np.int64)
    for j in range(len(obs.scans)):
        sel = np.flatnonzero(obs.scan == j)
        if len(sel) > 1:
            wraps = np.diff(obs.encoder_rad[sel]) < -math.pi
            rev[sel[1:]] = np.cumsum(wraps)
    return rev


def motion_during_scans(obs: Observations, result, options: ScreeningOptions) -> dict:
    """Scans whose planes move between revolutions: {scan: largest drift [m]}. A static scan sees
    every plane at the same place in every revolution; a sensor that moves during the capture
    (a vehicle, a knocked tripod) does not, and no calibration mends it."""
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    use = np.asarray(result.used, bool) & np.isfinite(mis) & (obs.plane >= 0)
    rev = revolution_index(obs)
    if not np.any(use) or rev.max() < 1:
        return {}
    S, P, R = len(obs.scans), len(result.planes), int(rev.max()) + 1
    key = (obs.scan[use] * P + obs.plane[use]) * R + rev[use]
    count = np.bincount(key, minlength=S * P * R).reshape(S, P, R).astype(np.float64)
    mean = (np.bincount(key, mis[use], minlength=S * P * R).reshape(S, P, R) / np.maximum(count, 1))
    sigma = _robust_sigma(mis[use])
    ok = count >= options.min_group_points
    out = {}
    for j in range(S):
        rows = ok[j].sum(axis=1) >= 2            # planes seen in at least two revolutions
        if not rows.any():
            continue
        m, c = mean[j][rows], ok[j][rows]
        ref = np.array([row[mask].mean() for row, mask in zip(m, c)])
        dev = np.where(c, np.abs(m - ref[:, None]), 0.0)
        err = sigma / np.sqrt(np.minimum(np.maximum(count[j][rows], 1), options.group_points_cap))
        significant = c & (dev > options.motion_m) & (dev > options.group_bias_sigmas * err)
        # a drift moves many planes, not one
        if np.count_nonzero(significant.any(axis=1)) >= max(2, int(0.3 * rows.sum())):
            out[j] = float(dev.max())
    return out


def pose_moves(result, poses0) -> tuple:
    """(shift [m], turn [deg]) of every scan from its registration."""
    shift = np.linalg.norm(result.poses[:, 3:] - poses0[:, 3:], axis=1)
    turn = np.degrees(np.abs((result.poses[:, :3] - poses0[:, :3] + np.pi) % (2 * np.pi) - np.pi)).max(axis=1)
    return shift, turn


def baseline_misfits(obs: Observations, result) -> list:
    """Per measured baseline: (label, adjusted − measured [m], in σ). A station is the mean of its
    level scans' origins (as the datum takes it). With three or more stations the distances
    over-determine the scale, and a misfit far beyond σ says the planes distort the network."""
    level, any_scan = {}, {}
    for j, s in enumerate(obs.scans):
        any_scan.setdefault(s.station or s.name, []).append(j)
        if abs(s.tilt_deg) < 1e-9:
            level.setdefault(s.station or s.name, []).append(j)
    out = []
    for b in obs.baselines:
        ja = level.get(b.station_a) or any_scan.get(b.station_a)
        jb = level.get(b.station_b) or any_scan.get(b.station_b)
        if not ja or not jb or not b.sigma_m > 0:
            continue
        d = float(np.linalg.norm(result.poses[jb, 3:].mean(0) - result.poses[ja, 3:].mean(0)))
        out.append((f"{b.station_a}–{b.station_b}", d - b.distance_m, (d - b.distance_m) / b.sigma_m))
    return out


def assess(obs, result, poses0, options: ScreeningOptions) -> dict:
    """The adjusted network's health: what is wrong with it, if anything (empty 'problems')."""
    stats = group_statistics(obs, result, options)
    shift, turn = pose_moves(result, poses0)
    problems = []
    if not result.converged:
        problems.append(f"the adjustment did not converge in {result.iterations} iterations")
    low, high = options.variance_factor_range
    vf = float(result.variance_factor)
    if not (low <= vf <= high):
        problems.append(f"variance factor σ̂0² = {vf:.3g} outside {low:g}…{high:g} (the a-priori σ or "
                        "the model do not fit the data)")
    # a registration on factory-table points can be off by a metre (a direction its planes fix
    # weakly) and the adjustment then rightly moves the scan: only moves well beyond that count
    moved = np.flatnonzero((shift > SCREEN_POSE_SHIFT_M) | (turn > SCREEN_POSE_TURN_DEG))
    for j in moved:
        problems.append(f"scan {obs.scans[j].name} moved {shift[j]:.2f} m / {turn[j]:.2f}° from its registration")
    n_bad = int(np.count_nonzero(stats["bad"]))
    if n_bad:
        problems.append(f"{n_bad} scan-plane group(s) fail the misclosure tests")
    for label, misfit, sigmas in baseline_misfits(obs, result):
        if abs(sigmas) > options.baseline_sigmas and abs(misfit) > options.baseline_misfit_m:
            problems.append(f"the adjusted network misses the surveyed distance {label} by {misfit * 1000:+.1f} mm "
                            f"({sigmas:+.0f}σ): wrong plane associations distort it, or the survey is wrong")
    moving = motion_during_scans(obs, result, options)
    for j, drift in moving.items():
        problems.append(f"scan {obs.scans[j].name}: its planes move between revolutions by up to "
                        f"{drift * 1000:.0f} mm (the sensor moved during the scan)")
    flat = planarity(obs, result, options)
    folded = np.flatnonzero(flat["bad_share"] > options.cell_fraction)
    if len(folded):
        problems.append(f"{len(folded)} plane(s) are not planar")
    return {"problems": problems, "groups": stats, "shift_m": shift, "turn_deg": turn, "moved": moved,
            "variance_factor": vf, "planarity": flat, "folded": folded, "moving": moving}


def choose_removals(obs, plane_ids, health, options: ScreeningOptions) -> tuple:
    """What to take out of an unhealthy network: (scans to drop, (scan, plane) groups to unlabel,
    planes to drop, [Removal]). Worst first; whole planes or scans only where most of their groups
    are inconsistent, or a scan moved far."""
    stats = health["groups"]
    bad, present, t = stats["bad"], stats["present"], np.nan_to_num(stats["t"])
    S, P = bad.shape
    removals = []
    per_scan = bad.sum(axis=1) / np.maximum(present.sum(axis=1), 1)
    per_plane = bad.sum(axis=0) / np.maximum(present.sum(axis=0), 1)
    drop_scans = set(int(j) for j in np.flatnonzero((per_scan > options.scan_fraction) & (bad.sum(axis=1) >= 2)))
    for j in health["moved"]:
        drop_scans.add(int(j))
    for j in sorted(drop_scans):
        why = []
        if bad[j].any():
            why.append(f"inconsistent on {int(bad[j].sum())} of its {int(present[j].sum())} planes")
        if j in set(int(x) for x in health["moved"]):
            why.append(f"moved {health['shift_m'][j]:.2f} m / {health['turn_deg'][j]:.2f}° from its registration")
        removals.append(Removal("scan", obs.scans[j].name, None, "; ".join(why) + " (a moving or blundered "
                                "scan, another sensor, or a field-book error)"))
    alive = np.array([j not in drop_scans for j in range(S)])
    drop_planes = set(int(k) for k in np.flatnonzero((per_plane > options.plane_fraction)
                                                     & (bad[alive].sum(axis=0) >= 2)))
    for k in sorted(drop_planes):
        removals.append(Removal("plane", None, int(plane_ids[k]),
                                f"inconsistent in {int(bad[:, k].sum())} of the {int(present[:, k].sum())} scans "
                                "that see it (not one plane: parallel surfaces joined, or not planar)"))
    flat = health["planarity"]
    for k in health["folded"]:
        if int(k) in drop_planes:
            continue
        removals.append(Removal("split", None, int(plane_ids[k]),
                                f"not planar: {100 * flat['bad_share'][k]:.0f} % of its cells (≤ {options.cell_m:g} m) are "
                                f"off the adjusted plane, by up to {1000 * flat['worst_m'][k]:.0f} mm (a fold, or "
                                "surfaces of different slope joined): split into planar parts"))
    groups = []
    drop_planes_sorted = sorted(drop_planes)
    cand = bad & alive[:, None]
    cand[:, drop_planes_sorted] = False
    for j, k in zip(*np.nonzero(cand)):
        groups.append((float(t[j, k]), int(j), int(k)))
    groups.sort(reverse=True)
    # one association per plane per round, worst first: a wrong one biases the others' misclosures
    seen_planes = set()
    chosen = []
    for _, j, k in groups:
        if k in seen_planes:
            continue
        seen_planes.add(k)
        chosen.append((j, k))
        removals.append(Removal("association", obs.scans[j].name, int(plane_ids[k]),
                                f"mean misclosure {stats['mean_m'][j, k] * 1000:+.1f} mm, σ {stats['spread_m'][j, k] * 1000:.1f} mm "
                                f"over {int(stats['count'][j, k])} returns (network σ {stats['sigma_m'] * 1000:.1f} mm)"))
    return sorted(drop_scans), chosen, drop_planes_sorted, removals


def drop_from_network(obs, poses0, plane_ids, scans, groups, planes):
    """The network without the given scans, (scan, plane) associations and planes; planes that
    lose their support are removed and renumbered. Returns (obs, poses0, plane_ids, scan_index)
    with scan_index mapping old scan numbers to new ones (−1: dropped)."""
    keep = np.ones(len(obs), bool)
    P = len(plane_ids)
    if groups:
        key = obs.scan * P + obs.plane
        keep &= ~np.isin(key, [j * P + k for j, k in groups])
    if planes:
        keep &= ~np.isin(obs.plane, planes)
    scan_index = np.arange(len(obs.scans))
    if scans:
        keep &= ~np.isin(obs.scan, scans)
        alive = ~np.isin(np.arange(len(obs.scans)), scans)
        scan_index = np.where(alive, np.cumsum(alive) - 1, -1)
    out = obs.subset(keep)
    if scans:
        out.scan = scan_index[out.scan]
        out.scans = [s for j, s in enumerate(obs.scans) if scan_index[j] >= 0]
        poses0 = poses0[scan_index >= 0]
    out, plane_ids = _renumber_planes(out, plane_ids)
    return out, poses0, plane_ids, scan_index


# ----------------------------------------------------------------------------- the whole job

def weak_geometry(obs, result, poses0) -> list:
    """Warnings for a converged but weakly determined solution: large σ, or a scan that moved far
    from its plane registration (a direction its usable planes do not fix)."""
    from .report import parse_parameter_names
    out = []
    sigma = np.sqrt(np.clip(np.diag(np.asarray(result.covariance, dtype=np.float64)), 0, None))
    parsed = parse_parameter_names(result.parameter_names)
    worst = {}
    for row, (kind, entity, param) in enumerate(parsed):
        limit = WEAK_SIGMA.get(param)
        if kind and limit and sigma[row] > limit and sigma[row] / limit > worst.get((kind, param), (0, 0))[0]:
            worst[(kind, param)] = (sigma[row] / limit, entity, sigma[row])
    for (kind, param), (_, entity, value) in sorted(worst.items()):
        name = obs.scans[entity].name if kind == "scan" and entity < len(obs.scans) else f"{kind} {entity}"
        shown = f"{math.degrees(value):.3g}°" if param.endswith("_rad") else f"{value:.3g}"
        count = sum(1 for r, (k, e, p) in enumerate(parsed) if k == kind and p == param and sigma[r] > WEAK_SIGMA[param])
        out.append(f"{param} weakly determined: σ up to {shown} ({name}; {count} {kind}(s) above "
                   f"{WEAK_SIGMA[param]:.3g}{' rad' if param.endswith('_rad') else ''})")
    shift, turn = pose_moves(result, poses0)
    for j in np.flatnonzero((shift > MAX_POSE_SHIFT_M) | (turn > MAX_POSE_TURN_DEG)):
        out.append(f"scan {obs.scans[j].name} moved {shift[j]:.2f} m / {turn[j]:.2f}° from its plane registration: "
                   "its usable planes may not fix its pose")
    wraps = np.zeros(len(obs.scans), np.int64)
    np.maximum.at(wraps, obs.scan, revolution_index(obs))
    short = [scan.name for j, scan in enumerate(obs.scans) if wraps[j] < 2]
    if short:
        out.append(f"{len(short)} scan(s) hold less than two revolutions ({', '.join(short[:4])}"
                   f"{' …' if len(short) > 4 else ''}): a sensor that moved during them cannot be told "
                   "from a static one; capture a few seconds per scan")
    return out


def calibrate_job(job, factory: CalibrationTable, options: Optional[PipelineOptions] = None,
                  prior: Optional[np.ndarray] = None, progress: Optional[Callable[[str], None]] = None
                  ) -> CalibrationOutcome:
    """Extract (if asked) → initialise → adjust → reselect → screen → adjust, on a loaded job
    (beamcal.manifest.load_job; without labels for extraction). Raises PipelineError when no
    consistent network can be had; a network that is still not converged after the screening is
    returned with ``ok`` False and ``error`` saying why (the caller writes its report, no table)."""
    opt = options or PipelineOptions()
    say = progress or (lambda message: None)
    if prior is None:
        prior = manifest_io.prior_poses(job.manifest)
    obs = job.observations
    if len(obs) and int(obs.laser.max()) >= factory.laser_count:
        raise PipelineInputError(f"laser {int(obs.laser.max())} in the scans but the factory table has "
                            f"{factory.laser_count} lasers")
    extraction = candidates = None
    if opt.extract:
        extraction, candidates = extract(job, factory, prior, job.manifest, opt.min_planar_points, say)
        obs = job.observations
        # the extraction's registered poses (coarse registration, then plane registration) are a
        # better start than the field book's
        prior = extraction.pop("_poses")
    plane_ids = np.asarray(job.plane_ids)
    say(f"{len(obs)} labelled points on {len(plane_ids)} planes in {len(obs.scans)} scans")
    start_table = factory.as_eq1() if factory.model != "eq1" else factory.copy()
    # the extraction's poses are coarse-registered (decimetres): a registration far from them is wrong
    obs, plane_ids, poses0, planes0, rms, dropped = initialise(
        obs, plane_ids, start_table, factory, prior, opt, say,
        max_shift_m=manifest_io.MAX_REGISTRATION_SHIFT_M if opt.extract else None)
    adj_opt = opt.adjustment
    network = {"candidates": candidates, "rms": rms}

    def follow(index):
        """Scans removed from the network: the candidates and registration RMS follow."""
        if np.all(index == np.arange(len(index))):
            return
        network["rms"] = network["rms"][index >= 0]
        pool = network["candidates"]
        if pool is not None:
            pool = pool.subset(index[pool.scan] >= 0)
            pool.scan = index[pool.scan]
            pool.scans = list(obs.scans)
            network["candidates"] = pool

    obs, plane_ids, poses0, _, removals, index = drop_thin_scans(
        obs, plane_ids, poses0, network["rms"], 3, adj_opt.min_points_per_plane, say)
    follow(index)
    # extracted labels are selected again with the first solution and adjusted once more: the first
    # solution need not be the full points' (the coarse subsample's is as good for the selection)
    reselecting = candidates is not None and opt.reselect_passes > 0
    first = (dataclasses.replace(opt, adjustment=dataclasses.replace(adj_opt, preliminary=True))
             if reselecting else opt)
    result, obs, poses0, plane_ids, planes0, index = adjust_dropping(obs, start_table, poses0, plane_ids, first,
                                                                     removals, say)
    follow(index)
    for clean_pass in range(opt.reselect_passes if candidates is not None else 0):
        if not result.converged:
            break
        # the extracted labels were selected on distances with the factory table: they hold
        # returns of neighbouring surfaces that its errors hid, and their residuals are truncated
        # unevenly (a biased selection). Select again among all candidates of the extracted
        # planes, symmetrically about the adjusted planes with the adjusted table, and adjust again.
        before = len(obs)
        obs, plane_ids, counts = reselect(network["candidates"], plane_ids, result, obs,
                                          opt.screening.group_spread_ratio)
        extraction.setdefault("reselected_points", []).append(counts["reselected"])
        extraction.setdefault("clean_limit_m", []).append(counts["limit_m"])
        spread = counts["group_limits_m"] or (counts["limit_m"],) * 3
        say(f"extracted planes, pass {clean_pass + 1}/{opt.reselect_passes}: {counts['reselected']} of "
            f"{counts['candidates']} candidate returns within {CLEAN_SIGMAS:g} robust σ of their scan's returns on "
            f"their adjusted plane ({spread[0] * 1000:.1f} / {spread[1] * 1000:.1f} / {spread[2] * 1000:.1f} mm "
            f"min / median / max; were {before}); adjusting again")
        planes0 = initial_planes(obs, start_table, poses0)
        if not opt.strict_planes:
            obs, plane_ids, planes0, more = drop_weak_planes(
                obs, plane_ids, planes0, start_table, poses0, adj_opt.max_incidence_deg, adj_opt.min_points_per_plane,
                say)
            dropped += more
        result, obs, poses0, plane_ids, planes0, index = adjust_dropping(obs, start_table, poses0, plane_ids, opt,
                                                                         removals, say,
                                                                         warm=(result.table, result.poses),
                                                                         dropped=dropped)
        follow(index)

    split_done = set()
    hinge_tested = set()
    step_tested = set()

    def screened():
        """assess(), without asking again to split planes that were split once already (a part
        that still fails is left to the other tests: its misclosures are what they are)."""
        health = assess(obs, result, poses0, opt.screening)
        folded = [k for k in health["folded"] if int(plane_ids[k]) not in split_done]
        if len(folded) != len(health["folded"]):
            health["folded"] = np.asarray(folded, dtype=np.int64)
            health["problems"] = [p for p in health["problems"] if "not planar" not in p]
            if folded:
                health["problems"].append(f"{len(folded)} plane(s) are not planar")
        health["hinges"] = {}
        if opt.screening.enabled and result.converged:
            share = np.bincount(obs.plane[obs.plane >= 0], minlength=len(plane_ids)) / max(len(obs), 1)
            for k in np.flatnonzero(share >= opt.screening.hinge_min_share):
                if int(plane_ids[k]) in hinge_tested:
                    continue
                hinge_tested.add(int(plane_ids[k]))
                hinge = hinge_test(obs, result, int(k), opt.screening)
                if hinge is not None:
                    say(f"fold test of plane {int(plane_ids[k])} ({100 * share[k]:.0f} % of the returns): a fold "
                        f"explains {100 * hinge['gain']:.1f} % of its centred misclosures, slope change "
                        f"{1000 * math.degrees(2 * abs(hinge['slope_rad'])):.0f} mdeg"
                        + (" — split" if hinge["found"] else " (no fold)"))
                if hinge is not None and hinge["found"]:
                    health["hinges"][int(k)] = hinge
            if health["hinges"]:
                health["problems"].append(f"{len(health['hinges'])} plane(s) are folded along a line")
        health["steps"] = {}
        if opt.screening.enabled and result.converged and not health["hinges"]:
            used = np.bincount(obs.plane[obs.plane >= 0], minlength=len(plane_ids))
            for k in np.flatnonzero(used >= opt.screening.step_min_points):
                if int(plane_ids[k]) in step_tested:
                    continue
                step_tested.add(int(plane_ids[k]))
                step = step_test(obs, result, int(k), opt.screening)
                if step is not None and step["found"]:
                    say(f"step test of plane {int(plane_ids[k])}: a step of {1000 * abs(step['step_m']):.0f} mm "
                        f"explains {100 * step['gain']:.0f} % of its misclosures — "
                        + ("split" if opt.screening.step_split else "dropped"))
                    health["steps"][int(k)] = step
            if health["steps"]:
                health["problems"].append(f"{len(health['steps'])} plane(s) are two surfaces a step apart")
        return health

    def split_at_hinges(hinges):
        """The round's work when planes are folded: split them (nothing else, since a fold bends the
        lasers and so every other test's misclosures) and return the removals that say so."""
        nonlocal obs, plane_ids
        found = [Removal("split", None, int(plane_ids[k]),
                         f"folded along a line: two planes of slightly different slope joined (the fold explains "
                         f"{100 * h['gain']:.1f} % of its misclosures once each laser's offset and each scan's tilt "
                         f"are removed; slope change {1000 * math.degrees(2 * abs(h['slope_rad'])):.0f} mdeg, "
                         f"{100 * np.mean(h['side']):.0f} % of its returns beyond the line): split in two")
                 for k, h in sorted(hinges.items())]
        obs, plane_ids = split_hinged(obs, plane_ids, hinges)
        return found

    def split_at_steps(steps):
        """Like split_at_hinges, for planes that are two parallel surfaces a step apart."""
        nonlocal obs, plane_ids
        found = [Removal("split", None, int(plane_ids[k]),
                         f"two parallel surfaces a step apart joined (a step of {1000 * abs(h['step_m']):.0f} mm "
                         f"across a line explains {100 * h['gain']:.0f} % of its misclosures; "
                         f"{100 * np.mean(h['side']):.0f} % of its returns beyond the line): split in two, "
                         f"the {int(np.count_nonzero(~h['clear']))} returns at the step dropped")
                 for k, h in sorted(steps.items())]
        obs, plane_ids = split_stepped(obs, plane_ids, steps)
        return found

    health = screened()
    rounds = 0
    while opt.screening.enabled and health["problems"] and rounds < opt.screening.max_rounds:
        rounds += 1
        say(f"screening round {rounds}: " + "; ".join(health["problems"]))
        warm_table, warm_poses = result.table, result.poses
        if health["hinges"]:
            scans, groups, planes, found = [], [], [], split_at_hinges(health["hinges"])
            health["folded"] = np.zeros(0, np.int64)
        elif health["steps"] and opt.screening.step_split:
            scans, groups, planes, found = [], [], [], split_at_steps(health["steps"])
            health["folded"] = np.zeros(0, np.int64)
        elif health["steps"]:
            # a joined pair is dropped, not split: what else the extraction joined there (a car's
            # glass, its bonnet) is unknown, and its parts bent the same lasers (yard seed 1)
            scans, groups, planes = [], [], sorted(health["steps"])
            found = [Removal("plane", None, int(plane_ids[k]),
                             f"two parallel surfaces a step apart joined (a step of {1000 * abs(h['step_m']):.0f} mm "
                             f"across a line explains {100 * h['gain']:.0f} % of its misclosures)")
                     for k, h in sorted(health["steps"].items())]
            health["folded"] = np.zeros(0, np.int64)
        else:
            scans, groups, planes, found = choose_removals(obs, plane_ids, health, opt.screening)
        previous_ids = np.asarray(plane_ids).copy()
        if not found:
            say("screening: no inconsistent scan, plane or association found to remove")
            break
        for removal in found:
            say(f"  removed {removal.text()}")
        removals += found
        folded_ids = [int(plane_ids[k]) for k in health["folded"] if k not in planes]
        split_done.update(folded_ids)
        obs, poses0, plane_ids, index = drop_from_network(obs, poses0, plane_ids, scans, groups, planes)
        follow(index)
        warm_poses = warm_poses[index >= 0]
        if folded_ids:
            # the adjusted poses and planes of the scans and planes that remain, for the split
            kept = index >= 0
            where = {int(i): k for k, i in enumerate(plane_ids)}
            folded = [where[i] for i in folded_ids if i in where]
            old_planes = {int(i): k for k, i in enumerate(previous_ids)}
            view = dataclasses.replace(result, poses=result.poses[kept],
                                       planes=result.planes[[old_planes[int(i)] for i in plane_ids]],
                                       misclosure_after_m=adjustment_mod.misclosures(
                                           obs, result.table, result.poses[kept],
                                           result.planes[[old_planes[int(i)] for i in plane_ids]]))
            obs, plane_ids = split_folded(obs, view, plane_ids, folded, opt.screening)
        if len(obs.scans) < 2:
            raise PipelineError(_no_network_message(removals, job))
        planes0 = initial_planes(obs, start_table, poses0)
        obs, plane_ids, planes0, more = drop_weak_planes(
            obs, plane_ids, planes0, start_table, poses0, adj_opt.max_incidence_deg, adj_opt.min_points_per_plane,
            say)
        dropped += more
        obs, plane_ids, poses0, _, more_removals, index = drop_thin_scans(
            obs, plane_ids, poses0, network["rms"], 3, adj_opt.min_points_per_plane, say)
        follow(index)
        warm_poses = warm_poses[index >= 0]
        removals += more_removals
        try:
            result, obs, poses0, plane_ids, planes0, index = adjust_dropping(obs, start_table, poses0, plane_ids,
                                                                             opt, removals, say,
                                                                             warm=(warm_table, warm_poses),
                                                                             dropped=dropped)
        except PipelineError as error:
            raise PipelineError(f"{error}. {_no_network_message(removals, job)}") from None
        follow(index)
        health = screened()
    rms = network["rms"]
    error = None
    removed_text = (f" after {rounds} screening round(s) (removed: " + "; ".join(r.text() for r in removals) + ")"
                    if removals else "")
    if not result.converged:
        error = (f"the adjustment did not converge after {result.iterations} iterations{removed_text}. "
                 + _capture_advice(health, obs))
    elif opt.screening.enabled and health["problems"]:
        # a network the screening could not mend: its table would be wrong without saying so
        severe = [p for p in health["problems"]
                  if "scan-plane group" not in p and "not planar" not in p and "a step apart" not in p]
        if severe:
            error = ("the adjusted network is not consistent" + removed_text + ": " + "; ".join(severe)
                     + ". " + _capture_advice(health, obs)
                     + " If the a-priori σ do not describe this sensor, --variance-components estimates them.")
    summary_health = {"problems": health["problems"], "network_sigma_m": health["groups"]["sigma_m"],
                      "groups_failing": int(np.count_nonzero(health["groups"]["bad"])),
                      "screening_rounds": rounds,
                      "max_pose_shift_m": float(np.max(health["shift_m"])) if len(health["shift_m"]) else 0.0,
                      "max_pose_turn_deg": float(np.max(health["turn_deg"])) if len(health["turn_deg"]) else 0.0,
                      "scans_used": [s.name for s in obs.scans],
                      "scans_removed": [r.scan for r in removals if r.kind == "scan"]}
    return CalibrationOutcome(result=result, observations=obs, plane_ids=plane_ids, initial_table=start_table,
                              initial_poses=poses0, registration_rms_m=rms, dropped_planes=dropped,
                              removals=removals, extraction=extraction,
                              warnings=weak_geometry(obs, result, poses0), health=summary_health, error=error)


def _capture_advice(health, obs) -> str:
    moved = [obs.scans[j].name for j in health["moved"]]
    if moved:
        return (f"Scans {', '.join(moved)} are not fixed by their planes: check their station, azimuth and tilt "
                "in the field book, and capture them again with at least three large, differently oriented "
                "planes in view that other scans see too.")
    return ("Check the field book (stations, azimuths, tilts, baselines) and that every scan is static and "
            "from this sensor; capture more scans of large planes (floor or ground, walls in two directions, "
            "a ceiling or sloped surface) from several stations and tilts.")


def _no_network_message(removals, job) -> str:
    scans = [r.scan for r in removals if r.kind == "scan"]
    removed = "; ".join(r.text() for r in removals) or "nothing"
    return (f"no consistent network remains after the screening removed: {removed}. "
            + (f"Capture scans {', '.join(scans)} again (static, this sensor, field book checked), "
               if scans else "Capture ")
            + "more scans of large planes (floor or ground, walls in two directions, a ceiling or slope) "
              "from several stations and tilts, each seeing at least three planes that other scans see.")
