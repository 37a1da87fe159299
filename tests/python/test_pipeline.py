"""beamcal.pipeline: the calibration job as a library call, its network bookkeeping and screening,
and the refusals of inputs no calibration can come from (through the real command line)."""
import dataclasses
import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from beamcal import calfiles, manifest, pipeline
from beamcal.observations import Observations, ScanInfo

ROOT = pathlib.Path(__file__).resolve().parents[2]
CALIBRATE = [sys.executable, str(ROOT / "calibrator" / "calibrate.py")]


def _simulate(out, *extra):
    subprocess.run(CALIBRATE + ["simulate", "--out", str(out), "--seed", "1", "--preset", "small", "--quiet",
                                "--evaluation-scans", "0", *map(str, extra)], check=True)
    return out


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return _simulate(tmp_path_factory.mktemp("site"))


def _observations(scan, plane, encoder=None):
    n = len(scan)
    scans = [ScanInfo(name=f"s{j}", pcap=f"s{j}.pcap", station="A", azimuth_deg=0.0, tilt_deg=0.0)
             for j in range(int(max(scan)) + 1)]
    return Observations(scan=np.asarray(scan), laser=np.zeros(n, np.int64), range_m=np.full(n, 10.0),
                        encoder_rad=np.zeros(n) if encoder is None else np.asarray(encoder, float),
                        plane=np.asarray(plane), intensity=np.zeros(n, np.uint8), scans=scans, baselines=[])


def test_drop_from_network_renumbers_scans_and_planes():
    obs = _observations([0, 0, 1, 1, 2, 2, 2], [0, 1, 1, 2, 0, 2, 1])
    poses = np.arange(18.0).reshape(3, 6)
    ids = np.array([10, 11, 12])
    out, poses_out, ids_out, index = pipeline.drop_from_network(obs, poses, ids, scans=[1], groups=[(2, 1)],
                                                                planes=[])
    assert index.tolist() == [0, -1, 1]
    assert [s.name for s in out.scans] == ["s0", "s2"] and np.array_equal(poses_out, poses[[0, 2]])
    assert out.scan.tolist() == [0, 0, 1, 1]
    # plane ids follow their points: scan 2's points on plane 11 are gone, the rest keep their id
    assert ids_out[out.plane].tolist() == [10, 11, 10, 12]


def test_revolution_index_counts_encoder_wraps_per_scan():
    enc = np.r_[np.linspace(0, 6.2, 5), np.linspace(0, 6.2, 5), np.linspace(0.1, 6.2, 4)]
    obs = _observations([0] * 10 + [1] * 4, [0] * 14, enc)
    assert pipeline.revolution_index(obs).tolist() == [0] * 5 + [1] * 5 + [0] * 4


def test_calibrate_job_as_a_library_call(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    job = manifest.load_job(m, site / "labels")
    factory = calfiles.read_calibration(site / "factory.xml")
    lines = []
    outcome = pipeline.calibrate_job(job, factory, pipeline.PipelineOptions(), progress=lines.append)
    assert outcome.ok and outcome.error is None
    assert outcome.result.converged and 0.8 < outcome.result.variance_factor < 1.2
    assert outcome.extraction is None and len(outcome.observations.scans) == 16
    assert len(outcome.plane_ids) == len(outcome.result.planes) == outcome.observations.plane.max() + 1
    assert outcome.health["problems"] == [] and outcome.health["scans_removed"] == []
    assert any("iterations, converged True" in line for line in lines)


def test_a_wrong_association_is_found_and_removed(site):
    """One scan's returns of one plane relabelled as another, parallel-offset plane: the screening
    names that scan and plane and the network is adjusted again without them."""
    m = manifest.read_manifest(site / "manifest.yaml")
    job = manifest.load_job(m, site / "labels")
    factory = calfiles.read_calibration(site / "factory.xml")
    obs = job.observations
    # the largest plane of scan 3, moved onto the labels of another plane that scan 3 does not see
    j = 3
    mine = obs.scan == j
    counts = np.bincount(obs.plane[mine], minlength=len(job.plane_ids))
    k = int(np.argmax(counts))
    seen = np.unique(obs.plane[mine])
    other = next(p for p in np.argsort(-np.bincount(obs.plane, minlength=len(job.plane_ids)))
                 if p not in seen and p != k)
    obs.plane = np.where(mine & (obs.plane == k), other, obs.plane)
    outcome = pipeline.calibrate_job(job, factory, pipeline.PipelineOptions())
    assert any(r.scan == obs.scans[j].name and r.plane == int(job.plane_ids[other]) for r in outcome.removals
               if r.kind == "association") or any(r.kind == "scan" and r.scan == obs.scans[j].name
                                                  for r in outcome.removals), outcome.removals
    assert outcome.result.converged


def _refused(manifest_path, tmp_path, *patterns, codes=(1, 2)):
    out = tmp_path / "t.bcal"
    r = subprocess.run(CALIBRATE + ["run", str(manifest_path), "--out", str(out), "--report", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in codes, r.stderr[-3000:]
    for pattern in patterns:
        assert pattern in r.stderr, r.stderr[-3000:]
    assert not out.exists()
    return r


def test_a_field_book_heading_20_degrees_off_is_refused(tmp_path):
    site = _simulate(tmp_path / "site", "--fieldbook-blunder", "A_az090_tilt00:20")
    _refused(site / "manifest.yaml", tmp_path, "scan A_az090_tilt00", "azimuth", codes=(2,))


def test_a_moving_scan_is_refused(tmp_path):
    """A sensor that translates at 0.5 m/s during one scan of three revolutions: its planes move
    between revolutions, the run names the scan and writes no table."""
    site = _simulate(tmp_path / "site", "--revolutions", "3", "--moving-scan", "A_az090_tilt00:0.5,0")
    _refused(site / "manifest.yaml", tmp_path, "scan A_az090_tilt00", "move between revolutions",
             "the sensor moved during the scan")


def test_a_site_with_two_planes_is_refused(tmp_path):
    site = _simulate(tmp_path / "site", "--site", "two_planes")
    _refused(site / "manifest.yaml", tmp_path, "three planes")


def test_screening_options_are_plain_data():
    options = pipeline.PipelineOptions()
    assert dataclasses.replace(options.screening, enabled=False).enabled is False
    json.dumps(dataclasses.asdict(options.screening))


def test_a_scan_of_another_sensor_is_refused_by_its_status_bytes(tmp_path):
    """The status-byte cycle spans the campaign's scans (beamcal.unit_params); a scan of another
    sensor (another factory table) carries different unit parameters and is named."""
    mine, other = tmp_path / "mine", tmp_path / "other"
    for out, seed, extra in ((mine, 1, ()), (other, 2, ("--factory", ROOT / "protocol/vectors/source/64e_utexas.yaml"))):
        subprocess.run(CALIBRATE + ["simulate", "--out", str(out), "--seed", str(seed), "--quiet", "--evaluation-scans",
                                    "0", *map(str, extra)], check=True)
    (mine / "scans" / "A_az090_tilt00.pcap").write_bytes((other / "scans" / "A_az090_tilt00.pcap").read_bytes())
    _refused(mine / "manifest.yaml", tmp_path, "another sensor", "A_az090_tilt00", codes=(2,))


def test_a_scan_whose_planes_drift_between_revolutions_is_moving():
    """Two scans of four revolutions on three planes; in scan 1 every plane moves 2 cm per
    revolution (a sensor driving off at 0.2 m/s), scan 0 is static with 1 cm noise."""
    from types import SimpleNamespace
    rng = np.random.default_rng(0)
    per = 200
    scan, plane, enc, mis = [], [], [], []
    for j in range(2):
        for rev in range(4):
            for k in range(3):
                scan += [j] * per
                plane += [k] * per
                enc += list(np.linspace(0.1 + 2 * k, 2.0 + 2 * k, per))
                mis += list(rng.normal(0.0, 0.01, per) + (0.02 * rev if j == 1 else 0.0))
    order = np.lexsort((np.array(enc), np.repeat(np.arange(8), 3 * per)))   # capture order: by revolution
    obs = _observations(np.array(scan)[order], np.array(plane)[order], np.array(enc)[order])
    result = SimpleNamespace(misclosure_after_m=np.array(mis)[order], used=np.ones(len(obs), bool),
                             planes=np.zeros((3, 4)))
    assert pipeline.revolution_index(obs).max() == 3
    moving = pipeline.motion_during_scans(obs, result, pipeline.ScreeningOptions())
    assert list(moving) == [1] and 0.025 < moving[1] < 0.04     # 0…6 cm about their mean of 3 cm


def test_baseline_misfits_compare_level_scan_stations_with_the_survey():
    from types import SimpleNamespace
    from beamcal.observations import Baseline
    scans = [ScanInfo(name=f"{st}{k}", pcap="x", station=st, azimuth_deg=0.0, tilt_deg=tilt)
             for st in "ABC" for k, tilt in enumerate((0.0, 30.0))]
    where = {"A": [0.0, 0.0, 1.7], "B": [10.0, 0.0, 1.7], "C": [0.0, 10.0, 1.7]}
    poses = np.array([[0, 0, 0, *where[s.station]] for s in scans], dtype=float)
    poses[1::2, 3] += 0.5        # tilted scans turn about a hinge: not the station's position
    obs = _observations([0], [0])
    obs.scans = scans
    obs.baselines = [Baseline("A", "B", 10.0, 0.001), Baseline("A", "C", 10.003, 0.001)]
    fits = pipeline.baseline_misfits(obs, SimpleNamespace(poses=poses))
    assert [label for label, _, _ in fits] == ["A–B", "A–C"]
    assert fits[0][1] == pytest.approx(0.0, abs=1e-12) and fits[1][2] == pytest.approx(-3.0)


def test_group_medians_are_each_groups_upper_median():
    rng = np.random.default_rng(3)
    for n, groups in ((1, 1), (57, 5), (20000, 900)):
        group = rng.integers(0, groups + 2, n)          # some groups empty
        values = np.abs(rng.normal(size=n)) * rng.choice([1e-4, 1.0, 50.0], n)
        got = pipeline.group_medians(values, group, groups + 2)
        for k in range(groups + 2):
            mine = np.sort(values[group == k])
            expected = mine[len(mine) // 2] if len(mine) else np.nan
            assert got[k] == expected or (np.isnan(expected) and np.isnan(got[k]))


def test_cell_sizes_follow_a_narrow_planes_width():
    rng = np.random.default_rng(5)
    wide = np.c_[rng.uniform(0, 60, 4000), rng.uniform(0, 20, 4000)]       # a facade: 3 m cells
    narrow = np.c_[rng.uniform(0, 4.5, 4000), rng.uniform(0, 1.4, 4000)]   # a car side: width/4
    tiny = np.c_[rng.uniform(0, 2, 4000), rng.uniform(0, 0.4, 4000)]       # a sill: not below cell_min_m
    uv = np.r_[wide, narrow, tiny]
    plane = np.repeat([0, 1, 2], 4000)
    options = pipeline.ScreeningOptions()
    size = pipeline.cell_sizes(uv, plane, 4, options)
    assert size[0] == options.cell_m and size[3] == options.cell_m          # plane 3 has no points
    assert size[1] == pytest.approx(0.9 * 1.4 / 4, rel=0.05)
    assert size[2] == options.cell_min_m


def test_planarity_finds_two_parallel_surfaces_joined_in_a_narrow_plane(monkeypatch):
    """A 4.5 × 1.4 m wall whose lower and upper halves are 20 mm off the adjusted plane in
    opposite senses (a car's body and cabin sides joined), beside a 30 × 30 m floor that sets the
    network's σ: the 3 m cells of a large plane hold the wall in two cells and cannot tell; cells
    across its width do."""
    from types import SimpleNamespace
    rng = np.random.default_rng(8)
    n, m = 20000, 200000
    u, v = rng.uniform(0, 4.5, n), rng.uniform(0, 1.4, n)
    step = np.where(v < 0.7, 0.02, -0.02)
    points = np.r_[np.c_[u, np.zeros(n), v], np.c_[rng.uniform(0, 30, (m, 2)), np.zeros(m)]]
    noise = rng.normal(0, 0.008, n + m)
    obs = _observations(np.zeros(n + m, np.int64), np.r_[np.zeros(n, np.int64), np.ones(m, np.int64)])
    monkeypatch.setattr(pipeline.adjustment_mod, "site_points", lambda o, t, p: points[: len(o)])
    options = pipeline.ScreeningOptions()

    def planarity(misclosure, opt=options):
        result = SimpleNamespace(planes=np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
                                 misclosure_after_m=misclosure, used=np.ones(n + m, bool),
                                 weight=np.ones(n + m), table=None, poses=None)
        return pipeline.planarity(obs, result, opt)
    joined = planarity(noise + np.r_[step, np.zeros(m)])
    assert joined["bad_share"][0] > options.cell_fraction and joined["worst_m"][0] > 0.015
    assert joined["bad_share"][1] == 0.0
    assert planarity(noise)["bad_share"].tolist() == [0.0, 0.0]
    wide = dataclasses.replace(options, cell_min_m=options.cell_m)   # 3 m cells everywhere, as before
    assert planarity(noise + np.r_[step, np.zeros(m)], wide)["bad_share"][0] == 0.0


def _hinge_case(fold_rad, seed=4):
    """Returns of one 40 × 40 m ground plane from four scans (eight lasers each) with each
    (scan, laser) group's own offset, each scan's own tilt and 8 mm noise in the misclosures,
    plus a fold of ``fold_rad`` along the line x + y = 4 (what the joined plane's adjustment leaves)."""
    from types import SimpleNamespace
    rng = np.random.default_rng(seed)
    n = 40000
    scan = rng.integers(0, 4, n)
    laser = rng.integers(0, 8, n)
    stations = np.array([[-6.0, -4.0], [9.0, 3.0], [-2.0, 11.0], [4.0, -12.0]])
    xy = stations[scan] + rng.uniform(-15, 15, (n, 2))
    s = (xy @ np.array([1.0, 1.0]) - 4.0) / math.sqrt(2.0)
    tilt = rng.normal(0, 2e-4, (4, 2))
    mis = (rng.normal(0, 0.01, (4, 8))[scan, laser] + np.einsum("ij,ij->i", xy - stations[scan], tilt[scan])
           + 0.5 * fold_rad * np.abs(s) + rng.normal(0, 0.008, n))
    obs = _observations(scan, np.zeros(n, np.int64))
    obs.laser = laser
    poses = np.zeros((4, 6))
    poses[:, 3:5] = stations
    result = SimpleNamespace(planes=np.array([[0.0, 0.0, 1.0, 0.0]]), misclosure_after_m=mis,
                             used=np.ones(n, bool), weight=np.ones(n), table=None, poses=poses)
    return obs, result, np.c_[xy, np.zeros(n)], s





def _patch_site_points(monkeypatch, points):
    """adjustment.site_points of the (thinned) returns of _hinge_case: its points, the same rows."""
    picked = {}
    real_thin = pipeline.observations_mod.thin_per_group

    def thin(group, cap):
        keep = real_thin(group, cap)
        picked["rows"] = np.flatnonzero(keep)
        return keep
    monkeypatch.setattr(pipeline.observations_mod, "thin_per_group", thin)
    monkeypatch.setattr(pipeline.adjustment_mod, "site_points",
                        lambda o, t, p: points if len(o) == len(points) else points[picked["rows"]])


@pytest.mark.parametrize("fold_deg", [0.29, 0.1])
def test_hinge_test_finds_a_fold_behind_laser_offsets_and_scan_tilts(monkeypatch, fold_deg):
    obs, result, points, s = _hinge_case(math.radians(fold_deg))
    _patch_site_points(monkeypatch, points)
    hinge = pipeline.hinge_test(obs, result, 0, pipeline.ScreeningOptions())
    assert hinge["found"], hinge["gain"]
    agree = np.mean(hinge["side"] == (s > 0))           # the line's direction and place
    assert max(agree, 1 - agree) > 0.97
    assert 2 * abs(hinge["slope_rad"]) == pytest.approx(math.radians(fold_deg), rel=0.25)
    obs2, ids = pipeline.split_hinged(obs, np.array([7]), {0: hinge})
    assert ids.tolist() == [7, 8] and np.array_equal(obs2.plane == 1, hinge["side"])


def test_hinge_test_leaves_a_flat_plane_alone(monkeypatch):
    obs, result, points, _ = _hinge_case(0.0)
    _patch_site_points(monkeypatch, points)
    hinge = pipeline.hinge_test(obs, result, 0, pipeline.ScreeningOptions())
    assert hinge is None or (not hinge["found"] and hinge["gain"] < 0.005)


def _step_case(step_m, seed=6):
    """Returns of a 4.5 × 1.4 m vertical face from three scans (eight lasers each) that is two
    parallel surfaces: 0–0.8 m up at y = 0, above at y = step_m (a car's body and cabin sides);
    the misclosures about the one plane fitted through both, 8 mm noise and each (scan, laser)
    group's own 2 mm offset."""
    from types import SimpleNamespace
    rng = np.random.default_rng(seed)
    n = 20000
    scan, laser = rng.integers(0, 3, n), rng.integers(0, 8, n)
    x, z = rng.uniform(0, 4.5, n), rng.uniform(0, 1.4, n)
    y = np.where(z > 0.8, step_m, 0.0)
    fit = np.polyval(np.polyfit(z, y, 1), z)
    mis = y - fit + rng.normal(0, 0.002, (3, 8))[scan, laser] + rng.normal(0, 0.008, n)
    obs = _observations(scan, np.zeros(n, np.int64))
    obs.laser = laser
    poses = np.zeros((3, 6))
    poses[:, 3:6] = [[2.0, -7.0, 1.8], [-3.0, -6.0, 1.8], [6.0, -5.0, 1.8]]
    result = SimpleNamespace(planes=np.array([[0.0, 1.0, 0.0, 0.0]]), misclosure_after_m=mis,
                             used=np.ones(n, bool), weight=np.ones(n), table=None, poses=poses)
    return obs, result, np.c_[x, y, z], z


def test_step_test_splits_two_parallel_surfaces_joined(monkeypatch):
    obs, result, points, z = _step_case(0.10)
    _patch_site_points(monkeypatch, points)
    step = pipeline.step_test(obs, result, 0, pipeline.ScreeningOptions())
    assert step["found"] and step["gain"] > 0.5, step["gain"]
    assert abs(step["step_m"]) == pytest.approx(0.10, rel=0.1)
    agree = np.mean(step["side"] == (z > 0.8))
    assert max(agree, 1 - agree) > 0.99
    # the returns within the step's size of the line belong to neither surface
    assert np.mean(~step["clear"] == (np.abs(z - 0.8) <= 0.1)) > 0.99
    obs2, ids = pipeline.split_stepped(obs, np.array([4]), {0: step})
    assert ids.tolist() == [4, 5] and len(obs2) == np.count_nonzero(step["clear"])
    kept_z = z[step["clear"]]
    assert np.array_equal(obs2.plane == 1, step["side"][step["clear"]]) and \
        np.all((kept_z > 0.8) == step["side"][step["clear"]])


@pytest.mark.parametrize("step_m", [0.0, 0.01])
def test_step_test_leaves_one_plane_alone(monkeypatch, step_m):
    # one surface (or a step of 1 cm: what a laser offset or a plane's own shape may leave)
    obs, result, points, _ = _step_case(step_m)
    _patch_site_points(monkeypatch, points)
    step = pipeline.step_test(obs, result, 0, pipeline.ScreeningOptions())
    assert step is None or not step["found"]


def test_step_test_takes_a_fold_for_a_fold(monkeypatch):
    # two slopes 1° apart leave a sawtooth a step explains in part (30 %); a fold explains more
    obs, result, points, _ = _hinge_case(math.radians(1.0))
    _patch_site_points(monkeypatch, points)
    step = pipeline.step_test(obs, result, 0, pipeline.ScreeningOptions())
    assert step["gain"] > pipeline.ScreeningOptions().step_min_gain and not step["found"]
    assert step["fold_gain"] > step["gain"]


def test_reselection_limits_follow_each_groups_own_spread(monkeypatch):
    """A wall seen square on (misclosure σ 15 mm) and ground beyond 65° incidence (6 mm) in one
    scan: the pooled limit (4 robust σ of both) cut the wall's returns at ≈ 2 of their own σ; each
    (scan, plane) group's limit is 4 of its own."""
    from types import SimpleNamespace
    rng = np.random.default_rng(9)
    n_wall, n_ground = 20000, 60000
    plane = np.r_[np.zeros(n_wall, np.int64), np.ones(n_ground, np.int64)]
    mis = np.r_[rng.normal(0, 0.015, n_wall), rng.normal(0, 0.006, n_ground)]
    obs = _observations(np.zeros(len(plane), np.int64), plane)
    result = SimpleNamespace(misclosure_after_m=mis, used=np.ones(len(mis), bool), weight=np.ones(len(mis)),
                             table=None, poses=None, planes=np.zeros((2, 4)))
    pooled = pipeline.clean_limit(result)
    limits = pipeline.clean_limits(obs, result, 2)
    assert limits[0] == pytest.approx(4 * 0.015, rel=0.05) and limits[1] == pytest.approx(4 * 0.006, rel=0.05)
    assert pooled < 2.5 * 0.015                                     # the pooled one: ≈ 2 σ of the wall
    # reselect keeps a wall return 45 mm off (3 σ) and drops a ground return 30 mm off (5 σ)
    candidates = _observations(np.zeros(4, np.int64), np.array([0, 0, 1, 1]))
    monkeypatch.setattr(pipeline.adjustment_mod, "misclosures", lambda *a, **k: np.array([0.045, 0.0, 0.030, 0.0]))
    kept, ids, counts = pipeline.reselect(candidates, np.array([0, 1]), result, obs)
    assert kept.plane.tolist() == [0, 0, 1] and counts["reselected"] == 3
    kept, _, _ = pipeline.reselect(candidates, np.array([0, 1]), result)       # the pooled limit
    assert kept.plane.tolist() == [0, 1]
    # a group with too few returns takes the pooled limit
    small = _observations(np.r_[np.zeros(len(plane), np.int64), [1] * 10], np.r_[plane, [0] * 10])
    res2 = SimpleNamespace(misclosure_after_m=np.r_[mis, np.full(10, 0.1)], used=np.ones(len(mis) + 10, bool),
                           weight=np.ones(len(mis) + 10), planes=np.zeros((2, 4)))
    assert pipeline.clean_limits(small, res2, 2)[2] == pytest.approx(pipeline.clean_limit(res2))
    # a group of mixed surfaces (σ 60 mm, far beyond the spread test's 3 pooled σ) gets the pooled
    # limit when the spread test's ratio is given, its own 4 σ otherwise
    mixed = _observations(np.r_[np.zeros(len(plane), np.int64), np.ones(5000, np.int64)],
                          np.r_[plane, np.zeros(5000, np.int64)])
    res3 = SimpleNamespace(misclosure_after_m=np.r_[mis, rng.normal(0, 0.06, 5000)],
                           used=np.ones(len(mis) + 5000, bool), weight=np.ones(len(mis) + 5000), planes=np.zeros((2, 4)))
    assert pipeline.clean_limits(mixed, res3, 2)[2] == pytest.approx(4 * 0.06, rel=0.05)
    capped = pipeline.clean_limits(mixed, res3, 2, max_spread_ratio=3.0)
    assert capped[2] == pytest.approx(pipeline.clean_limit(res3)) and capped[0] == pytest.approx(4 * 0.015, rel=0.05)
