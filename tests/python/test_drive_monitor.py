"""The drive simulator (beamcal.drive, calibrate.py simulate-drive) and beamcal-monitor on its
captures: real pcaps of a moving sensor, the JSON contract, common-mode detection, a static capture. Deterministic seeds; a few seconds of driving each."""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "calibrator"))

from beamcal import drive, packets, pcap  # noqa: E402


def monitor_binary() -> pathlib.Path:
    build = os.environ.get("BEAMCAL_BUILD")
    path = pathlib.Path(build or ROOT / "build") / "bin" / "beamcal-monitor"
    if not path.exists():
        if build:
            pytest.fail(f"{path} missing: the C build did not produce beamcal-monitor")
        pytest.skip(f"{path} not built (make build)")
    return path


def run_monitor(folder: pathlib.Path) -> dict:
    out = folder / "monitor.json"
    subprocess.run([str(monitor_binary()), str(folder / "drive.pcap"), "--table", str(folder / "office.bcal"),
                    "--json", str(out), "--history", str(folder / "history.csv"), "--quiet"],
                   check=True, timeout=120)
    return json.loads(out.read_text())


def simulate(tmp: pathlib.Path, name: str, **changes) -> pathlib.Path:
    config = drive.DriveConfig(**{"duration_s": 8.0, "v_max_m_s": 15.0, "constant_speed": True, **changes})
    result = drive.simulate_drive(config, seed=3)
    drive.write_drive(result, tmp / name)
    return tmp / name


def test_simulated_drive_is_a_real_moving_capture(tmp_path):
    folder = simulate(tmp_path, "clean", duration_s=2.0)
    payloads = [p for p in pcap.iter_udp_payloads(folder / "drive.pcap")]
    payloads = [p[1] for p in payloads]
    decoded = packets.decode_packets(payloads)
    assert len(decoded.laser) > 100_000
    truth = json.loads((folder / "truth.json").read_text())
    assert truth["changes"] == [] and truth["config"]["packet_stride"] == 16


def test_monitor_json_contract_and_common_mode_detection(tmp_path):
    folder = simulate(tmp_path, "common", changes=((3.0, "all", "delta", 0.1),))
    report = run_monitor(folder)
    assert len(report["lasers"]) == 64
    for entry in report["lasers"]:
        assert {"laser", "state", "delta_deg", "beta_deg", "D_m", "s"} <= set(entry)
        assert entry["state"] in ("ok", "suspect", "stale", "no_data")
    assert report["common"]["state"] == "stale"
    assert report["common"]["delta_deg"] == pytest.approx(0.1, abs=0.03)
    rows = [line.split(",") for line in (folder / "history.csv").read_text().splitlines()[1:]]
    common = [(float(r[0]), r[2], float(r[8])) for r in rows if r[1] == "-1"]
    t0 = common[0][0]
    before = [w for t, s, w in common if t - t0 < 2.0]
    after = [w for t, s, w in common if t - t0 > 3.5]
    assert all(abs(w) < 0.02 for w in before)          # no common change before 3 s
    assert all(abs(w - 0.1) < 0.02 for w in after)     # each window sees it after
    stale_at = min(t for t, s, _ in common if s == "stale") - t0
    assert 3.0 <= stale_at <= 5.0


def test_static_capture(tmp_path):
    folder = simulate(tmp_path, "parked", duration_s=3.0, v_max_m_s=0.0)
    report = run_monitor(folder)
    assert report["windows"] >= 2 and report["observations"] > 10_000
    assert report["common"]["state"] == "ok"
