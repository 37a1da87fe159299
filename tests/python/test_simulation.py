"""beamcal.simulation and `calibrate.py simulate`: truth consistency, noise, pcap round trip,
determinism."""
import dataclasses
import filecmp
import json

import numpy as np
import pytest

from beamcal import calfiles, cli, geometry, model, packets, pcap, simulation
from beamcal.simulation import SimulationConfig

SEED = 11


def _misclosure(result, table, range_m, encoder_rad, mask):
    """Point-to-plane distances of the labelled points (true poses and planes)."""
    obs = result.observations
    mask = mask & (obs.plane >= 0)
    local = model.eq1_points(table, obs.laser[mask], range_m[mask], encoder_rad[mask])
    out = np.empty(len(local))
    scan = obs.scan[mask]
    for j, pose in enumerate(result.true_poses):
        k = scan == j
        r = geometry.transform(pose, local[k])
        g = result.true_planes[obs.plane[mask][k]]
        out[k] = np.sum(r * g[:, :3], axis=1) + g[:, 3]
    return out


@pytest.fixture(scope="module")
def small():
    return simulation.simulate_site(SimulationConfig.small(), SEED)


@pytest.fixture(scope="module")
def noise_free():
    config = SimulationConfig.small(range_sigma_m=0.0, encoder_sigma_rad=0.0)
    return simulation.simulate_site(config, SEED)


@pytest.fixture(scope="module")
def written(tmp_path_factory, small):
    out = tmp_path_factory.mktemp("sim")
    simulation.write_campaign(small, out, preset="small")
    return out


def test_small_preset_network(small):
    obs = small.observations
    assert len(obs.scans) == 16 and small.true_poses.shape == (16, 6)
    assert 50_000 <= len(obs) <= 100_000
    assert np.mean(obs.plane >= 0) > 0.9
    assert len(np.unique(obs.plane[obs.plane >= 0])) >= 10
    assert set(np.unique(obs.laser)) == set(range(64))
    assert obs.range_m.max() > 35.0
    tilts = sorted({s.tilt_deg for s in obs.scans})
    assert tilts == [0.0, 30.0]
    # nominal κ/ω in the scan list, true ones close to them
    nominal = np.deg2rad([[s.tilt_deg, 0.0, s.azimuth_deg] for s in obs.scans])
    diff = np.angle(np.exp(1j * (small.true_poses[:, :3] - nominal)))
    assert np.all(np.abs(diff) < np.deg2rad(5.0))
    # the level scans of a station share their origin; the baseline is between those
    for name, origin in small.stations.items():
        level = [j for j, s in enumerate(obs.scans) if s.station == name and s.tilt_deg == 0]
        np.testing.assert_array_equal(small.true_poses[level, 3:], np.tile(origin, (4, 1)))
    (b,) = small.baselines
    true = np.linalg.norm(small.stations["A"] - small.stations["B"])
    assert abs(b.distance_m - true) < 5 * b.sigma_m and b.sigma_m > 0


def test_true_table_differs_from_factory_by_table6_magnitudes(small):
    true, factory = small.true_table, small.factory_table
    assert true.model == "eq1" and np.all(factory.dist_scale == 1.0)
    assert not factory.two_point.any() and not true.two_point.any()
    for name, (lo, hi, mean) in simulation.TABLE6_CORRECTIONS.items():
        corr = getattr(true, name) - getattr(factory, name)
        assert np.all(corr >= lo - 1e-15) and np.all(corr <= hi + 1e-15), name
        assert abs(corr.mean() - mean) < 0.35 * (hi - lo), name
        assert corr.std() > 0.05 * (hi - lo), name
    # the factory table as written is the Eq. (1) function with s = 1 for any reader
    reference = calfiles.read_calibration(small.config.factory_path)
    np.testing.assert_array_equal(factory.vert_correction_rad, reference.vert_correction_rad)
    np.testing.assert_array_equal(factory.dist_correction_x_m, factory.dist_offset_m)


def test_noise_free_points_lie_on_their_planes(noise_free):
    obs = noise_free.observations
    everything = np.ones(len(obs), bool)
    # before quantisation: exact up to rounding
    exact = _misclosure(noise_free, noise_free.true_table, noise_free.range_true_m,
                        noise_free.encoder_true_rad, everything)
    assert np.max(np.abs(exact)) < 1e-9
    np.testing.assert_array_equal(noise_free.encoder_true_rad, obs.encoder_rad)
    # after quantisation to 2 mm: within half a unit along the ray
    quantised = _misclosure(noise_free, noise_free.true_table, obs.range_m, obs.encoder_rad, everything)
    assert np.max(np.abs(quantised)) <= 0.5 * 0.002 * noise_free.true_table.dist_scale.max() + 1e-9
    assert np.max(np.abs(obs.range_m - noise_free.range_true_m)) <= 0.001 + 1e-12
    # the factory table does not close (it is the wrong table)
    wrong = _misclosure(noise_free, noise_free.factory_table, obs.range_m, obs.encoder_rad, everything)
    assert np.sqrt(np.mean(wrong ** 2)) > 0.01


def test_noise_levels(small):
    obs = small.observations
    cfg = small.config
    inc = small.incidence_rad
    err = obs.range_m - small.range_true_m
    low = inc < np.deg2rad(60.0)
    expected = np.hypot(cfg.range_sigma_m, 0.002 / np.sqrt(12.0))
    assert abs(err[low].std() / expected - 1.0) < 0.03
    assert abs(err[low].mean()) < 0.001
    high = inc > np.deg2rad(80.0)
    assert err[high].std() > 2.0 * cfg.range_sigma_m
    np.testing.assert_allclose(simulation.range_sigma(cfg, np.deg2rad([0.0, 65.0])), 0.015)
    enc = small.encoder_true_rad - obs.encoder_rad
    assert abs(enc.std() / cfg.encoder_sigma_rad - 1.0) < 0.03
    # with noise the true table closes to the noise level, far better than the factory table
    mask = (obs.plane >= 0) & (inc < np.deg2rad(65.0))
    true_rms = np.sqrt(np.mean(_misclosure(small, small.true_table, obs.range_m, obs.encoder_rad, mask) ** 2))
    factory_rms = np.sqrt(np.mean(_misclosure(small, small.factory_table, obs.range_m, obs.encoder_rad, mask) ** 2))
    assert true_rms < cfg.range_sigma_m and factory_rms > 2.0 * true_rms


def test_encoder_angles_follow_the_firmware_rule(small):
    scan = small.scans[3]
    # the firing angle without the 0.01° rounding, ε + φ (sensor-packet.md)
    eps_int, frac = packets.encoder_angle(scan.rotation, np.zeros(len(scan.rotation), bool))
    eps = eps_int + frac.astype(np.float64)
    obs = small.observations
    mine = obs.encoder_rad[obs.scan == 3]
    np.testing.assert_array_equal(mine, eps[scan.range_raw > 0] * (np.pi / 18000.0))
    # block pairs share a rotation; consecutive columns 48 µs apart at ~600 rpm ≈ 0.17°
    np.testing.assert_array_equal(scan.rotation[:, 0::2], scan.rotation[:, 1::2])
    step = np.diff(scan.rotation[:, 0::2].astype(int), axis=1) % 36000
    assert np.all((step >= 16) & (step <= 19))
    # ε interpolates the quantised block rotations to each firing instant (packets.firing_time_us):
    # it is the head angle at that instant to within the rounding of the block rotation (0.5)
    # and of the rate (±1 over 240 µs, times ≤ 45.66 µs) [0.01°]; ε alone adds its own 0.5
    diff = (eps - scan.head_angle_cdeg() + 18000.0) % 36000.0 - 18000.0
    assert np.max(np.abs(diff)) <= 0.5 + 45.66 / 240.0 + 1e-3
    assert np.sqrt(np.mean(diff ** 2)) < 0.5


def test_pcap_round_trip_reproduces_the_observations(written, small):
    obs = small.observations
    assert (written / "manifest.yaml").is_file()
    parts = []
    for j, info in enumerate(obs.scans):
        payloads = pcap.read_udp_payloads(written / info.pcap).payloads
        decoded = packets.decode_packets(payloads)
        assert decoded.packet_count == len(small.scans[j].rotation)
        assert not any(decoded.rejected.values())
        labels = np.load(written / "labels" / f"{info.name}.npy")
        assert labels.dtype == np.int16 and len(labels) == len(decoded)
        parts.append((np.full(len(decoded), j), decoded.laser, decoded.range_raw,
                      decoded.encoder_cdeg, labels, decoded.intensity))
    scan, laser, raw, azimuth, plane, intensity = (np.concatenate(x) for x in zip(*parts))
    np.testing.assert_array_equal(scan, obs.scan)
    np.testing.assert_array_equal(laser, obs.laser)
    np.testing.assert_array_equal(raw * 0.002, obs.range_m)
    np.testing.assert_array_equal(azimuth * (np.pi / 18000.0), obs.encoder_rad)
    np.testing.assert_array_equal(plane, obs.plane)
    np.testing.assert_array_equal(intensity, obs.intensity)


def test_written_truth_and_tables(written, small):
    truth = json.loads((written / "truth.json").read_text())
    assert truth["seed"] == SEED
    np.testing.assert_allclose([[p[k] for k in geometry.POSE_NAMES] for p in truth["poses"]],
                               small.true_poses, rtol=0, atol=0)
    planes = np.array([p["normal"] + [p["d_m"]] for p in truth["planes"]])
    np.testing.assert_array_equal(planes, small.true_planes)
    table = calfiles.read_calibration(str(written / "truth.yaml"))
    assert table.model == "eq1"
    np.testing.assert_allclose(table.parameters(), small.true_table.parameters(), rtol=0, atol=1e-15)
    factory = calfiles.read_calibration(str(written / "factory.xml"))
    assert np.all(factory.dist_scale == 1.0)
    np.testing.assert_allclose(factory.parameters(), small.factory_table.parameters(), rtol=0, atol=1e-12)
    # whatever model the reader picks, factory.xml gives the points of the eq1 factory table
    obs = small.observations
    pick = slice(0, 5000)
    via_file = model.factory_points(factory, obs.laser[pick], obs.range_m[pick], obs.encoder_rad[pick])
    via_eq1 = model.eq1_points(small.factory_table, obs.laser[pick], obs.range_m[pick], obs.encoder_rad[pick])
    np.testing.assert_allclose(via_file, via_eq1, rtol=0, atol=1e-12)


def test_manifest_is_readable_by_the_job_loader(written, small):
    from beamcal import manifest
    m = manifest.read_manifest(written / "manifest.yaml")
    assert [s.name for s in m.scans] == [s.name for s in small.observations.scans]
    assert m.labels_dir is None and m.raw["simulator_labels"] == "labels"   # a field book has no labels
    (b,) = m.baselines
    assert (b.station_a, b.station_b) == ("A", "B")
    assert abs(b.distance_m - small.baselines[0].distance_m) < 1e-4


def test_command_is_deterministic(tmp_path):
    args = ["simulate", "--preset", "small", "--seed", "5", "--quiet", "--packet-stride", "60"]
    assert cli.main(args + ["--out", str(tmp_path / "a")]) == 0
    assert cli.main(args + ["--out", str(tmp_path / "b")]) == 0
    assert cli.main(args[:4] + ["6"] + args[5:] + ["--out", str(tmp_path / "c")]) == 0
    files = sorted(str(p.relative_to(tmp_path / "a")) for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert "manifest.yaml" in files and "factory.xml" in files and len(files) == 4 + 2 * 16 + 2 * 4 + 1
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", files, shallow=False)
    assert mismatch == [] and errors == []
    _, differ, _ = filecmp.cmpfiles(tmp_path / "a", tmp_path / "c", files, shallow=False)
    assert "scans/A_az000_tilt00.pcap" in differ and "truth.yaml" in differ


def test_command_options_and_bad_input(tmp_path, capsys):
    out = tmp_path / "tilt90"
    code = cli.main(["simulate", "--out", str(out), "--preset", "small", "--quiet", "--tilt", "30",
                     "--tilt", "90", "--stations", "3", "--packet-stride", "80"])
    assert code == 0
    truth = json.loads((out / "truth.json").read_text())
    omegas = np.rad2deg([p["omega_rad"] for p in truth["poses"]])
    assert len(omegas) == 3 * 3 * 4 and np.sum(np.abs(omegas - 90) < 2) == 12
    for bad in (["--stations", "9"], ["--range-sigma", "-1"], ["--max-range", "200"],
                ["--factory", str(tmp_path / "missing.xml")]):
        assert cli.main(["simulate", "--out", str(tmp_path / "x"), "--preset", "small"] + bad) == 2
        assert "error" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert cli.main(["simulate", "--out", str(tmp_path / "file"), "--preset", "small", "--quiet"]) == 2


def test_config_presets_and_noise_options():
    survey, paper, small = SimulationConfig.survey(), SimulationConfig.paper(), SimulationConfig.small()
    assert survey.packet_stride < paper.packet_stride < small.packet_stride
    assert SimulationConfig.preset(simulation.DEFAULT_PRESET) == survey
    assert SimulationConfig.preset("small") == small
    # the network is the paper's in every preset; only the number of returns differs
    assert survey.tilts_deg == paper.tilts_deg == small.tilts_deg == (0.0, 30.0)
    assert survey.azimuths_deg == paper.azimuths_deg == (0.0, 90.0, 180.0, 270.0)
    with pytest.raises(ValueError):
        SimulationConfig.preset("huge")
    cfg = dataclasses.replace(small, range_sigma_growth=0.0)
    np.testing.assert_allclose(simulation.range_sigma(cfg, np.deg2rad([0.0, 85.0])), 0.015)
    assert json.dumps(small.to_dict())


def test_an_independent_decoder_reads_the_pcaps(written, small, tmp_path):
    """velodyne-decoder (a peer implementation) decodes the same points from our pcap."""
    import velodyne_decoder as vd
    from scipy.spatial import cKDTree
    factory = calfiles.read_calibration(str(written / "factory.xml"))
    calfiles.write_calibration(factory, str(tmp_path / "factory.yaml"))
    config = vd.Config(model=vd.Model.HDL64E_S2,
                       calibration=vd.Calibration.read(str(tmp_path / "factory.yaml")))
    config.min_range, config.max_range = 0.0, 200.0
    info = small.observations.scans[5]
    clouds = [cloud for _, cloud in vd.read_pcap(str(written / info.pcap), config)]
    theirs = np.concatenate(clouds)[:, :3].astype(np.float64)
    obs = small.observations.subset(small.observations.scan == 5)
    # velodyne-decoder rounds the firing angle to 0.01°: the same points with the rounded mode
    rounded = packets.decode_packets(pcap.read_udp_payloads(written / info.pcap).payloads,
                                     azimuth="rounded")
    mine = model.factory_points(factory, obs.laser, obs.range_m, rounded.encoder_rad)
    mine_ros = np.c_[mine[:, 1], -mine[:, 0], mine[:, 2]]      # velodyne-decoder's ROS frame
    assert len(theirs) == len(mine_ros)
    distance, _ = cKDTree(theirs).query(mine_ros)
    assert distance.max() < 1e-4


def test_level_scans_see_near_horizontal_planes_below_65_degrees(small):
    """The lowest laser looks 24.9° down, so a level scan sees the ground at ≥ 65° incidence;
    the lawn island's banks give every level scan points that fix its height (z) even when the
    adjustment rejects incidence angles > 65°."""
    obs = small.observations
    near_horizontal = np.abs(small.true_planes[:, 2]) > 0.5
    usable = (obs.plane >= 0) & (small.incidence_rad <= np.deg2rad(65.0))
    usable &= near_horizontal[np.maximum(obs.plane, 0)]
    for j, info in enumerate(obs.scans):
        if info.tilt_deg == 0:
            assert np.count_nonzero(usable & (obs.scan == j)) >= 20, info.name
