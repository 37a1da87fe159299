"""HDL-64E S2 packets: encode/decode, firing times, the ε rule, dual return, rejections."""
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from beamcal import packets
from conftest import VECTORS, examples


def f32(x: float) -> float:
    """Round a double to binary32 (one correctly rounded f32 operation when x is the exact
    double result of +, −, ×, ÷ on binary32 operands)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def scalar_epsilon(rotation, b, j, dual):
    """The rule of sensor-packet.md written out for one slot, with Python floats + struct."""
    pattern = [0.0, 1.26, 2.46, 3.66]

    def t_s(column, position):
        return f32((48.0 * column + 6.0 * (position // 4) + pattern[position % 4]) * 1e-6)
    diff = (rotation[11] - rotation[0] + 36000) % 36000
    duration = f32(t_s(2 if dual else 5, 0) - t_s(0, 0))
    rate = f32(f32(float(diff)) / duration)
    column = b // 4 if dual else b // 2
    dt = f32(t_s(column, j) - t_s(column, 0))
    source = (b if b % 4 < 2 else b - 2) if dual else b
    a = f32(f32(float(rotation[source])) + f32(rate * dt))
    shifted = f32(a + 36000.0)
    rounded = math.floor(abs(shifted) + 0.5) * (1 if shifted >= 0 else -1)
    return int(rounded) % 36000


def test_firing_times():
    t = packets.firing_time_us
    assert t(0, 0) == 0.0 and t(1, 0) == 0.0 and t(2, 0) == 48.0
    assert t(0, 5) == pytest.approx(7.26)
    assert t(11, 31) == pytest.approx(240.0 + 42.0 + 3.66)
    assert t(4, 0, dual=True) == 48.0 and t(3, 0, dual=True) == 0.0 and t(11, 0, dual=True) == 96.0
    assert t(np.arange(12), 0).tolist() == [48.0 * (b // 2) for b in range(12)]


rotations = hnp.arrays(np.int64, 12, elements=st.integers(0, 35999))


@settings(max_examples=examples(40), deadline=None)
@given(start=st.integers(0, 35999), step=st.integers(0, 40), dual=st.booleans(),
       wild=st.booleans(), noise=rotations)
def test_encoder_angle_matches_scalar_rule(start, step, dual, wild, noise):
    if wild:                      # corrupt / spin-up rotations still give valid ε
        rot = noise
    else:
        column = np.repeat(np.arange(3), 4) if dual else np.repeat(np.arange(6), 2)
        rot = (start + step * column) % 36000
    if dual:
        rot = rot.copy()
        rot[2] = rot[0]
    eps = packets.encoder_angle_cdeg(rot[None, :].astype(np.uint16), np.array([dual]))
    assert eps.shape == (1, 12, 32)
    assert eps.min() >= 0 and eps.max() < 36000
    for b in range(12):
        for j in (0, 1, 2, 3, 7, 13, 30, 31):
            assert eps[0, b, j] == scalar_epsilon(rot.tolist(), b, j, dual), (b, j)


@settings(max_examples=examples(40), deadline=None)
@given(start=st.integers(0, 35999), step=st.integers(0, 40), dual=st.booleans(), wild=st.booleans(),
       noise=rotations)
def test_fraction_is_the_unrounded_interpolation(start, step, dual, wild, noise):
    """ε + φ = rotation + rate·dt (the binary32 step, exactly), |φ| ≤ ½ + 2⁻⁷, and the decoded
    points carry it: encoder_cdeg = ε + φ by default, ε in the rounded mode."""
    rot = noise if wild else (start + step * (np.repeat(np.arange(3), 4) if dual
                                              else np.repeat(np.arange(6), 2))) % 36000
    rot = np.asarray(rot).copy()
    if dual:
        rot[2] = rot[0]
    eps, frac = packets.encoder_angle(rot[None, :].astype(np.uint16), np.array([dual]))
    assert frac.dtype == np.float32 and np.all(np.abs(frac) <= 0.5 + 2 ** -7)
    diff = (int(rot[11]) - int(rot[0])) % 36000
    f32 = np.float32
    rate = f32(diff) / (f32((96.0 if dual else 240.0) * 1e-6) - f32(0.0))
    for b in range(12):
        source = (b // 4) * 4 + (b % 2) if dual else b
        column = b // 4 if dual else b // 2
        for j in (0, 5, 31):
            t = f32((48.0 * column + 6.0 * (j // 4) + [0, 1.26, 2.46, 3.66][j % 4]) * 1e-6)
            dt = f32(t - f32(48.0 * column * 1e-6))
            exact = float(rot[source]) + float(f32(rate * dt))
            got = float(eps[0, b, j]) + float(frac[0, b, j])
            assert abs((got - exact + 18000) % 36000 - 18000) == 0.0, (b, j)
    payloads = packets.encode_packets(np.full((1, 12, 32), 1000), np.zeros((1, 12, 32)), rot[None], [0])
    d = packets.decode_packets(payloads)
    eps, frac = packets.encoder_angle(rot[None, :].astype(np.uint16), np.array([rot[0] == rot[2]]))
    emitted = np.ones(384, bool) if rot[0] != rot[2] else (np.arange(384) // 32) % 4 < 2
    assert np.array_equal(d.encoder_cdeg, (eps.reshape(-1) + frac.reshape(-1).astype(np.float64))[emitted])
    r = packets.decode_packets(payloads, azimuth="rounded")
    assert np.array_equal(r.azimuth_cdeg, d.azimuth_cdeg) and np.array_equal(r.encoder_cdeg, d.azimuth_cdeg)
    with pytest.raises(ValueError):
        packets.decode_packets(payloads, azimuth="nearest")


def test_encoder_wrap_and_interpolation():
    rot = np.array([[35899 + 17 * (b // 2) for b in range(12)]]) % 36000
    eps = packets.encoder_angle_cdeg(rot, np.array([False]))
    # block 10 fires at 35984; its last lasers are ~16 cdeg later: past 36000 → small angles
    assert eps[0, 10, 0] == 35984
    assert eps[0, 10, 31] < 100
    # a rotation that wraps inside the packet: the rate uses the wrapped difference
    rot = np.array([[(35950 + 17 * (b // 2)) % 36000 for b in range(12)]])
    eps = packets.encoder_angle_cdeg(rot, np.array([False]))
    assert eps[0, 6, 0] == 1 and eps[0, 0, 31] == scalar_epsilon(rot[0].tolist(), 0, 31, False)


def _random_packets(rng, p, dual=False):
    rr = rng.integers(0, 65536, size=(p, 12, 32))
    rr[rng.random(rr.shape) < 0.2] = 0
    inten = rng.integers(0, 256, size=(p, 12, 32))
    column = np.repeat(np.arange(3), 4) if dual else np.repeat(np.arange(6), 2)
    rot = (rng.integers(0, 36000, size=(p, 1)) + 17 * column[None, :]) % 36000
    return rr, inten, rot


def test_encode_decode_roundtrip_single():
    rng = np.random.default_rng(5)
    rr, inten, rot = _random_packets(rng, 5)
    gps = np.array([0, 1, 2, 3599999999, 12345])
    payloads = packets.encode_packets(rr, inten, rot, gps, status=[[ord("V"), 7]] * 5)
    assert payloads.shape == (5, 1206) and payloads.dtype == np.uint8
    # the wire bytes: FF EE / FF DD, little-endian rotation and distances
    assert payloads[0, 0:2].tolist() == [0xFF, 0xEE] and payloads[0, 100:102].tolist() == [0xFF, 0xDD]
    assert struct.unpack_from("<H", payloads[0].tobytes(), 2)[0] == rot[0, 0]
    assert struct.unpack_from("<HB", payloads[2].tobytes(), 4 + 100 * 3 + 3 * 7) == (rr[2, 3, 7], inten[2, 3, 7])
    assert struct.unpack_from("<I", payloads[3].tobytes(), 1200)[0] == 3599999999
    assert payloads[1, 1204] == ord("V") and payloads[1, 1205] == 7
    raw = packets.split_fields(payloads)
    assert np.array_equal(raw.range_raw, rr) and np.array_equal(raw.rotation, rot)
    assert np.array_equal(raw.gps_timestamp_us, gps)

    d = packets.decode_packets(payloads)
    nz = rr != 0
    assert len(d) == nz.sum() and d.no_return == (~nz).sum() and d.dual_duplicate == 0
    p, b, j = np.nonzero(nz)                      # wire order
    assert np.array_equal(d.packet, p) and np.array_equal(d.block, b) and np.array_equal(d.position, j)
    assert np.array_equal(d.laser, j + 32 * (b % 2))
    assert np.array_equal(d.range_raw, rr[nz]) and np.array_equal(d.intensity, inten[nz])
    np.testing.assert_allclose(d.time_offset_us, packets.firing_time_us(b, j))
    eps = packets.encoder_angle_cdeg(rot, np.zeros(5, bool))
    assert np.array_equal(d.azimuth_cdeg, eps[nz])
    assert not d.dual.any()
    assert np.array_equal(d.gps_timestamp_us, gps)
    # the same through a list of bytes
    d2 = packets.decode_packets([row.tobytes() for row in payloads])
    assert np.array_equal(d2.azimuth_cdeg, d.azimuth_cdeg) and np.array_equal(d2.packet, d.packet)


def test_dual_return_rules():
    strongest = np.array([100, 200, 0, 0, 500] + [600] * 27)
    last = np.array([100, 0, 300, 0, 550] + [600] * 27)
    rr = np.zeros((1, 12, 32), np.int64)
    for q in range(3):
        rr[0, 4 * q] = rr[0, 4 * q + 1] = strongest
        rr[0, 4 * q + 2] = rr[0, 4 * q + 3] = last
    rot = np.array([[1000] * 4 + [1017] * 4 + [1034] * 4])
    d = packets.decode_packets(packets.encode_packets(rr, np.zeros_like(rr), rot, [0]))
    assert d.dual.all()
    # per block pair and bank: strongest 100, 200, 500, 27×600; last: 300 and 550 only
    per_bank = 3 + 27 + 2
    assert len(d) == 6 * per_bank
    assert d.dual_duplicate == 6 * (1 + 27)        # equal pairs, emitted once (strongest)
    assert d.no_return == 6 * (2 + 2)
    last_rows = d.block % 4 >= 2
    assert sorted(set(d.range_raw[last_rows].tolist())) == [300, 550]
    # both returns of a firing share ε (from the strongest block's rotation) and firing time
    for b in range(12):
        sel = (d.block == b) & (d.position == 4)
        src = (d.block == (b if b % 4 < 2 else b - 2)) & (d.position == 4)
        assert d.azimuth_cdeg[sel][0] == d.azimuth_cdeg[src][0]
        assert d.time_offset_us[sel][0] == packets.firing_time_us(b, 4, dual=True)
    assert np.array_equal(d.laser, d.position + 32 * (d.block % 2))


def test_rejections_are_counted_not_raised():
    rng = np.random.default_rng(1)
    rr, inten, rot = _random_packets(rng, 1)
    good = packets.encode_packets(rr, inten, rot, [0])[0].tobytes()
    bad_id = bytearray(good)
    bad_id[200:202] = b"\x00\x00"
    order = bytearray(good)
    order[0:2] = b"\xff\xdd"
    bad_rot = bytearray(good)
    bad_rot[1102:1104] = struct.pack("<H", 36000)
    both = bytearray(bad_id)
    both[2:4] = struct.pack("<H", 40000)
    d = packets.decode_packets([good, good[:100], good + b"x", b"", bytes(bad_id), bytes(order),
                                bytes(bad_rot), bytes(both), good])
    assert d.rejected == {"bad_length": 3, "bad_block_id": 3, "bad_rotation": 1}
    assert d.packet_count == 9 and d.valid_packets.tolist() == [True] + [False] * 7 + [True]
    assert set(d.packet.tolist()) == {0, 8}          # rejected datagrams keep their index
    empty = packets.decode_packets([])
    assert len(empty) == 0 and empty.no_return == 0
    wrong_width = packets.decode_packets(np.zeros((3, 1000), np.uint8))
    assert wrong_width.rejected["bad_length"] == 3


def test_malformed_vectors(manifest):
    for case in manifest["malformed"]:
        data = (VECTORS / case["packets"]).read_bytes()
        assert len(data) == case["bytes"]
        d = packets.decode_packets([data])
        assert d.rejected[case["reason"]] == 1, case["name"]
        assert sum(d.rejected.values()) == 1 and len(d) == 0


@settings(max_examples=examples(30), deadline=None)
@given(data=st.binary(min_size=0, max_size=1300))
def test_garbage_never_crashes(data):
    d = packets.decode_packets([data, data.ljust(1206, b"\xff")[:1206]])
    assert sum(d.rejected.values()) + d.valid_packets.sum() == 2
    assert len(d) + d.no_return + d.dual_duplicate == 384 * d.valid_packets.sum()


def test_chunked_decoding_equals_piecewise():
    rng = np.random.default_rng(9)
    rr, inten, rot = _random_packets(rng, 5000)
    rot[::7, 2] = rot[::7, 0]                       # some dual-return packets in between
    payloads = packets.encode_packets(rr, inten, rot, np.arange(5000))
    whole = packets.decode_packets(payloads)
    first, second = packets.decode_packets(payloads[:2500]), packets.decode_packets(payloads[2500:])
    for name in ("block", "laser", "azimuth_cdeg", "range_raw", "intensity", "time_offset_us", "dual"):
        assert np.array_equal(getattr(whole, name),
                              np.concatenate([getattr(first, name), getattr(second, name)])), name
    assert np.array_equal(whole.packet, np.concatenate([first.packet, second.packet + 2500]))
    assert whole.no_return == first.no_return + second.no_return
    assert whole.dual_duplicate == first.dual_duplicate + second.dual_duplicate
