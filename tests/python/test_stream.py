"""beamcal.stream: corrected-point datagram decoding and the check against the float64 reference."""

import numpy as np
import pytest


from beamcal import model, packets, pcap, stream  # noqa: E402
from beamcal import protocol_constants as pc  # noqa: E402


def test_header_layout_matches_protocol_json():
    spec = pc.POINT_STREAM
    data = stream.encode_datagram(np.zeros(3, stream.POINT_DTYPE), sequence=7, table_id=0xDEADBEEF,
                                  receive_time_ns=123456789, sensor_time_us=42, flags=2,
                                  sensor_time_ns=1_766_000_000_123_456_789)
    assert len(data) == spec["header_bytes"] + 3 * spec["point_bytes"]
    off = {f["name"]: f["offset"] for f in spec["header"]}
    assert data[:4] == b"BCPT"
    assert int.from_bytes(data[off["sequence"]:off["sequence"] + 4], "little") == 7
    assert int.from_bytes(data[off["table_id"]:off["table_id"] + 4], "little") == 0xDEADBEEF
    assert int.from_bytes(data[off["point_count"]:off["point_count"] + 2], "little") == 3
    d = stream.decode_datagram(data)
    assert (d.sequence, d.table_id, d.receive_time_ns, d.sensor_time_us, d.flags) == (7, 0xDEADBEEF, 123456789, 42, 2)
    assert int.from_bytes(data[off["sensor_time_ns"]:off["sensor_time_ns"] + 8], "little") == d.sensor_time_ns
    assert d.sensor_time_ns == 1_766_000_000_123_456_789 and d.version == (1, 1)


def test_readers_honour_larger_header_and_points():
    pts = np.zeros(2, stream.POINT_DTYPE)
    pts["x_m"] = [1.5, -2.0]
    pts["laser_id"] = [3, 63]
    data = bytearray(stream.encode_datagram(pts, sensor_time_ns=7))
    h = stream.HEADER_BYTES
    # rebuild with header h + 8 B and points 20 B
    body = b"".join(bytes(data[h + 16 * i:h + 16 + 16 * i]) + b"\0" * 4 for i in range(2))
    data = bytearray(data[:h]) + b"\0" * 8 + body
    data[6:8] = (h + 8).to_bytes(2, "little")
    data[30] = 20
    d = stream.decode_datagram(bytes(data))
    assert d.points["x_m"].tolist() == [1.5, -2.0] and d.points["laser_id"].tolist() == [3, 63]
    assert d.sensor_time_ns == 7


def test_version_1_0_datagrams_are_still_read():
    """A 1.0 datagram (32-byte header, no sensor_time_ns; flags bits 2-7 reserved) decodes."""
    pts = np.zeros(2, stream.POINT_DTYPE)
    pts["x_m"] = [1.0, 2.0]
    new = stream.encode_datagram(pts, sensor_time_us=5, flags=0xFF, sensor_time_ns=99)
    old = bytearray(new[:32]) + new[stream.HEADER_BYTES:]
    old[5] = 0              # minor 0
    old[6:8] = (32).to_bytes(2, "little")
    d = stream.decode_datagram(bytes(old))
    assert d.version == (1, 0) and d.sensor_time_ns == 0 and d.flags == 3 and d.gps_status == "unknown"
    assert d.points["x_m"].tolist() == [1.0, 2.0]
    # a 1.1 datagram must have the 48-byte header
    bad = bytearray(old)
    bad[5] = 1
    with pytest.raises(stream.StreamError, match="too small"):
        stream.decode_datagram(bytes(bad))


def test_gps_status_and_time_jump_flags():
    for name, code in stream.GPS_STATUS.items():
        flags = code << stream.FLAG_GPS_STATUS_SHIFT | stream.FLAG_TIME_JUMP
        d = stream.decode_datagram(stream.encode_datagram(np.zeros(1, stream.POINT_DTYPE), flags=flags))
        assert d.gps_status == name and d.time_jump


@pytest.mark.parametrize("data, message", [
    (b"BCPT", "shorter"), (b"XXXX" + bytes(28), "bad magic"),
    (b"BCPT\x02\x00" + bytes(26), "unsupported stream version"),
])
def test_malformed_datagrams(data, message):
    with pytest.raises(stream.StreamError, match=message):
        stream.decode_datagram(data)
    good = bytearray(stream.encode_datagram(np.zeros(4, stream.POINT_DTYPE)))
    with pytest.raises(stream.StreamError, match="too short"):
        stream.decode_datagram(bytes(good[:-1]))


def test_sequence_gaps_with_wrap():
    assert stream.sequence_gaps([1, 2, 3]) == 0
    assert stream.sequence_gaps([1, 2, 5]) == 2
    assert stream.sequence_gaps([2**32 - 2, 2**32 - 1, 0, 2]) == 1


def _capture(tmp_path, n=12):
    rng = np.random.default_rng(5)
    rng_raw = rng.integers(0, 20000, (n, 12, 32)).astype(np.uint16)
    rotation = (np.arange(n)[:, None] * 120 + np.arange(12)[None, :] // 2 * 20) % 36000
    payloads = packets.encode_packets(rng_raw, rng.integers(0, 255, (n, 12, 32)).astype(np.uint8),
                                      rotation.astype(np.uint16), (1000 + np.arange(n) * 288).astype(np.uint32))
    path = tmp_path / "in.pcap"
    pcap.write_pcap(path, payloads)
    return path


def _stream_of(table, path, perturb=0.0, drop=0):
    """What a correct daemon would send: points in wire order, 90 per datagram, float32."""
    decoded = packets.decode_packets(pcap.read_udp_payloads(path).payloads)
    xyz = model.decoded_points(table, decoded)[1]  # the firing angle the firmware uses (epsilon + phi)
    t_100ns = decoded.gps_timestamp_us[decoded.packet].astype(np.int64) * 10 + np.round(decoded.time_offset_us * 10).astype(np.int64)
    out = []
    for seq, start in enumerate(range(0, len(xyz), 90)):
        sl = slice(start, start + 90)
        base = int(decoded.gps_timestamp_us[decoded.packet[start]])   # first contributing packet
        pts = np.zeros(len(xyz[sl]), stream.POINT_DTYPE)
        pts["x_m"], pts["y_m"], pts["z_m"] = (xyz[sl] + perturb).T
        pts["laser_id"] = decoded.laser[sl]
        pts["time_offset_100ns"] = t_100ns[sl] - base * 10
        out.append(stream.decode_datagram(stream.encode_datagram(pts, sequence=seq, table_id=0x1234, sensor_time_us=base)))
    return out[drop:]


def test_verify_a_correct_stream(tmp_path):
    path = _capture(tmp_path)
    table = model.CalibrationTable.identity(64)
    table.dist_offset_m[:] = 1.3
    table.vert_correction_rad[:] = np.radians(np.linspace(2, -24.8, 64))
    r = stream.verify(_stream_of(table, path), table, path, table_id=0x1234)
    assert r["lost_points"] == 0 and r["points_unmatched"] == 0 and r["table_id_ok"]
    assert r["points_checked"] == r["points_out"] and r["max_diff_m"] < 1e-5
    bad = stream.verify(_stream_of(table, path, perturb=1e-3, drop=2), table, path, table_id=0x9999)
    assert bad["lost_points"] == 180 and not bad["table_id_ok"]
    assert bad["max_diff_m"] == pytest.approx(np.sqrt(3) * 1e-3, rel=1e-2)


def test_verify_the_daemon_with_a_disabled_laser(tmp_path):
    """The reference drops the returns of disabled lasers as the firmware does (perturbed_eq1 has
    laser 17 disabled), so a correct daemon stream verifies with nothing lost."""
    import subprocess
    from _daemon import binary
    from beamcal import table_io
    from conftest import VECTORS
    path, out = _capture(tmp_path), tmp_path / "out.pcap"
    table_path = VECTORS / "tables" / "perturbed_eq1.bcal"
    table = table_io.read_table(table_path)
    assert table.disabled.any()
    done = subprocess.run([str(binary("beamcald")), "--table", str(table_path), "--pcap", str(path), "--max",
                           "--out-pcap", str(out), "--forward", "127.0.0.1:2369"],
                          capture_output=True, text=True, timeout=20)
    assert done.returncode == 0, done.stderr
    datagrams = [stream.decode_datagram(p) for p in pcap.read_udp_payloads(out, port=2369).payloads]
    r = stream.verify(datagrams, table, path, table_id=table_io.write_table(table, tmp_path / "t.bcal"))
    assert r["lost_points"] == 0 and r["points_unmatched"] == 0, r
    assert r["max_diff_m"] < 1e-4
