"""Calibration-site simulator: static scans of a site of beamcal.site (courtyard, hall, yard,
two_planes; SimulationConfig.site_kind) by an HDL-64E S2 with a known ("true") Eq. (1) table,
producing the raw packet fields of real sensor packets.

Per scan (one station, one nominal azimuth κ and tilt ω): the head spins at ~600 rpm; each packet
holds 6 firing columns 48 µs apart; the block rotation is the head angle at the column's first
firing quantised to 0.01°; the decoded firing angle ε + φ (interpolated, not rounded) comes from
beamcal.packets.encoder_angle (the firmware's rule); the true beam direction is ε + φ + encoder noise. Laser i fires from its Eq. (1)
origin (−H cosθ, H sinθ, V) along (cosδ sinθ, cosδ cosθ, sinδ), θ = ε − β, mapped to the site by the
scan pose r = R(ω, φ, κ)·l + t. The raw range is R = (ρ − D)/s plus noise (σ grows with the
incidence angle past a knee), quantised to 2 mm; no return (0) where nothing is hit within range.

Truth: the true table is eq1 with s; the factory table (what db.xml says) is the truth minus
corrections drawn with the magnitudes of Table 6 of the paper, with s = 1 and no two-point terms
(Dx = Dy = D, so every reader's factory model gives exactly Eq. (1) with s = 1).

Network: per site (SITE_NETWORKS) its first station_count stations (Site.stations, jittered),
every tilt × azimuth at each; tilted heads turn about a hinge below the origin (up to 90°).
Field book (make_fieldbook, FieldBookNoise): what manifest.yaml says is the truth plus errors
(positions, headings, tilts, optional blunders), recorded beside the truth in truth.json; every
pair of stations has a measured distance. A moving scan (moving_scans) translates the sensor by
v·t at each firing time. Evaluation scans (simulate_evaluation): noise-free scans from new poses
with the true sensor-frame point of every return, for end-to-end accuracy through the corrector.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
from typing import Optional

import numpy as np

from . import geometry, packets
from . import protocol_constants as pc
from .model import CDEG_TO_RAD, CalibrationTable, eq1_points
from .observations import Baseline, Observations, ScanInfo
from .site import COURTYARD_STATIONS, REFLECTIVITY, SITE_KINDS, Site, SiteConfig, build_site, site_config

_P = pc.SENSOR_PACKET
DISTANCE_UNIT_M = _P["distance_unit_m"]
BLOCKS = _P["block_count"]
POSITIONS = _P["lasers_per_block"]
COLUMNS = BLOCKS // 2
PACKET_PERIOD_US = 1e6 / _P["packets_per_second"]
UNITS_PER_REV = _P["rotation_units_per_rev"]      # 36000 [0.01°]
#: first unix time of the simulated field day (2010-06-01 10:00:00 UTC), scans 5 min apart
START_UNIX_S = 1275386400.0
SCAN_INTERVAL_S = 300.0

#: Table 6 of the paper: (minimum, maximum, average) correction, SI units (rad, m, 1)
TABLE6_CORRECTIONS = {
    "vert_correction_rad": tuple(np.deg2rad([-0.1299, 0.3967, 0.1118])),
    "rot_correction_rad": tuple(np.deg2rad([-0.1941, 0.1703, -0.0517])),
    "dist_offset_m": (-0.0140, 0.1640, 0.0657),
    "horiz_offset_m": (-0.0238, 0.0351, -0.0006),
    "vert_offset_m": (-0.0203, 0.0601, 0.0223),
    "dist_scale": (-0.0022, 0.0009, -0.0006),
}

#: courtyard station positions as fractions of the courtyard half-size (x east, y north); the
#: first ``station_count`` are used. Every site lays out as many (beamcal.site, Site.stations)
STATION_LAYOUT = COURTYARD_STATIONS

#: the network of each site kind unless the configuration says otherwise: number of stations,
#: tilts (level always included) and azimuths of the scans at every station
SITE_NETWORKS = {
    "courtyard": {"station_count": 2, "tilts_deg": (0.0, 30.0), "azimuths_deg": (0.0, 90.0, 180.0, 270.0)},
    "hall": {"station_count": 3, "tilts_deg": (0.0, 30.0, 90.0), "azimuths_deg": (0.0, 90.0, 180.0, 270.0)},
    "yard": {"station_count": 3, "tilts_deg": (0.0, 30.0), "azimuths_deg": (0.0, 90.0, 180.0, 270.0)},
    "two_planes": {"station_count": 2, "tilts_deg": (0.0, 30.0), "azimuths_deg": (0.0, 90.0, 180.0, 270.0)},
}
#: tilts of the evaluation scans, in turn [deg]
EVALUATION_TILTS_DEG = (0.0, 30.0, 90.0, 15.0, 60.0, 45.0)


def _default_factory_path() -> str:
    """BEAMCAL_FACTORY_TABLE, else the real sztaki HDL-64E S2.1 table kept in the repository
    (protocol/vectors/source, BSD-3, see PROVENANCE.md there)."""
    override = os.environ.get("BEAMCAL_FACTORY_TABLE", "")
    if override:
        return override
    root = pathlib.Path(__file__).resolve().parents[2]
    return str(root / "protocol" / "vectors" / "source" / "64e_s2.1-sztaki.yaml")


@dataclasses.dataclass
class FieldBookNoise:
    """Errors of what the field book (manifest.yaml) says about the set-ups: the written station
    position is the true one plus N(0, position_sigma_m) in x, y and z; each scan's written
    azimuth_deg is its true κ plus N(0, heading_sigma_deg) and its tilt_deg its true ω plus
    N(0, tilt_sigma_deg). Level scans are written as tilt 0 (the head was levelled, the operator
    writes "level"; their true ω is the levelling error) unless ``level_tilt_noisy``.
    ``blunders`` ((scan name, heading error [deg]), …) adds a gross error to some scans'
    written azimuth. Azimuths are written on the branch of the true κ (a scan at nominal 0° may
    say -1.3), or in [0, 360) with ``wrap_azimuth``. All zero: the field book is the truth."""
    position_sigma_m: float = 0.2
    heading_sigma_deg: float = 2.0
    tilt_sigma_deg: float = 0.5
    level_tilt_noisy: bool = False
    blunders: tuple = ()
    wrap_azimuth: bool = False

    @classmethod
    def exact(cls) -> "FieldBookNoise":
        """No field-book error at all."""
        return cls(position_sigma_m=0.0, heading_sigma_deg=0.0, tilt_sigma_deg=0.0)


@dataclasses.dataclass
class SimulationConfig:
    """Everything that defines a simulated campaign except the random seed.

    ``site_kind`` picks the scene (beamcal.site.SITE_KINDS); ``site`` is its configuration (a
    configuration of another kind is replaced by the kind's default). ``station_count``,
    ``tilts_deg`` and ``azimuths_deg`` left at None take the kind's network (SITE_NETWORKS); to
    move an existing configuration to another site use ``with_site`` (``dataclasses.replace``
    keeps the network already resolved)."""
    site: SiteConfig = dataclasses.field(default_factory=SiteConfig)
    site_kind: str = "courtyard"
    station_count: Optional[int] = None
    station_height_m: float = 1.7          # scanner origin above the ground, level set-up
    station_jitter_m: float = 0.2          # true station = layout position + N(0, this)
    azimuths_deg: Optional[tuple] = None   # nominal κ of the scans (courtyard 0 90 180 270)
    tilts_deg: Optional[tuple] = None      # nominal ω (tilt about the scanner x axis; courtyard 0 30)
    tilt_hinge_m: float = 0.12             # origin height above the tilt hinge
    levelling_sigma_deg: float = 0.2       # true ω, φ deviate from nominal by this
    azimuth_sigma_deg: float = 1.0         # true κ deviates from nominal by this
    revolutions: float = 4.0               # recorded per scan
    packet_stride: int = 2                 # keep every n-th packet (decimation; 1 = all)
    rpm: float = 600.0
    rpm_sigma: float = 3.0                 # per-scan spin rate deviation
    max_range_m: float = 120.0             # ρ beyond this: no return
    min_range_m: float = 2.0               # ρ below this: no return
    range_sigma_m: float = 0.015
    range_sigma_knee_deg: float = 65.0     # σ(α) = σ·max(1, cos(knee)/cos α)^growth
    range_sigma_growth: float = 1.0        # 0 = constant σ
    encoder_sigma_rad: float = float(np.deg2rad(0.026))
    dropout: float = 0.0                   # probability that a hit gives no return
    # σ of the surveyed distance between the stations: a precise total station (0.6 mm + 1 ppm)
    # averaged over four sets with forced centring. It is the scale datum, and the point error at
    # 2–100 m carries ≈ 45 m × σ/distance of it (0.6 mm of the 1.7 mm predicted for the default
    # campaign, in quadrature; 1.9 mm for a 1 mm survey): see beamcal.precision
    baseline_sigma_m: float = 0.0003
    min_plane_points: int = 30             # a plane keeps its labels if it has at least this
    min_plane_scans: int = 2               # many points in at least this many scans
    factory_path: str = dataclasses.field(default_factory=_default_factory_path)
    corrections: dict = dataclasses.field(default_factory=lambda: dict(TABLE6_CORRECTIONS))
    fieldbook: FieldBookNoise = dataclasses.field(default_factory=FieldBookNoise)
    # scans whose sensor translates during the capture: ((scan name, vx, vy [m/s]), …)
    moving_scans: tuple = ()
    # noise-free scans from new poses with the true table, for end-to-end evaluation
    evaluation_scans: int = 4
    evaluation_revolutions: float = 1.0

    def __post_init__(self):
        if self.site_kind not in SITE_NETWORKS:
            raise ValueError(f"unknown site {self.site_kind!r} (expected one of {', '.join(SITE_KINDS)})")
        self.site = site_config(self.site_kind, self.site)
        for key, value in SITE_NETWORKS[self.site_kind].items():
            if getattr(self, key) is None:
                setattr(self, key, value)
        if isinstance(self.fieldbook, dict):
            self.fieldbook = FieldBookNoise(**self.fieldbook)

    def with_site(self, kind: str, **changes) -> "SimulationConfig":
        """This configuration at another site, with that site's configuration and network."""
        network = {key: None for key in SITE_NETWORKS[self.site_kind]} if kind in SITE_NETWORKS else {}
        return dataclasses.replace(self, site_kind=kind, site=None, **{**network, **changes})

    @classmethod
    def survey(cls, **changes) -> "SimulationConfig":
        """The default campaign: at the courtyard the paper's network (2 stations × 4 azimuths ×
        level/30°, 16 scans of 4 revolutions; other sites: their network) with every 2nd packet
        kept: ≈ 4 M returns (hall ≈ 9 M, yard ≈ 5.3 M). With the paper's 65°
        rejection about half of them are used, and the point error is ≈ √4 smaller than with
        the ≈ 1 M of ``paper``."""
        return cls(**{"revolutions": 4.0, "packet_stride": 2, **changes})   # = cls()

    @classmethod
    def paper(cls, **changes) -> "SimulationConfig":
        """The paper-size job (the benchmark's): the same network with every 8th packet kept:
        ≈ 1 M returns, ranges up to ≈ 50 m."""
        return cls(**{"revolutions": 4.0, "packet_stride": 8, **changes})

    @classmethod
    def small(cls, **changes) -> "SimulationConfig":
        """Same network, one revolution with every 24th packet: ≈ 85 k returns, < 1 s."""
        return cls(**{"revolutions": 1.0, "packet_stride": 24, **changes})

    @classmethod
    def preset(cls, name: str, **changes) -> "SimulationConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
        return getattr(cls, name)(**changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["corrections"] = {k: list(map(float, v)) for k, v in self.corrections.items()}
        return _plain(d)


PRESETS = ("survey", "paper", "small")
DEFAULT_PRESET = "survey"


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclasses.dataclass
class ScanData:
    """Raw packet fields of one scan, in packet order (what the pcap holds)."""
    info: ScanInfo
    rotation: np.ndarray          # (P, 12) uint16
    range_raw: np.ndarray         # (P, 12, 32) uint16
    intensity: np.ndarray         # (P, 12, 32) uint8
    gps_timestamp_us: np.ndarray  # (P,) uint32
    timestamps_s: np.ndarray      # (P,) float64 unix capture time of each datagram
    plane: np.ndarray             # (P, 12, 32) int16 plane label of the slot (-1 none)
    start_cdeg: float = 0.0       # head angle at the first firing of packet 0 [0.01°]
    rate_cdeg_per_us: float = 0.0  # spin rate
    packet_us: np.ndarray = None  # (P,) first firing of each packet after packet 0 [µs]
    status: np.ndarray = None     # (P, 2) status type/value bytes (unit_params.attach_campaign_status)

    def head_angle_cdeg(self) -> np.ndarray:
        """(P, 12, 32) true head angle at every firing (packets.firing_time_us), unwrapped."""
        t = self.packet_us[:, None, None] + packets.firing_time_us(
            np.arange(BLOCKS)[:, None], np.arange(POSITIONS)[None, :])[None]
        return self.start_cdeg + self.rate_cdeg_per_us * t

    def payloads(self) -> np.ndarray:
        """(P, 1206) payloads; the status bytes carry the factory table's unit-parameter rotation
        when ``status`` is set (beamcal.unit_params.campaign_status says which scans hold what)."""
        status = self.status if self.status is not None else np.zeros((len(self.rotation), 2), np.uint8)
        return packets.encode_packets(self.range_raw, self.intensity, self.rotation,
                                      self.gps_timestamp_us, status_type=status[:, 0],
                                      status_value=status[:, 1])

    def labels(self) -> np.ndarray:
        """Plane label of every return, in the order decode_packets emits them."""
        return self.plane[self.range_raw > 0].astype(np.int16)


@dataclasses.dataclass
class SimulatedSite:
    config: SimulationConfig
    seed: int
    site: Site
    observations: Observations     # every return of every scan, plane labels (-1 = none)
    true_table: CalibrationTable   # eq1 with s
    factory_table: CalibrationTable  # eq1-equivalent, s = 1, Dx = Dy = D, no two-point
    true_poses: np.ndarray         # (S, 6) geometry.POSE_NAMES
    true_planes: np.ndarray        # (P, 4) unit normal n and d
    plane_names: list
    stations: dict                 # name -> true (3,) origin of its level scans
    scans: list                    # [ScanData]
    incidence_rad: np.ndarray      # (N,) of each observation on its surface
    range_true_m: np.ndarray       # (N,) (ρ − D)/s without noise or quantisation
    encoder_true_rad: np.ndarray   # (N,) true beam angle ε + encoder noise
    dropped_planes: list           # plane ids whose points were relabelled -1 (too few points)
    fieldbook: dict = None         # what manifest.yaml says: see make_fieldbook
    evaluation: list = None        # [EvaluationScan] noise-free scans from new poses
    velocities: dict = None        # scan name -> (3,) sensor velocity [m/s] of the moving scans

    @property
    def baselines(self) -> list:
        return self.observations.baselines

    def payloads(self) -> list:
        """(P, 1206) uint8 sensor payloads of every scan (what each pcap holds)."""
        return [s.payloads() for s in self.scans]


def perturbed_table(factory: CalibrationTable, corrections: dict, rng) -> CalibrationTable:
    """True table = factory + per-laser corrections; each correction is triangular on
    [min, max] with its mode chosen so that its mean is the Table 6 average."""
    n = factory.laser_count
    params = {}
    for name, (lo, hi, mean) in corrections.items():
        mode = float(np.clip(3.0 * mean - lo - hi, lo, hi))
        params[name] = getattr(factory, name) + rng.triangular(lo, mode, hi, size=n)
    return factory.copy(model="eq1", two_point=np.zeros(n, bool), label="simulated truth",
                        dist_correction_x_m=params["dist_offset_m"],
                        dist_correction_y_m=params["dist_offset_m"], **params)


def factory_table_from(path: str) -> CalibrationTable:
    """The starting table: the factory file as an Eq. (1) table with s = 1 and Dx = Dy = D."""
    from . import calfiles
    table = calfiles.read_calibration(path)
    n = table.laser_count
    return table.copy(model="eq1", dist_scale=np.ones(n), two_point=np.zeros(n, bool),
                      dist_correction_x_m=table.dist_offset_m.copy(),
                      dist_correction_y_m=table.dist_offset_m.copy(),
                      disabled=np.zeros(n, bool), label="simulated factory")


@dataclasses.dataclass
class EvaluationScan:
    """A noise-free scan (no range or encoder noise, 2 mm range quantisation, the true table)
    from a pose not in the campaign, and its truth: the exact Eq. (1) point of the true table
    (unquantised true range, true beam angle) of every return in the sensor frame, in the
    order decode_packets (and beamcal-correct) emit the returns."""
    data: ScanData
    pose: np.ndarray               # (6,) true pose, geometry.POSE_NAMES
    truth_xyz: np.ndarray          # (N, 3) float64 sensor-frame points
    laser: np.ndarray              # (N,) of each return
    range_true_m: np.ndarray       # (N,) (ρ − D)/s before quantisation
    encoder_rad: np.ndarray        # (N,) beam angle ε (= the decoded one: no encoder noise)


def scan_name(station: str, azimuth_deg: float, tilt_deg: float) -> str:
    return f"{station}_az{int(round(azimuth_deg)) % 360:03d}_tilt{int(round(tilt_deg)):02d}"


def _tilted_pose(origin, omega, phi, kappa, hinge_m, tilted: bool) -> np.ndarray:
    """Pose of a set-up whose level origin is ``origin``: the tilt wedge turns the head about a
    hinge ``hinge_m`` below the origin (any tilt up to 90°); the levelled head turns about its
    own axis, so level scans of a station share the origin."""
    rot = geometry.rotation_matrix(omega, phi, kappa)
    hinge = np.array([0.0, 0.0, hinge_m])
    if tilted:
        level = geometry.rotation_matrix(0.0, 0.0, kappa)
        t = origin + rot @ hinge - level @ hinge
    else:
        t = origin.copy()
    return np.r_[omega, phi, kappa, t]


def scan_poses(config: SimulationConfig, rng, site: Optional[Site] = None) -> tuple:
    """(scan infos, true poses (S, 6), true station origins {name: (3,)}) of the campaign: the
    first station_count of the site's stations, each at its layout position plus
    N(0, station_jitter_m), station_height_m above the ground; per station every tilt × azimuth."""
    site = site or build_site(config.site, config.site_kind)
    layout = site.stations[:config.station_count]
    if len(layout) < config.station_count:
        raise ValueError(f"at most {len(site.stations)} stations are laid out at the {site.kind}")
    tilts = sorted(set(float(t) for t in config.tilts_deg))
    infos, poses, stations = [], [], {}
    lev = np.deg2rad(config.levelling_sigma_deg)
    for name, x0, y0 in layout:
        xy = np.array([x0, y0]) + rng.normal(0, config.station_jitter_m, 2)
        origin = np.array([xy[0], xy[1], site.ground_height(xy[0], xy[1]) + config.station_height_m])
        stations[name] = origin
        for tilt in tilts:
            for az in config.azimuths_deg:
                omega = np.deg2rad(tilt) + rng.normal(0, lev)
                phi = rng.normal(0, lev)
                kappa = np.deg2rad(az) + rng.normal(0, np.deg2rad(config.azimuth_sigma_deg))
                poses.append(_tilted_pose(origin, omega, phi, kappa, config.tilt_hinge_m, tilt != 0.0))
                label = scan_name(name, az, tilt)
                infos.append(ScanInfo(name=label, pcap=f"scans/{label}.pcap", station=name,
                                      azimuth_deg=float(az), tilt_deg=float(tilt)))
    return infos, np.array(poses), stations


def evaluation_poses(config: SimulationConfig, site: Site, seed: int) -> tuple:
    """(names, true poses (K, 6)) of the evaluation scans: at the site's evaluation positions
    (jittered by 0.3 m), headings 37° + 97°·k, tilts EVALUATION_TILTS_DEG in turn."""
    rng = np.random.default_rng([seed, 99_999])
    names, poses = [], []
    spots = site.evaluation_stations or tuple((x, y) for _, x, y in site.stations)
    lev = np.deg2rad(config.levelling_sigma_deg)
    for k in range(int(config.evaluation_scans)):
        x0, y0 = spots[k % len(spots)]
        xy = np.array([x0, y0]) + rng.normal(0, 0.3, 2)
        origin = np.array([xy[0], xy[1], site.ground_height(xy[0], xy[1]) + config.station_height_m])
        tilt = EVALUATION_TILTS_DEG[k % len(EVALUATION_TILTS_DEG)]
        az = (37.0 + 97.0 * k) % 360.0
        pose = _tilted_pose(origin, np.deg2rad(tilt) + rng.normal(0, lev), rng.normal(0, lev),
                            np.deg2rad(az + rng.normal(0, 3.0)), config.tilt_hinge_m, tilt != 0.0)
        names.append(f"eval{k + 1}_az{int(round(az)):03d}_tilt{int(round(tilt)):02d}")
        poses.append(pose)
    return names, np.array(poses).reshape(-1, 6)


def range_sigma(config: SimulationConfig, incidence_rad: np.ndarray) -> np.ndarray:
    """σ of the range for an incidence angle: constant up to the knee, then ∝ 1/cos α."""
    knee = np.cos(np.deg2rad(config.range_sigma_knee_deg))
    growth = np.maximum(1.0, knee / np.maximum(np.cos(incidence_rad), 1e-3))
    return config.range_sigma_m * growth ** config.range_sigma_growth


def _simulate_scan(config, site, table, pose, info, scan_index, rng, velocity=None):
    """Raw packet fields of one scan plus per-slot truth. ``velocity`` (3,) [m/s]: the sensor
    translates during the capture (pose = its pose at the first firing of packet 0)."""
    rpm = config.rpm + rng.normal(0, config.rpm_sigma)
    rate_cdeg_per_us = rpm * UNITS_PER_REV / 60e6
    packets_per_rev = UNITS_PER_REV / (rate_cdeg_per_us * PACKET_PERIOD_US)
    n_total = int(np.ceil(config.revolutions * packets_per_rev))
    keep = np.arange(0, n_total, max(1, int(config.packet_stride)))
    start_cdeg = rng.uniform(0, UNITS_PER_REV)
    start_us = rng.uniform(0, 3.0e9)                  # µs past the hour of the first packet
    packet_us = keep * PACKET_PERIOD_US                 # first firing of each kept packet
    # each block reports the encoder at its column's first firing (both banks fire together)
    block_us = packet_us[:, None] + packets.firing_time_us(np.arange(BLOCKS), 0)[None, :]
    angle_cdeg = start_cdeg + rate_cdeg_per_us * block_us
    rotation = np.mod(np.rint(angle_cdeg), UNITS_PER_REV).astype(np.uint16)       # (P, 12)
    n_packets = len(keep)
    # the firing angle the decoder gives (sensor-packet.md): ε + φ, the interpolation without
    # the 0.01° rounding
    eps_int, eps_frac = packets.encoder_angle(rotation, np.zeros(n_packets, bool))  # (P, 12, 32)
    eps_cdeg = eps_int + eps_frac.astype(np.float64)

    laser = (np.arange(POSITIONS)[None, :] + POSITIONS * (np.arange(BLOCKS)[:, None] % 2))
    laser = np.broadcast_to(laser, eps_cdeg.shape).reshape(-1)
    eps_rad = eps_cdeg.reshape(-1) * CDEG_TO_RAD
    true_rad = eps_rad + rng.normal(0, config.encoder_sigma_rad, eps_rad.shape)
    theta = true_rad - table.rot_correction_rad[laser]
    delta = table.vert_correction_rad[laser]
    h, v = table.horiz_offset_m[laser], table.vert_offset_m[laser]
    origin_l = np.stack([-h * np.cos(theta), h * np.sin(theta), v], axis=1)
    dir_l = np.stack([np.cos(delta) * np.sin(theta), np.cos(delta) * np.cos(theta),
                      np.sin(delta)], axis=1)
    rot = geometry.rotation_matrix(*pose[:3])
    origin_site = origin_l @ rot.T + pose[3:]
    if velocity is not None:
        fire_s = 1e-6 * (packet_us[:, None, None] + packets.firing_time_us(
            np.arange(BLOCKS)[:, None], np.arange(POSITIONS)[None, :])[None]).reshape(-1)
        origin_site = origin_site + fire_s[:, None] * np.asarray(velocity, float)[None, :]
    hits = site.intersect(origin_site, dir_l @ rot.T,
                          max_range_m=config.max_range_m, min_range_m=config.min_range_m)
    rho = hits.distance_m
    s, d = table.dist_scale[laser], table.dist_offset_m[laser]
    range_true = (rho - d) / s
    hit = hits.hit
    if config.dropout > 0:
        hit &= rng.random(hit.shape) >= config.dropout
    sigma = range_sigma(config, np.where(hit, hits.incidence_rad, 0.0))
    noisy = range_true + rng.normal(0.0, 1.0, rho.shape) * sigma
    with np.errstate(invalid="ignore"):
        raw = np.where(hit, np.rint(noisy / DISTANCE_UNIT_M), 0.0)
    raw = np.where((raw >= 1) & (raw <= 65535), raw, 0).astype(np.uint16)
    valid = raw > 0
    reflect = np.array([REFLECTIVITY[p.material] for p in site.patches] + [0.0])[hits.patch]
    with np.errstate(invalid="ignore"):
        inten = reflect * 255.0 * np.sqrt(np.cos(np.where(valid, hits.incidence_rad, 0.0)))
    inten = inten * (1.0 + 0.1 * rng.standard_normal(inten.shape))
    intensity = np.where(valid, np.clip(np.rint(inten), 1, 255), 0).astype(np.uint8)
    shape = (n_packets, BLOCKS, POSITIONS)
    gps = (np.rint(start_us + packet_us) % 3.6e9).astype(np.uint32)
    timestamps = START_UNIX_S + SCAN_INTERVAL_S * scan_index + (start_us + packet_us) * 1e-6
    data = ScanData(info=info, rotation=rotation, range_raw=raw.reshape(shape),
                    intensity=intensity.reshape(shape), gps_timestamp_us=gps,
                    timestamps_s=timestamps,
                    plane=np.where(valid, hits.plane, -1).astype(np.int16).reshape(shape),
                    start_cdeg=start_cdeg, rate_cdeg_per_us=rate_cdeg_per_us, packet_us=packet_us)
    truth = {"laser": laser[valid], "eps_rad": eps_rad[valid], "true_rad": true_rad[valid],
             "range_true_m": range_true[valid], "incidence_rad": hits.incidence_rad[valid]}
    return data, truth


def simulate_site(config: Optional[SimulationConfig] = None, seed: int = 0,
                  progress=None) -> SimulatedSite:
    """Simulate the whole campaign (and its evaluation scans and field book). Deterministic for
    a given (config, seed); the field book, the moving scans' motion and the evaluation scans
    draw from their own random streams, so they change nothing else of the campaign.

    progress: optional callable(str) called once per scan (e.g. print to stderr)."""
    config = config or SimulationConfig.small()      # cheap by default for library callers
    rng = np.random.default_rng(seed)
    site = build_site(dataclasses.replace(config.site), config.site_kind)
    factory = factory_table_from(config.factory_path)
    truth_table = perturbed_table(factory, config.corrections, rng)
    infos, poses, stations = scan_poses(config, rng, site)
    names = [info.name for info in infos]
    velocities = {}
    for entry in config.moving_scans:
        name, vx, vy = entry[0], float(entry[1]), float(entry[2])
        if name not in names:
            raise ValueError(f"moving scan {name!r} is not a scan of this campaign "
                             f"(scans: {', '.join(names)})")
        velocities[name] = np.array([vx, vy, 0.0])
    scans, parts = [], []
    for j, (info, pose) in enumerate(zip(infos, poses)):
        scan_rng = np.random.default_rng([seed, j])
        data, truth = _simulate_scan(config, site, truth_table, pose, info, j, scan_rng,
                                     velocity=velocities.get(info.name))
        scans.append(data)
        parts.append(truth)
        if progress:
            moving = (f", moving at {np.linalg.norm(velocities[info.name]):g} m/s"
                      if info.name in velocities else "")
            progress(f"scan {j + 1}/{len(infos)} {info.name}: station {info.station} "
                     f"azimuth {info.azimuth_deg:g}° tilt {info.tilt_deg:g}°, "
                     f"{len(data.rotation)} packets, {len(truth['laser'])} returns{moving}")
    from . import unit_params     # the factory table's (not the truth's) unit parameters in the pcaps
    unit_params.attach_campaign_status(scans, factory)
    dropped = _drop_thin_planes(config, scans, site.plane_count)
    plane = np.concatenate([s.labels() for s in scans])
    obs = Observations(
        scan=np.concatenate([np.full(len(p["laser"]), j, np.int32) for j, p in enumerate(parts)]),
        laser=np.concatenate([p["laser"] for p in parts]).astype(np.int32),
        range_m=np.concatenate([s.range_raw[s.range_raw > 0] for s in scans]) * DISTANCE_UNIT_M,
        encoder_rad=np.concatenate([p["eps_rad"] for p in parts]),
        plane=plane.astype(np.int32),
        intensity=np.concatenate([s.intensity[s.range_raw > 0] for s in scans]),
        scans=infos, baselines=_baselines(config, stations, rng))
    fieldbook = make_fieldbook(config, infos, poses, stations, seed)
    evaluation = simulate_evaluation(config, site, truth_table, seed, progress)
    return SimulatedSite(
        config=config, seed=seed, site=site, observations=obs, true_table=truth_table,
        factory_table=factory, true_poses=poses, true_planes=site.planes.copy(),
        plane_names=list(site.plane_names), stations=stations, scans=scans,
        incidence_rad=np.concatenate([p["incidence_rad"] for p in parts]),
        range_true_m=np.concatenate([p["range_true_m"] for p in parts]),
        encoder_true_rad=np.concatenate([p["true_rad"] for p in parts]),
        dropped_planes=dropped, fieldbook=fieldbook, evaluation=evaluation, velocities=velocities)


def make_fieldbook(config: SimulationConfig, infos, poses, stations, seed: int) -> dict:
    """What the field book says, from the truth and config.fieldbook (its own random stream):
    {"stations": {name: {"true_m", "written_m"}}, "scans": [{"name", "azimuth_true_deg",
    "azimuth_written_deg", "tilt_true_deg", "tilt_written_deg", "blunder_deg"}]}: written =
    true + error. Written values are rounded to 1 mm and 0.01°."""
    fb = config.fieldbook
    rng = np.random.default_rng([seed, 77_777])
    names = [info.name for info in infos]
    blunders = {}
    for entry in fb.blunders:
        name, error = entry[0], float(entry[1])
        if name not in names:
            raise ValueError(f"field-book blunder on {name!r}: not a scan of this campaign "
                             f"(scans: {', '.join(names)})")
        blunders[name] = blunders.get(name, 0.0) + error
    out_st = {}
    for name, origin in stations.items():
        written = origin + rng.normal(0.0, 1.0, 3) * fb.position_sigma_m
        out_st[name] = {"true_m": [float(v) for v in origin],
                        "written_m": [round(float(v), 3) for v in written]}
    out_sc = []
    for info, pose in zip(infos, poses):
        kappa_deg = float(np.rad2deg(pose[2]))
        omega_deg = float(np.rad2deg(pose[0]))
        heading_error = rng.normal(0.0, 1.0) * fb.heading_sigma_deg
        tilt_error = rng.normal(0.0, 1.0) * fb.tilt_sigma_deg
        azimuth = kappa_deg + heading_error + blunders.get(info.name, 0.0)
        azimuth = round(azimuth % 360.0 if fb.wrap_azimuth else azimuth, 2)
        if info.tilt_deg == 0.0 and not fb.level_tilt_noisy:
            tilt = 0.0
        else:
            tilt = omega_deg + tilt_error
        out_sc.append({"name": info.name, "station": info.station,
                       "azimuth_true_deg": kappa_deg, "azimuth_written_deg": azimuth % 360.0 if fb.wrap_azimuth else azimuth,
                       "tilt_true_deg": omega_deg, "tilt_written_deg": round(tilt, 2),
                       "blunder_deg": blunders.get(info.name, 0.0)})
    return {"noise": _plain(dataclasses.asdict(fb)), "stations": out_st, "scans": out_sc}


def simulate_evaluation(config: SimulationConfig, site: Site, table: CalibrationTable, seed: int,
                        progress=None) -> list:
    """The noise-free evaluation scans (config.evaluation_scans of them, evaluation_revolutions
    each): [EvaluationScan]."""
    if config.evaluation_scans <= 0:
        return []
    quiet = dataclasses.replace(config, range_sigma_m=0.0, encoder_sigma_rad=0.0, dropout=0.0,
                                revolutions=config.evaluation_revolutions)
    names, poses = evaluation_poses(config, site, seed)
    out = []
    for k, (name, pose) in enumerate(zip(names, poses)):
        info = ScanInfo(name=name, pcap=f"evaluation/{name}.pcap", station=name, azimuth_deg=0.0,
                        tilt_deg=0.0)
        data, truth = _simulate_scan(quiet, site, table, pose, info, 1000 + k,
                                     np.random.default_rng([seed, 100_000 + k]))
        xyz = eq1_points(table, truth["laser"], truth["range_true_m"], truth["true_rad"])
        out.append(EvaluationScan(data=data, pose=pose, truth_xyz=xyz, laser=truth["laser"],
                                  range_true_m=truth["range_true_m"], encoder_rad=truth["true_rad"]))
        if progress:
            progress(f"evaluation scan {k + 1}/{len(names)} {name}: {len(xyz)} returns (noise-free)")
    return out


def _drop_thin_planes(config, scans, plane_count) -> list:
    """Relabel (-1) the points of planes that are not seen well enough to be used."""
    counts = np.zeros((len(scans), plane_count), np.int64)
    for j, s in enumerate(scans):
        lab = s.plane[s.plane >= 0]
        counts[j] = np.bincount(lab, minlength=plane_count)
    good = (counts >= config.min_plane_points).sum(axis=0) >= config.min_plane_scans
    dropped = [int(k) for k in np.nonzero(~good)[0]]
    if dropped:
        for s in scans:
            s.plane[np.isin(s.plane, dropped)] = -1
    return dropped


def _baselines(config, stations, rng) -> list:
    """Measured distances between every pair of stations (level-scan origins), σ baseline_sigma_m."""
    names = list(stations)
    out = []
    for a, b in ((names[i], names[k]) for i in range(len(names)) for k in range(i + 1, len(names))):
        true = float(np.linalg.norm(stations[a] - stations[b]))
        out.append(Baseline(station_a=a, station_b=b,
                            distance_m=true + rng.normal(0, config.baseline_sigma_m),
                            sigma_m=config.baseline_sigma_m))
    return out


def stderr_progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- output files

LABELS_FORMAT = ("labels/NAME.npy: int16 plane id of every return of scan NAME, in the order "
                 "beamcal.packets.decode_packets emits the returns of scans/NAME.pcap (packet, "
                 "block, position; distance-0 slots skipped); -1 = not on a calibration plane "
                 "(window glass, or a plane seen too little); ids index truth.json planes")


def write_campaign(result: SimulatedSite, out_dir, preset: str = "", progress=None) -> dict:
    """Write the pcaps, labels, factory.xml, truth.yaml, truth.json and manifest.yaml of a
    simulated campaign into out_dir; returns the manifest as a dict."""
    import json
    import yaml
    from . import calfiles, pcap

    say = progress or (lambda message: None)
    out = pathlib.Path(out_dir)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    obs = result.observations
    for j, data in enumerate(result.scans):
        info = data.info
        pcap.write_pcap(out / info.pcap, data.payloads(), data.timestamps_s)
        np.save(out / "labels" / f"{info.name}.npy", data.labels())
        say(f"wrote scan {j + 1}/{len(result.scans)} {info.pcap}: {len(data.rotation)} packets, "
            f"{int(np.count_nonzero(data.range_raw))} returns, "
            f"{int(np.count_nonzero(data.labels() >= 0))} labelled")
    calfiles.write_calibration(result.factory_table, str(out / "factory.xml"))
    calfiles.write_calibration(result.true_table, str(out / "truth.yaml"))
    write_evaluation(result, out, progress=say)
    truth = truth_document(result, preset)
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    manifest = manifest_document(result, preset)
    text = "# Simulated calibration campaign (beamcal simulate): a field book of the scans.\n" + \
        yaml.safe_dump(manifest, sort_keys=False, default_flow_style=None, allow_unicode=True)
    (out / "manifest.yaml").write_text(text, encoding="utf-8")
    say(f"wrote {out / 'manifest.yaml'}: {len(result.scans)} scans, {len(obs)} returns, "
        f"{int(np.count_nonzero(obs.plane >= 0))} labelled on "
        f"{len(np.unique(obs.plane[obs.plane >= 0]))} planes")
    return manifest


EVALUATION_FORMAT = ("evaluation/NAME.pcap: a noise-free scan (no range or encoder noise, 2 mm range "
                     "quantisation, the true table truth.yaml) from a pose not in the campaign; "
                     "evaluation/NAME.truth.npy: float64 (N, 3) true points in the sensor frame (the "
                     "Eq. (1) point of the true table from the unquantised true range and the true beam "
                     "angle) of every return, in the order beamcal-correct --csv and "
                     "beamcal.packets.decode_packets emit them (packet, block, position; no-return "
                     "slots skipped); evaluation/truth.bcal: the true table for beamcal-correct")


def write_evaluation(result: SimulatedSite, out_dir, progress=None) -> list:
    """Write evaluation/NAME.pcap, NAME.truth.npy and truth.bcal; returns the truth.json entries."""
    import re
    from . import pcap, table_io
    say = progress or (lambda message: None)
    folder = pathlib.Path(out_dir) / "evaluation"
    written = set()
    if result.evaluation:
        folder.mkdir(parents=True, exist_ok=True)
    for ev in result.evaluation or []:
        name = ev.data.info.name
        pcap.write_pcap(folder / f"{name}.pcap", ev.data.payloads(), ev.data.timestamps_s)
        np.save(folder / f"{name}.truth.npy", np.ascontiguousarray(ev.truth_xyz, dtype=np.float64))
        written |= {f"{name}.pcap", f"{name}.truth.npy"}
        say(f"wrote evaluation scan {ev.data.info.pcap}: {len(ev.truth_xyz)} returns")
    if result.evaluation:
        table_io.write_table(result.true_table.copy(label="simulated truth"), folder / "truth.bcal")
    # evaluation scans of an earlier run into the same directory would be taken for this site's
    if folder.is_dir():
        stale = [f for f in folder.iterdir() if f.name not in written
                 and re.fullmatch(r"eval\d+_az\d{3}_tilt\d{2}\.(pcap|truth\.npy)", f.name)]
        for f in stale:
            f.unlink()
        if stale:
            say(f"removed {len(stale)} evaluation files of an earlier run from {folder}")
    return evaluation_entries(result)


def evaluation_entries(result: SimulatedSite) -> list:
    """truth.json's list of the evaluation scans."""
    out = []
    for ev in result.evaluation or []:
        name = ev.data.info.name
        out.append({"name": name, "pcap": f"evaluation/{name}.pcap", "truth": f"evaluation/{name}.truth.npy",
                    "returns": int(len(ev.truth_xyz)),
                    "pose": dict(zip(geometry.POSE_NAMES, map(float, ev.pose))),
                    "max_range_m": float(np.max(ev.range_true_m)) if len(ev.range_true_m) else 0.0})
    return out


def manifest_document(result: SimulatedSite, preset: str = "") -> dict:
    """manifest.yaml in the layout beamcal.manifest reads: the field book (station positions,
    azimuths and tilts with the errors of config.fieldbook, see make_fieldbook), the measured
    baselines, where the labels and the truth are."""
    cfg = result.config
    fb = result.fieldbook or make_fieldbook(cfg, [s.info for s in result.scans], result.true_poses,
                                            result.stations, result.seed)
    stations = {}
    for name in result.stations:
        x, y, z = fb["stations"][name]["written_m"]
        stations[name] = {"x_m": x, "y_m": y, "z_m": z}
    written = {entry["name"]: entry for entry in fb["scans"]}
    noise = cfg.fieldbook
    return {
        "sensor": "hdl64e_s2",
        "generator": {"command": "calibrate.py simulate", "preset": preset, "seed": result.seed},
        "site": cfg.site_kind,
        "note": ("a field book: azimuth_deg is the heading κ and tilt_deg the tilt ω of "
                 "r = Rz(κ)·Ry(φ)·Rx(ω)·l + t as read in the field (true values plus errors of σ "
                 f"{noise.heading_sigma_deg:g}° and {noise.tilt_sigma_deg:g}°; level scans "
                 + ("too" if noise.level_tilt_noisy else "written as 0") + "); station positions "
                 f"are the true ones plus errors of σ {noise.position_sigma_m:g} m; the level scans of "
                 "a station share one origin, tilted scans are turned about a hinge "
                 f"{cfg.tilt_hinge_m} m below it"),
        "stations": stations,
        "scans": [{"name": s.info.name, "pcap": s.info.pcap, "station": s.info.station,
                   "azimuth_deg": float(written[s.info.name]["azimuth_written_deg"]),
                   "tilt_deg": float(written[s.info.name]["tilt_written_deg"])}
                  for s in result.scans],
        "baselines": [{"station_a": b.station_a, "station_b": b.station_b,
                       "distance_m": round(float(b.distance_m), 4), "sigma_m": float(b.sigma_m),
                       "between": "Eq. (1) origins of the level scans of the two stations"}
                      for b in result.baselines],
        # the simulator's plane labels are its truth, not part of a field book: `run` extracts
        # the planes itself unless given --labels DIR
        "simulator_labels": "labels",
        "labels_format": LABELS_FORMAT,
        "factory": "factory.xml",
        "truth": {"table": "truth.yaml", "poses_planes": "truth.json"},
    }


def truth_document(result: SimulatedSite, preset: str = "") -> dict:
    obs = result.observations
    labelled = obs.plane >= 0
    counts = np.bincount(obs.plane[labelled], minlength=len(result.true_planes))
    poses = [dict(zip(("name",) + geometry.POSE_NAMES, (s.info.name, *map(float, p))))
             for s, p in zip(result.scans, result.true_poses)]
    params = result.true_table.parameters()
    from .model import PARAMETER_NAMES
    return {
        "seed": result.seed,
        "preset": preset,
        "pose_convention": "r = Rz(kappa)·Ry(phi)·Rx(omega)·l + t, angles in radians, t in metres",
        "plane_convention": "n·r + d = 0, |n| = 1, n toward the side the scanner sees",
        "poses": poses,
        "planes": [{"id": k, "name": name, "normal": list(map(float, g[:3])), "d_m": float(g[3]),
                    "points": int(counts[k]), "used": k not in result.dropped_planes}
                   for k, (name, g) in enumerate(zip(result.plane_names, result.true_planes))],
        "site": result.config.site_kind,
        "stations": {k: list(map(float, v)) for k, v in result.stations.items()},
        "fieldbook": {**(result.fieldbook or {}),
                      "relation": "written = true + error (manifest.yaml)"
                                  + ("; azimuths modulo 360°" if result.config.fieldbook.wrap_azimuth else "")
                                  + "; positions are the level-scan origins"},
        "moving_scans": {name: {"velocity_m_s": list(map(float, v)),
                                "pose_at": "first firing of the first packet; the origin moves by "
                                           "velocity × firing time (packets.firing_time_us)"}
                         for name, v in (result.velocities or {}).items()},
        "evaluation": {"format": EVALUATION_FORMAT, "table": "evaluation/truth.bcal",
                       "scans": evaluation_entries(result)},
        "baselines_true_m": {f"{b.station_a}-{b.station_b}":
                             float(np.linalg.norm(result.stations[b.station_a] - result.stations[b.station_b]))
                             for b in result.baselines},
        "true_table": {name: list(map(float, params[:, k])) for k, name in enumerate(PARAMETER_NAMES)},
        "factory_table": {name: list(map(float, result.factory_table.parameters()[:, k]))
                          for k, name in enumerate(PARAMETER_NAMES)},
        "counts": {"scans": len(result.scans), "returns": len(obs),
                   "labelled": int(np.count_nonzero(labelled)),
                   "planes_used": int(np.count_nonzero(counts)),
                   "incidence_over_65deg": int(np.count_nonzero(result.incidence_rad > np.deg2rad(65))),
                   "max_range_m": float(obs.range_m.max()) if len(obs) else 0.0,
                   "evaluation_returns": int(sum(len(e.truth_xyz) for e in result.evaluation or []))},
        "config": result.config.to_dict(),
    }
