"""Drive simulator: an HDL-64E S2 on a vehicle driving a loop through a street scene, written as
real sensor pcaps, with calibration changes injected at chosen times (for the health monitor,
firmware/monitor, and tools/monitor_study.py).

Scene (``build_street``): flat ground (z = 0), a rounded-rectangle loop road (straights
``loop_x_m`` × ``loop_y_m``, corner radius ``corner_radius_m``), along both sides of the straights
buildings (boxes 6–15 m high, 10–14 m from the centre line), parked cars (boxes), poles (8-sided
prisms) and trees (a trunk and a crown of small two-sided leaves). Everything is a beamcal.site
patch; the ray caster is beamcal.site.Site.intersect, vectorised, run per time chunk on the
patches within reach of the chunk's sensor positions.

Vehicle: drives the loop counter-clockwise at v(t) = v_max·(1 − cos(2π t / speed_period_s))/2
(0 … v_max, stops included; ``constant_speed`` for a fixed speed), yaw along the road (turns in
the corners); the sensor sits ``sensor_height_m`` above the ground, mounted with a small roll and
pitch. Every firing has its own pose (the origin and the axes at its firing time): a moving scan.

Sensor: as beamcal.simulation (same packet layout, encoder rule, the interpolated firing angle
ε + φ as the truth, noise and 2 mm quantisation);
1/``packet_stride`` of the packets are written, in bursts of ``packet_burst`` consecutive packets
(what the monitor's decimated queue sees: its comparisons need consecutive packets).

Changes (``DriveConfig.changes``): (time_s, lasers, parameter, delta): from ``time_s`` on the true
table has ``parameter`` (one of δ β D s as "vert_correction_rad", "rot_correction_rad",
"dist_offset_m", "dist_scale" or the short names delta, beta, D, s; angles given in degrees for
the short names, s in relative units) changed by ``delta`` for the ``lasers`` (a list, or "all" for
a common-mode change). The office table (what the monitor is given) is the true table before
any change (a perfect office calibration) unless ``office_error_sigma`` adds errors.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Optional

import numpy as np

from . import packets, pcap
from . import protocol_constants as pc
from .model import CDEG_TO_RAD, CalibrationTable
from .site import Patch, Site, _box, _leaves, _prism, _quad
from .simulation import (BLOCKS, DISTANCE_UNIT_M, PACKET_PERIOD_US, POSITIONS, TABLE6_CORRECTIONS,
                         UNITS_PER_REV, _default_factory_path, factory_table_from, perturbed_table)

START_UNIX_S = 1275397200.0        # 2010-06-01 13:00:00 UTC
SHORT_NAMES = {"delta": "vert_correction_rad", "beta": "rot_correction_rad",
               "D": "dist_offset_m", "s": "dist_scale"}
MONITORED = ("vert_correction_rad", "rot_correction_rad", "dist_offset_m", "dist_scale")


@dataclasses.dataclass
class DriveConfig:
    duration_s: float = 10.0
    v_max_m_s: float = 15.0
    speed_period_s: float = 40.0
    constant_speed: bool = False
    start_arc_m: float = 0.0           # where on the loop the drive starts
    loop_x_m: float = 220.0
    loop_y_m: float = 120.0
    corner_radius_m: float = 25.0
    sensor_height_m: float = 1.9
    mount_roll_deg: float = 0.3
    mount_pitch_deg: float = -0.2
    packet_stride: int = 16            # 1/packet_stride of the packets are written …
    packet_burst: int = 32             # … in bursts of this many consecutive packets
    rpm: float = 600.0
    max_range_m: float = 80.0
    min_range_m: float = 2.0
    range_sigma_m: float = 0.015
    encoder_sigma_rad: float = float(np.deg2rad(0.01))
    scene_seed: int = 0                # the scene (not the drive's noise)
    chunk_s: float = 0.25              # ray-casting time chunk
    changes: tuple = ()                # ((time_s, lasers | "all", parameter, delta), ...)
    office_error_sigma: Optional[dict] = None   # {parameter: σ} added to the office table
    factory_path: str = dataclasses.field(default_factory=_default_factory_path)


def normalise_change(change) -> tuple:
    """(time_s, lasers tuple or "all", long parameter name, delta in SI units)."""
    time_s, lasers, name, delta = change
    if name in SHORT_NAMES:
        long = SHORT_NAMES[name]
        delta = float(np.deg2rad(delta)) if name in ("delta", "beta") else float(delta)
    elif name in MONITORED:
        long = name
    else:
        raise ValueError(f"unknown parameter {name!r} (delta, beta, D, s)")
    if isinstance(lasers, str):
        if lasers != "all":
            raise ValueError(f"lasers: a list or 'all', not {lasers!r}")
    else:
        lasers = tuple(int(k) for k in np.atleast_1d(lasers))
    return float(time_s), lasers, long, float(delta)


# ----------------------------------------------------------------------------- the route

class Loop:
    """A rounded-rectangle centre line, counter-clockwise, arc length s from the middle of the
    south straight."""

    def __init__(self, lx: float, ly: float, r: float):
        self.lx, self.ly, self.r = lx, ly, r
        self.ax, self.ay = lx / 2 - r, ly / 2 - r           # half straights
        arc = np.pi * r / 2
        # segments: (length, kind, data)
        self.segments = [
            (self.ax, "line", (np.array([0.0, -ly / 2]), np.array([1.0, 0.0]))),
            (arc, "arc", (np.array([self.ax, -self.ay]), -np.pi / 2)),
            (2 * self.ay, "line", (np.array([lx / 2, -self.ay]), np.array([0.0, 1.0]))),
            (arc, "arc", (np.array([self.ax, self.ay]), 0.0)),
            (2 * self.ax, "line", (np.array([self.ax, ly / 2]), np.array([-1.0, 0.0]))),
            (arc, "arc", (np.array([-self.ax, self.ay]), np.pi / 2)),
            (2 * self.ay, "line", (np.array([-lx / 2, self.ay]), np.array([0.0, -1.0]))),
            (arc, "arc", (np.array([-self.ax, -self.ay]), np.pi)),
            (self.ax, "line", (np.array([-self.ax, -ly / 2]), np.array([1.0, 0.0]))),
        ]
        self.starts = np.cumsum([0.0] + [s[0] for s in self.segments])
        self.length = float(self.starts[-1])

    def at(self, s) -> tuple:
        """(xy (N, 2), heading (N,), straight (N,) bool) at arc lengths s."""
        s = np.mod(np.asarray(s, float), self.length)
        xy = np.zeros(s.shape + (2,))
        heading = np.zeros(s.shape)
        straight = np.zeros(s.shape, bool)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.segments) - 1)
        for j, (_, kind, data) in enumerate(self.segments):
            m = k == j
            if not m.any():
                continue
            u = s[m] - self.starts[j]
            if kind == "line":
                p0, d = data
                xy[m] = p0 + u[:, None] * d
                heading[m] = np.arctan2(d[1], d[0])
                straight[m] = True
            else:
                c, phi0 = data
                phi = phi0 + u / self.r
                xy[m] = c + self.r * np.c_[np.cos(phi), np.sin(phi)]
                heading[m] = phi + np.pi / 2
        return xy, heading, straight


def arc_length(config: DriveConfig, t) -> np.ndarray:
    t = np.asarray(t, float)
    if config.constant_speed:
        return config.start_arc_m + config.v_max_m_s * t
    w = 2 * np.pi / config.speed_period_s
    return config.start_arc_m + 0.5 * config.v_max_m_s * (t - np.sin(w * t) / w)


def speed(config: DriveConfig, t) -> np.ndarray:
    t = np.asarray(t, float)
    if config.constant_speed:
        return np.full(t.shape, config.v_max_m_s)
    return 0.5 * config.v_max_m_s * (1 - np.cos(2 * np.pi * t / config.speed_period_s))


# ----------------------------------------------------------------------------- the scene

def build_street(config: DriveConfig) -> Site:
    """The street scene around the loop (see the module text); depends on the configuration and
    scene_seed only."""
    rng = np.random.default_rng([config.scene_seed, 4242])
    loop = Loop(config.loop_x_m, config.loop_y_m, config.corner_radius_m)
    half = 0.5 * max(config.loop_x_m, config.loop_y_m) + 120.0
    patches = [_quad("ground", np.zeros(3), (0, 0, 1), (1, 0, 0), 2 * half, 2 * half, -1, "ground")]
    # walk along the straights, both sides
    for side in (+1, -1):                      # +1 left of travel (outside of a CCW loop)… no:
        s = 0.0                                # left of a CCW loop is the inside
        while s < loop.length:
            xy, heading, straight = loop.at(np.array([s]))
            length = rng.uniform(14.0, 26.0)
            end_xy, _, end_straight = loop.at(np.array([s + length]))
            if straight[0] and end_straight[0] and abs(loop.at(np.array([s + length / 2]))[1][0] - heading[0]) < 1e-9:
                t = np.array([np.cos(heading[0]), np.sin(heading[0]), 0.0])
                n = np.array([-t[1], t[0], 0.0]) * side
                mid = 0.5 * (xy[0] + end_xy[0])
                offset = rng.uniform(10.0, 14.0)
                depth = rng.uniform(8.0, 12.0)
                height = rng.uniform(6.0, 15.0)
                centre = np.r_[mid, 0.0] + n * (offset + depth / 2) + np.array([0, 0, height / 2])
                patches += _box(f"bldg{len(patches)}", centre, (length / 2 - 1.0, depth / 2, height / 2),
                                yaw_rad=heading[0], material="plaster")
            s += length + rng.uniform(2.0, 10.0)
        s = 3.0
        while s < loop.length:                 # parked cars, poles, trees
            xy, heading, straight = loop.at(np.array([s]))
            if straight[0]:
                t = np.array([np.cos(heading[0]), np.sin(heading[0]), 0.0])
                n = np.array([-t[1], t[0], 0.0]) * side
                p = np.r_[xy[0], 0.0]
                kind = rng.random()
                if kind < 0.5:
                    patches += _box(f"car{len(patches)}", p + n * rng.uniform(4.2, 5.0) + [0, 0, 0.75],
                                    (2.2, 0.9, 0.7), yaw_rad=heading[0] + rng.normal(0, 0.05),
                                    material="metal")
                elif kind < 0.75:
                    patches += _prism(f"pole{len(patches)}", p + n * 6.5, (0, 0, 1), 0.12, 6.0, 8,
                                      material="metal", start_rad=rng.uniform(0, np.pi))
                else:
                    base = p + n * rng.uniform(7.5, 9.0)
                    patches += _prism(f"trunk{len(patches)}", base, (0, 0, 1), 0.18, 3.5, 6,
                                      material="bark")
                    patches += _leaves(f"tree{len(patches)}", rng, 50, base + [0, 0, 4.5], (1.8, 1.8, 1.5))
            s += rng.uniform(7.0, 14.0)
    return Site(patches, np.zeros((0, 4)), [], kind="street")


# ----------------------------------------------------------------------------- simulation

@dataclasses.dataclass
class DriveResult:
    config: DriveConfig
    seed: int
    office_table: CalibrationTable     # what the monitor is given
    true_table: CalibrationTable       # before any change
    payloads: np.ndarray               # (P, 1206)
    timestamps_s: np.ndarray           # (P,)
    changes: list                      # normalised changes
    returns: int
    packet_time_s: np.ndarray          # (P,) first firing of each packet after the start
    raw: Optional[np.ndarray] = None   # (P, 12, 32) raw ranges (a base for simulate_drive)
    intensity: Optional[np.ndarray] = None

    def truth(self) -> dict:
        return {"seed": self.seed,
                "config": {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in dataclasses.asdict(self.config).items()},
                "changes": [{"time_s": t, "lasers": (l if isinstance(l, str) else list(l)),
                             "parameter": p, "delta": d} for t, l, p, d in self.changes],
                "packets": int(len(self.payloads)), "returns": int(self.returns),
                "start_unix_s": START_UNIX_S,
                "relation": "true = office + delta for firings at or after time_s (seconds after the "
                            "first firing of the capture)"}


def base_tables(config: DriveConfig, seed: int) -> tuple:
    """(true table before any change, office table)."""
    rng = np.random.default_rng([seed, 5150])
    factory = factory_table_from(config.factory_path)
    true = perturbed_table(factory, dict(TABLE6_CORRECTIONS), rng)
    office = true.copy(label="simulated office")
    if config.office_error_sigma:
        for name, sigma in config.office_error_sigma.items():
            name = SHORT_NAMES.get(name, name)
            setattr(office, name, getattr(office, name) + rng.normal(0, float(sigma), office.laser_count))
    return true, office


def _true_parameters(table: CalibrationTable, changes, laser, fire_s) -> dict:
    out = {name: getattr(table, name)[laser].copy() for name in
           ("dist_scale", "dist_offset_m", "vert_correction_rad", "rot_correction_rad",
            "horiz_offset_m", "vert_offset_m")}
    for time_s, lasers, name, delta in changes:
        after = fire_s >= time_s
        if lasers != "all":
            after &= np.isin(laser, lasers)
        if name == "dist_scale":
            out[name] = np.where(after, out[name] * (1.0 + delta), out[name])
        else:
            out[name] = np.where(after, out[name] + delta, out[name])
    return out


def simulate_drive(config: Optional[DriveConfig] = None, seed: int = 1, site: Optional[Site] = None,
                   progress=None, base: Optional[DriveResult] = None) -> DriveResult:
    """base: the same drive without changes (same seed, config with changes=()); then only the
    firings a change affects are ray-cast again and the rest are taken from it. The random
    streams are drawn as in a full simulation, so the result is the full simulation's (checked
    by tests/python/test_drive_monitor.py); a one-laser change costs ~1/64 of a drive."""
    config = config or DriveConfig()
    changes = [normalise_change(c) for c in config.changes]
    if base is not None:
        if base.seed != seed or base.config != dataclasses.replace(config, changes=()) or base.raw is None:
            raise ValueError("base: the same drive (seed, configuration) without changes")
    site = site or build_street(config)
    loop = Loop(config.loop_x_m, config.loop_y_m, config.corner_radius_m)
    true_table, office = base_tables(config, seed)
    rng = np.random.default_rng([seed, 777])
    rate_cdeg_per_us = config.rpm * UNITS_PER_REV / 60e6
    n_total = int(np.floor(config.duration_s * 1e6 / PACKET_PERIOD_US))
    keep = kept_packets(n_total, config)
    packet_us = keep * PACKET_PERIOD_US
    start_cdeg = rng.uniform(0, UNITS_PER_REV)
    start_us = rng.uniform(0, 3.0e9)
    block_us = packet_us[:, None] + packets.firing_time_us(np.arange(BLOCKS), 0)[None, :]
    rotation = np.mod(np.rint(start_cdeg + rate_cdeg_per_us * block_us), UNITS_PER_REV).astype(np.uint16)
    laser_grid = (np.arange(POSITIONS)[None, :] + POSITIONS * (np.arange(BLOCKS)[:, None] % 2))
    slot_us = packets.firing_time_us(np.arange(BLOCKS)[:, None], np.arange(POSITIONS)[None, :])
    mount = _mount_rotation(config)
    raw_all = np.zeros((len(keep), BLOCKS, POSITIONS), np.uint16)
    inten_all = np.zeros_like(raw_all, dtype=np.uint8)
    per_chunk = max(1, int(round(config.chunk_s * 1e6 / (PACKET_PERIOD_US * max(1, config.packet_stride)))))
    materials = None
    near_cache: dict = {}
    for lo in range(0, len(keep), per_chunk):
        hi = min(len(keep), lo + per_chunk)
        # the firing angle the decoder gives (sensor-packet.md): ε + φ, the interpolation
        # between the block rotations without the 0.01° rounding (the monitor's corrected points
        # use it; the rounded ε as the truth was an azimuth error of up to 0.005°)
        eps_int, eps_frac = packets.encoder_angle(rotation[lo:hi], np.zeros(hi - lo, bool))  # (p, 12, 32)
        eps = eps_int + eps_frac.astype(np.float64)
        laser = np.broadcast_to(laser_grid, eps.shape).reshape(-1)
        fire_s = ((packet_us[lo:hi, None, None] + slot_us[None]) * 1e-6).reshape(-1)
        true_rad = eps.reshape(-1) * CDEG_TO_RAD + rng.normal(0, config.encoder_sigma_rad, laser.shape)
        range_noise = rng.normal(0.0, config.range_sigma_m, laser.shape)
        if base is not None:
            # only the firings a change affects (every ray's hit is its own: the same result as
            # casting them all, the random streams drawn in full above)
            cast = np.zeros(laser.shape, bool)
            for time_s, lasers, _, _ in changes:
                cast |= (fire_s >= time_s) & (True if lasers == "all" else np.isin(laser, lasers))
            raw_all[lo:hi] = base.raw[lo:hi]
            inten_all[lo:hi] = base.intensity[lo:hi]
            if not cast.any():
                continue
            laser, fire_s, true_rad, range_noise = laser[cast], fire_s[cast], true_rad[cast], range_noise[cast]
        par = _true_parameters(true_table, changes, laser, fire_s)
        theta = true_rad - par["rot_correction_rad"]
        delta = par["vert_correction_rad"]
        h, v = par["horiz_offset_m"], par["vert_offset_m"]
        origin_l = np.stack([-h * np.cos(theta), h * np.sin(theta), v], axis=1)
        dir_l = np.stack([np.cos(delta) * np.sin(theta), np.cos(delta) * np.cos(theta), np.sin(delta)], axis=1)
        xy, heading, _ = loop.at(arc_length(config, fire_s))
        c, s = np.cos(heading), np.sin(heading)
        # vehicle frame: x forward along the heading; the sensor's y axis points forward
        # (beamcal's sensor frame: azimuth 0 along +y), so R_vehicle·R_mount maps sensor → site
        r00, r01, r10, r11 = s, c, -c, s          # Rz(heading − 90°)
        ol = origin_l @ mount.T
        dl = dir_l @ mount.T
        origin = np.stack([r00 * ol[:, 0] + r01 * ol[:, 1] + xy[:, 0],
                           r10 * ol[:, 0] + r11 * ol[:, 1] + xy[:, 1],
                           ol[:, 2] + config.sensor_height_m], axis=1)
        direction = np.stack([r00 * dl[:, 0] + r01 * dl[:, 1], r10 * dl[:, 0] + r11 * dl[:, 1], dl[:, 2]], axis=1)
        near = _near_site(site, origin, config.max_range_m, near_cache if base is not None else None)
        hits = near.intersect(origin, direction, max_range_m=config.max_range_m,
                              min_range_m=config.min_range_m)
        range_true = (hits.distance_m - par["dist_offset_m"]) / par["dist_scale"]
        noisy = range_true + range_noise
        with np.errstate(invalid="ignore"):
            raw = np.where(hits.hit, np.rint(noisy / DISTANCE_UNIT_M), 0.0)
        raw = np.where((raw >= 1) & (raw <= 65535), raw, 0).astype(np.uint16)
        valid = raw > 0
        with np.errstate(invalid="ignore"):
            inten = 40.0 + 150.0 * np.sqrt(np.cos(np.where(valid, hits.incidence_rad, 0.0)))
        intensity = np.where(valid, np.clip(np.rint(inten), 1, 255), 0).astype(np.uint8)
        if base is not None:
            raw_all[lo:hi].reshape(-1)[cast] = raw
            inten_all[lo:hi].reshape(-1)[cast] = intensity
        else:
            raw_all[lo:hi] = raw.reshape(hi - lo, BLOCKS, POSITIONS)
            inten_all[lo:hi] = intensity.reshape(hi - lo, BLOCKS, POSITIONS)
        if progress:
            progress(f"drive: {fire_s[-1]:.2f} s of {config.duration_s:g} s, "
                     f"{len(near.patches)} patches near")
    gps = (np.rint(start_us + packet_us) % 3.6e9).astype(np.uint32)
    payloads = packets.encode_packets(raw_all, inten_all, rotation, gps)
    timestamps = START_UNIX_S + packet_us * 1e-6
    del materials
    return DriveResult(config=config, seed=seed, office_table=office, true_table=true_table,
                       payloads=payloads, timestamps_s=timestamps, changes=changes,
                       returns=int(np.count_nonzero(raw_all)), packet_time_s=packet_us * 1e-6,
                       raw=raw_all, intensity=inten_all)


def kept_packets(n_total: int, config: DriveConfig) -> np.ndarray:
    """Indices of the packets written: bursts of ``packet_burst`` consecutive packets, one of
    every ``packet_burst × packet_stride`` (1/packet_stride of the packets; what the monitor's
    bc_monitor_offer pushes). packet_burst 1: every packet_stride-th packet."""
    k = np.arange(n_total)
    burst = max(1, int(config.packet_burst))
    return k[k % (burst * max(1, int(config.packet_stride))) < burst]


def _mount_rotation(config: DriveConfig) -> np.ndarray:
    from .geometry import rotation_matrix
    return rotation_matrix(np.deg2rad(config.mount_roll_deg), np.deg2rad(config.mount_pitch_deg), 0.0)


_NEAR_CELL_M = 20.0         # _near_site: one patch selection per cell of this size …
_NEAR_SPREAD_M = 10.0       # … for chunks whose origins stay within this of their mean


def _near_site(site: Site, origins: np.ndarray, reach_m: float, cache: Optional[dict] = None) -> Site:
    """A Site of the patches that can be hit within reach_m from the origins (a superset: the hits
    are those of the whole site). With a cache (kept over one drive) the selection is made per
    20 m cell of the origins' mean with a margin, and reused by every chunk in that cell:
    building a Site was most of a re-cast drive's time."""
    centre = origins.mean(axis=0)
    spread = float(np.sqrt(np.max(np.sum((origins - centre) ** 2, axis=1))))
    if cache is None or spread > _NEAR_SPREAD_M:
        keep = np.linalg.norm(site._centres - centre, axis=1) - site._radii <= reach_m + spread
        return Site([p for p, k in zip(site.patches, keep) if k], np.zeros((0, 4)), [], kind=site.kind)
    cell = tuple(np.floor(centre[:2] / _NEAR_CELL_M).astype(int))
    if cell not in cache:
        mid = np.r_[(np.array(cell) + 0.5) * _NEAR_CELL_M, centre[2]]
        margin = reach_m + _NEAR_SPREAD_M + _NEAR_CELL_M * np.sqrt(0.5) + abs(centre[2]) + 5.0
        keep = np.linalg.norm(site._centres[:, :2] - mid[:2], axis=1) - site._radii <= margin
        cache[cell] = Site([p for p, k in zip(site.patches, keep) if k], np.zeros((0, 4)), [], kind=site.kind)
    return cache[cell]


def write_drive(result: DriveResult, out_dir) -> dict:
    """out_dir/drive.pcap, office.bcal (the monitor's table), truth.yaml (true table before the
    change), truth.json; returns the paths."""
    from . import calfiles, table_io
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pcap.write_pcap(out / "drive.pcap", result.payloads, result.timestamps_s)
    table_io.write_table(result.office_table, out / "office.bcal")
    calfiles.write_calibration(result.true_table, str(out / "truth.yaml"))
    (out / "truth.json").write_text(json.dumps(result.truth(), indent=1) + "\n", encoding="utf-8")
    return {"pcap": str(out / "drive.pcap"), "table": str(out / "office.bcal"),
            "truth": str(out / "truth.json")}


assert pc.SENSOR_PACKET["lasers_per_block"] == POSITIONS
