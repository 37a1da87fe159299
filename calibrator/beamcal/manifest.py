"""The input of a calibration job: manifest.yaml (or a list of pcaps), the scans, plane labels,
and rough initial poses.

manifest.yaml (paths relative to the manifest's directory)::

    sensor: hdl64e_s2                  # optional
    stations:                          # optional approximate positions [m] in the site frame
      S1: {x_m: 0.0, y_m: 0.0, z_m: 1.8}     # or [x, y, z]
    scans:
      - name: S1_az000_tilt00          # optional, default: the pcap's stem
        pcap: scans/S1_az000_tilt00.pcap
        station: S1
        azimuth_deg: 0                 # approximate heading (κ) of the scanner
        tilt_deg: 0                    # approximate tilt (ω)
    baselines:                         # measured distances between stations (scale datum)
      - {station_a: S1, station_b: S2, distance_m: 12.345, sigma_m: 0.002}
    labels: labels                     # optional directory of per-point plane labels

Plane labels, one file per scan in the labels directory, named after the scan (or the pcap stem):
``NAME.npy`` (int plane id per decoded return, wire order, -1 = none) or ``NAME.npz`` with
``plane`` and optionally ``packet``, ``block``, ``position`` (then joined on those keys).

Every error is a ManifestError naming the scan (and the file).
"""
from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from typing import Callable, Optional, Sequence

import numpy as np

from . import geometry, model
from .observations import Baseline, Observations, ScanInfo, thin_per_group

MIN_PLANAR_POINTS = 200       # per scan, after labelling
MIN_POINTS_PER_PLANE_FIT = 30
REGISTRATION_POINTS_PER_GROUP = 20000
#: with a prior from the coarse registration (beamcal.segmentation, good to decimetres in the
#: field book's frame), a registration that moves a scan farther than this keeps the prior
#: position; a field book's prior is not clamped (scan 0's heading error turns the whole frame)
MAX_REGISTRATION_SHIFT_M = 1.0
REFINE_ROUNDS = 0    # re-registration rounds on all scans' planes (measured: no gain with factory tables)


class ManifestError(ValueError):
    """Bad job input; the message names the scan and the file."""


@dataclasses.dataclass
class Manifest:
    path: Optional[pathlib.Path]
    scans: list                    # [ScanInfo] with absolute pcap paths
    baselines: list                # [Baseline]
    stations: dict                 # name -> (3,) approximate position [m] (may be empty)
    labels_dir: Optional[pathlib.Path]
    truth_path: Optional[pathlib.Path] = None
    raw: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class ScanLoad:
    """Per-scan loading counts (printed as progress and shown in the report)."""
    name: str
    packets: int
    valid_packets: int
    rejected: dict
    returns: int
    labelled: int
    planes: int


@dataclasses.dataclass
class Job:
    manifest: Manifest
    observations: Observations
    loads: list                    # [ScanLoad]
    plane_ids: np.ndarray          # original label of plane index k (labels are renumbered 0..P-1)


# ----------------------------------------------------------------------------- manifest

def _float(value, what: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ManifestError(f"{what}: {value!r} is not a number") from None
    if not math.isfinite(out):
        raise ManifestError(f"{what}: {value!r} is not finite")
    return out


def _position(value, what: str) -> np.ndarray:
    if isinstance(value, dict):
        keys = [k for k in (("x_m", "y_m", "z_m"), ("x", "y", "z")) if all(c in value for c in k)]
        if not keys:
            raise ManifestError(f"{what}: expected x_m, y_m, z_m")
        value = [value[c] for c in keys[0]]
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ManifestError(f"{what}: expected three coordinates [m], got {value!r}")
    return np.array([_float(v, what) for v in value])


def read_manifest(path) -> Manifest:
    """Read and validate manifest.yaml (structure only; pcaps are opened by load_job)."""
    import yaml
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ManifestError(f"manifest {path}: cannot read: {error.strerror or error}") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ManifestError(f"manifest {path}: not valid YAML: {error}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("scans"), list) or not raw["scans"]:
        raise ManifestError(f"manifest {path}: expected a mapping with a non-empty list 'scans'")
    base = path.parent
    stations = {}
    for name, value in (raw.get("stations") or {}).items():
        if isinstance(value, dict) and "position_m" in value:
            value = value["position_m"]
        stations[str(name)] = _position(value, f"manifest {path}: station {name}")
    scans, seen = [], set()
    for k, entry in enumerate(raw["scans"]):
        if not isinstance(entry, dict) or not entry.get("pcap"):
            raise ManifestError(f"manifest {path}: scan #{k + 1}: needs at least a 'pcap' path")
        pcap = pathlib.Path(str(entry["pcap"]))
        pcap = pcap if pcap.is_absolute() else base / pcap
        name = str(entry.get("name") or pcap.stem)
        if name in seen:
            raise ManifestError(f"manifest {path}: scan {name}: name used twice")
        seen.add(name)
        what = f"manifest {path}: scan {name}"
        station = str(entry.get("station", name))
        info = ScanInfo(name=name, pcap=str(pcap), station=station,
                        azimuth_deg=_float(entry.get("azimuth_deg", 0.0), f"{what}: azimuth_deg"),
                        tilt_deg=_float(entry.get("tilt_deg", 0.0), f"{what}: tilt_deg"))
        if "position_m" in entry and station not in stations:
            stations[station] = _position(entry["position_m"], f"{what}: position_m")
        scans.append(info)
    station_names = {s.station for s in scans}
    baselines = []
    for k, entry in enumerate(raw.get("baselines") or []):
        what = f"manifest {path}: baseline #{k + 1}"
        if not isinstance(entry, dict):
            raise ManifestError(f"{what}: expected a mapping")
        pair = entry.get("stations") or [entry.get("station_a", entry.get("from")),
                                         entry.get("station_b", entry.get("to"))]
        if len(pair) != 2 or None in pair:
            raise ManifestError(f"{what}: needs two stations (station_a, station_b)")
        a, b = str(pair[0]), str(pair[1])
        for s in (a, b):
            if s not in station_names:
                raise ManifestError(f"{what}: station {s} has no scan in this manifest")
        distance = _float(entry.get("distance_m"), f"{what}: distance_m")
        sigma = _float(entry.get("sigma_m", 0.001), f"{what}: sigma_m")
        if distance <= 0 or sigma <= 0:
            raise ManifestError(f"{what}: distance_m and sigma_m must be positive")
        baselines.append(Baseline(a, b, distance, sigma))
    labels = raw.get("labels")
    labels_dir = None
    if labels:
        labels_dir = pathlib.Path(str(labels))
        labels_dir = labels_dir if labels_dir.is_absolute() else base / labels_dir
    names = ["truth.json", "truth.yaml"]
    if isinstance(raw.get("truth"), dict):      # the simulator names its truth files
        names = [str(v) for v in raw["truth"].values()] + names
    truth = next((base / n for n in names if (base / n).exists()), None)
    return Manifest(path=path, scans=scans, baselines=baselines, stations=stations,
                    labels_dir=labels_dir, truth_path=truth, raw=raw)


def manifest_from_pcaps(paths: Sequence) -> Manifest:
    """A job from bare pcaps: one station per scan, no prior orientation, no baseline."""
    scans = []
    for p in paths:
        p = pathlib.Path(p)
        scans.append(ScanInfo(name=p.stem, pcap=str(p), station=p.stem))
    names = [s.name for s in scans]
    if len(set(names)) != len(names):
        raise ManifestError("two pcaps have the same file name; use a manifest to name the scans")
    return Manifest(path=None, scans=scans, baselines=[], stations={}, labels_dir=None)


def read_inputs(inputs: Sequence) -> Manifest:
    """One manifest.yaml/.yml, or one or more pcap/pcapng files."""
    inputs = [pathlib.Path(p) for p in inputs]
    if not inputs:
        raise ManifestError("no input: give a manifest.yaml or pcap files")
    if len(inputs) == 1 and inputs[0].suffix.lower() in (".yaml", ".yml"):
        return read_manifest(inputs[0])
    bad = [p for p in inputs if p.suffix.lower() in (".yaml", ".yml")]
    if bad:
        raise ManifestError(f"{bad[0]}: give either one manifest or pcap files, not both")
    return manifest_from_pcaps(inputs)


# ----------------------------------------------------------------------------- scans

def read_scan(info: ScanInfo):
    """Decode one scan's pcap; returns beamcal.packets.DecodedPoints. Errors name the scan."""
    from . import packets, pcap
    path = pathlib.Path(info.pcap)
    if not path.exists():
        raise ManifestError(f"scan {info.name}: pcap {path} does not exist")
    if not os.access(path, os.R_OK) or path.is_dir():
        raise ManifestError(f"scan {info.name}: pcap {path} is not a readable file")
    try:
        captured = pcap.read_udp_payloads(path)
    except (pcap.PcapError, OSError) as error:
        raise ManifestError(f"scan {info.name}: {error}") from None
    if not captured.payloads:
        try:
            others = pcap.read_udp_payloads(path, port=None)
            extra = f" ({len(others.payloads)} UDP datagrams to other ports)" if others.payloads else \
                " (no UDP datagrams at all)"
        except (pcap.PcapError, OSError):
            extra = ""
        raise ManifestError(f"scan {info.name}: {path} has no datagrams to the HDL-64E S2 data port "
                            f"{pcap.DATA_PORT}{extra}")
    decoded = packets.decode_packets(captured.payloads)
    valid = int(np.count_nonzero(decoded.valid_packets))
    if valid == 0:
        reasons = ", ".join(f"{k} {v}" for k, v in decoded.rejected.items() if v)
        raise ManifestError(f"scan {info.name}: {path} holds no valid HDL-64E S2 data packets "
                            f"({decoded.packet_count} datagrams rejected: {reasons}) — a capture of "
                            "another sensor model?")
    return decoded


def read_labels(info: ScanInfo, labels_dir: pathlib.Path, decoded) -> np.ndarray:
    """(len(decoded),) plane labels of one scan (-1 = none)."""
    candidates = [labels_dir / f"{stem}{ext}" for stem in (info.name, pathlib.Path(info.pcap).stem)
                  for ext in (".npz", ".npy")]
    found = next((p for p in candidates if p.exists()), None)
    if found is None:
        raise ManifestError(f"scan {info.name}: no plane labels in {labels_dir} "
                            f"(looked for {', '.join(p.name for p in candidates[:2])})")
    try:
        data = np.load(found, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise ManifestError(f"scan {info.name}: labels {found}: cannot read: {error}") from None
    n = len(decoded)
    if isinstance(data, np.ndarray):
        plane, keys = data, None
    else:
        with data:
            if "plane" not in data.files:
                raise ManifestError(f"scan {info.name}: labels {found}: no array 'plane' "
                                    f"(has {', '.join(data.files)})")
            plane = data["plane"]
            keys = {k: data[k] for k in ("packet", "block", "position") if k in data.files}
    plane = np.asarray(plane).reshape(-1)
    if not np.issubdtype(plane.dtype, np.integer):
        raise ManifestError(f"scan {info.name}: labels {found}: plane ids must be integers, not {plane.dtype}")
    if keys is not None and len(keys) == 3:
        return _join_labels(info, found, decoded, plane, keys)
    if len(plane) != n:
        raise ManifestError(f"scan {info.name}: labels {found} has {len(plane)} entries but the pcap "
                            f"decodes to {n} returns (labels from another capture?)")
    return plane.astype(np.int64)


def _join_labels(info, found, decoded, plane, keys) -> np.ndarray:
    def key(p, b, j):
        return (np.asarray(p, np.int64) * 12 + np.asarray(b, np.int64)) * 32 + np.asarray(j, np.int64)
    label_key = key(keys["packet"], keys["block"], keys["position"])
    if len(label_key) != len(plane):
        raise ManifestError(f"scan {info.name}: labels {found}: packet/block/position/plane lengths differ")
    order = np.argsort(label_key, kind="stable")
    label_key, plane = label_key[order], plane[order]
    point_key = key(decoded.packet, decoded.block, decoded.position)
    at = np.searchsorted(label_key, point_key)
    at = np.clip(at, 0, max(len(label_key) - 1, 0))
    hit = (label_key[at] == point_key) if len(label_key) else np.zeros(len(point_key), bool)
    return np.where(hit, plane[at] if len(plane) else -1, -1).astype(np.int64)


def load_job(manifest: Manifest, labels_dir=None, *, min_planar_points: int = MIN_PLANAR_POINTS,
             keep_unlabelled: bool = False, without_labels: bool = False,
             progress: Optional[Callable[[str], None]] = None) -> Job:
    """Read every scan into one Observations (plane labels renumbered 0..P-1).

    without_labels: read no labels at all; every return is kept with plane −1 (for
    beamcal.segmentation, which labels them)."""
    say = progress or (lambda message: None)
    labels_dir = None if without_labels else (pathlib.Path(labels_dir) if labels_dir else manifest.labels_dir)
    if labels_dir is None and not without_labels:
        raise ManifestError("no plane labels: pass --labels DIR, or leave the labels out for "
                            "automatic plane extraction (calibrate.py run does that)")
    if labels_dir is not None and not labels_dir.is_dir():
        raise ManifestError(f"labels directory {labels_dir} does not exist")
    if without_labels:
        keep_unlabelled, min_planar_points = True, 0
    parts, loads = [], []
    for j, info in enumerate(manifest.scans):
        decoded = read_scan(info)
        plane = (np.full(len(decoded), -1, np.int64) if without_labels
                 else read_labels(info, labels_dir, decoded))
        labelled = plane >= 0
        planes_seen = np.unique(plane[labelled])
        load = ScanLoad(info.name, decoded.packet_count, int(np.count_nonzero(decoded.valid_packets)),
                        {k: v for k, v in decoded.rejected.items() if v}, len(decoded),
                        int(np.count_nonzero(labelled)), len(planes_seen))
        loads.append(load)
        rejected = f", rejected {load.rejected}" if load.rejected else ""
        say(f"  scan {j + 1}/{len(manifest.scans)} {info.name}: {load.valid_packets}/{load.packets} "
            f"packets{rejected}, {load.returns} returns"
            + ("" if without_labels else f", {load.labelled} on {load.planes} planes"))
        if load.labelled < min_planar_points:
            raise ManifestError(f"scan {info.name}: only {load.labelled} points on labelled planes "
                                f"(at least {min_planar_points} needed)")
        keep = np.ones(len(plane), bool) if keep_unlabelled else labelled
        parts.append(dict(scan=np.full(int(np.count_nonzero(keep)), j, dtype=np.int64),
                          laser=decoded.laser[keep].astype(np.int64),
                          range_m=decoded.range_m[keep],
                          encoder_rad=decoded.encoder_rad[keep],
                          plane=plane[keep],
                          intensity=decoded.intensity[keep]))
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    ids, inverse = np.unique(merged["plane"], return_inverse=True)
    negative = ids < 0
    plane_ids = ids[~negative]
    renumbered = inverse - int(np.count_nonzero(negative))
    merged["plane"] = np.where(merged["plane"] < 0, -1, renumbered).astype(np.int64)
    observations = Observations(scans=list(manifest.scans), baselines=list(manifest.baselines), **merged)
    return Job(manifest=manifest, observations=observations, loads=loads, plane_ids=plane_ids)


# ----------------------------------------------------------------------------- initial poses

def prior_poses(manifest: Manifest) -> np.ndarray:
    """(S, 6) poses from the manifest: ω = tilt, κ = azimuth, position of the station (0 if unknown)."""
    poses = np.zeros((len(manifest.scans), 6))
    for j, s in enumerate(manifest.scans):
        poses[j, 0] = math.radians(s.tilt_deg)
        poses[j, 2] = math.radians(s.azimuth_deg)
        poses[j, 3:] = manifest.stations.get(s.station, np.zeros(3))
    return poses


def _plane_fits(points: np.ndarray, group: np.ndarray, groups: int):
    """Least-squares planes of point groups: (normal (G,3), d (G,), count (G,), ok (G,))."""
    count = np.bincount(group, minlength=groups).astype(np.float64)
    mean = np.stack([np.bincount(group, points[:, a], groups) for a in range(3)], axis=1)
    mean /= np.maximum(count, 1)[:, None]
    centred = points - mean[group]
    cov = np.empty((groups, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(group, centred[:, a] * centred[:, b], groups)
    cov /= np.maximum(count, 1)[:, None, None]
    values, vectors = np.linalg.eigh(cov)
    normal = vectors[:, :, 0]
    d = -np.einsum("ij,ij->i", normal, mean)
    flip = d < 0           # orient towards the scanner (origin on the positive side)
    normal[flip] *= -1
    d[flip] *= -1
    # planar patch, not a line: the middle spread must be a decent fraction of a metre
    ok = (count >= MIN_POINTS_PER_PLANE_FIT) & (values[:, 1] > 0.05 ** 2) & \
        (values[:, 0] < 0.25 * values[:, 1])
    return normal, d, count, ok


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation R minimising Σ w |R a − b|²."""
    h = (a * w[:, None]).T @ b
    u, _, vt = np.linalg.svd(h)
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T)) or 1.0])
    return vt.T @ s @ u.T


def register_scans(observations: Observations, table: model.CalibrationTable,
                   prior: np.ndarray, progress: Optional[Callable[[str], None]] = None,
                   max_shift_m: Optional[float] = None):
    """Initial poses by plane-to-plane registration on the labelled planes.

    Scan 0 keeps its prior pose (it carries the datum); every other scan is rotated onto the
    plane normals already placed (Kabsch on the normals, sign-consistent because every fit is
    oriented towards its scanner; planes seen from opposite sides are detected and flipped), then
    shifted by least squares on the plane offsets, regularised towards the prior position in
    directions the planes do not fix. Returns (poses (S, 6), rms (S,) point-to-plane [m]).
    """
    say = progress or (lambda message: None)
    S = len(observations.scans)
    P = int(observations.plane.max()) + 1 if len(observations) else 0
    labelled = observations.plane >= 0
    group = np.where(labelled, observations.scan * P + observations.plane, S * P)
    # the fits and the RMS on about REGISTRATION_POINTS_PER_GROUP returns of each (scan, plane),
    # the weights from every return
    full_count = np.bincount(group, minlength=S * P + 1).astype(np.float64)
    observations = observations.subset(thin_per_group(np.where(labelled, group, -1), REGISTRATION_POINTS_PER_GROUP))
    labelled = observations.plane >= 0
    group = np.where(labelled, observations.scan * P + observations.plane, S * P)
    local = (model.eq1_points(table, observations.laser, observations.range_m, observations.encoder_rad)
             if table.model == "eq1" else
             model.factory_points(table, observations.laser, observations.range_m, observations.encoder_rad))
    normal, d, _, ok = _plane_fits(local, group, S * P + 1)
    count = full_count
    ok &= count >= MIN_POINTS_PER_PLANE_FIT
    normal, d, count, ok = (normal[:-1].reshape(S, P, 3), d[:-1].reshape(S, P), count[:-1].reshape(S, P),
                            ok[:-1].reshape(S, P))
    poses = np.array(prior, dtype=np.float64, copy=True)
    site_n = np.zeros((P, 3))
    site_d = np.zeros(P)
    site_w = np.zeros(P)

    def place(j):
        r = geometry.rotation_matrix(*poses[j, :3])
        t = poses[j, 3:]
        for k in np.flatnonzero(ok[j]):
            n = r @ normal[j, k]
            dd = d[j, k] - n @ t
            w = count[j, k]
            if site_w[k] == 0:
                site_n[k], site_d[k], site_w[k] = n, dd, w
            elif n @ site_n[k] > 0:
                total = site_w[k] + w
                site_n[k] = (site_n[k] * site_w[k] + n * w) / total
                site_n[k] /= np.linalg.norm(site_n[k])
                site_d[k] = (site_d[k] * site_w[k] + dd * w) / total
                site_w[k] = total

    def solve(j):
        """Pose of scan j on the site planes placed so far: (pose or None, planes used, weak)."""
        common = np.flatnonzero(ok[j] & (site_w > 0))
        if len(common) < 3:
            return None, len(common), False
        a, b = normal[j, common], site_n[common]
        w = np.sqrt(count[j, common])
        sign = np.ones(len(common))
        r = _kabsch(a, b, w)
        for _ in range(3):      # planes seen from the other side: flip and redo
            cos = np.einsum("ij,ij->i", (r @ (a * sign[:, None]).T).T, b)
            if not np.any(cos < 0):
                break
            sign = np.where(cos < 0, -sign, sign)
            r = _kabsch(a * sign[:, None], b, w)
        cos = np.einsum("ij,ij->i", (r @ (a * sign[:, None]).T).T, b)
        good = cos > math.cos(math.radians(15.0))
        if np.count_nonzero(good) < 3:
            return None, int(np.count_nonzero(good)), False
        if not np.all(good):
            r = _kabsch(a[good] * sign[good, None], b[good], w[good])
        nn = b[good]
        rhs = d[j, common][good] * sign[good] - site_d[common][good]
        ww = w[good]
        m = (nn * ww[:, None]).T @ nn
        eps = 1e-6 * max(np.trace(m), 1.0)
        t = np.linalg.solve(m + eps * np.eye(3), (nn * ww[:, None]).T @ rhs + eps * prior[j, 3:])
        angles = geometry.euler_from_matrix(r)   # stay on the manifest's branch (κ = 270°, not −90°)
        pose = np.r_[prior[j, :3] + (angles - prior[j, :3] + math.pi) % (2 * math.pi) - math.pi, t]
        singular = np.linalg.svd(nn * np.sqrt(ww)[:, None], compute_uv=False)
        return pose, int(np.count_nonzero(good)), bool(singular[-1] <= 1e-3 * singular[0])

    place(0)
    done = {0}
    while len(done) < S:   # greedy: the scan sharing most planes with those placed so far
        candidates = [(int(np.count_nonzero(ok[j] & (site_w > 0))), j) for j in range(S) if j not in done]
        _, j = max(candidates)
        name = observations.scans[j].name
        pose, used, weak = solve(j)
        if pose is None:
            say(f"  warning: scan {name} shares only {used} usable planes with the scans placed so "
                "far; keeping its manifest pose")
        elif max_shift_m is not None and np.linalg.norm(pose[3:] - prior[j, 3:]) > max_shift_m:
            # planes that fix a direction only weakly (or wrongly) can push a scan metres away;
            # the prior is good to a few decimetres, so such a shift is refused
            poses[j, :3] = pose[:3]
            say(f"  warning: scan {name}: the registration on {used} planes would move it "
                f"{np.linalg.norm(pose[3:] - prior[j, 3:]):.2f} m from its prior position; keeping that position")
        else:
            poses[j] = pose
            say(f"  registered {name} on {used} planes"
                + (" (position weakly fixed by its planes)" if weak else ""))
        place(j)
        done.add(j)
    for _ in range(REFINE_ROUNDS):   # re-register every scan on the planes of all the others
        site_n[:], site_d[:], site_w[:] = 0.0, 0.0, 0.0
        for j in range(S):
            place(j)
        new = poses.copy()
        for j in range(1, S):
            pose, _, _ = solve(j)
            if pose is not None:
                new[j] = pose
        poses = new
    site_n[:], site_d[:], site_w[:] = 0.0, 0.0, 0.0
    for j in range(S):
        place(j)
    rms = np.zeros(S)
    for j in range(S):
        sel = labelled & (observations.scan == j) & (site_w[np.maximum(observations.plane, 0)] > 0)
        site = geometry.transform(poses[j], local[sel])
        k = observations.plane[sel]
        dist = np.einsum("ij,ij->i", site, site_n[k]) + site_d[k]
        rms[j] = float(np.sqrt(np.mean(dist ** 2))) if len(dist) else math.nan
    return poses, rms
