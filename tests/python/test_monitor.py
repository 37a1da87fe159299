"""The health monitor's library (firmware/monitor, C++17 + Eigen) through ctypes: the plane fit and
the weighted least squares against numpy on the same points, and the BEAMCAL_MONITOR CAN frame
encoded by the library decoded with cantools (protocol/beamcal.dbc)."""
from __future__ import annotations

import ctypes
import math
import os
import pathlib

import cantools
import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
DBC = ROOT / "protocol" / "beamcal.dbc"


def library() -> ctypes.CDLL:
    build = os.environ.get("BEAMCAL_BUILD")
    path = pathlib.Path(build or ROOT / "build") / "lib" / "libbeamcal_monitor.so"
    if not path.exists():
        if build:
            pytest.fail(f"{path} missing: the C build did not produce the monitor's shared library")
        pytest.skip(f"{path} not built (make build)")
    lib = ctypes.CDLL(str(path))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.bc_monitor_fit_plane.argtypes = [dp, ctypes.c_size_t, dp, dp, dp]
    lib.bc_monitor_solve_wls.argtypes = [dp, dp, dp, ctypes.c_size_t, ctypes.c_size_t, dp, dp]
    lib.bc_monitor_encode_can.argtypes = [ctypes.c_void_p, ctypes.c_uint8, ctypes.c_void_p]
    return lib


def _p(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


@pytest.mark.parametrize("seed", range(5))
def test_plane_fit_matches_numpy(seed):
    lib = library()
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    u = np.cross(n, [0.3, 0.1, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    k = int(rng.integers(5, 40))
    pts = (rng.normal(size=(k, 1)) * 0.5 * u + rng.normal(size=(k, 1)) * 0.2 * v
           + rng.normal(size=(k, 1)) * 0.01 * n + rng.normal(size=3) * 10)
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    normal, centroid, ev = np.zeros(3), np.zeros(3), np.zeros(3)
    assert lib.bc_monitor_fit_plane(_p(pts), k, _p(normal), _p(centroid), _p(ev)) == 0
    c = pts.mean(axis=0)
    w, vec = np.linalg.eigh(np.cov((pts - c).T, bias=True))
    np.testing.assert_allclose(centroid, c, atol=1e-12)
    np.testing.assert_allclose(ev, w, rtol=1e-9, atol=1e-14)
    assert abs(abs(normal @ vec[:, 0]) - 1.0) < 1e-10


@pytest.mark.parametrize("seed", range(5))
def test_weighted_least_squares_matches_numpy(seed):
    lib = library()
    rng = np.random.default_rng(100 + seed)
    n, k = 300, 4
    # the ground fit's design: 1, x, y, horizontal distance
    xy = rng.uniform(-30, 30, size=(n, 2))
    a = np.ascontiguousarray(np.c_[np.ones(n), xy, np.hypot(xy[:, 0], xy[:, 1])])
    y = a @ np.array([-1.9, 0.003, -0.005, 0.0017]) + rng.normal(0, 0.015, n)
    w = rng.uniform(0.2, 1.0, n)
    x, cov = np.zeros(k), np.zeros(k * k)
    assert lib.bc_monitor_solve_wls(_p(a), _p(y), _p(w), n, k, _p(x), _p(cov)) == 0
    sw = np.sqrt(w)
    ref = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)[0]
    ref_cov = np.linalg.inv(a.T @ (a * w[:, None]))
    np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cov.reshape(k, k), ref_cov, rtol=1e-8, atol=1e-14)


class Summary(ctypes.Structure):
    """bc_monitor_summary (bc_monitor.h), field for field."""
    _fields_ = [("state", ctypes.c_int), ("worst_laser", ctypes.c_int), ("worst_parameter", ctypes.c_int),
                ("worst_statistic", ctypes.c_double), ("suspect_lasers", ctypes.c_int),
                ("stale_lasers", ctypes.c_int), ("common_state", ctypes.c_int),
                ("common_delta_rad", ctypes.c_double), ("common_delta_sigma_rad", ctypes.c_double),
                ("common_window_delta_rad", ctypes.c_double), ("common_window_sigma_rad", ctypes.c_double),
                ("common_statistic", ctypes.c_double), ("tilt_roll_rad", ctypes.c_double),
                ("tilt_pitch_rad", ctypes.c_double), ("time_s", ctypes.c_double),
                ("windows", ctypes.c_uint64), ("packets_pushed", ctypes.c_uint64),
                ("packets_dropped", ctypes.c_uint64), ("packets_processed", ctypes.c_uint64),
                ("observations", ctypes.c_uint64), ("ground_points", ctypes.c_uint64)]


class Frame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("dlc", ctypes.c_uint8), ("data", ctypes.c_uint8 * 8)]


CASES = [
    dict(state=2, common_state=0, worst_laser=17, worst_parameter=0, worst_statistic=31.27,
         common_delta_deg=0.0213, flagged=1, counter=5),
    dict(state=0, common_state=2, worst_laser=63, worst_parameter=3, worst_statistic=0.0,
         common_delta_deg=-0.1004, flagged=0, counter=15),
    dict(state=3, common_state=3, worst_laser=127, worst_parameter=7, worst_statistic=5000.0,
         common_delta_deg=9.0, flagged=200, counter=0),
]


@pytest.mark.parametrize("case", CASES)
def test_can_frame_round_trips_through_cantools(case):
    lib = library()
    s = Summary(state=case["state"], common_state=case["common_state"], worst_laser=case["worst_laser"],
                worst_parameter=case["worst_parameter"], worst_statistic=case["worst_statistic"],
                common_delta_rad=math.radians(case["common_delta_deg"]), suspect_lasers=case["flagged"],
                stale_lasers=0)
    f = Frame()
    assert lib.bc_monitor_encode_can(ctypes.byref(s), case["counter"], ctypes.byref(f)) == 0
    db = cantools.database.load_file(str(DBC), strict=True)
    message = db.get_message_by_name("BEAMCAL_MONITOR")
    assert f.id == message.frame_id == 0x6B4 and f.dlc == 8
    data = bytes(f.data)
    decoded = message.decode(data, decode_choices=False)
    assert decoded["state"] == case["state"]
    assert decoded["common_state"] == case["common_state"]
    assert decoded["worst_laser"] == case["worst_laser"]
    assert decoded["worst_parameter"] == (case["worst_parameter"] if case["worst_laser"] != 127 else 7)
    assert decoded["worst_statistic"] == pytest.approx(min(case["worst_statistic"], 1638.3), abs=0.05)
    assert decoded["common_delta"] == pytest.approx(min(abs(case["common_delta_deg"]), 1.6383), abs=5e-5)
    assert decoded["common_delta_negative"] == (1 if case["common_delta_deg"] < 0 else 0)
    assert decoded["flagged_lasers"] == min(case["flagged"], 127)
    assert decoded["counter"] == case["counter"]
    from crccheck.crc import Crc8SaeJ1850
    assert decoded["crc"] == Crc8SaeJ1850.calc(bytes([f.id & 0xFF, f.id >> 8]) + data[:7])
    # and back: cantools encodes the same bytes from the decoded signals
    assert message.encode(decoded, scaling=True, strict=True) == data
