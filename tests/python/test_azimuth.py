"""The firing angle without the 0.01° rounding (protocol/sensor-packet.md, "The encoder angle").

The TRUE table's points on long-range simulated scans (the yard, ranges to 120 m) through the
firmware corrector `beamcal-correct` reach the range-quantisation floor (2 mm steps: 0.577 mm
RMS along the beam) with the default interpolated angle, and not with velodyne-decoder's rounding
(`--azimuth rounded`), whose error grows with the range (up to 0.005°: 8.7 mm at 100 m). The
simulator's truth is the sensor's own interpolation between the block rotations (it cannot know
the head better than its encoder), computed here once more in float64 from the packets as a
check of the binary32 rule.
"""
import dataclasses
import os
import subprocess

import numpy as np
import pytest

from beamcal import packets, pcap, simulation, table_io
from beamcal.model import decoded_points
from beamcal.site import build_site
from conftest import beamcal_build

FLOOR_M = 0.65e-3          # the acceptance: 2 mm / sqrt(12) = 0.577 mm plus float32 and margin
SEED = 8


@pytest.fixture(scope="module")
def long_range_scans(tmp_path_factory):
    """Four noise-free evaluation scans of the yard (every 4th packet of one revolution), their
    pcaps, the true points and the true table."""
    config = simulation.SimulationConfig.small().with_site("yard", evaluation_scans=4,
                                                           packet_stride=4, max_range_m=120.0)
    site = build_site(dataclasses.replace(config.site), config.site_kind)
    factory = simulation.factory_table_from(config.factory_path)
    truth = simulation.perturbed_table(factory, config.corrections, np.random.default_rng(SEED))
    scans = simulation.simulate_evaluation(config, site, truth, SEED)
    folder = tmp_path_factory.mktemp("azimuth")
    table_io.write_table(truth.copy(label="simulated truth"), folder / "truth.bcal")
    paths = []
    for ev in scans:
        path = folder / f"{ev.data.info.name}.pcap"
        pcap.write_pcap(path, ev.data.payloads(), ev.data.timestamps_s)
        paths.append(path)
    return folder / "truth.bcal", paths, scans, truth


def _correct(table_path, pcap_path, *options, kernel_path=None):
    binary = beamcal_build() / "bin" / "beamcal-correct"
    if not binary.is_file():
        pytest.fail(f"{binary} not found: run `make build` first (or set BEAMCAL_BUILD)")
    env = dict(os.environ)
    if kernel_path:
        env["BEAMCAL_KERNEL_PATH"] = kernel_path
    out = subprocess.run([str(binary), "--table", str(table_path), str(pcap_path), "--csv", "-",
                          *options], capture_output=True, text=True, timeout=120, env=env,
                         check=True).stdout
    rows = np.array(out.split("\n", 1)[1].replace("\n", ",").rstrip(",").split(","), dtype=np.float64)
    return rows.reshape(-1, 9)


def _rms(error):
    return float(np.sqrt(np.mean(np.sum(error ** 2, axis=1))))


def _errors(scans, points):
    truth = np.concatenate([ev.truth_xyz for ev in scans])
    xyz = np.concatenate(points)
    assert xyz.shape == truth.shape, "beamcal-correct emitted another set of returns"
    return xyz - truth, np.linalg.norm(truth, axis=1)


def test_truth_is_the_interpolation_in_float64(long_range_scans):
    """ε + φ of the binary32 rule equals the float64 interpolation between the packets' block
    rotations within 1e-4 of a unit (the simulator's truth is the former)."""
    _, _, scans, _ = long_range_scans
    for ev in scans[:2]:
        rotation = ev.data.rotation.astype(np.int64)
        eps, frac = packets.encoder_angle(rotation, np.zeros(len(rotation), bool))
        diff = (rotation[:, 11] - rotation[:, 0]) % 36000
        column_t = packets.firing_time_us(np.arange(12), 0)
        t = packets.firing_time_us(np.arange(12)[:, None], np.arange(32)[None, :]) - column_t[:, None]
        exact = rotation[:, :, None] + (diff / 240.0)[:, None, None] * t[None]
        delta = np.mod(eps + frac.astype(np.float64) - exact + 18000, 36000) - 18000
        assert np.max(np.abs(delta)) < 1e-4
        assert np.max(np.abs(frac)) <= 0.5 + 2 ** -7


@pytest.mark.parametrize("kernel_path", [None, "generic"], ids=["dispatched", "generic"])
def test_true_table_reaches_the_quantisation_floor(long_range_scans, kernel_path):
    table_path, paths, scans, _ = long_range_scans
    if kernel_path:
        support = subprocess.run([str(beamcal_build() / "bin" / "beamcal-correct"), "--kernel-paths"],
                                 capture_output=True, text=True, check=True).stdout
        if f"{kernel_path} yes" not in support:
            pytest.skip(f"kernel path {kernel_path} not run here")
    results = {}
    for mode in ("interpolated", "rounded"):
        points = [_correct(table_path, p, "--azimuth", mode, kernel_path=kernel_path)[:, 6:9]
                  for p in paths]
        error, distance = _errors(scans, points)
        far = distance > 20.0
        very_far = distance > 100.0
        results[mode] = (_rms(error), _rms(error[far]), _rms(error[very_far]))
        print(f"{mode}: {len(error)} points ({very_far.sum()} beyond 100 m, max "
              f"{distance.max():.1f} m): RMS 3-D {results[mode][0] * 1e3:.3f} mm, beyond 20 m "
              f"{results[mode][1] * 1e3:.3f} mm, beyond 100 m {results[mode][2] * 1e3:.3f} mm")
        if mode == "interpolated":
            assert very_far.sum() >= 1000 and distance.max() > 110.0
    interpolated, rounded = results["interpolated"], results["rounded"]
    assert interpolated[0] <= FLOOR_M and interpolated[1] <= FLOOR_M and interpolated[2] <= FLOOR_M
    # the rounding: uniform over ±0.005°, RMS 0.0029° ≈ 5 mm at 100 m
    assert rounded[0] > 1.3 * interpolated[0]
    assert rounded[2] > 3 * FLOOR_M


def test_default_mode_is_interpolated_and_agrees_with_the_reference(long_range_scans):
    """beamcal-correct without --azimuth equals the interpolated mode, and the float64 reference
    (beamcal.model on beamcal.packets, the calibrator's decoding) reaches the same floor."""
    table_path, paths, scans, truth = long_range_scans
    default = _correct(table_path, paths[0])
    assert np.array_equal(default, _correct(table_path, paths[0], "--azimuth", "interpolated"))
    assert not np.array_equal(default, _correct(table_path, paths[0], "--azimuth", "rounded"))
    reference = []
    for p in paths:
        decoded = packets.decode_packets(pcap.read_udp_payloads(p).payloads)
        keep, xyz = decoded_points(truth, decoded)
        assert keep.all()
        reference.append(xyz)
    error, _ = _errors(scans, reference)
    assert _rms(error) <= FLOOR_M
    rounded = [decoded_points(truth, packets.decode_packets(pcap.read_udp_payloads(p).payloads,
                                                            azimuth="rounded"))[1] for p in paths]
    assert _rms(_errors(scans, rounded)[0]) > 1.3 * _rms(error)
