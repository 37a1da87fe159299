"""beamcal.segmentation: automatic plane extraction against the simulator's truth labels, the
single-scan rule, missing station coordinates and degenerate scans."""
import dataclasses
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

from beamcal import calfiles, manifest, segmentation  # noqa: E402
from beamcal.observations import Observations, ScanInfo  # noqa: E402

CALIBRATE = [sys.executable, str(ROOT / "calibrator" / "calibrate.py")]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    subprocess.run(CALIBRATE + ["simulate", "--out", str(out), "--seed", "1", "--preset", "small", "--quiet"],
                   check=True)
    return out


@pytest.fixture(scope="module")
def extracted(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    job = manifest.load_job(m, site / "labels", keep_unlabelled=True)   # truth labels, every return kept
    truth = np.where(job.observations.plane >= 0, job.plane_ids[np.maximum(job.observations.plane, 0)], -1)
    factory = calfiles.read_calibration(site / "factory.xml")
    bare = manifest.load_job(m, without_labels=True)
    assert np.array_equal(bare.observations.range_m, job.observations.range_m)
    assert np.all(bare.observations.plane == -1)
    result = segmentation.extract_planes(bare.observations, factory, manifest.prior_poses(m), manifest=m)
    return result, truth, job.observations.scan


def test_extracted_planes_match_the_truth(extracted):
    result, truth, _ = extracted
    labels = result.labels
    assert labels.shape == truth.shape and labels.max() + 1 == len(result.planes) >= 5
    wrong = 0
    for k in range(labels.max() + 1):
        t = truth[labels == k]
        values, counts = np.unique(t[t >= 0], return_counts=True)
        # right = on the plane's majority truth plane; a return on no truth plane is wrong
        wrong += len(t) - (counts.max() if len(counts) else 0)
    purity = 1 - wrong / np.count_nonzero(labels >= 0)
    recall = np.mean(labels[truth >= 0] >= 0)
    # measured on this site: purity 0.9845, recall 0.87 (all truth planes; 0.8707 on those the labelled run keeps)
    assert purity > 0.98, purity
    assert recall > 0.8, recall
    # the ground (truth plane 0) is one of the extracted planes and mostly found
    assert np.mean(labels[truth == 0] >= 0) > 0.7


def test_counts_are_consistent(extracted):
    result, _, scan = extracted
    c = result.counts
    assert c["points"] == len(result.labels) and c["points_labelled"] == np.count_nonzero(result.labels >= 0)
    assert c["planes"] == len(result.planes) and c["segments"] == sum(c["segments_per_scan"].values())
    assert sum(c["points_per_scan"].values()) == c["points_labelled"]
    # every kept plane has points in at least two scans
    for k in range(c["planes"]):
        assert len(np.unique(scan[result.labels == k])) >= 2


def test_a_plane_seen_by_one_scan_only_is_dropped_and_counted():
    rng = np.random.default_rng(0)
    n = 200
    xy = rng.uniform(0, 5, (3 * n, 2))
    site = np.c_[xy, np.zeros(3 * n)]
    site[2 * n:, 2] = 3.0 + 0.01 * xy[2 * n:, 0]          # a second plane, seen by scan 0 only
    scan_of = np.r_[np.zeros(n), np.ones(n), np.zeros(n)].astype(np.int64)
    cluster = np.r_[np.zeros(2 * n), np.ones(n)].astype(np.int64)
    labels, planes, single, small, candidates, _ = segmentation._finish(site, cluster, scan_of, 2, segmentation.ExtractionOptions())
    assert single == 1 and small == 0 and len(planes) == 1
    assert np.all(labels[:2 * n] == 0) and np.all(labels[2 * n:] == -1)
    assert np.array_equal(candidates, labels)
    assert abs(abs(planes[0, 2]) - 1) < 1e-9


def test_two_surfaces_a_step_apart_joined_as_one_plane_are_dropped():
    # a car's side: the body face (z 0.3–1.1 m) and the cabin face 10 cm further in (z 1.1–1.7 m),
    # both vertical; one plane fitted through both leans ~6° against the returns' own normals
    rng = np.random.default_rng(1)
    n = 400
    x = rng.uniform(0, 4, 2 * n)
    z = np.r_[rng.uniform(0.3, 1.1, n), rng.uniform(1.1, 1.7, n)]
    y = np.r_[np.zeros(n), np.full(n, 0.1)]
    wall_x = rng.uniform(0, 4, n)
    wall = np.c_[wall_x, np.full(n, 5.0), rng.uniform(0, 3, n)]          # a real plane beside it
    site = np.r_[np.c_[x, y, z], wall]
    scan_of = np.tile(np.r_[np.zeros(n // 2), np.ones(n // 2)].astype(np.int64), 3)
    cluster = np.r_[np.zeros(2 * n), np.ones(n)].astype(np.int64)
    normals = np.tile([0.0, 1.0, 0.0], (3 * n, 1))
    origins = np.array([[2.0, -6.0, 1.5], [1.0, -5.0, 1.5]])
    options = segmentation.ExtractionOptions(max_local_normal_tilt_deg=1.0)
    labels, planes, single, small, candidates, tilted = segmentation._finish(
        site, cluster, scan_of, 2, options, origins, normals, np.ones(3 * n, bool))
    assert tilted == 1 and single == 0 and len(planes) == 1
    assert np.all(labels[:2 * n] == -1) and np.all(labels[2 * n:] == 0)
    assert abs(abs(planes[0, 1]) - 1) < 1e-9
    # the same surfaces without the step are one plane, kept
    flat = site.copy()
    flat[n:2 * n, 1] = 0.0
    labels, planes, _, _, _, tilted = segmentation._finish(
        flat, cluster, scan_of, 2, options, origins, normals, np.ones(3 * n, bool))
    assert tilted == 0 and len(planes) == 2


def test_a_manifest_without_station_positions_is_refused(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    m = dataclasses.replace(m, stations={"A": m.stations["A"]})
    job = manifest.load_job(m, without_labels=True)
    with pytest.raises(segmentation.ExtractionError, match=r"scan B_\w+: station 'B' has no approximate position.*"
                       r"needs approximate station coordinates"):
        segmentation.extract_planes(job.observations, calfiles.read_calibration(site / "factory.xml"),
                                    manifest.prior_poses(m), manifest=m)


def test_the_command_line_names_the_missing_station(site, tmp_path):
    import yaml
    data = yaml.safe_load((site / "manifest.yaml").read_text())
    data.pop("stations")
    for key in ("factory",):
        data.pop(key, None)
    for scan in data["scans"]:
        scan["pcap"] = str(site / scan["pcap"])
    (tmp_path / "manifest.yaml").write_text(yaml.safe_dump(data))
    r = subprocess.run(CALIBRATE + ["run", str(tmp_path / "manifest.yaml"), "--factory", str(site / "factory.xml"),
                                    "--out", str(tmp_path / "t.bcal")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "automatic plane extraction" in r.stderr and "station coordinates" in r.stderr
    assert "scan A_az000_tilt00" in r.stderr
    assert not (tmp_path / "t.bcal").exists()


def _observations(scans, laser, range_m, encoder_rad, scan):
    return Observations(scan=np.asarray(scan, np.int64), laser=np.asarray(laser, np.int64),
                        range_m=np.asarray(range_m, np.float64), encoder_rad=np.asarray(encoder_rad, np.float64),
                        plane=np.full(len(range_m), -1, np.int64), intensity=np.zeros(len(range_m), np.uint8),
                        scans=scans)


def test_degenerate_scans_are_counted_or_refused(site):
    table = calfiles.read_calibration(site / "factory.xml")
    scans = [ScanInfo(name="empty", station="A"), ScanInfo(name="nan", station="A")]
    prior = np.zeros((2, 6))
    # no returns at all, and only NaN ranges: a clear error, no crash
    obs = _observations(scans, [0] * 50, [np.nan] * 50, np.linspace(0, 1, 50), [1] * 50)
    with pytest.raises(segmentation.ExtractionError, match="no planar segments"):
        segmentation.extract_planes(obs, table, prior)
    obs = _observations(scans, [], [], [], [])
    with pytest.raises(segmentation.ExtractionError, match="no planar segments"):
        segmentation.extract_planes(obs, table, prior)
    # a scan without planar returns next to real ones is skipped and counted
    m = manifest.read_manifest(site / "manifest.yaml")
    job = manifest.load_job(m, without_labels=True)
    obs = job.observations
    noisy = obs.scan == 3
    rng = np.random.default_rng(1)
    obs.range_m = np.where(noisy, rng.uniform(2, 60, len(obs)), obs.range_m)
    obs.encoder_rad = np.where(noisy, rng.uniform(0, 2 * np.pi, len(obs)), obs.encoder_rad)
    result = segmentation.extract_planes(obs, table, manifest.prior_poses(m), manifest=m)
    name = m.scans[3].name
    assert result.counts["points_per_scan"][name] == 0
    assert result.counts["points_labelled"] > 0
    assert prior.shape == (2, 6)
    with pytest.raises(segmentation.ExtractionError, match="prior poses"):
        segmentation.extract_planes(obs, table, np.zeros((3, 6)))


def test_segment_scan_of_one_plane():
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-5, 5, 3000), rng.uniform(3, 10, 3000), np.full(3000, -1.7)]
    pts[:, 2] += rng.normal(0, 0.01, 3000)
    segs = segmentation.segment_scan(pts)
    assert len(segs.count) >= 1 and np.mean(segs.segment >= 0) > 0.95
    assert np.all(np.abs(np.abs(segs.normal[:, 2]) - 1) < 0.01)
    assert segmentation.segment_scan(np.zeros((0, 3))).count.size == 0


def test_run_without_labels_calibrates(site, tmp_path):
    """`calibrate.py run` on a manifest without labels: planes extracted, the adjustment converges,
    the table is far better than the factory one, and the report says where the planes came from."""
    import json
    import yaml
    data = yaml.safe_load((site / "manifest.yaml").read_text())
    (site / "manifest_nolabels.yaml").write_text(yaml.safe_dump(data))
    r = subprocess.run(CALIBRATE + ["run", str(site / "manifest_nolabels.yaml"), "--factory", str(site / "factory.xml"),
                                    "--out", str(tmp_path / "t.bcal"), "--report", str(tmp_path / "report")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "automatic plane extraction" in r.stderr and "candidate returns" in r.stderr
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["converged"] is True and 0.9 < summary["variance_factor"] < 1.1
    meta = summary["meta"]
    assert meta["plane_source"] == "automatic extraction" and meta["plane_extraction"]["planes"] >= 5
    truth = summary["truth"]
    # measured: 14.3 mm (11.5 mm with the simulator's labels), factory 145 mm
    assert truth["point_error_rms_calibrated_m"] < truth["point_error_rms_factory_m"] / 6
    assert truth["laser_parameters_within_3sigma"] > 0.9


def test_a_wrong_prior_azimuth_is_corrected(site):
    """A field-book azimuth 6° off (a wall 20 m away moves by 2 m): the coarse registration brings
    it back to within 0.3° of the truth relative to scan 0, so the scan keeps its planes."""
    import json
    m = manifest.read_manifest(site / "manifest.yaml")
    bare = manifest.load_job(m, without_labels=True)
    factory = calfiles.read_calibration(site / "factory.xml")
    prior = manifest.prior_poses(m)
    j = 5
    prior[j, 2] += np.radians(6.0)
    result = segmentation.extract_planes(bare.observations, factory, prior, manifest=m)
    true_kappa = np.array([p["kappa_rad"] for p in json.loads((site / "truth.json").read_text())["poses"]])
    relative_error = lambda k: np.degrees((k[j] - k[0]) - (true_kappa[j] - true_kappa[0]))  # noqa: E731
    corrected = prior[:, 2] + np.radians([result.counts["prior_azimuth_corrections_deg"].get(s.name, 0.0)
                                          for s in m.scans])
    assert abs(relative_error(prior[:, 2])) > 5.0
    assert abs(relative_error(corrected)) < 0.3, relative_error(corrected)
    on_planes = np.count_nonzero((result.labels >= 0) & (bare.observations.scan == j))
    assert on_planes > 0.5 * np.count_nonzero(bare.observations.scan == j)


def _image_observations(labels_by_row_col, lasers=8, firings=400, revolutions=2):
    """Returns on a range image of ``lasers`` rows (vertical angles from laser 0 down) × firings,
    in capture order (firing by firing, every laser), ``revolutions`` times over; labels from the
    function of (row, firing)."""
    from beamcal.model import CalibrationTable
    table = CalibrationTable.identity(lasers)
    table.vert_correction_rad = -np.radians(np.arange(lasers) * 0.4)
    table.rot_correction_rad = np.zeros(lasers)
    firing = np.tile(np.repeat(np.arange(firings), lasers), revolutions)
    laser = np.tile(np.arange(lasers), firings * revolutions)
    enc = (firing + 0.5) * (2 * np.pi / firings)
    label = np.array([labels_by_row_col(l, f) for l, f in zip(laser, firing)])
    obs = Observations(scan=np.zeros(len(laser), np.int32), laser=laser.astype(np.int32),
                       range_m=np.full(len(laser), 10.0), encoder_rad=enc, plane=label.astype(np.int32),
                       intensity=np.zeros(len(laser), np.uint8), scans=[ScanInfo(name="s")])
    return obs, table, laser, firing, label


def test_label_edges_are_the_returns_next_to_another_label_in_the_range_image():
    # plane 0 left of firing 200, plane 1 right of it; rows 0-1 of firings 300-309 unlabelled (−1);
    # firings 100-109 have no return at all in row 5 (−2: removed below)
    def lab(row, f):
        if 300 <= f < 310 and row < 2:
            return -1
        return 0 if f < 200 else 1
    obs, table, laser, firing, label = _image_observations(lab)
    keep = ~((laser == 5) & (firing >= 100) & (firing < 110))
    obs = obs.subset(keep)
    laser, firing, label = laser[keep], firing[keep], label[keep]
    edge = segmentation.label_edges(label, obs, table, rows=2, columns=2)
    # across the 0|1 border: two firings either side (and the wrap 399|0 is plane 1|0 too)
    near_border = (np.abs(firing - 199.5) < 2) | (firing < 2) | (firing > 397)
    near_unlabelled = (firing >= 298) & (firing < 312) & (laser < 4) & (label >= 0)
    assert np.array_equal(edge, (near_border | near_unlabelled) & (label >= 0))
    # a gap without returns is no border, and unlabelled returns are never edges
    assert not edge[(laser == 4) & (firing >= 100) & (firing < 110)].any()
    assert not edge[label < 0].any()
    assert not segmentation.label_edges(label, obs, table, rows=0, columns=0).any()
