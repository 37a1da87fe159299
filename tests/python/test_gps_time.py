"""Sensor time done right: beamcald resolves the µs-past-the-hour GPS timestamp of every packet
to an absolute time (the hour from the capture time in --pcap replay, from the kernel receive time
on the network), follows the sensor clock across the top of the hour, counts time jumps, and
reports the GPS status byte ('G' of the status rotation) in the stats, the stream header (1.1)."""
import datetime
import json
import subprocess

import numpy as np
import pytest

from _daemon import Daemon, Sink, VECTORS, binary, free_port
from beamcal import packets as pk
from beamcal import pcap, stream

TABLES = VECTORS / "tables"
HOUR_US = 3_600_000_000
PERIOD_US = 1e6 / 3472.17
STEP_CDEG = 36000 * 600 / 60 / 3472.17


def _packets(gps_us, status_value=ord("A")):
    """Packets of a head at 600 rpm with the given GPS stamps; every 16th packet carries the 'G'
    status byte (slot 6 of the status rotation), the others 'T' (temperature)."""
    n = len(gps_us)
    start = np.arange(n) * STEP_CDEG
    rotation = (np.rint(start[:, None] + (np.arange(12) // 2) * STEP_CDEG / 6) % 36000).astype(np.uint16)
    rng = np.random.default_rng(3)
    ranges = rng.integers(1000, 20000, (n, 12, 32)).astype(np.uint16)
    stype = np.where(np.arange(n) % 16 == 6, ord("G"), ord("T")).astype(np.uint8)
    svalue = np.where(stype == ord("G"), status_value, 27).astype(np.uint8)
    return pk.encode_packets(ranges, np.full((n, 12, 32), 50, np.uint8), rotation,
                             np.asarray(gps_us, dtype=np.uint64).astype(np.uint32),
                             status_type=stype, status_value=svalue)


def _replay(tmp_path, payloads, capture_s, *extra):
    capture = tmp_path / "in.pcap"
    pcap.write_pcap(capture, payloads, timestamps_s=capture_s, nanosecond=True)
    out = tmp_path / "out.pcap"
    p = subprocess.run([str(binary("beamcald")), "--table", str(TABLES / "identity.bcal"), "--pcap", str(capture),
                        "--max", "--out-pcap", str(out), "--forward", "127.0.0.1:9", *extra],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    final = json.loads([line for line in p.stdout.splitlines() if '"type":"final"' in line][-1])
    datagrams = [stream.decode_datagram(x) for x in pcap.read_udp_payloads(out, port=9).payloads]
    return final, datagrams, p.stderr


def _point_times_ns(datagrams):
    return np.concatenate([np.int64(d.sensor_time_ns) + d.points["time_offset_100ns"].astype(np.int64) * 100
                           for d in datagrams])


def _epoch(y, mo, d, h, mi, s):
    return datetime.datetime(y, mo, d, h, mi, s, tzinfo=datetime.timezone.utc).timestamp()


@pytest.mark.parametrize("clock_offset_s", [0.0, 2.5, -2.5])
def test_replay_across_the_top_of_the_hour_gives_monotonic_times(tmp_path, clock_offset_s):
    """0.5 s of packets from 59:59.75 to 00:00.25; the capture clock may be off by seconds. The
    resolved times are monotonic, continuous across the wrap and in the right hour."""
    n = 1736
    gps = (HOUR_US - 250_000 + np.rint(np.arange(n) * PERIOD_US).astype(np.int64)) % HOUR_US
    top = _epoch(2026, 12, 18, 3, 0, 0)
    capture_s = top - 0.25 + np.arange(n) * PERIOD_US * 1e-6 + clock_offset_s
    final, dgs, _ = _replay(tmp_path, _packets(gps), capture_s)
    assert final["packets_in"] == n and final["time_jumps"] == 0 and final["hour_rollovers"] == 1
    assert final["gps_status"] == "locked" and final["gps_locked"] is True
    assert all(d.version == (1, 1) for d in dgs)
    first = np.array([d.sensor_time_ns for d in dgs], dtype=np.int64)
    assert (np.diff(first) >= 0).all(), "datagram times go backwards"
    t = _point_times_ns(dgs)
    # every point's firing time: the datagram's resolved time plus its offset, none before the
    # first packet and none beyond the last packet's column span
    assert t.min() == first[0] and t.max() < first[-1] + 2 * PERIOD_US * 1e3
    before = np.concatenate([d.points["time_offset_100ns"] for d in dgs if d.sensor_time_us > HOUR_US // 2])
    assert len(before) and (t[:len(before)] < int(top * 1e9) + 1e6).all()
    # the packets' times, exactly: top of the hour (03:00) minus 250 ms plus k periods
    want_first = int(round((top - 0.25) * 1e9 / 1000)) * 1000
    assert first[0] == want_first
    assert first[-1] - first[0] == pytest.approx(0.5e9, abs=1e6)
    assert final["sensor_time_first_ns"] == want_first
    assert final["sensor_minus_reference_ms"] == pytest.approx(-clock_offset_s * 1e3, abs=1.0)
    # every datagram's first point, within a packet period of the one before: continuous
    assert np.diff(first).max() < 2 * PERIOD_US * 1e3


def test_time_jump_is_counted_flagged_and_resolved_again(tmp_path):
    """The sensor clock steps by +7 s in the middle (as when GPS lock is gained) while the capture
    clock runs on: one jump, the datagram that starts at it carries the flag, and the times after
    it follow the sensor again."""
    n = 400
    gps = (1_000_000_000 + np.rint(np.arange(n) * PERIOD_US).astype(np.int64))
    gps[200:] += 7_000_000
    capture_s = _epoch(2026, 12, 18, 2, 16, 40) + np.arange(n) * PERIOD_US * 1e-6
    final, dgs, err = _replay(tmp_path, _packets(gps), capture_s, "--stats-interval", "0")
    assert final["time_jumps"] == 1, final
    jumped = [d for d in dgs if d.time_jump]
    assert len(jumped) == 1 and jumped[0].sensor_time_us == gps[200]
    assert final["time_backward_steps"] == 0


@pytest.mark.parametrize("value,name", [(ord("A"), "locked"), (ord("P"), "pps"), (ord("V"), "nmea"),
                                        (0, "none"), (ord("x"), "invalid")])
def test_gps_status_byte_in_stats_and_stream(tmp_path, value, name):
    n = 64
    gps = np.rint(np.arange(n) * PERIOD_US).astype(np.int64) + 5_000_000
    final, dgs, _ = _replay(tmp_path, _packets(gps, value), _epoch(2026, 12, 18, 2, 0, 5) + np.arange(n) * 288e-6)
    assert final["gps_status"] == name and final["gps_status_bytes"] == n // 16
    assert final["gps_locked"] is (name == "locked")
    # packets before the first 'G' byte are 'unknown'; from it on the status is in every header
    assert dgs[0].gps_status == "unknown" and dgs[-1].gps_status == name


def test_network_input_is_resolved_against_the_host_clock(tmp_path):
    """On the network the reference is the kernel receive time: a sensor stamp 10 ms before the
    host's current µs past the hour resolves into the current hour (or across it), not an hour off."""
    import socket
    import time
    now_us = int(time.time() * 1e6)
    gps = ((now_us - 10_000) % HOUR_US + np.rint(np.arange(32) * PERIOD_US).astype(np.int64)) % HOUR_US
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr)
    for p in _packets(gps):
        d.send([p.tobytes()])
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["packets_in"] == 32
    assert abs(stats["sensor_minus_reference_ms"]) < 60_000, stats  # minutes at most, never ~an hour
    t0 = min(dg.sensor_time_ns for dg in sink.datagrams)
    assert abs(t0 / 1e9 - now_us / 1e6) < 60
