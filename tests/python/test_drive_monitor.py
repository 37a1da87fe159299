"""The drive simulator (beamcal.drive, calibrate.py simulate-drive) and beamcal-monitor on its
captures: real pcaps of a moving sensor, the JSON contract, common-mode detection, a static capture. Deterministic seeds; a few seconds of driving each."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib
import socket
import struct
import subprocess
import sys
import threading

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
    assert truth["config"]["packet_burst"] == 32
    # bursts of 32 consecutive packets, one burst of every 512 (the monitor's bc_monitor_offer)
    stamps = np.array([t for t, _ in pcap.iter_udp_payloads(folder / "drive.pcap")])
    gaps = np.diff(stamps)
    assert np.count_nonzero(gaps > 1e-3) == len(stamps) // 32 - 1
    assert np.allclose(gaps[gaps < 1e-3], 1 / 3472.17, atol=2e-6)      # µs pcap stamps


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
    assert 5.0 <= stale_at <= 7.0      # at least h_stale / max_step = 3 windows after the change


@pytest.fixture(scope="module")
def laser17_drive(tmp_path_factory):
    # laser 17 (delta -1 deg: walls, cars, poles) D +4 cm from 1 s on (twice the size: the
    # tests are the mechanism, tools/monitor_study.py the detection rates)
    # 10 s: a stale takes at least h_stale / max_step = 6 windows (since the CUSUM steps are
    # clipped to 3), so the daemon's CAN frames carry it before the capture ends
    return simulate(tmp_path_factory.mktemp("drive"), "laser17", changes=((1.0, [17], "D", 0.04),), duration_s=10.0)


def test_one_laser_range_change_is_detected_and_named(laser17_drive):
    folder = laser17_drive
    report = run_monitor(folder)
    states = {entry["laser"]: entry["state"] for entry in report["lasers"]}
    assert states[17] == "stale"
    assert report["worst_laser"] == 17
    assert [k for k, s in states.items() if s == "stale"] == [17]
    assert report["lasers"][17]["D_m"] == pytest.approx(0.04, abs=0.015)


def test_third_size_change_is_measured_but_not_stale(tmp_path):
    """A ground laser (36, -22 deg: the ground at ~5 m) with D +6.7 mm, a third of the issue's
    detection size: the monitor measures it (its D estimate) but names no laser stale. On the
    ground at 5 m that D change moves the returns as s +0.27 % (5.3 office sigmas of s) would,
    which the single-parameter s channel used to take for a stale s; the bound (each channel's
    estimate times N~_pp / |N~ e_p|, at most the office size of the change) keeps it at 1.33."""
    folder = simulate(tmp_path, "third", changes=((1.0, [36], "D", 0.02 / 3),))
    report = run_monitor(folder)
    states = {entry["laser"]: entry["state"] for entry in report["lasers"]}
    assert [k for k, s in states.items() if s == "stale"] == []
    assert states[36] in ("ok", "suspect")
    assert report["lasers"][36]["D_m"] == pytest.approx(0.02 / 3, abs=0.003)


def test_beta_of_a_laser_without_walls_is_detected(tmp_path):
    """Laser 57 (-10 deg: the ground at ~11 m, parked cars and a few walls) with beta +0.1 deg
    (8 office sigmas, twice the issue's size as above) from 1 s on, 16 s: no single window
    resolves its beta (the ground shows none: beta moves a return within a level surface), so it
    is summed over blocks of windows and measured on extra centres next to steep patches; it turns
    stale, named beta, alone. On the clean drive (same seed) its beta estimate stays within 0.5
    office sigma: aligned by beta alone (without the lasers' horizontal offsets h) it read
    +0.03 to +0.06 deg there, the sign of -h, and the blocks made that a false stale."""
    folder = simulate(tmp_path, "beta57", duration_s=16.0, changes=((1.0, [57], "beta", 0.1),))
    report = run_monitor(folder)
    states = {entry["laser"]: entry["state"] for entry in report["lasers"]}
    assert [k for k, s in states.items() if s == "stale"] == [57]
    assert report["lasers"][57]["worst_parameter"] == "beta"
    assert report["lasers"][57]["beta_deg"] == pytest.approx(0.1, abs=0.02)
    clean = run_monitor(simulate(tmp_path, "clean16", duration_s=16.0))
    assert [entry["laser"] for entry in clean["lasers"] if entry["state"] == "stale"] == []
    assert abs(clean["lasers"][57]["beta_deg"]) < 0.5 * 0.0125


def test_a_laser_with_two_neighbour_strips_is_not_biased(tmp_path):
    """Laser 9 (beta 9 deg) has within 4 deg of its beta only lasers 8 (0.2 deg below) and 23
    (3.3 deg above). Two strips are two nearly parallel lines and always lie on one plane, so where
    23 met something standing on the ground at ~30 m and 8 the ground at ~16 m, the patch through
    them passed every planarity test tilted by 0.7-4 deg, and laser 9's ground returns next to 8's
    strip read delta too high: on this drive (the first 30 s of study seed 33, clean) the version
    before entered 6 delta windows at +3.2 office sigmas on average (+3.7 over the 62 s; laser 9
    stale in 18 of 140 clean 62 s drives). A patch now needs three lasers and laser 9 takes more
    neighbours: its entered delta windows average within 1 office sigma of 0, no laser stale."""
    config = drive.DriveConfig(duration_s=30.0, v_max_m_s=18.6, start_arc_m=159.2)
    result = drive.simulate_drive(config, seed=33)
    drive.write_drive(result, tmp_path / "clean33")
    report = run_monitor(tmp_path / "clean33")
    assert [entry["laser"] for entry in report["lasers"] if entry["state"] == "stale"] == []
    office_sigma_deg = 0.0075
    entered = [float(r["window_delta_deg"]) / office_sigma_deg
               for r in csv.DictReader(open(tmp_path / "clean33" / "history.csv"))
               if r["laser"] == "9" and r["window_delta_sigma_deg"] != "nan"
               and float(r["window_delta_sigma_deg"]) <= office_sigma_deg]
    assert abs(np.mean(entered)) < 1.0, entered
    assert len(entered) >= 10


def test_static_capture(tmp_path):
    folder = simulate(tmp_path, "parked", duration_s=3.0, v_max_m_s=0.0)
    report = run_monitor(folder)
    assert report["windows"] >= 2 and report["observations"] > 10_000
    assert report["common"]["state"] == "ok"


def test_beamcald_runs_the_monitor(laser17_drive, tmp_path):
    """beamcald's hook (BEAMCALD_MONITOR=sync: the monitor's work in the point path, so the replay
    is reproducible): the stats JSON, a journal line per state change, the evidence snapshot when
    laser 17 turns stale, BEAMCAL_MONITOR frames on the CAN test transport."""
    daemon = monitor_binary().parent / "beamcald"
    evidence = tmp_path / "evidence"
    evidence.mkdir()
    can_path = str(tmp_path / "can.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(can_path)
    rx.settimeout(0.05)
    frames, done = [], threading.Event()

    def receive():      # drained while the daemon runs (a Unix datagram queue holds only ~10)
        while not done.is_set():
            try:
                frames.append(struct.unpack("<IB3x8s", rx.recv(64)))
            except socket.timeout:
                pass

    receiver = threading.Thread(target=receive)
    receiver.start()
    # the monitor's settings as --config keys (the long option names: --monitor sync,
    # --monitor-decimation 1, --evidence-dir DIR); the environment's aliases must not be needed
    config = tmp_path / "beamcald.conf"
    config.write_text(f"monitor = sync\nmonitor-decimation = 1\nevidence-dir = {evidence}\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMCALD_")}
    result = subprocess.run([str(daemon), "--config", str(config), "--table", str(laser17_drive / "office.bcal"),
                             "--pcap", str(laser17_drive / "drive.pcap"), "--speed", "4", "--out-pcap",
                             str(tmp_path / "out.pcap"), "--can", "unix:" + can_path, "--can-interval", "0.2"],
                            env=env, capture_output=True, text=True, timeout=120)
    done.set()
    receiver.join()
    rx.close()
    assert result.returncode == 0, result.stderr
    final = [json.loads(line.lstrip("<0123456789>")) for line in result.stdout.splitlines() if '"final"' in line][-1]
    mon = final["monitor"]
    assert mon["state"] == "stale" and mon["worst_laser"] == 17 and mon["worst_parameter"] == "D"
    assert mon["packets_dropped"] == 0 and mon["packets_pushed"] == mon["packets_processed"] > 1000
    assert [entry["laser"] for entry in mon["lasers"] if entry["state"] == "stale"] == [17]
    journal = result.stdout + result.stderr
    assert "monitor laser 17 ok -> suspect" in journal or "monitor laser 17 ok -> stale" in journal
    assert "-> stale (D" in journal
    pcaps = sorted(evidence.glob("evidence-*-laser17.pcap"))
    assert len(pcaps) == 1 and mon["evidence_written"] == 1
    snapshot = json.loads(pcaps[0].with_suffix(".json").read_text())
    assert snapshot["worst_laser"] == 17 and snapshot["lasers"][17]["state"] == "stale"
    stamps = [t for t, _ in pcap.iter_udp_payloads(pcaps[0])]
    assert 500 < len(stamps) <= 1160                 # the ring: up to two revolutions of sensor packets
    monitor_frames = [f for f in frames if f[0] == 0x6B4]
    assert monitor_frames and mon["can_frames_sent"] == len(monitor_frames)
    last = monitor_frames[-1][2]
    assert last[0] & 3 == 2 and (last[0] >> 4 | (last[1] & 7) << 4) == 17     # state stale, worst laser 17


@pytest.mark.parametrize("how", ["environment", "option-off"])
def test_beamcald_monitor_environment_aliases(tmp_path, how):
    """BEAMCALD_MONITOR / BEAMCALD_MONITOR_DECIMATION (the first version's switches) still turn
    the monitor on where --monitor is not given; --monitor off overrides them."""
    folder = simulate(tmp_path, "short", duration_s=1.5)
    daemon = monitor_binary().parent / "beamcald"
    env = {**os.environ, "BEAMCALD_MONITOR": "sync", "BEAMCALD_MONITOR_DECIMATION": "1"}
    extra = ["--monitor", "off"] if how == "option-off" else []
    result = subprocess.run([str(daemon), "--table", str(folder / "office.bcal"), "--pcap", str(folder / "drive.pcap"),
                             "--max", "--out-pcap", str(tmp_path / "out.pcap"), *extra],
                            env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    final = [json.loads(line.lstrip("<0123456789>")) for line in result.stdout.splitlines() if '"final"' in line][-1]
    if how == "environment":
        assert final["monitor"]["packets_processed"] > 100
    else:
        assert "monitor" not in final


def test_recast_from_a_clean_base_is_the_full_simulation():
    """simulate_drive(base=clean drive) re-casts only the changed laser's firings
    (tools/monitor_study.py): the same payloads as simulating the changed drive in full."""
    config = drive.DriveConfig(duration_s=1.5, v_max_m_s=12.0, constant_speed=True,
                               changes=((0.5, [40], "beta", 0.05), (0.8, [3], "D", 0.02)))
    full = drive.simulate_drive(config, seed=4)
    base = drive.simulate_drive(dataclasses.replace(config, changes=()), seed=4)
    recast = drive.simulate_drive(config, seed=4, base=base)
    assert np.array_equal(recast.payloads, full.payloads)
    assert not np.array_equal(base.payloads, full.payloads)
    with pytest.raises(ValueError):
        drive.simulate_drive(config, seed=5, base=base)


@pytest.mark.parametrize("args,text", [
    (["--window", "abc"], "--window 'abc': expected a number in [0.05, 3600]"),
    (["--window", "0"], "--window '0': expected a number in [0.05, 3600]"),
    (["--port", "70000"], "--port '70000': expected an integer in [1, 65535]"),
    (["--decimation", "16x"], "--decimation '16x': expected an integer"),
    (["--office-sigma", "0.01,0.01,0.005"], "--office-sigma '0.01,0.01,0.005': expected four positive numbers"),
    (["--office-sigma", "0.01,0.01,0.005,-1"], "expected four positive numbers"),
    (["--h-suspect", "20", "--h-stale", "18"], "--h-suspect 20 is above --h-stale 18"),
])
def test_monitor_refuses_bad_option_values_naming_them(tmp_path, args, text):
    """A bad number is refused (exit 2) with the option and the accepted range, not read as 0."""
    p = subprocess.run([str(monitor_binary()), str(tmp_path / "drive.pcap"), "--table", str(tmp_path / "t.bcal"),
                        *args], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and text in p.stderr, p.stderr


def test_monitor_counts_what_it_could_not_use(tmp_path):
    """Frames that are not sensor datagrams and datagrams the decoder refuses are counted in the
    JSON and named on stderr, not dropped silently."""
    folder = simulate(tmp_path, "drive", duration_s=1.0)
    good = list(pcap.read_udp_payloads(folder / "drive.pcap").payloads)[:200]
    broken = bytearray(good[5])
    broken[0] ^= 0xFF                             # block id of the first block
    payloads = good[:10] + [bytes(100), bytes(broken)] + good[10:]
    pcap.write_pcap(folder / "drive.pcap", payloads)
    pcap.write_pcap(tmp_path / "other.pcap", [bytes(1206)], dst_port=9)
    with open(folder / "drive.pcap", "ab") as handle:       # one frame to another port, appended
        handle.write((tmp_path / "other.pcap").read_bytes()[24:])
    out = folder / "monitor.json"
    p = subprocess.run([str(monitor_binary()), str(folder / "drive.pcap"), "--table", str(folder / "office.bcal"),
                        "--json", str(out), "--quiet"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    doc = json.loads(out.read_text())
    assert doc["packets"] == len(good) and doc["datagrams_refused"] == 2
    assert doc["frames"] == len(good) + 3 and doc["frames_skipped"] == 1 and doc["frames_malformed"] == 0
    assert "2 datagrams refused by the decoder" in p.stderr and "1 frames skipped" in p.stderr, p.stderr
