"""beamcal's factory model agrees with velodyne-decoder 3.1 to ≤ 1 mm, point for point.

Same packets, same calibration file (real 64-laser factory files; the db.xml ones converted to
YAML by beamcal, since velodyne-decoder reads YAML only), frame change x_ros = y, y_ros = −x.
velodyne-decoder drops points whose corrected distance R + D (plain R without "advanced"
calibration) is outside [min_range, max_range]: compared once with the filter opened wide (every
return) and once with its defaults (beamcal applies the same rule to count).
"""
import numpy as np
import pytest

from beamcal import packets
from beamcal.calfiles import read_calibration, write_calibration
from beamcal.model import sensor_points
from conftest import FACTORY_XML, FACTORY_YAML, VECTORS

import velodyne_decoder as vd  # a test dependency (requirements.txt): missing means failing, not skipping

TOLERANCE_M = 1e-3
CALIBRATIONS = FACTORY_YAML + FACTORY_XML


def _packets():
    """Random single-return packets (all azimuths, 0.9–131 m, half of them in the two-point
    region), the golden single-return sets, and the dual-return set."""
    rng = np.random.default_rng(64)
    p = 40
    near = rng.random((p, 12, 32)) < 0.5
    rr = np.where(near, rng.integers(450, 12520, (p, 12, 32)), rng.integers(450, 65536, (p, 12, 32)))
    rr[rng.random(rr.shape) < 0.05] = 0
    column = np.repeat(np.arange(6), 2)
    rot = (rng.integers(0, 36000, (p, 1)) + rng.integers(10, 25, (p, 1)) * column) % 36000
    single = [packets.encode_packets(rr, rng.integers(0, 256, rr.shape), rot, np.zeros(p))]
    for name in ("single_all_lasers", "encoder_wrap", "range_extremes", "near_range"):
        single.append(np.frombuffer((VECTORS / "packets" / f"{name}.bin").read_bytes(), np.uint8).reshape(-1, 1206))
    dual = np.frombuffer((VECTORS / "packets" / "dual_return.bin").read_bytes(), np.uint8).reshape(-1, 1206)
    return np.concatenate(single), dual


SINGLE, DUAL = _packets()


def _zero_gps(payloads):
    out = payloads.copy()
    out[:, 1200:1204] = 0           # same device time for every packet: time = firing offset
    return out


@pytest.fixture(scope="module", params=CALIBRATIONS, ids=lambda p: p.name)
def calibration(request, tmp_path_factory):
    path = request.param
    table = read_calibration(path)
    if path.suffix == ".xml":
        yaml_path = tmp_path_factory.mktemp("cal") / (path.stem + ".yaml")
        write_calibration(table, yaml_path)
        path = yaml_path
    return table, vd.Calibration.read(str(path))


def _velodyne(calib, payloads, **limits):
    config = vd.Config(model=vd.Model.HDL64E_S2, calibration=calib, **limits)
    _, cloud = vd.ScanDecoder(config).decode([vd.VelodynePacket(0.0, row) for row in payloads])
    return np.asarray(cloud)


def _beamcal(table, payloads, azimuth=packets.AZIMUTH_ROUNDED):
    """beamcal's points in velodyne-decoder's frame; by default with its 0.01° rounding of the
    firing angle (the "rounded" mode of sensor-packet.md), which the agreement needs."""
    d = packets.decode_packets(payloads, azimuth=azimuth)
    xyz = sensor_points(table, d.laser, d.range_raw, d.encoder_cdeg)
    ros = np.stack([xyz[:, 1], -xyz[:, 0], xyz[:, 2]], axis=1)
    return d, ros


def _velodyne_order(d):
    """velodyne-decoder's emission order: for dual packets, per strongest block and laser the
    last return first, then the strongest."""
    strongest_block = np.where(d.dual & (d.block % 4 >= 2), d.block - 2, d.block)
    is_strongest = ~(d.dual & (d.block % 4 >= 2))
    return np.lexsort((is_strongest, d.position, strongest_block, d.packet))


@pytest.mark.parametrize("mode", ["single", "dual"])
def test_points_agree_to_a_millimetre(calibration, mode):
    table, calib = calibration
    payloads = _zero_gps(SINGLE if mode == "single" else DUAL)
    theirs = _velodyne(calib, payloads, min_range=-1e6, max_range=1e6)
    d, ours = _beamcal(table, payloads)
    order = _velodyne_order(d)
    assert len(theirs) == len(ours) == len(d), "point counts differ"
    ours = ours[order]
    error = np.linalg.norm(theirs[:, :3] - ours, axis=1)
    print(f"{table.label} {mode}: {len(ours)} points, max |Δ| = {error.max() * 1e3:.4f} mm,"
          f" RMS {np.sqrt(np.mean(error ** 2)) * 1e3:.4f} mm")
    assert error.max() <= TOLERANCE_M, f"max error {error.max() * 1e3:.3f} mm at point {error.argmax()}"
    # firing time offsets (velodyne-decoder: seconds after the packet's device time)
    np.testing.assert_allclose(theirs[:, 4], d.time_offset_us[order] * 1e-6, atol=1e-9)
    if mode == "dual":
        return_type = theirs[:, 7].astype(int)
        assert len(set(return_type.tolist())) == 3     # last, strongest, both (equal)


def test_default_interpolated_angle_differs_by_the_rounding(calibration):
    """The default (interpolated, unrounded) firing angle differs from velodyne-decoder's by its
    rounding: up to 0.005° (≈ 11 mm at 131 m), so the agreement above needs the rounded mode."""
    table, calib = calibration
    payloads = _zero_gps(SINGLE)
    theirs = _velodyne(calib, payloads, min_range=-1e6, max_range=1e6)
    d, ours = _beamcal(table, payloads, azimuth=packets.AZIMUTH_INTERPOLATED)
    ours = ours[_velodyne_order(d)]
    error = np.linalg.norm(theirs[:, :3] - ours, axis=1)
    horizontal = d.range_m * np.cos(table.vert_correction_rad[d.laser])
    bound = horizontal * np.radians(0.005 + 2 ** -7 * 0.01) + TOLERANCE_M
    assert error.max() > 3 * TOLERANCE_M
    assert np.all(error <= bound[_velodyne_order(d)])


def test_counts_with_velodyne_default_range_filter(calibration):
    table, calib = calibration
    payloads = _zero_gps(SINGLE)
    config = vd.Config(model=vd.Model.HDL64E_S2, calibration=calib)
    theirs = _velodyne(calib, payloads, min_range=config.min_range, max_range=config.max_range)
    d, ours = _beamcal(table, payloads)
    corrected = d.range_m + table.dist_offset_m[d.laser]
    f32 = np.float32
    keep = (corrected.astype(f32) >= f32(config.min_range)) & (corrected.astype(f32) <= f32(config.max_range))
    assert len(theirs) == int(keep.sum())
    assert np.max(np.linalg.norm(theirs[:, :3] - ours[keep], axis=1)) <= TOLERANCE_M


def test_at_least_three_real_64_laser_files():
    assert len(CALIBRATIONS) >= 3
    assert all(read_calibration(p).laser_count == 64 for p in CALIBRATIONS)


def test_basic_calibration_path(tmp_path):
    """Only rot/vert corrections and V: velodyne-decoder takes its non-"advanced" branch (no D, H
    or two-point terms, range filter on R itself); beamcal's Eq. (1) with D = H = 0 matches."""
    full = read_calibration(FACTORY_YAML[0])
    zeros = np.zeros(full.laser_count)
    table = full.copy(dist_offset_m=zeros, horiz_offset_m=zeros, dist_correction_x_m=zeros,
                      dist_correction_y_m=zeros, two_point=zeros.astype(bool), intensity_params=None,
                      model="eq1")
    write_calibration(table, tmp_path / "basic.yaml")
    calib = vd.Calibration.read(str(tmp_path / "basic.yaml"))
    payloads = _zero_gps(SINGLE)
    theirs = _velodyne(calib, payloads, min_range=1.0, max_range=100.0)
    d, ours = _beamcal(table, payloads)
    keep = (d.range_m.astype(np.float32) >= np.float32(1.0)) & (d.range_m.astype(np.float32) <= np.float32(100.0))
    assert len(theirs) == int(keep.sum()) < len(d)
    error = np.linalg.norm(theirs[:, :3] - ours[keep], axis=1)
    assert error.max() <= TOLERANCE_M
    # intensity is passed through unchanged on this branch
    assert np.array_equal(theirs[:, 3].astype(int), d.intensity[keep].astype(int))
