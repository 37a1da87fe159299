"""beamcal.manifest: manifest parsing, scan loading with plane labels, bad input, initial registration."""
import json
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

from beamcal import calfiles, geometry, manifest, pcap  # noqa: E402
from beamcal.packets import encode_packets  # noqa: E402


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A small simulated site written by the real `calibrate.py simulate` (≈ 0.5 s)."""
    out = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, str(ROOT / "calibrator" / "calibrate.py"), "simulate", "--out", str(out),
                    "--seed", "3", "--preset", "small", "--quiet"], check=True)
    # the simulator's field book has no labels (they are its truth); these tests read them through
    # the manifest's own labels: key
    import yaml
    doc = yaml.safe_load((out / "manifest.yaml").read_text())
    doc["labels"] = doc["simulator_labels"]
    (out / "manifest.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _copy(site, tmp_path) -> pathlib.Path:
    dst = tmp_path / "site"
    shutil.copytree(site, dst)
    return dst


def _edit_manifest(path: pathlib.Path, edit):
    import yaml
    data = yaml.safe_load(path.read_text())
    edit(data)
    path.write_text(yaml.safe_dump(data))


def test_read_manifest(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    assert len(m.scans) == 16
    assert {s.station for s in m.scans} == {"A", "B"}
    # the field book's tilts carry its reading error (σ 0.5°) on the tilted scans
    assert sorted({30.0 * round(s.tilt_deg / 30.0) for s in m.scans}) == [0.0, 30.0]
    assert all(abs(s.tilt_deg - 30.0 * round(s.tilt_deg / 30.0)) < 3.0 for s in m.scans)
    assert all(pathlib.Path(s.pcap).is_file() for s in m.scans)
    assert len(m.baselines) == 1 and m.baselines[0].distance_m > 1.0 and m.baselines[0].sigma_m > 0
    assert m.labels_dir == site / "labels"
    assert m.truth_path is not None and m.truth_path.parent == site
    assert set(m.stations) == {"A", "B"}


def test_load_job_counts_match_the_simulator(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    lines = []
    job = manifest.load_job(m, progress=lines.append)
    truth = json.loads((site / "truth.json").read_text())
    obs = job.observations
    assert len(obs) == truth["counts"]["labelled"]
    assert len(lines) == 16 and all("packets" in line for line in lines)
    # labels renumbered 0..P-1, original ids kept
    assert obs.plane.min() == 0 and obs.plane.max() == len(job.plane_ids) - 1
    used = [p["id"] for p in truth["planes"] if p.get("used", True)]
    assert set(job.plane_ids.tolist()) <= set(used)
    assert set(np.unique(obs.scan).tolist()) == set(range(16))
    # raw units: 2 mm range steps; the firing angle ε + φ, not rounded to 0.01° (sensor-packet.md)
    assert np.allclose(np.round(obs.range_m / 0.002) * 0.002, obs.range_m)
    cdeg = obs.encoder_rad * 18000 / np.pi
    assert np.all(np.abs(cdeg - np.round(cdeg)) <= 0.5 + 2 ** -7)
    assert not np.allclose(np.round(cdeg), cdeg, atol=1e-6)
    assert sum(load.labelled for load in job.loads) == len(obs)


def test_read_inputs_accepts_a_list_of_pcaps(site):
    pcaps = sorted((site / "scans").glob("*.pcap"))[:3]
    m = manifest.read_inputs(pcaps)
    assert [s.name for s in m.scans] == [p.stem for p in pcaps]
    assert m.baselines == [] and m.labels_dir is None
    job = manifest.load_job(m, site / "labels")
    assert len(job.observations.scans) == 3
    with pytest.raises(manifest.ManifestError, match="no plane labels"):
        manifest.load_job(m)


def test_missing_pcap_names_the_scan(site, tmp_path):
    s = _copy(site, tmp_path)
    (s / "scans" / "B_az090_tilt00.pcap").unlink()
    m = manifest.read_manifest(s / "manifest.yaml")
    with pytest.raises(manifest.ManifestError, match=r"scan B_az090_tilt00: pcap .* does not exist"):
        manifest.load_job(m)


def test_garbage_file_names_the_scan(site, tmp_path):
    s = _copy(site, tmp_path)
    (s / "scans" / "A_az000_tilt30.pcap").write_bytes(b"this is not a capture at all")
    with pytest.raises(manifest.ManifestError, match="scan A_az000_tilt30: .*not a pcap"):
        manifest.load_job(manifest.read_manifest(s / "manifest.yaml"))


def _vlp16_like(n=20) -> np.ndarray:
    """1206-byte packets whose blocks all carry 0xEEFF (a VLP-16 / HDL-32E layout)."""
    rng = np.random.default_rng(0)
    packets = encode_packets(rng.integers(1, 5000, (n, 12, 32)).astype(np.uint16),
                             np.zeros((n, 12, 32), np.uint8),
                             np.tile(np.arange(12, dtype=np.uint16) * 20, (n, 1)),
                             np.arange(n, dtype=np.uint32) * 1000)
    for b in range(12):
        packets[:, 100 * b] = 0xFF
        packets[:, 100 * b + 1] = 0xEE
    return packets


@pytest.mark.parametrize("kind", ["other_model_block_ids", "other_model_length", "other_port"])
def test_pcap_of_another_sensor_is_refused(site, tmp_path, kind):
    s = _copy(site, tmp_path)
    target = s / "scans" / "A_az180_tilt00.pcap"
    if kind == "other_model_block_ids":
        pcap.write_pcap(target, _vlp16_like())
        pattern = r"scan A_az180_tilt00: .*no valid HDL-64E S2 data packets .*bad_block_id 20"
    elif kind == "other_model_length":
        pcap.write_pcap(target, [bytes(1248)] * 10)      # VLS-128 / VLP-32C-sized datagrams
        pattern = r"scan A_az180_tilt00: .*no valid HDL-64E S2 data packets .*bad_length 10"
    else:
        pcap.write_pcap(target, [bytes(512)] * 10, dst_port=8308)    # position packets only
        pattern = r"scan A_az180_tilt00: .*no datagrams to the HDL-64E S2 data port 2368 \(10 UDP"
    with pytest.raises(manifest.ManifestError, match=pattern):
        manifest.load_job(manifest.read_manifest(s / "manifest.yaml"))


def test_too_few_planar_points_names_the_scan(site, tmp_path):
    s = _copy(site, tmp_path)
    labels = s / "labels" / "B_az270_tilt30.npy"
    plane = np.load(labels)
    plane[50:] = -1
    np.save(labels, plane)
    with pytest.raises(manifest.ManifestError, match=r"scan B_az270_tilt30: only \d+ points on labelled planes"):
        manifest.load_job(manifest.read_manifest(s / "manifest.yaml"))


def test_labels_of_another_capture_are_refused(site, tmp_path):
    s = _copy(site, tmp_path)
    labels = s / "labels" / "A_az090_tilt30.npy"
    np.save(labels, np.load(labels)[:-7])
    with pytest.raises(manifest.ManifestError, match=r"scan A_az090_tilt30: labels .* entries but the pcap"):
        manifest.load_job(manifest.read_manifest(s / "manifest.yaml"))
    (s / "labels" / "A_az090_tilt30.npy").unlink()
    with pytest.raises(manifest.ManifestError, match=r"scan A_az090_tilt30: no plane labels"):
        manifest.load_job(manifest.read_manifest(s / "manifest.yaml"))


def test_labels_joined_on_packet_block_position(site, tmp_path):
    s = _copy(site, tmp_path)
    m = manifest.read_manifest(s / "manifest.yaml")
    info = m.scans[0]
    decoded = manifest.read_scan(info)
    plane = np.load(s / "labels" / f"{info.name}.npy")
    order = np.random.default_rng(1).permutation(len(plane))
    np.savez(s / "labels" / f"{info.name}.npz", plane=plane[order], packet=decoded.packet[order],
             block=decoded.block[order], position=decoded.position[order])
    (s / "labels" / f"{info.name}.npy").unlink()
    assert np.array_equal(manifest.read_labels(info, s / "labels", decoded), plane)


@pytest.mark.parametrize("edit, pattern", [
    (lambda d: d.pop("scans"), "non-empty list 'scans'"),
    (lambda d: d["scans"][2].update(azimuth_deg="north"), r"scan A_az180_tilt00: azimuth_deg: 'north' is not a number"),
    (lambda d: d["scans"][3].update(name="A_az000_tilt00"), "scan A_az000_tilt00: name used twice"),
    (lambda d: d["baselines"][0].update(station_b="Z"), "baseline #1: station Z has no scan"),
    (lambda d: d["baselines"][0].update(distance_m=-3), "baseline #1: distance_m and sigma_m must be positive"),
    (lambda d: d["scans"][0].pop("pcap"), r"scan #1: needs at least a 'pcap'"),
])
def test_bad_manifest(site, tmp_path, edit, pattern):
    s = _copy(site, tmp_path)
    _edit_manifest(s / "manifest.yaml", edit)
    with pytest.raises(manifest.ManifestError, match=pattern):
        manifest.read_manifest(s / "manifest.yaml")


def test_unreadable_manifest(tmp_path):
    with pytest.raises(manifest.ManifestError, match="cannot read"):
        manifest.read_manifest(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("scans: [unclosed")
    with pytest.raises(manifest.ManifestError, match="not valid YAML"):
        manifest.read_manifest(tmp_path / "bad.yaml")


def test_prior_poses_from_station_azimuth_tilt(site):
    m = manifest.read_manifest(site / "manifest.yaml")
    prior = manifest.prior_poses(m)
    j = [s.name for s in m.scans].index("B_az270_tilt30")
    scan = m.scans[j]
    assert prior[j, 0] == pytest.approx(np.radians(scan.tilt_deg)) and abs(scan.tilt_deg - 30.0) < 3.0
    assert prior[j, 2] == pytest.approx(np.radians(scan.azimuth_deg)) and abs(scan.azimuth_deg - 270.0) < 10.0
    assert np.allclose(prior[j, 3:], m.stations["B"])


def test_registration_recovers_the_poses(site):
    """Plane-to-plane registration with the factory table lands within ~1° and ~0.3 m of the
    true poses (the factory table itself is off by up to 0.4° and 0.16 m)."""
    m = manifest.read_manifest(site / "manifest.yaml")
    job = manifest.load_job(m)
    truth = json.loads((site / "truth.json").read_text())
    by_name = {p["name"]: p for p in truth["poses"]}
    true = np.array([[by_name[s.name][k] for k in geometry.POSE_NAMES] for s in m.scans])
    prior = manifest.prior_poses(m)
    prior[0] = true[0]
    factory = calfiles.read_calibration(site / "factory.xml")
    poses, rms = manifest.register_scans(job.observations, factory, prior)
    angle_err = np.degrees(np.abs((poses[:, :3] - true[:, :3] + np.pi) % (2 * np.pi) - np.pi))
    assert angle_err.max() < 1.0
    assert np.abs(poses[:, 3:] - true[:, 3:]).max() < 0.3
    assert np.all(rms < 0.1)
    # far better than the manifest's nominal values
    prior_err = np.degrees(np.abs((prior[1:, :3] - true[1:, :3] + np.pi) % (2 * np.pi) - np.pi))
    assert prior_err.max() > angle_err[1:].max()
