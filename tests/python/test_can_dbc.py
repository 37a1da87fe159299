"""CAN status: the DBC, the generated C constants, and the C encoder's frames decoded with cantools
after a trip over a python-can virtual bus (protocol/can-status.md)."""
from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys
import threading
import time

import can
import cantools
import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import HealthCheck, given, settings, strategies as st

ROOT = pathlib.Path(__file__).resolve().parents[2]

from beamcal import can_status  # noqa: E402
import gen_can  # noqa: E402
from conftest import examples

DBC = ROOT / "protocol" / "beamcal.dbc"
IDS = {"BEAMCAL_STATUS": 0x6B0, "BEAMCAL_RATES": 0x6B1, "BEAMCAL_LOSS": 0x6B2, "BEAMCAL_LATENCY": 0x6B3}
MONITOR_IDS = {"BEAMCAL_MONITOR": 0x6B4}   # the health monitor's frame (tests/python/test_monitor_can.py)
FLOAT_FIELDS = ("uptime_s", "packet_rate_hz", "points_rate_per_s", "rpm", "latency_p50_us", "latency_p99_us")
COUNT_FIELDS = ("kernel_drops", "malformed_packets", "rotation_gaps", "send_errors")
DUMP_OPTIONS = {
    "table_id": "--table-id", "uptime_s": "--uptime", "packet_rate_hz": "--packet-rate",
    "points_rate_per_s": "--points-rate", "rpm": "--rpm", "kernel_drops": "--kernel-drops",
    "malformed_packets": "--malformed", "rotation_gaps": "--gaps", "send_errors": "--send-errors",
    "latency_p50_us": "--p50", "latency_p99_us": "--p99", "counter": "--counter",
    "gps_status": "--gps-status", "time_jumps": "--time-jumps",
}


def dump_binary() -> pathlib.Path:
    build = os.environ.get("BEAMCAL_BUILD")
    path = pathlib.Path(build or ROOT / "build") / "bin" / "beamcal-can-dump"
    if not path.exists():
        if build:
            pytest.fail(f"{path} missing: the C build did not produce beamcal-can-dump")
        pytest.skip(f"{path} not built (make build)")
    return path


def c_frames(status: dict) -> list[tuple[int, bytes]]:
    """Frames of one cycle from the C encoder, via beamcal-can-dump's candump output."""
    args = [str(dump_binary()), "--time", "12.5", "--state", str(status.get("state", "starting"))]
    for field, option in DUMP_OPTIONS.items():
        if field in status:
            value = status[field]
            args += [option, repr(float(value)) if isinstance(value, float) else str(value)]
    if status.get("reload_refused"):
        args.append("--reload-refused")
    out = subprocess.run(args, capture_output=True, text=True, timeout=10, check=True).stdout
    frames = []
    for line in out.splitlines():
        timestamp, channel, frame_id, data = can_status.parse_candump_line(line)
        assert (timestamp, channel) == (12.5, "can0")
        frames.append((frame_id, data))
    return frames


class DecodingListener(can.Listener):
    """Receives from the virtual bus, decodes with cantools, assembles snapshots."""

    def __init__(self):
        self.db = cantools.database.load_file(str(DBC))
        self.frames, self.snapshots, self.errors = [], [], []
        self.assembler = can_status.SnapshotAssembler()
        self.done = threading.Event()
        self.expected = 0

    def on_message_received(self, message: can.Message) -> None:
        try:
            decoded = self.db.decode_message(message.arbitration_id, message.data, decode_choices=False)
            crc_ok = decoded["crc"] == Crc8SaeJ1850.calc(
                bytes([message.arbitration_id & 0xFF, message.arbitration_id >> 8]) + bytes(message.data[:7]))
            frame = can_status.decode_frame(message.arbitration_id, message.data)
            assert frame.crc_ok == crc_ok
            self.frames.append((message.arbitration_id, decoded, crc_ok))
            snapshot = self.assembler.add(frame)
            if snapshot:
                self.snapshots.append(snapshot)
        except Exception as error:  # surfaced by the test, not lost in the notifier thread
            self.errors.append(repr(error))
        if len(self.frames) + len(self.errors) >= self.expected:
            self.done.set()


def over_virtual_bus(frames: list[tuple[int, bytes]]) -> DecodingListener:
    channel = f"beamcal-can-test-{os.getpid()}-{time.monotonic_ns()}"
    listener = DecodingListener()
    listener.expected = len(frames)
    with can.Bus(interface="virtual", channel=channel) as rx, can.Bus(interface="virtual", channel=channel) as tx:
        notifier = can.Notifier(rx, [listener], timeout=0.05)
        try:
            for frame_id, data in frames:
                tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
            assert listener.done.wait(5.0), "virtual bus: frames did not arrive"
        finally:
            notifier.stop()
    assert not listener.errors, listener.errors
    return listener


def expected_value(field: str, value, db=None):
    """What the receiver must read for an input value: round-half-up on the DBC grid, saturated."""
    db = db or cantools.database.load_file(str(DBC))
    (message, signal_name), (_, divisor) = next(
        (k, v) for k, v in can_status.SIGNAL_FIELDS.items() if v[0] == field)
    signal = db.get_message_by_name(message).get_signal_by_name(signal_name)
    top = signal.maximum * divisor
    if field in COUNT_FIELDS:
        return min(int(value), (1 << signal.length) - 1), 0.0
    if not value > 0:
        return 0.0, 1e-9
    if value >= top:
        return top, 1e-9 * top
    return value, signal.scale * divisor / 2 * (1 + 1e-9)


def check_snapshot(status: dict, snapshot: dict) -> None:
    assert snapshot["counter"] == int(status.get("counter", 0)) % 16
    assert snapshot["table_id"] == int(status.get("table_id", 0))
    state = status.get("state", "starting")
    assert snapshot["state"] == (state if state in can_status.STATES else "error")
    assert snapshot["reload_refused"] == bool(status.get("reload_refused", False))
    for field in FLOAT_FIELDS + COUNT_FIELDS:
        want, tolerance = expected_value(field, status.get(field, 0))
        got = snapshot[field]
        assert abs(got - want) <= tolerance, f"{field}: input {status.get(field)} read back {got}, want {want}"


# ---- the DBC and the generator ----

def test_dbc_loads_and_follows_the_rules():
    db = cantools.database.load_file(str(DBC), strict=True)
    assert {m.name: m.frame_id for m in db.messages} == {**IDS, **MONITOR_IDS}
    for message in db.messages:
        assert message.length == 8 and not message.is_extended_frame
        assert message.cycle_time == 1000
        signals = {s.name: s for s in message.signals}
        assert (signals["counter"].start, signals["counter"].length) == (52, 4)
        assert (signals["crc"].start, signals["crc"].length) == (56, 8)
        for s in message.signals:
            assert s.byte_order == "little_endian" and not s.is_signed
    state = db.get_message_by_name("BEAMCAL_STATUS").get_signal_by_name("state")
    assert dict(state.choices) == {0: "starting", 1: "running", 2: "degraded", 3: "error"}
    gen_can.validate(db)


def test_generated_files_are_fresh():
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_can.py"), "--check"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_generator_notices_a_changed_dbc(tmp_path):
    changed = tmp_path / "changed.dbc"
    changed.write_text(DBC.read_text().replace(
        'SG_ rpm : 38|14@1+ (0.1,0) [0|1638.3]', 'SG_ rpm : 38|14@1+ (0.2,0) [0|3276.6]'))
    header = (ROOT / "firmware" / "include" / "beamcal" / "bc_can_ids.h").read_text()
    assert gen_can.c_header(gen_can.load(changed)) != header
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_can.py"), "--check", "--dbc", str(changed)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "bc_can_ids.h" in result.stderr


@pytest.mark.parametrize("old,new,complaint", [
    ("SG_ state : 32|3@1+", "SG_ state : 34|3@0+", "little-endian"),
    ("SG_ rpm : 38|14@1+ (0.1,0) [0|1638.3]", "SG_ rpm : 38|14@1+ (0.1,0) [0|1000]", "range"),
    ("SG_ rpm : 38|14@1+ (0.1,0)", "SG_ rpm : 38|14@1+ (0.1,5)", "offset"),
    ("SG_ points_rate : 20|18@1+", "SG_ points_rate : 19|18@1+", "overlap"),
    ('SG_ time_jumps : 43|9@1+ (1,0) [0|511] "" VEHICLE_LOGGER\n SG_ counter : 52|4@1+',
     'SG_ time_jumps : 43|5@1+ (1,0) [0|31] "" VEHICLE_LOGGER\n SG_ counter : 48|4@1+', "counter at bit 52"),
    ("BO_ 1715 BEAMCAL_LATENCY: 8", "BO_ 1715 BEAMCAL_LATENCY: 7", "length 7|does not fit"),
])
def test_generator_refuses_a_dbc_the_encoder_cannot_follow(tmp_path, old, new, complaint):
    text = DBC.read_text()
    assert old in text
    bad = tmp_path / "bad.dbc"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises((gen_can.DbcError, cantools.database.UnsupportedDatabaseFormatError), match=complaint):
        gen_can.validate(gen_can.load(bad))
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_can.py"), "--check", "--dbc", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "gen_can.py: error:" in result.stderr


def test_crc8_matches_an_independent_implementation():
    assert can_status.crc8_sae_j1850(b"123456789") == 0x4B
    for length in range(0, 20):
        data = bytes((7 * i + length) & 0xFF for i in range(length))
        assert can_status.crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data)


def test_python_encoder_reproduces_the_documented_example():
    frames = can_status.encode_status({"table_id": 0x1234ABCD, "state": "running", "uptime_s": 3600.0, "counter": 5})
    assert frames[0] == (0x6B0, bytes.fromhex("CDAB3412811650A8"))
    assert "6B0#CDAB3412811650A8" in (ROOT / "protocol" / "can-status.md").read_text()


# ---- the C encoder against the DBC ----

CASES = [
    {"state": "running", "table_id": 0x1234ABCD, "uptime_s": 3600.0, "counter": 5,
     "packet_rate_hz": 3472.17, "points_rate_per_s": 1333312.0, "rpm": 600.0,
     "latency_p50_us": 4.2, "latency_p99_us": 41.7},
    {"state": "degraded", "reload_refused": True, "table_id": 0xFFFFFFFF, "counter": 15,
     "kernel_drops": 12, "malformed_packets": 3, "rotation_gaps": 1, "send_errors": 8190,
     "packet_rate_hz": 347217.0, "points_rate_per_s": 133331200.0, "rpm": 1200.0},
    {"state": "error", "counter": 16, "uptime_s": 1e9, "packet_rate_hz": 1e12, "points_rate_per_s": math.inf,
     "rpm": 5000.0, "kernel_drops": 2**64 - 1, "malformed_packets": 8191, "rotation_gaps": 8192,
     "send_errors": 10**12, "latency_p50_us": 2e5, "latency_p99_us": math.inf},
    {"state": "starting", "uptime_s": -1.0, "packet_rate_hz": math.nan, "rpm": -3.0, "latency_p99_us": math.nan},
    {"state": "7", "table_id": 1},
]


@pytest.mark.parametrize("status", CASES, ids=["nominal", "degraded-100x", "saturated", "negative-nan", "unknown-state"])
def test_c_frames_decode_to_the_inputs_over_a_virtual_bus(status):
    frames = c_frames(status)
    assert [frame_id for frame_id, _ in frames] == list(IDS.values())
    assert all(len(data) == 8 for _, data in frames)
    reference = can_status.encode_status({**status, "state": status["state"] if status["state"] != "7" else 7})
    assert frames == reference, "C and Python encoders disagree"
    listener = over_virtual_bus(frames)
    assert [crc_ok for _, _, crc_ok in listener.frames] == [True] * 4
    assert len(listener.snapshots) == 1
    check_snapshot(status if status["state"] != "7" else {**status, "state": "error"}, listener.snapshots[0])


def test_a_corrupted_frame_fails_its_checksum_on_the_bus():
    frames = c_frames(CASES[0])
    frame_id, data = frames[1]
    corrupted = bytearray(data)
    corrupted[2] ^= 0x10
    frames[1] = (frame_id, bytes(corrupted))
    listener = over_virtual_bus(frames)
    assert [crc_ok for _, _, crc_ok in listener.frames] == [True, False, True, True]
    assert listener.snapshots == []  # an incomplete cycle is never reported as a status


finite = st.floats(min_value=-10.0, max_value=2e6, allow_nan=False)
any_float = st.one_of(finite, st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.05, 0.15, 2.5, 1638.35]))
counts = st.one_of(st.integers(0, 9000), st.integers(0, 2**64 - 1))


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(state=st.sampled_from(can_status.STATES), reload_refused=st.booleans(), table_id=st.integers(0, 2**32 - 1),
       counter=st.integers(0, 255), uptime_s=any_float, packet_rate_hz=any_float, points_rate_per_s=any_float,
       rpm=any_float, latency_p50_us=any_float, latency_p99_us=any_float, kernel_drops=counts,
       malformed_packets=counts, rotation_gaps=counts, send_errors=counts)
def test_c_encoder_property(**status):
    frames = c_frames(status)
    assert frames == can_status.encode_status(status)
    db = cantools.database.load_file(str(DBC))
    assembler = can_status.SnapshotAssembler()
    snapshot = None
    for frame_id, data in frames:
        db.decode_message(frame_id, data)  # cantools accepts every frame (ranges respected)
        snapshot = assembler.add(can_status.decode_frame(frame_id, data)) or snapshot
    check_snapshot(status, snapshot)


# ---- the tools ----

def test_candump_cli_decodes_c_output(tmp_path):
    log = tmp_path / "status.log"
    lines = [f"(12.500000) can0 {i:03X}#{d.hex().upper()}" for i, d in c_frames(CASES[1])]
    log.write_text("\n".join(lines + ["(13.0) can0 123#00", "not a frame"]) + "\n")
    cmd = [sys.executable, "-m", "beamcal.can_status", "--candump", str(log)]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "calibrator")}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "state=degraded" in result.stdout and "send_errors=8190" in result.stdout
    assert result.stdout.count("crc=ok") == 4
    assert "4 beamcal frames, 0 with a bad checksum" in result.stderr and "1 unreadable" in result.stderr
    log.write_text(lines[0][:-2] + "00\n")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 1 and "crc=BAD" in result.stdout


def test_dump_send_to_a_missing_interface_says_so():
    result = subprocess.run([str(dump_binary()), "--send", "bcnocan9"], capture_output=True, text=True, timeout=10)
    assert result.returncode == 1
    assert "CAN interface 'bcnocan9' does not exist" in result.stderr
