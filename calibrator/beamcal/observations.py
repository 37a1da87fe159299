"""Plain-data containers passed between I/O, the simulator, the adjustment and the report.

The adjustment sees only these arrays, never pcaps: one row per laser return.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from .model import CalibrationTable


@dataclasses.dataclass
class ScanInfo:
    """One static scan (one pcap) as the manifest describes it (approximate values)."""
    name: str
    pcap: str = ""
    station: str = ""
    azimuth_deg: float = 0.0
    tilt_deg: float = 0.0


@dataclasses.dataclass
class Baseline:
    """A measured distance between two stations (taped / total station), for the scale datum."""
    station_a: str
    station_b: str
    distance_m: float
    sigma_m: float = 0.001


@dataclasses.dataclass
class Observations:
    """Laser returns of all scans. range_m is the raw range R (2 mm units × 0.002), encoder_rad
    the encoder angle ε of protocol/sensor-packet.md in radians."""
    scan: np.ndarray          # (N,) int, index into scans
    laser: np.ndarray         # (N,) int, 0..63
    range_m: np.ndarray       # (N,) float64
    encoder_rad: np.ndarray   # (N,) float64
    plane: np.ndarray         # (N,) int, plane label, -1 = none
    intensity: np.ndarray     # (N,) uint8
    scans: list               # [ScanInfo]
    baselines: list = dataclasses.field(default_factory=list)  # [Baseline]

    def __len__(self) -> int:
        return len(self.range_m)

    def subset(self, mask: np.ndarray) -> "Observations":
        pick = {f: getattr(self, f)[mask] for f in ("scan", "laser", "range_m", "encoder_rad", "plane", "intensity")}
        return Observations(scans=self.scans, baselines=self.baselines, **pick)


@dataclasses.dataclass
class AdjustmentResult:
    """Everything the report needs. Angles in radians, lengths in metres."""
    table: CalibrationTable            # adjusted, model eq1
    poses: np.ndarray                  # (S, 6) geometry.POSE_NAMES order
    planes: np.ndarray                 # (P, 4) unit normal n and d
    variance_factor: float             # a-posteriori σ̂0²
    redundancy: int                    # r = m − u + c (as the paper counts)
    counts: dict                       # {"m", "n", "u", "c", "r", ...}
    iterations: int
    converged: bool
    parameter_names: list              # names of covariance rows, e.g. "laser12.dist_offset_m", "scan3.omega_rad"
    covariance: np.ndarray             # (q, q) of the laser and pose parameters, scaled by σ̂0²
    correlation: np.ndarray            # (q, q)
    used: np.ndarray                   # (N,) bool, observation kept (incidence, robust rejection)
    weight: np.ndarray                 # (N,) final robust weight factor (1 = full)
    residual_range_m: np.ndarray       # (N,) v of the range observations (NaN where not used)
    residual_encoder_rad: np.ndarray   # (N,) v of the encoder observations
    misclosure_before_m: np.ndarray    # (N,) point-to-plane with the factory table, adjusted poses
    misclosure_after_m: np.ndarray     # (N,) point-to-plane with the adjusted table, same poses
    incidence_rad: np.ndarray          # (N,) incidence angle on its plane
    datum: str                         # description of the datum used
    datum_defects: list                # [str] null-space directions found numerically
    variance_components: Optional[dict] = None  # {"range_m": σ̂, "encoder_rad": σ̂} if estimated
    log: list = dataclasses.field(default_factory=list)  # per-iteration lines


def every_kth_per_group(key: np.ndarray, cap: int) -> np.ndarray:
    """Sorted positions into ``key`` that keep about ``cap`` elements of each group (equal keys):
    every k-th of a group, k = ⌈size / cap⌉, in the original order; smaller groups whole."""
    order = stable_argsort(key)
    sorted_key = key[order]
    start = np.r_[0, np.flatnonzero(sorted_key[1:] != sorted_key[:-1]) + 1] if len(key) else np.zeros(0, np.int64)
    size = np.diff(np.r_[start, len(key)])
    rank = np.arange(len(key)) - np.repeat(start, size)
    stride = np.repeat(np.maximum(1, -(-size // cap)), size)
    kept = np.zeros(len(key), bool)
    kept[order[rank % stride == 0]] = True
    return np.flatnonzero(kept)


def stable_argsort(key: np.ndarray) -> np.ndarray:
    """np.argsort(key, kind="stable") of integer keys; keys in 0 … 2³² − 1 by two 16-bit radix
    passes (numpy sorts 16-bit keys by radix: linear time, where int64 keys take a merge sort)."""
    key = np.asarray(key)
    if len(key) < 2 or key.dtype.kind not in "iu":
        return np.argsort(key, kind="stable")
    low, high = int(key.min()), int(key.max())
    if low < 0 or high >= 1 << 32:
        return np.argsort(key, kind="stable")
    order = np.argsort((key & 0xFFFF).astype(np.uint16), kind="stable")
    if high >= 1 << 16:
        order = order[np.argsort((key[order] >> 16).astype(np.uint16), kind="stable")]
    return order


def thin_per_group(group: np.ndarray, cap: int) -> np.ndarray:
    """Mask keeping about ``cap`` rows of each group (group ≥ 0; rows of group < 0 are never
    kept): each row with probability cap / size by a fixed hash of its index, so the same rows are
    picked on every run, without the sort that every_kth_per_group needs."""
    group = np.asarray(group, np.int64)
    on = group >= 0
    size = np.bincount(group[on]).astype(np.float64) if np.any(on) else np.zeros(1)
    share = np.minimum(1.0, cap / np.maximum(size, 1.0))
    row = np.arange(len(group), dtype=np.uint64)
    uniform = ((row * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)).astype(np.float64) / float(1 << 24)
    return on & (uniform < share[np.maximum(group, 0)])
