"""beamcald --can: the CAN status channel of protocol/can-status.md, received through the Unix
datagram test transport (--can unix:PATH; this kernel has no SocketCAN), decoded with cantools
against protocol/beamcal.dbc and passed over a python-can virtual bus to a listener."""
import os
import shutil
import socket
import struct
import subprocess
import tempfile
import threading
import time

import numpy as np
import pytest

from _daemon import Daemon, Sink, VECTORS, binary, packets, table_id
from beamcal import can_status
from beamcal.pcap import write_pcap

TABLES = VECTORS / "tables"
SENSOR_RATE_HZ = 3472.17
STEP_CDEG = 104          # per packet: 600 rpm at the sensor rate
FIRING_CDEG = 17         # between the six firings of one packet
FRAME = struct.Struct("<IB3x8s")   # Linux struct can_frame: can_id, len, pad/res0/len8_dlc, data
INTERVAL_S = 0.25


def _packet(template: bytes, rotation_cdeg: int, gps_us: int) -> bytes:
    """template with consistent block rotations (pairs of upper/lower blocks share one firing)
    and a GPS timestamp that advances with them (the daemon's rpm is in sensor time)."""
    out = bytearray(template)
    for block in range(12):
        rot = (rotation_cdeg + (block // 2) * FIRING_CDEG) % 36000
        out[block * 100 + 2:block * 100 + 4] = struct.pack("<H", rot)
    out[1200:1204] = struct.pack("<I", gps_us % 3_600_000_000)
    return bytes(out)


def _stream(n: int, start_cdeg: int = 0) -> list:
    template = packets("single_all_lasers")[0]
    period_us = 1e6 / SENSOR_RATE_HZ
    return [_packet(template, start_cdeg + k * STEP_CDEG, round(k * period_us)) for k in range(n)]


class CanReceiver(threading.Thread):
    """Binds the Unix datagram socket, decodes every record, forwards it on a virtual CAN bus."""

    def __init__(self, path, bus_channel=None):
        super().__init__(daemon=True)
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.records, self.frames, self.snapshots = [], [], []
        self.bad_sizes = 0
        self.assembler = can_status.SnapshotAssembler()
        self.bus = None
        if bus_channel:
            import can
            self.bus = can.Bus(interface="virtual", channel=bus_channel)
        self.halt = threading.Event()
        self.lock = threading.Lock()

    def run(self):
        while not self.halt.is_set():
            try:
                data = self.sock.recv(64)
            except socket.timeout:
                continue
            t = time.monotonic()
            if len(data) != FRAME.size:
                self.bad_sizes += 1
                continue
            frame_id, dlc, payload = FRAME.unpack(data)
            frame = can_status.decode_frame(frame_id, payload[:dlc], timestamp=t)
            with self.lock:
                self.records.append((frame_id, dlc, payload))
                self.frames.append(frame)
                snap = self.assembler.add(frame)
                if snap is not None:
                    snap["t"] = t
                    self.snapshots.append(snap)
            if self.bus is not None:
                import can
                self.bus.send(can.Message(arbitration_id=frame_id, data=payload[:dlc], is_extended_id=False))

    def snaps(self):
        with self.lock:
            return list(self.snapshots)

    def wait_snapshots(self, n, timeout_s=10.0):
        end = time.monotonic() + timeout_s
        while len(self.snaps()) < n and time.monotonic() < end:
            time.sleep(0.02)
        return self.snaps()

    def close(self):
        self.halt.set()
        self.join(timeout=5)
        self.sock.close()
        if self.bus is not None:
            self.bus.shutdown()


@pytest.fixture
def sockdir():
    path = tempfile.mkdtemp(prefix="bccan", dir="/tmp")  # AF_UNIX paths are limited to 107 bytes
    yield path
    shutil.rmtree(path, ignore_errors=True)


def _states(snaps):
    return [s["state"] for s in snaps]


def test_status_frames_through_the_daemon(tmp_path, sockdir):
    import can
    table = TABLES / "perturbed_eq1.bcal"
    want_id = table_id(table)
    channel = f"beamcal-test-{os.getpid()}"
    listener = can.Bus(interface="virtual", channel=channel)
    rx = CanReceiver(os.path.join(sockdir, "can.sock"), bus_channel=channel)
    rx.start()
    sink = Sink()
    n_clean = int(2.5 * SENSOR_RATE_HZ)
    clean = _stream(n_clean)
    pcap = tmp_path / "clean.pcap"
    write_pcap(pcap, clean, timestamps_s=100.0 + np.arange(n_clean) / SENSOR_RATE_HZ)
    d = Daemon(table, sink.addr, "--datagram-bytes", "65507", "--can", f"unix:{rx.path}",
               "--can-interval", str(INTERVAL_S))
    try:
        # 1. no input yet: starting
        t_start = time.monotonic()
        starting = rx.wait_snapshots(2)
        assert len(starting) >= 2
        # 2. clean traffic at the sensor rate (beamcal-replay, recorded timing): running
        replay = subprocess.run([str(binary("beamcal-replay")), str(pcap), "--to", f"127.0.0.1:{d.port}"],
                                capture_output=True, text=True, timeout=30)
        assert replay.returncode == 0, replay.stderr
        t_replay_end = time.monotonic()
        n_before_bad = len(rx.snaps())
        # 3. malformed datagrams mixed into valid traffic (Python, ~1000 pkt/s): degraded
        bad = (VECTORS / "malformed" / "short_1205.bin").read_bytes()
        more = _stream(1500, start_cdeg=n_clean * STEP_CDEG)
        n_bad = 0
        for i, p in enumerate(more):
            d.send([p])
            if i % 10 == 0:
                d.send([bad])
                n_bad += 1
            if i % 20 == 19:
                time.sleep(0.02)
        t_input_end = time.monotonic()
        # 4. input stops: error after > 1 s
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not any(s["state"] == "error" for s in rx.snaps()[n_before_bad:]):
            time.sleep(0.05)
        time.sleep(2 * INTERVAL_S)
    finally:
        rc, stats, err, _ = d.stop()
        time.sleep(0.1)
        rx.close()
        sink.close()
    assert rc == 0, err
    assert "CAN status on unix:" in err
    snaps = rx.snapshots

    # every record: 16 bytes, DLC 8, a beamcal id, valid checksum
    assert rx.bad_sizes == 0
    assert rx.records and all(dlc == 8 for _, dlc, _ in rx.records)
    assert all(f is not None and f.ok for f in rx.frames), [f.error for f in rx.frames if f and not f.ok]
    # frames come in cycles of the four ids in order, one counter per cycle, +1 mod 16
    ids = [fid for fid, _, _ in rx.records]
    assert ids == [0x6B0, 0x6B1, 0x6B2, 0x6B3] * (len(ids) // 4) and len(ids) % 4 == 0
    counters = [f.counter for f in rx.frames]
    assert all(len(set(counters[i:i + 4])) == 1 for i in range(0, len(counters), 4))
    assert len(snaps) == len(ids) // 4
    assert [s["counter"] for s in snaps] == [k % 16 for k in range(len(snaps))]
    assert stats["can_frames_sent"] == len(ids) and stats["can_send_errors"] == 0
    # publish interval
    gaps = np.diff([s["t"] for s in snaps])
    assert 0.8 * INTERVAL_S < np.median(gaps) < 2.0 * INTERVAL_S, gaps   # upper margin: load

    assert all(s["table_id"] == want_id for s in snaps)
    assert all(not s["reload_refused"] for s in snaps)
    uptimes = [s["uptime_s"] for s in snaps]
    assert uptimes == sorted(uptimes) and uptimes[-1] <= time.monotonic() - t_start + 10

    states = _states(snaps)
    assert states[0] == "starting" and states[1] == "starting"
    first_input = next(i for i, s in enumerate(states) if s != "starting")
    assert "starting" not in states[first_input:], states
    assert states.index("running") < states.index("degraded") < len(states) - 1 - states[::-1].index("error")

    running = [s for s in snaps if s["state"] == "running"]
    assert len(running) >= 4, states
    for s in running:
        assert s["malformed_packets"] == s["kernel_drops"] == s["rotation_gaps"] == s["send_errors"] == 0
    # full intervals of clean replay (the first one is partial): rate, rpm, points, latency
    full = [s for s in running if s["t"] <= t_replay_end][1:]
    assert len(full) >= 3, states
    rates = np.array([s["packet_rate_hz"] for s in full])
    # a replay on a loaded machine falls behind and catches up: the rate is checked loosely per
    # interval, and exactly as a sum below
    assert np.all((rates > 0.4 * SENSOR_RATE_HZ) & (rates < 1.6 * SENSOR_RATE_HZ)), rates
    rpms = np.array([s["rpm"] for s in full])
    assert np.all(np.abs(rpms - 600.0) < 0.3 * 600.0), rpms
    points_per_packet = stats["points_in"] / stats["packets_in"]
    kpts = np.array([s["points_rate_per_s"] for s in full]) / 1000.0
    assert np.all(np.abs(kpts - rates * points_per_packet / 1000.0) <= 0.05 * kpts + 1.5), (kpts, rates)
    assert all(0 < s["latency_p50_us"] <= s["latency_p99_us"] for s in full)

    degraded = [s for s in snaps if s["state"] == "degraded"]
    assert degraded and all(s["malformed_packets"] + s["rotation_gaps"] > 0 for s in degraded)
    assert any(s["malformed_packets"] > 0 for s in degraded)
    # the per-interval deltas add up to the daemon's exact totals
    assert sum(s["malformed_packets"] for s in snaps) == stats["malformed_total"] == n_bad
    assert sum(s["rotation_gaps"] for s in snaps) == stats["rotation_gaps"]
    t_snaps = np.array([s["t"] for s in snaps])
    counted = sum(s["packet_rate_hz"] * dt for s, dt in zip(snaps[1:], np.diff(t_snaps)))
    assert abs(counted - stats["packets_in"]) < 0.1 * stats["packets_in"], counted
    assert stats["packets_in"] == n_clean + len(more)

    errors = [s for s in snaps if s["state"] == "error"]
    assert errors and all(s["packet_rate_hz"] == 0 and s["rpm"] == 0 and s["latency_p99_us"] == 0
                          for s in errors)
    first_error = next(s for s in snaps if s["state"] == "error")
    assert first_error["t"] - t_input_end > 1.0 - 0.15   # input timeout, seen at housekeeping granularity
    assert first_error["t"] - t_input_end < 1.0 + 2 * INTERVAL_S + 2.0   # upper margin: load

    # the same frames over a python-can virtual bus, decoded again on the listener side
    got = []
    for _ in range(len(rx.records)):
        m = listener.recv(timeout=1.0)
        if m is None:
            break
        got.append(m)
    listener.shutdown()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(fid, p) for fid, _, p in rx.records]
    again = can_status.SnapshotAssembler()
    snaps_bus = [x for x in (again.add(can_status.decode_frame(m.arbitration_id, m.data)) for m in got) if x]
    assert [(s["counter"], s["state"], s["table_id"], s["malformed_packets"]) for s in snaps_bus] == \
        [(s["counter"], s["state"], s["table_id"], s["malformed_packets"]) for s in snaps]


def test_reload_refused_is_flagged_and_cleared(tmp_path, sockdir):
    import signal as sig
    table = TABLES / "identity.bcal"
    live = tmp_path / "live.bcal"
    shutil.copy(table, live)
    rx = CanReceiver(os.path.join(sockdir, "can.sock"))
    rx.start()
    sink = Sink()
    d = Daemon(live, sink.addr, "--can", f"unix:{rx.path}", "--can-interval", "0.1")
    stream = _stream(3000)
    pos = 0

    # a fixed number of packets (not a fixed time, which a loaded machine turns into fewer):
    # 3200 in all, so the 3000-packet stream wraps once and the daemon counts a rotation gap
    def feed(packets):
        nonlocal pos
        for _ in range(packets // 20):
            d.send(stream[pos:pos + 20])
            pos = (pos + 20) % (len(stream) - 20)
            time.sleep(0.01)
    try:
        feed(1000)
        live.write_bytes(b"not a table")
        d.send_signal(sig.SIGHUP)
        d.wait_for("refused", 5.0)
        feed(1000)
        n_refused = len(rx.snaps())
        shutil.copy(TABLES / "perturbed_eq1.bcal", live)
        d.send_signal(sig.SIGHUP)
        d.wait_for("(SIGHUP) loaded", 5.0)
        feed(1200)
        time.sleep(0.4)  # let the last counter deltas go out in a cycle before the daemon stops
    finally:
        rc, stats, err, _ = d.stop()
        rx.close()
        sink.close()
    assert rc == 0, err
    snaps = rx.snapshots
    assert all(f.ok for f in rx.frames)
    flagged = [s for s in snaps if s["reload_refused"]]
    assert flagged and all(s["state"] == "degraded" and s["table_id"] == table_id(table) for s in flagged)
    assert any(s["reload_refused"] for s in snaps[:n_refused])
    tail = snaps[-3:]
    assert all(not s["reload_refused"] and s["table_id"] == table_id(TABLES / "perturbed_eq1.bcal")
               for s in tail), tail
    assert stats["table_reload_failures"] == 1 and stats["table_reloads"] == 1
    assert sum(s["rotation_gaps"] for s in snaps) == stats["rotation_gaps"] > 0  # the stream wraps
    assert sum(s["kernel_drops"] for s in snaps) == stats["kernel_drops"]


def test_can_send_failures_are_counted_and_never_block(sockdir):
    """A receiver that never reads (queue full: EAGAIN), then one that is gone (ECONNREFUSED):
    every frame not sent is counted in can_send_errors, and the packet path keeps flowing."""
    path = os.path.join(sockdir, "stuck.sock")
    stuck = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stuck.bind(path)
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--can", f"unix:{path}", "--can-interval", "0.01")
    stream = _stream(400)
    try:
        for k in range(20):
            d.send(stream[20 * k:20 * k + 20])
            time.sleep(0.03)
        stuck.close()      # now the peer is gone
        for k in range(20):
            d.send(stream[20 * k:20 * k + 20])
            time.sleep(0.02)
        sink.drain()
    finally:
        rc, stats, err, _ = d.stop()
        sink.close()
    assert rc == 0, err
    assert stats["packets_in"] == 800
    assert stats["points_sent"] == stats["points_in"] > 0
    total = stats["can_frames_sent"] + stats["can_send_errors"]
    assert total % 4 == 0 and total >= 4 * 10
    assert 0 < stats["can_frames_sent"] <= 20   # the unread queue holds a few (max_dgram_qlen)
    assert stats["can_send_errors"] > total // 2


def test_can_option_errors(sockdir):
    beamcald = str(binary("beamcald"))
    base = [beamcald, "--table", str(TABLES / "identity.bcal"), "--forward", "127.0.0.1:9",
            "--listen", "127.0.0.1:0"]

    def run(*extra):
        return subprocess.run(base + list(extra), capture_output=True, text=True, timeout=10)
    p = run("--can", "nosuchif0")
    assert p.returncode == 1
    assert "--can nosuchif0" in p.stderr and "does not exist" in p.stderr
    p = run("--can", f"unix:{sockdir}/nobody.sock")
    assert p.returncode == 1 and "nobody.sock" in p.stderr and "receiver must bind" in p.stderr
    p = run("--can", "unix:/" + "x" * 120)  # refused while parsing: a config file's line is named
    assert p.returncode == 2 and "absolute PATH of at most 107 bytes" in p.stderr
    for extra, text in ((("--can-interval", "1"), "only applies with --can"),
                        (("--can", "can0", "--can-interval", "0"), "0.01..3600"),
                        (("--can", "can0", "--can-interval", "5000"), "0.01..3600"),
                        (("--can", ""), "interface name")):
        p = run(*extra)
        assert p.returncode == 2 and text in p.stderr, (extra, p.stderr)
    assert "--can IFACE" in run("--help").stdout


_IFACE = os.environ.get("BEAMCAL_TEST_CAN_IFACE", "vcan0")


@pytest.mark.skipif(not os.path.exists(f"/sys/class/net/{_IFACE}"),
                    reason=f"no SocketCAN interface {_IFACE} (set BEAMCAL_TEST_CAN_IFACE)")
def test_socketcan_interface_when_available():
    """The real transport, where the kernel has SocketCAN (e.g. `ip link add vcan0 type vcan`)."""
    import can
    bus = can.Bus(interface="socketcan", channel=_IFACE)
    sink = Sink()
    table = TABLES / "identity.bcal"
    d = Daemon(table, sink.addr, "--can", _IFACE, "--can-interval", "0.1")
    frames, assembler, snaps = [], can_status.SnapshotAssembler(), []
    try:
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = bus.recv(timeout=0.1)
            frame = m and can_status.decode_frame(m.arbitration_id, m.data)
            if frame is not None:
                frames.append(frame)
                snap = assembler.add(frame)
                if snap:
                    snaps.append(snap)
    finally:
        rc, stats, err, _ = d.stop()
        bus.shutdown()
        sink.close()
    assert rc == 0, err
    assert frames and all(f.ok for f in frames)
    assert len(snaps) >= 5 and all(s["state"] == "starting" and s["table_id"] == table_id(table) for s in snaps)
    assert stats["can_send_errors"] == 0 and stats["can_frames_sent"] >= 4 * len(snaps)


def test_gps_status_and_time_jumps_in_the_can_status(sockdir):
    """BEAMCAL_LATENCY 1.1: the sensor's GPS status byte ('A' = locked) and the interval's time
    jumps (one +5 s step of the sensor clock) reach the bus."""
    rx = CanReceiver(os.path.join(sockdir, "can.sock"))
    rx.start()
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--can", f"unix:{rx.path}", "--can-interval", "0.1")
    try:
        template = bytearray(packets("single_all_lasers")[0])
        period_us = 1e6 / SENSOR_RATE_HZ
        for k in range(64):
            pkt = bytearray(_packet(bytes(template), k * STEP_CDEG, round(k * period_us) + (5_000_000 if k >= 32 else 0)))
            pkt[1204:1206] = b"GA" if k % 16 == 6 else b"T\x1b"
            d.send([bytes(pkt)])
            time.sleep(0.0003)
        end = time.monotonic() + 10
        while time.monotonic() < end and not any(s.get("gps_status") == "locked" and s.get("time_jumps", 0) >= 1
                                                 for s in rx.snaps()):
            time.sleep(0.05)
    finally:
        rc, stats, err, _ = d.stop()
        rx.close()
        sink.close()
    assert rc == 0, err
    assert stats["gps_status"] == "locked" and stats["time_jumps"] == 1, stats
    snaps = rx.snaps()
    assert any(s.get("gps_status") == "locked" for s in snaps), snaps[-3:]
    assert sum(s.get("time_jumps", 0) for s in snaps) == 1, [s.get("time_jumps") for s in snaps]


def _can_daemon_then_receiver_gone(path):
    """A daemon publishing to a receiver at path every 50 ms; after two cycles the receiver closes
    and the daemon's 'down' line has been written. Returns (receiver, sink, daemon)."""
    rx = CanReceiver(path)
    rx.start()
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--can", f"unix:{path}", "--can-interval", "0.05")
    try:
        assert len(rx.wait_snapshots(2)) >= 2
        rx.close()
        d.wait_for(" down: frames not sent", 10.0)
    except BaseException:
        d.stop()
        sink.close()
        raise
    return rx, sink, d


def test_can_channel_down_is_one_journal_line(sockdir):
    """The receiver of the CAN frames goes away: frames fail (can_send_errors), and the daemon
    says so once, not once per frame."""
    rx, sink, d = _can_daemon_then_receiver_gone(os.path.join(sockdir, "can.sock"))
    try:
        time.sleep(0.5)   # more failing cycles: still one line
    finally:
        rc, stats, err, _ = d.stop()
        sink.close()
    assert rc == 0, err
    assert stats["can_send_errors"] > 4, stats
    assert err.count(" down: frames not sent") == 1 and " up again" not in err, err


def test_can_channel_down_then_up_again(sockdir):
    """The receiver goes away and comes back at the same path: one 'down' line, one 'up again'
    line, and complete cycles are received again."""
    path = os.path.join(sockdir, "can.sock")
    rx, sink, d = _can_daemon_then_receiver_gone(path)
    try:
        os.unlink(path)
        rx = CanReceiver(path)
        rx.start()
        assert len(rx.wait_snapshots(3)) >= 3
        d.wait_for(" up again after", 10.0)
    finally:
        rc, stats, err, _ = d.stop()
        rx.close()
        sink.close()
    assert rc == 0, err
    assert err.count(" down: frames not sent") == 1 and err.count(" up again after") == 1, err
