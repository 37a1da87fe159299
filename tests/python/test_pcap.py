"""Pure-Python pcap / pcapng reading and writing (beamcal.pcap)."""
import struct

import numpy as np
import pytest

from beamcal import pcap
from conftest import FACTORY, VECTORS

PAYLOADS = [bytes([i]) * (1206 if i % 3 else 100 + i) for i in range(7)]
STAMPS = 1_700_000_000.0 + np.arange(7) * 0.000288


@pytest.mark.parametrize("variant", [
    dict(), dict(pcapng=True), dict(nanosecond=True), dict(big_endian=True),
    dict(pcapng=True, big_endian=True), dict(pcapng=True, nanosecond=True),
    dict(vlan=42), dict(ipv6=True), dict(linktype=pcap.LINKTYPE_LINUX_SLL),
    dict(linktype=pcap.LINKTYPE_LINUX_SLL2, ipv6=True), dict(linktype=pcap.LINKTYPE_RAW),
    dict(linktype=pcap.LINKTYPE_RAW, ipv6=True, pcapng=True), dict(linktype=pcap.LINKTYPE_IPV4),
])
def test_roundtrip_variants(tmp_path, variant):
    path = tmp_path / "x.cap"
    ports = [2368, 2368, 8308, 2368, 2368, 2369, 2368]
    assert pcap.write_pcap(path, PAYLOADS, STAMPS, dst_port=ports, **variant) == 7
    got = pcap.read_udp_payloads(path)
    keep = [i for i, p in enumerate(ports) if p == 2368]
    assert got.payloads == [PAYLOADS[i] for i in keep]
    tolerance = 1e-6                       # float seconds since the epoch: µs resolution
    np.testing.assert_allclose(got.timestamps_s, STAMPS[keep], atol=tolerance)
    assert got.skipped == {"other_port": 2}
    every = pcap.read_udp_payloads(path, port=None)
    assert len(every.payloads) == 7 and every.skipped == {}
    streamed = list(pcap.iter_udp_payloads(path, 8308))
    assert [p for _, p in streamed] == [PAYLOADS[2]]


def test_dpkt_reads_what_we_write(tmp_path):
    import dpkt  # installed with velodyne-decoder
    path = tmp_path / "x.pcap"
    pcap.write_pcap(path, PAYLOADS, STAMPS)
    with open(path, "rb") as handle:
        frames = list(dpkt.pcap.Reader(handle))
    assert len(frames) == 7
    for (ts, buf), payload in zip(frames, PAYLOADS):
        ip = dpkt.ethernet.Ethernet(buf).data
        assert ip.data.dport == 2368 and ip.data.data == payload
    path = tmp_path / "x.pcapng"
    pcap.write_pcap(path, PAYLOADS, STAMPS, pcapng=True)
    with open(path, "rb") as handle:
        frames = list(dpkt.pcapng.Reader(handle))
    assert [dpkt.ethernet.Ethernet(b).data.data.data for _, b in frames] == PAYLOADS
    np.testing.assert_allclose([t for t, _ in frames], STAMPS, atol=2e-6)


def test_ipv4_header_checksum(tmp_path):
    path = tmp_path / "x.pcap"
    pcap.write_pcap(path, PAYLOADS[:1])
    frame = path.read_bytes()[24 + 16:]
    header = frame[14:34]
    words = struct.unpack(">10H", header)
    total = sum(words)
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    assert total == 0xFFFF


def test_vector_captures_agree_with_bin(manifest):
    for case in manifest["cases"]:
        if "bin" not in case:
            continue
        data = (VECTORS / case["bin"]).read_bytes()
        expected = [data[i:i + 1206] for i in range(0, len(data), 1206)]
        for key in ("packets", "pcapng"):
            got = pcap.read_udp_payloads(VECTORS / case[key])
            assert got.payloads == expected, case[key]
            assert got.skipped == {"other_port": 1}


def test_truncated_last_record_is_counted(tmp_path):
    path = tmp_path / "x.pcap"
    pcap.write_pcap(path, PAYLOADS[:3])
    data = path.read_bytes()
    for cut in (1, 10, 17, 600):
        (tmp_path / "t.pcap").write_bytes(data[:-cut])
        got = pcap.read_udp_payloads(tmp_path / "t.pcap")
        assert len(got.payloads) == 2 and got.skipped == {"truncated_record": 1}
    path = tmp_path / "x.pcapng"
    pcap.write_pcap(path, PAYLOADS[:3], pcapng=True)
    data = path.read_bytes()
    (tmp_path / "t.pcapng").write_bytes(data[:-5])
    got = pcap.read_udp_payloads(tmp_path / "t.pcapng")
    assert len(got.payloads) == 2 and got.skipped == {"truncated_record": 1}


def test_garbage_raises_with_file_and_offset(tmp_path):
    bad = tmp_path / "garbage.pcap"
    bad.write_bytes(b"this is not a capture at all")
    with pytest.raises(pcap.PcapError, match=r"garbage.pcap: offset 0: unknown magic"):
        pcap.read_udp_payloads(bad)
    empty = tmp_path / "empty.pcap"
    empty.write_bytes(b"")
    with pytest.raises(pcap.PcapError, match="empty.pcap"):
        pcap.read_udp_payloads(empty)
    with pytest.raises(pcap.PcapError, match="cannot open"):
        pcap.read_udp_payloads(tmp_path / "missing.pcap")
    # a record header with an absurd length in the middle of the file
    path = tmp_path / "x.pcap"
    pcap.write_pcap(path, PAYLOADS[:3])
    data = bytearray(path.read_bytes())
    first_len = struct.unpack_from("<I", data, 24 + 8)[0]
    second = 24 + 16 + first_len
    struct.pack_into("<I", data, second + 8, 0x7FFFFFFF)
    path.write_bytes(bytes(data))
    with pytest.raises(pcap.PcapError, match=rf"x.pcap: offset {second}: corrupt record header"):
        pcap.read_udp_payloads(path)
    # pcapng block whose trailer disagrees
    path = tmp_path / "y.pcapng"
    pcap.write_pcap(path, PAYLOADS[:2], pcapng=True)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(pcap.PcapError, match=r"y.pcapng: offset \d+: pcapng block length"):
        pcap.read_udp_payloads(path)


def _ng(block_type, body):
    return struct.pack("<II", block_type, 12 + len(body)) + body + struct.pack("<I", 12 + len(body))


def test_pcapng_simple_packet_block_sections_and_resolution(tmp_path):
    frame = pcap._frame(b"hello", 2368, pcap.LINKTYPE_ETHERNET, False, None, 0)
    pad = b"\0" * (-len(frame) % 4)
    shb = _ng(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1))
    idb_ms = _ng(1, struct.pack("<HHI", 1, 0, 0) + struct.pack("<HHB3x", 9, 1, 3) + struct.pack("<HH", 0, 0))
    spb = _ng(3, struct.pack("<I", len(frame)) + frame + pad)
    epb = _ng(6, struct.pack("<IIIII", 0, 0, 1500, len(frame), len(frame)) + frame + pad)
    other = _ng(5, b"\0" * 8)          # interface statistics: ignored
    path = tmp_path / "s.pcapng"
    path.write_bytes(shb + idb_ms + spb + other + epb + shb + _ng(1, struct.pack("<HHI", 101, 0, 0)))
    got = pcap.read_udp_payloads(path)
    assert got.payloads == [b"hello", b"hello"]
    assert np.isnan(got.timestamps_s[0]) and got.timestamps_s[1] == pytest.approx(1.5)


def test_non_ip_and_fragments_are_skipped(tmp_path):
    good = pcap._frame(b"x" * 10, 2368, pcap.LINKTYPE_ETHERNET, False, None, 0)
    arp = good[:12] + b"\x08\x06" + good[14:]
    fragment = bytearray(good)
    fragment[14 + 6] = 0x20          # more fragments
    tcp = bytearray(good)
    tcp[14 + 9] = 6
    short = good[:20]
    records = b"".join(struct.pack("<IIII", 0, 0, len(f), len(f)) + bytes(f)
                       for f in (good, arp, fragment, tcp, short))
    path = tmp_path / "m.pcap"
    path.write_bytes(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1) + records)
    got = pcap.read_udp_payloads(path)
    assert got.payloads == [b"x" * 10]
    assert got.skipped == {"not_ip": 1, "ip_fragment": 1, "not_udp": 1, "short_frame": 1}


def test_snaplen_truncated_datagram_is_counted(tmp_path):
    frame = pcap._frame(bytes(1206), 2368, pcap.LINKTYPE_ETHERNET, False, None, 0)
    cut = frame[:200]
    path = tmp_path / "s.pcap"
    path.write_bytes(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 200, 1)
                     + struct.pack("<IIII", 0, 0, len(cut), len(frame)) + cut)
    got = pcap.read_udp_payloads(path)
    assert got.payloads == [] and got.skipped == {"truncated_udp": 1}


def test_velodyne_decoder_reads_our_pcap(tmp_path):
    import velodyne_decoder as vd
    payloads = (VECTORS / "packets" / "single_all_lasers.bin").read_bytes()
    path = tmp_path / "v.pcap"
    pcap.write_pcap(path, [payloads[:1206], payloads[1206:]])
    config = vd.Config(model=vd.Model.HDL64E_S2,
                       calibration=vd.Calibration.read(str(FACTORY / "64e_s2.1-sztaki.yaml")))
    clouds = [cloud for _, cloud in vd.read_pcap(str(path), config)]
    assert sum(len(c) for c in clouds) == 768
