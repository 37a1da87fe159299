"""The real beamcald over loopback: correctness with malformed traffic, reload under load, refusal
of bad tables, clean exit under load, refused forward destinations, IPv6."""
import json
import shutil
import signal
import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from _daemon import (Daemon, Sink, VECTORS, assert_matches, binary, check_accounting, expected_rows, free_port,
                     packets, slot_lut, table_id)
from beamcal.pcap import write_pcap

TABLES = VECTORS / "tables"
REASONS = {"bad_length": ["short_1205", "long_1207", "empty", "position_512"],
           "bad_block_id": ["unknown_block_id", "bank_order"],
           "bad_rotation": ["rotation_36000", "rotation_65535"]}


def _concat(datagrams):
    ordered = sorted(datagrams, key=lambda d: d.sequence)
    return np.concatenate([d.points for d in ordered]) if ordered else np.zeros(0)


@pytest.mark.parametrize("pset,table", [("single_all_lasers", "perturbed_eq1"),
                                        ("encoder_wrap", "factory_sztaki"),
                                        ("dual_return", "identity")])
def test_malformed_mixed_into_valid_traffic(pset, table):
    sink = Sink()
    d = Daemon(TABLES / f"{table}.bcal", sink.addr)
    valid = packets(pset)
    bad = {name: (VECTORS / "malformed" / f"{name}.bin").read_bytes()
           for names in REASONS.values() for name in names}
    sent = {reason: 0 for reason in REASONS}
    for rep in range(3):
        for i, p in enumerate(valid):
            d.send([p])
            for reason, names in REASONS.items():
                d.send([bad[names[(rep + i) % len(names)]]])
                sent[reason] += 1
        time.sleep(0.01)
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    check_accounting(stats)
    assert stats["packets_in"] == 3 * len(valid)
    for reason, n in sent.items():
        assert stats["malformed"][reason] == n, (reason, stats["malformed"])
    assert stats["malformed"]["other"] == 0
    assert stats["kernel_drops"] == 0
    rows = expected_rows(f"{pset}__{table}")
    want = np.concatenate([rows[k] for k in sorted(rows)] * 3)
    got = _concat(sink.datagrams)
    assert stats["points_sent"] == len(got) == len(want)
    assert all(dg.table_id == table_id(TABLES / f"{table}.bcal") for dg in sink.datagrams)
    assert (got["laser_id"] == want["laser"]).all()
    assert (got["intensity"] == want["intensity"]).all()
    for axis in "xyz":
        assert np.abs(got[f"{axis}_m"].astype(np.float64) - want[axis]).max() <= 1e-4
    seqs = sorted(dg.sequence for dg in sink.datagrams)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def _one_packet_pcap(tmp_path, copies):
    pkt = packets("single_all_lasers")[0]
    path = tmp_path / "one_packet.pcap"
    write_pcap(path, [pkt] * copies, timestamps_s=1000.0 + np.arange(copies) / 3472.17)
    return path


class _Collector(threading.Thread):
    def __init__(self, sink, stop):
        super().__init__(daemon=True)
        self.sink, self.stop = sink, stop

    def run(self):
        while not self.stop.is_set():
            self.sink.drain(quiet_s=0.05, limit_s=0.5)
        self.sink.drain(quiet_s=0.5, limit_s=10)


def test_sighup_reload_under_10x_load(tmp_path):
    """100 SIGHUPs alternating two tables under ~10x sensor rate; every datagram's points agree
    with the table its id names (a datagram never mixes tables)."""
    a, b = TABLES / "perturbed_eq1.bcal", TABLES / "identity.bcal"
    ids = {table_id(a): expected_rows("single_all_lasers__perturbed_eq1")[0],
           table_id(b): expected_rows("single_all_lasers__identity")[0]}
    luts = {k: slot_lut(v) for k, v in ids.items()}
    live = tmp_path / "live.bcal"
    shutil.copy(a, live)
    pcap = _one_packet_pcap(tmp_path, 3472)
    sink = Sink()
    d = Daemon(live, sink.addr, "--datagram-bytes", "65507")
    stop = threading.Event()
    col = _Collector(sink, stop)
    col.start()
    import subprocess
    replay = subprocess.Popen([str(binary("beamcal-replay")), str(pcap), "--to", f"127.0.0.1:{d.port}",
                               "--speed", "10", "--loop", "100", "--max-seconds", "6"],
                              stdout=subprocess.PIPE, text=True)
    time.sleep(0.3)
    for i in range(100):
        tmp = tmp_path / "next.bcal"
        shutil.copy(b if i % 2 == 0 else a, tmp)
        tmp.replace(live)  # atomic: the daemon reads either the old or the new file
        d.send_signal(signal.SIGHUP)
        # one signal at a time: a second SIGHUP before the first is handled would coalesce
        end = time.monotonic() + 5.0
        while d.stderr().count("(SIGHUP) loaded") < i + 1 and time.monotonic() < end:
            time.sleep(0.002)
        time.sleep(0.02)
    out, _ = replay.communicate(timeout=20)
    stop.set()
    col.join(timeout=20)
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    check_accounting(stats)
    assert stats["table_reload_failures"] == 0
    assert stats["table_reloads"] == 100
    assert stats["packets_in"] > 2000  # ~35k sent per second; far fewer on a loaded sanitizer build
    seen = set()
    for dg in sink.datagrams:
        assert dg.table_id in ids, f"unknown table id {dg.table_id:08x}"
        seen.add(dg.table_id)
        assert_matches(dg, ids[dg.table_id], luts[dg.table_id])
    assert seen == set(ids)
    # the Python sink cannot keep up with everything; what it got is what is checked
    assert len(sink.datagrams) > 200


def test_corrupt_table_on_reload_is_refused_and_traffic_continues(tmp_path):
    a = TABLES / "perturbed_eq1.bcal"
    live = tmp_path / "live.bcal"
    shutil.copy(a, live)
    sink = Sink()
    d = Daemon(live, sink.addr)
    pkt = packets("single_all_lasers")[0]
    d.send([pkt] * 20, gap_s=0.001)
    shutil.copy(TABLES / "bad" / "bad_crc.bcal", live)
    d.send_signal(signal.SIGHUP)
    d.wait_for("refused", 5.0)
    t_refused = time.monotonic()
    d.send([pkt] * 20, gap_s=0.001)
    live.write_bytes(b"not a table at all")
    d.send_signal(signal.SIGHUP)
    time.sleep(0.2)
    d.send([pkt] * 20, gap_s=0.001)
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert "CRC" in err and "keeping the current table" in err
    assert stats["table_reload_failures"] == 2 and stats["table_reloads"] == 0
    assert stats["table_id_u32"] == table_id(a)
    assert stats["packets_in"] == 60
    rows = expected_rows("single_all_lasers__perturbed_eq1")[0]
    assert all(dg.table_id == table_id(a) for dg in sink.datagrams)
    for dg in sink.datagrams:
        assert_matches(dg, rows)
    assert any(t > t_refused for t in sink.arrival)
    assert sum(len(dg.points) for dg in sink.datagrams) == 60 * len(rows)


def test_sigterm_under_load_exits_cleanly_with_final_stats(tmp_path):
    import subprocess
    pcap = _one_packet_pcap(tmp_path, 2000)
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--stats-interval", "0.2")
    stop = threading.Event()
    col = _Collector(sink, stop)
    col.start()
    replay = subprocess.Popen([str(binary("beamcal-replay")), str(pcap), "--to", f"127.0.0.1:{d.port}",
                               "--max", "--loop", "1000", "--max-seconds", "5"], stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    t0 = time.monotonic()
    rc, stats, err, lines = d.stop(signal.SIGTERM, timeout_s=5)
    # the exit drain is bounded to 2 x 0.5 s; the margin is for a loaded machine, not a target
    assert time.monotonic() - t0 < 8.0
    replay.terminate()
    replay.communicate(timeout=10)
    stop.set()
    col.join(timeout=20)
    sink.close()
    assert rc == 0, err
    assert "SIGTERM" in err
    assert stats is not None and stats["packets_in"] > 1000
    assert any(s["type"] == "stats" for s in lines)
    check_accounting(stats)
    assert stats["points_sent"] + stats["forward_points_dropped"] == stats["points_out"]
    for key in ("kernel_drops", "rotation_gaps", "forward_send_errors", "packet_rate_hz", "rpm", "latency_us"):
        assert key in stats
    assert stats["latency_total_us"]["samples"] == stats["packets_in"]


def test_refusing_forward_destination_is_counted_not_fatal():
    closed = f"127.0.0.1:{_closed_port()}"
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", [closed, sink.addr])
    pkt = packets("single_all_lasers")[0]
    d.send([pkt] * 50, gap_s=0.002)
    sink.drain()
    assert d.proc.poll() is None
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    # each ICMP port unreachable comes back as one ECONNREFUSED on a later send: counted
    assert stats["forward_send_errors"] > 0
    # the live destination got every point; nothing vanished without a counter
    assert sum(len(dg.points) for dg in sink.datagrams) == stats["points_out"]
    assert stats["points_sent"] + stats["forward_points_dropped"] == 2 * stats["points_out"]


def _closed_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_ipv6_listen_and_forward():
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    try:
        Sink(socket.AF_INET6).close()
    except OSError:
        pytest.skip("no ::1")
    sink = Sink(socket.AF_INET6)
    d = Daemon(TABLES / "identity.bcal", sink.addr, family=socket.AF_INET6)
    valid = packets("single_all_lasers")
    d.send(valid)
    sink.drain()
    rc, stats, err, _ = d.stop(signal.SIGINT)
    sink.close()
    assert rc == 0, err
    rows = expected_rows("single_all_lasers__identity")
    assert stats["packets_in"] == len(valid)
    assert sum(len(dg.points) for dg in sink.datagrams) == sum(len(r) for r in rows.values())


@pytest.mark.parametrize("bad", ["bad_crc", "nan_parameter", "degrees_as_radians", "truncated_header"])
def test_refuses_to_start_on_invalid_table(manifest, bad):
    import subprocess
    entry = next(e for e in manifest["bad_tables"] if e["file"].endswith(f"/{bad}.bcal"))
    proc = subprocess.run([str(binary("beamcald")), "--table", str(VECTORS / entry["file"]),
                           "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 1
    assert "refus" in proc.stderr
    if entry["field"]:
        assert f"field {entry['field']}" in proc.stderr
    if entry["laser"] is not None:
        assert f"laser {entry['laser']}" in proc.stderr


def test_usage_errors_exit_2():
    import subprocess
    exe = str(binary("beamcald"))
    for args in ([], ["--table", "x"], ["--table", "x", "--forward", "nonsense"],
                 ["--table", "x", "--forward", "127.0.0.1:1", "--speed", "2"]):
        proc = subprocess.run([exe] + args, capture_output=True, text=True, timeout=10)
        assert proc.returncode == 2, args
        assert "beamcald:" in proc.stderr
    assert subprocess.run([exe, "--help"], capture_output=True, timeout=10).returncode == 0


def test_missing_rotation_steps_are_counted_as_gaps():
    """Packets of a spinning head with every 10th packet missing: rotation gaps counted."""
    from beamcal.packets import encode_packets
    n = 200
    k = np.array([i for i in range(n) if i % 10 != 5])
    rot0 = (k * 104) % 36000
    rotation = (rot0[:, None] + (np.arange(12) // 2) * 17) % 36000
    rng = np.random.default_rng(1)
    ranges = rng.integers(500, 20000, size=(len(k), 12, 32))
    payloads = encode_packets(ranges, np.zeros_like(ranges), rotation, k * 288)
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr)
    d.send([p.tobytes() for p in payloads], gap_s=0.0003)
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["rotation_gaps"] == 19  # the gap at packet 5 comes before 8 steps were learnt
    assert stats["missing_packets"] == 19


def test_forward_position_packets_untouched():
    pos_in = _closed_port()
    pos_sink = Sink()
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--forward-position", "--position-listen",
               f"127.0.0.1:{pos_in}", "--position-port", str(pos_sink.port))
    d.wait_for("position packets from", 5.0)
    position = (VECTORS / "malformed" / "position_512.bin").read_bytes()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(5):
        tx.sendto(position, ("127.0.0.1", pos_in))
    tx.close()
    d.send(packets("single_all_lasers"))
    sink.drain()
    pos_sink.sock.settimeout(1.0)
    got = [pos_sink.sock.recv(2048) for _ in range(5)]
    rc, stats, err, _ = d.stop()
    sink.close()
    pos_sink.close()
    assert rc == 0, err
    assert got == [position] * 5
    assert stats["position_in"] == 5 and stats["position_forwarded"] == 5
    assert stats["packets_in"] == 2 and stats["malformed_total"] == 0
    assert sum(len(dg.points) for dg in sink.datagrams) == stats["points_out"] > 0


def test_multicast_forward_on_loopback():
    import struct
    group = "239.255.42.17"
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rx.bind(("0.0.0.0", 0))
    port = rx.getsockname()[1]
    lo = socket.if_nametoindex("lo")
    rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                  struct.pack("4s4si", socket.inet_aton(group), socket.inet_aton("0.0.0.0"), lo))
    sink = Sink()
    sink.sock.close()
    sink.sock = rx
    d = Daemon(TABLES / "identity.bcal", f"{group}:{port}", "--multicast-if", "lo")
    d.send(packets("single_all_lasers"))
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["forward_send_errors"] == 0
    assert sum(len(dg.points) for dg in sink.datagrams) == stats["points_out"] == 768


def test_watch_table_reloads_a_changed_file(tmp_path):
    live = tmp_path / "live.bcal"
    shutil.copy(TABLES / "identity.bcal", live)
    sink = Sink()
    d = Daemon(live, sink.addr, "--watch-table")
    tmp = tmp_path / "next.bcal"
    shutil.copy(TABLES / "perturbed_eq1.bcal", tmp)
    tmp.replace(live)
    d.wait_for("(file changed) loaded", 5.0)
    d.send(packets("single_all_lasers"))
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["table_reloads"] == 1 and stats["table_id_u32"] == table_id(TABLES / "perturbed_eq1.bcal")
    assert {dg.table_id for dg in sink.datagrams} == {table_id(TABLES / "perturbed_eq1.bcal")}


def test_a_second_daemon_on_the_same_port_refuses_to_start():
    """With SO_REUSEADDR on a unicast port the second daemon would bind and silently take all
    traffic of the first; it must fail to start instead."""
    sink = Sink()
    first = Daemon(VECTORS / "tables" / "identity.bcal", sink.addr)
    try:
        second = subprocess.run([str(binary("beamcald")), "--table", str(VECTORS / "tables" / "identity.bcal"),
                                 "--listen", first.listen, "--forward", sink.addr],
                                capture_output=True, text=True, timeout=10)
        assert second.returncode != 0
        assert "bind" in second.stderr and "in use" in second.stderr
        sent = packets("single_all_lasers") * 3
        first.send(sent)
    finally:
        rc, stats, err, _ = first.stop()
        sink.close()
    assert rc == 0, err
    assert stats["packets_in"] == len(sent), stats


def test_out_pcap_write_failure_is_reported():
    """--out-pcap on a full disk: counted, named on stderr, exit 1 (not a silent success)."""
    result = subprocess.run([str(binary("beamcald")), "--table", str(TABLES / "identity.bcal"),
                             "--pcap", str(VECTORS / "packets" / "single_all_lasers.pcap"), "--max",
                             "--out-pcap", "/dev/full", "--forward", "127.0.0.1:9"],
                            capture_output=True, text=True, timeout=20)
    assert result.returncode == 1, result.stderr
    assert "--out-pcap: write failed" in result.stderr
    final = json.loads(result.stdout.strip().splitlines()[-1])
    assert final["type"] == "final" and final["pcap_write_errors"] >= 1


def test_rpm_is_in_sensor_time_even_when_replayed_as_fast_as_possible(tmp_path):
    from beamcal import packets as pk
    count, period_us, step_cdeg = 400, 1e6 / 3472.17, 36000 * 600 / 60 / 3472.17  # 600 rpm
    start = np.arange(count) * step_cdeg
    rotation = (np.rint(start[:, None] + (np.arange(12) // 2) * step_cdeg / 6) % 36000).astype(np.uint16)
    payloads = pk.encode_packets(np.full((count, 12, 32), 5000, np.uint16), np.zeros((count, 12, 32), np.uint8),
                                 rotation, np.rint(np.arange(count) * period_us).astype(np.uint32))
    capture = tmp_path / "spin.pcap"
    write_pcap(capture, [bytes(p) for p in payloads], np.arange(count) * period_us * 1e-6)
    result = subprocess.run([str(binary("beamcald")), "--table", str(TABLES / "identity.bcal"), "--pcap",
                             str(capture), "--max", "--forward", "127.0.0.1:9"],
                            capture_output=True, text=True, timeout=20)
    assert result.returncode == 0, result.stderr
    final = json.loads(result.stdout.strip().splitlines()[-1])
    assert final["packets_in"] == count
    assert abs(final["rpm"] - 600.0) < 6.0, final["rpm"]


def _sensor_packets(gps_base_us, n=120):
    """n packets of one simulated sensor: its own GPS time range tells its points apart."""
    template = packets("single_all_lasers")[0]
    out = []
    for k in range(n):
        p = bytearray(template)
        p[1200:1204] = int(gps_base_us + k * 288).to_bytes(4, "little")
        out.append(bytes(p))
    return out


def _stop_all(daemons, sinks):
    """Stop every daemon and close every sink; source -> (rc, final stats, stderr, lines)."""
    results = {src: d.stop() for src, d in daemons.items()}
    for sink in sinks.values():
        sink.close()
    return results


def test_two_sensors_on_one_port_split_by_source_address():
    """Two daemons bind the same port, --source 127.0.0.2 and --source 127.0.0.3; two senders on
    those addresses (and a third, 127.0.0.4, that neither daemon wants) send to the port. Each daemon
    corrects exactly its sensor's packets: 0 mixed datagrams, nothing of the other counted as its own."""
    port = free_port()
    listen = f"127.0.0.1:{port}"
    sinks = {src: Sink() for src in ("127.0.0.2", "127.0.0.3")}
    base = {"127.0.0.2": 1_000_000, "127.0.0.3": 2_000_000_000}
    daemons = {src: Daemon(TABLES / "identity.bcal", sinks[src].addr, "--source", src, listen=listen)
               for src in sinks}
    try:
        for src in daemons:
            assert f"listening on {listen} from {src}" in daemons[src].stderr()
        senders = {}
        for src in ("127.0.0.2", "127.0.0.3", "127.0.0.4"):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((src, 0))
            senders[src] = s
        stray = _sensor_packets(3_000_000_000, 20)
        streams = {src: _sensor_packets(base[src]) for src in sinks}
        for k in range(120):
            for src in sinks:
                senders[src].sendto(streams[src][k], ("127.0.0.1", port))
            if k < 20:
                senders["127.0.0.4"].sendto(stray[k], ("127.0.0.1", port))
            if k % 16 == 15:
                time.sleep(0.005)
        for s in senders.values():
            s.close()
        for sink in sinks.values():
            sink.drain()
    finally:
        results = _stop_all(daemons, sinks)
    per_packet = len(expected_rows("single_all_lasers__identity")[0])
    for src, (rc, stats, err, _) in results.items():
        assert rc == 0, err
        check_accounting(stats)
        assert stats["packets_in"] == 120 and stats["kernel_drops"] == 0, (src, stats)
        assert stats["source_mismatch"] == 0, stats  # the kernel split them; nothing foreign reached it
        dgs = sinks[src].datagrams
        assert sum(len(dg.points) for dg in dgs) == 120 * per_packet == stats["points_sent"]
        lo, hi = base[src], base[src] + 120 * 288
        mixed = [dg for dg in dgs if not lo <= dg.sensor_time_us < hi]
        assert not mixed, f"{len(mixed)} datagrams of another sensor reached the daemon for {src}"


def test_source_filter_counts_foreign_datagrams_queued_before_connect():
    """A multicast-free check of the user-space guard: a daemon with --source 127.0.0.2 and a
    sender on 127.0.0.1 gets nothing corrected from it (the kernel refuses it; any that was queued
    would be counted in source_mismatch, never corrected)."""
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr, "--source", "127.0.0.2")
    d.send(packets("single_all_lasers"))  # from 127.0.0.1
    good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good.bind(("127.0.0.2", 0))
    for p in packets("single_all_lasers"):
        good.sendto(p, d.target)
    good.close()
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["packets_in"] == len(packets("single_all_lasers"))
    assert stats["datagrams_in"] == stats["packets_in"]


def test_source_option_errors():
    exe = str(binary("beamcald"))
    table = str(TABLES / "identity.bcal")
    for args, text in ((["--source", "nowhere"], "--source nowhere"),
                       (["--source", "[::1]", "--listen", "127.0.0.1:2368"], "is IPv6"),
                       (["--source", "127.0.0.2", "--pcap", "x.pcap"], "not --pcap")):
        p = subprocess.run([exe, "--table", table, "--forward", "127.0.0.1:9", *args], capture_output=True,
                           text=True, timeout=10)
        assert p.returncode == 2 and text in p.stderr, (args, p.stderr)


def test_loss_burst_is_one_line_when_it_begins_and_one_when_it_ends():
    """Event lines for the journal: malformed datagrams in one second give 'loss burst begins'
    (with the counts), a clean second after it 'loss burst ended' (with the burst's totals)."""
    sink = Sink()
    d = Daemon(TABLES / "identity.bcal", sink.addr)
    bad = (VECTORS / "malformed" / "short_1205.bin").read_bytes()
    template = bytearray(packets("single_all_lasers")[0])
    t0 = time.monotonic()

    def clean():  # a still head whose clock runs with ours: no gap, no time jump
        template[1200:1204] = int((time.monotonic() - t0) * 1e6).to_bytes(4, "little")
        return bytes(template)
    d.send([clean()])
    d.send([bad] * 5)
    end = time.monotonic() + 15
    while time.monotonic() < end and "loss burst ended" not in d.stderr():
        d.send([clean()])   # clean traffic keeps the loop turning
        time.sleep(0.05)
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert err.count("loss burst begins") == 1 and err.count("loss burst ended") == 1, err
    begins = next(line for line in err.splitlines() if "loss burst begins" in line)
    ended = next(line for line in err.splitlines() if "loss burst ended" in line)
    assert "5 malformed" in begins and "5 malformed" in ended and "0 kernel drops" in ended
    assert stats["malformed_total"] == 5


def test_two_sensors_on_one_multicast_group_split_by_source_address():
    """Both sensors send to one multicast group; two daemons listen on it (joined on lo with
    --multicast-if) with --source 127.0.0.2 and .3: each corrects only its own sensor's packets."""
    group, port = "239.255.42.19", free_port()
    sinks = {src: Sink() for src in ("127.0.0.2", "127.0.0.3")}
    base = {"127.0.0.2": 1_000_000, "127.0.0.3": 2_000_000_000}
    daemons = {src: Daemon(TABLES / "identity.bcal", sinks[src].addr, "--source", src, "--multicast-if", "lo",
                           listen=f"{group}:{port}") for src in sinks}
    try:
        for src in sinks:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((src, 0))
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(src))
            for k, p in enumerate(_sensor_packets(base[src], 64)):
                s.sendto(p, (group, port))
                if k % 16 == 15:
                    time.sleep(0.005)
            s.close()
        for sink in sinks.values():
            sink.drain()
    finally:
        results = _stop_all(daemons, sinks)
    for src, (rc, stats, err, _) in results.items():
        assert rc == 0, err
        assert stats["packets_in"] == 64 and stats["source_mismatch"] == 0, (src, stats)
        lo, hi = base[src], base[src] + 64 * 288
        assert sinks[src].datagrams and all(lo <= dg.sensor_time_us < hi for dg in sinks[src].datagrams)


def _run_with_journal_stream(tmp_path, args, journal=True):
    """beamcald with stdout and stderr on one file, as systemd connects both to the journal's socket;
    $JOURNAL_STREAM names that file (journal=True) or another one (journal=False)."""
    import os
    log = tmp_path / "journal.txt"
    other = tmp_path / "other.txt"
    other.write_text("")
    with open(log, "w") as out:
        st = os.fstat(out.fileno()) if journal else os.stat(other)
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        rc = subprocess.run([str(binary("beamcald")), *map(str, args)], stdout=out, stderr=out, env=env,
                            timeout=30).returncode
    return rc, log.read_text().splitlines()


def test_journal_lines_carry_their_priority_prefix(tmp_path):
    """Under systemd ($JOURNAL_STREAM is the stream): every line, events and stats JSON, starts with
    the sd-daemon(3) prefix; errors <3>, warnings <4>, events <6>. Elsewhere no prefix at all."""
    import re
    sink = Sink()
    run = ["--table", TABLES / "identity.bcal", "--forward", sink.addr, "--pcap",
           VECTORS / "packets" / "single_all_lasers.pcap", "--max"]
    rc, lines = _run_with_journal_stream(tmp_path, run)
    sink.close()
    assert rc == 0 and lines, lines
    assert all(re.match(r"<[0-7]>\S", line) for line in lines), lines
    assert any(line.startswith("<6>beamcald: table ") and " loaded: id " in line for line in lines), lines
    final = [line for line in lines if '"type":"final"' in line]
    assert final and final[0].startswith("<6>{") and json.loads(final[0][3:])["packets_in"] > 0
    rc, lines = _run_with_journal_stream(tmp_path, ["--table", VECTORS / "tables" / "bad" / "bad_crc.bcal",
                                                    "--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9"])
    assert rc == 1 and lines and all(line.startswith("<3>beamcald: ") for line in lines), lines
    rc, lines = _run_with_journal_stream(tmp_path, ["--table", TABLES / "identity.bcal", "--forward", "nonsense"])
    assert rc == 2 and lines and all(line.startswith("<3>") for line in lines), lines
    rc, lines = _run_with_journal_stream(tmp_path, ["--bogus"])  # the whole usage text, each line <3>
    assert rc == 2 and len(lines) > 40 and all(line.startswith("<3>") for line in lines), lines
    assert lines[-1].startswith("<3>  --version"), lines[-3:]
    rc, lines = _run_with_journal_stream(tmp_path, run, journal=False)
    assert rc == 0 and lines and not any(line.startswith("<") for line in lines), lines


def test_pipeline_bench_runs_the_floor_in_the_same_invocation():
    """beamcal-bench pipeline (a smoke run, no figures asserted: they depend on the machine's load):
    the daemon and the floor stand-in both run, the sampled points are right, the JSON line has the
    keys the issue-10 acceptance reads."""
    p = subprocess.run([str(binary("beamcal-bench")), "pipeline", "--multiplier", "1", "--seconds", "0.4",
                        "--repeat", "2", "--pin", "0"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    lines = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
    assert [line["mode"] for line in lines] == ["pipeline", "pipeline", "pipeline-medians"], lines
    assert lines[-1]["pairs"] == 2 and "daemon_cpu_ratio_to_floor" in lines[-1], lines[-1]
    medians = lines[-1]
    assert medians["pinned_cpu"] == 0 and 0 <= medians["runs_latency_p99_le_100us"] <= 2, medians
    assert 0 <= medians["runs_forward_latency_p99_le_100us"] <= 2, medians
    r = lines[0]
    assert r["verified_points"] > 0 and r["mismatched_points"] == 0 and r["table_id_errors"] == 0, r
    assert r["daemon_gro"] is True and r["daemon_wakeups_per_packet"] > 0 and r["floor_wakeups_per_packet"] > 0, r
    for key in ("floor_cpu_percent", "daemon_cpu_ratio_to_floor", "floor_latency_p99_us", "latency_p99_us",
                "latency_p99_ratio_to_floor", "load_average_1m", "forward_latency_p99_us",
                "floor_forward_latency_p99_us", "steal_percent"):
        assert key in r, key


@pytest.mark.parametrize("extra,gro", [([], True), (["--no-gro"], False), (["--max-wait-us", "1000"], True)])
def test_receive_options_keep_every_point(extra, gro):
    """UDP_GRO (the default; this kernel has it), --no-gro, and the bounded wait (datagrams ~0.3 ms
    apart, more often than every 500 us: the daemon waits after a wake-up and takes the next ones
    into the same batch's free slots; here 200 datagrams took ~100 wake-ups with it, 200 without):
    every packet corrected once, in order, whatever the timing."""
    sink = Sink()
    d = Daemon(TABLES / "perturbed_eq1.bcal", sink.addr, *extra)
    valid = packets("single_all_lasers")
    d.send(valid * 100, gap_s=0.0002)
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    check_accounting(stats)
    assert stats["receive_gro"] is gro, stats
    assert stats["packets_in"] == 100 * len(valid) and stats["kernel_drops"] == 0, stats
    assert 0 < stats["receive_wakeups"] <= stats["datagrams_in"], stats
    assert ("no GRO" in err) != gro, err
    rows = expected_rows("single_all_lasers__perturbed_eq1")
    want = np.concatenate([rows[k] for k in sorted(rows)] * 100)
    got = _concat(sink.datagrams)
    assert len(got) == len(want) == stats["points_sent"]
    assert (got["laser_id"] == want["laser"]).all() and (got["intensity"] == want["intensity"]).all()
    for axis in "xyz":
        assert np.abs(got[f"{axis}_m"].astype(np.float64) - want[axis]).max() <= 1e-4
