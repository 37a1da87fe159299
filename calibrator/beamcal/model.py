"""The sensor model of a multi-beam lidar: the per-laser table and the float64 reference of
Eq. (1) (model ``eq1``) and of the Velodyne factory two-point model (``factory_two_point``).

Formats and formulas: protocol/calibration-table.md. Everything here is vectorised numpy in
float64; the firmware's float32 kernel is tested against these functions.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from . import protocol_constants as pc

MODELS = tuple(pc.MODELS)  # ("eq1", "factory_two_point")
#: the six parameters of Eq. (1), in the order used for Jacobians and reports
PARAMETER_NAMES = ("dist_scale", "dist_offset_m", "vert_correction_rad",
                   "rot_correction_rad", "horiz_offset_m", "vert_offset_m")
PARAMETER_SYMBOLS = ("s", "D", "δ", "β", "H", "V")
FACTORY_EXTRA_NAMES = ("dist_correction_x_m", "dist_correction_y_m")
FIELD_NAMES = PARAMETER_NAMES + FACTORY_EXTRA_NAMES

_TABLE = pc.CALIBRATION_TABLE
NEAR_X_M = _TABLE["two_point_near_x_m"]
NEAR_Y_M = _TABLE["two_point_near_y_m"]
FAR_M = _TABLE["two_point_far_m"]
DISTANCE_UNIT_M = pc.SENSOR_PACKET["distance_unit_m"]
CDEG_TO_RAD = np.pi / 18000.0


@dataclasses.dataclass
class CalibrationTable:
    """Per-laser calibration, structure of arrays, SI units (metres, radians)."""

    model: str
    dist_scale: np.ndarray
    dist_offset_m: np.ndarray
    vert_correction_rad: np.ndarray
    rot_correction_rad: np.ndarray
    horiz_offset_m: np.ndarray
    vert_offset_m: np.ndarray
    dist_correction_x_m: np.ndarray
    dist_correction_y_m: np.ndarray
    two_point: np.ndarray          # bool, two-point near-range terms available
    disabled: np.ndarray           # bool, laser not used
    label: str = ""
    variance_factor: float = 0.0
    created_unix_s: int = 0
    #: optional per-laser intensity terms of the vendor files, kept for conversions only:
    #: {"focal_distance_m", "focal_slope", "min_intensity", "max_intensity"} -> (n,) arrays
    intensity_params: Optional[dict] = None

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r} (expected one of {', '.join(MODELS)})")
        n = len(self.dist_scale)
        for name in FIELD_NAMES:
            setattr(self, name, np.array(getattr(self, name), dtype=np.float64).reshape(n))
        self.two_point = np.array(self.two_point, dtype=bool).reshape(n)
        self.disabled = np.array(self.disabled, dtype=bool).reshape(n)

    @property
    def laser_count(self) -> int:
        return len(self.dist_scale)

    @classmethod
    def identity(cls, laser_count: int = 64, model: str = "eq1") -> "CalibrationTable":
        zeros = np.zeros(laser_count)
        return cls(model=model, dist_scale=np.ones(laser_count), dist_offset_m=zeros,
                   vert_correction_rad=zeros, rot_correction_rad=zeros, horiz_offset_m=zeros,
                   vert_offset_m=zeros, dist_correction_x_m=zeros, dist_correction_y_m=zeros,
                   two_point=np.zeros(laser_count, bool), disabled=np.zeros(laser_count, bool))

    def copy(self, **changes) -> "CalibrationTable":
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields = {k: (v.copy() if isinstance(v, (np.ndarray, dict)) else v) for k, v in fields.items()}
        fields.update(changes)
        return CalibrationTable(**fields)

    def parameters(self) -> np.ndarray:
        """(laser_count, 6) array of s, D, δ, β, H, V."""
        return np.stack([getattr(self, n) for n in PARAMETER_NAMES], axis=1)

    def with_parameters(self, parameters: np.ndarray, model: str = "eq1") -> "CalibrationTable":
        """A copy with s, D, δ, β, H, V replaced (and the model, default eq1)."""
        parameters = np.asarray(parameters, dtype=np.float64)
        changes = {n: parameters[:, k].copy() for k, n in enumerate(PARAMETER_NAMES)}
        return self.copy(model=model, **changes)

    def as_eq1(self) -> "CalibrationTable":
        """The same s, D, δ, β, H, V as an Eq. (1) table (two-point terms dropped)."""
        return self.copy(model="eq1", two_point=np.zeros(self.laser_count, bool))


def eq1_points(table: CalibrationTable, laser, range_m, encoder_rad) -> np.ndarray:
    """Eq. (1): scanner-frame points (N, 3) for raw ranges R [m] and encoder angles ε [rad]."""
    laser = np.asarray(laser, dtype=np.intp)
    range_m = np.asarray(range_m, dtype=np.float64)
    theta = np.asarray(encoder_rad, dtype=np.float64) - table.rot_correction_rad[laser]
    r = table.dist_scale[laser] * range_m + table.dist_offset_m[laser]
    return _assemble(table, laser, theta, r, r, r)


def factory_points(table: CalibrationTable, laser, range_m, encoder_rad) -> np.ndarray:
    """Velodyne factory model with near-range two-point terms, as velodyne-decoder 3.1 does it."""
    laser = np.asarray(laser, dtype=np.intp)
    range_m = np.asarray(range_m, dtype=np.float64)
    theta = np.asarray(encoder_rad, dtype=np.float64) - table.rot_correction_rad[laser]
    d = table.dist_offset_m[laser]
    dx = np.broadcast_to(d, range_m.shape).astype(np.float64).copy()
    dy = dx.copy()
    dz = dx.copy()
    near = table.two_point[laser] & (range_m < FAR_M)
    if np.any(near):
        xy = (range_m + d) * np.cos(table.vert_correction_rad)[laser]
        kx = (np.abs(xy * np.sin(theta)) - NEAR_X_M) / (FAR_M - NEAR_X_M)
        ky = (np.abs(xy * np.cos(theta)) - NEAR_Y_M) / (FAR_M - NEAR_Y_M)
        dx_near = kx * d + (1.0 - kx) * table.dist_correction_x_m[laser]
        dy_near = ky * d + (1.0 - ky) * table.dist_correction_y_m[laser]
        dx = np.where(near, dx_near, dx)
        dy = np.where(near, dy_near, dy)
        dz = np.where(near, 0.5 * (dx_near + dy_near), dz)
    return _assemble(table, laser, theta, range_m + dx, range_m + dy, range_m + dz)


def table_points(table: CalibrationTable, laser, range_m, encoder_rad) -> np.ndarray:
    """Scanner-frame points with the table's own model (eq1 or factory two-point)."""
    if table.model == "eq1":
        return eq1_points(table, laser, range_m, encoder_rad)
    return factory_points(table, laser, range_m, encoder_rad)


def _assemble(table, laser, theta, rx, ry, rz) -> np.ndarray:
    # the vertical angles' sine and cosine per laser, then per point (a gather, not two sines)
    cos_d = np.cos(table.vert_correction_rad)[laser]
    sin_d = np.sin(table.vert_correction_rad)[laser]
    sin_t, cos_t = np.sin(theta), np.cos(theta)
    h = table.horiz_offset_m[laser]
    out = np.empty(np.shape(theta) + (3,))
    out[..., 0] = rx * cos_d * sin_t - h * cos_t
    out[..., 1] = ry * cos_d * cos_t + h * sin_t
    out[..., 2] = rz * sin_d + table.vert_offset_m[laser]
    return out


def sensor_points(table: CalibrationTable, laser, range_raw, azimuth_cdeg) -> np.ndarray:
    """Points for raw packet values: range in 2 mm units and the firing angle in 0.01° (the
    firmware's inputs; float: ε + φ, or the rounded ε)."""
    range_m = np.asarray(range_raw, dtype=np.float64) * DISTANCE_UNIT_M
    encoder_rad = np.asarray(azimuth_cdeg, dtype=np.float64) * CDEG_TO_RAD
    if table.model == "eq1":
        return eq1_points(table, laser, range_m, encoder_rad)
    return factory_points(table, laser, range_m, encoder_rad)


def decoded_points(table: CalibrationTable, decoded) -> tuple:
    """Reference points of decoded returns (beamcal.packets.DecodedPoints) as the firmware emits
    them: returns of disabled lasers (or lasers beyond the table) are dropped.

    Returns (keep, xyz): keep (N,) bool over the decoded returns, xyz (keep.sum(), 3)."""
    laser = np.asarray(decoded.laser, dtype=np.intp)
    keep = laser < table.laser_count
    keep[keep] = ~table.disabled[laser[keep]]
    xyz = sensor_points(table, laser[keep], np.asarray(decoded.range_raw)[keep],
                        np.asarray(getattr(decoded, "encoder_cdeg", decoded.azimuth_cdeg))[keep])
    return keep, xyz
