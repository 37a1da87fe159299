"""beamcal.fast (the cffi binding of the C kernel) against the float64 reference (≤ 0.1 mm) and
against beamcal-correct --csv (exactly: the same float32 values, indices and counts)."""
import io
import shutil
import subprocess

import numpy as np
import pytest

from beamcal import fast, packets, pcap, table_io
from beamcal.model import decoded_points
from conftest import VECTORS, beamcal_build

TOLERANCE_M = 1e-4
INT_COLUMNS = ["packet", "block", "laser", "azimuth_cdeg", "range_raw", "intensity"]


def csv_of(text):
    lines = text.splitlines()
    assert lines[0] == ",".join(INT_COLUMNS + ["x", "y", "z"])
    if len(lines) == 1:
        return np.zeros((0, 6), np.int64), np.zeros((0, 3))
    data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2)
    return data[:, :6].astype(np.int64), data[:, 6:9]


def ints_of(chunk):
    return np.stack([chunk.packet.astype(np.int64), chunk.block, chunk.laser, chunk.azimuth_cdeg,
                     chunk.range_raw, chunk.intensity], axis=1).astype(np.int64)


def beamcal_correct(table, capture, *options) -> str:
    binary = beamcal_build() / "bin" / "beamcal-correct"
    if not binary.is_file():
        pytest.fail(f"{binary} not found: run `make build` first")
    result = subprocess.run([str(binary), "--table", str(table), str(capture), "--csv", "-",
                             *options], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout


def csv_text(chunk) -> str:
    """The chunk in beamcal-correct's CSV format (the same printf conversions)."""
    out = io.StringIO()
    out.write(",".join(INT_COLUMNS + ["x", "y", "z"]) + "\n")
    rows = np.concatenate([ints_of(chunk).astype(object),
                           chunk.xyz_m.astype(np.float64).astype(object)], axis=1)
    np.savetxt(out, rows, fmt="%d,%d,%d,%d,%d,%d,%.9f,%.9f,%.9f".split(","), delimiter=",")
    return out.getvalue()


def assert_same_as_c(chunk, table, capture, *options):
    """Exactly beamcal-correct's output: the same rows, text for text."""
    expected = beamcal_correct(table, capture, *options)
    assert csv_text(chunk) == expected


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A factory table and two synthetic drives (the second crosses the top of the hour)."""
    from downstream_data import synthetic_drive
    out = tmp_path_factory.mktemp("fast_drives")
    (out / "scans").mkdir()
    shutil.copy(VECTORS / "tables" / "factory_sztaki.bcal", out / "factory.bcal")
    synthetic_drive(out / "scans" / "a.pcap", revolutions=2.5, seed=1)
    synthetic_drive(out / "scans" / "b.pcap", revolutions=1.2, seed=2, gps_start_us=3_599_900_000)
    return out


def test_golden_vectors_against_reference_and_beamcal_correct(manifest):
    worst = 0.0
    for case in manifest["cases"]:
        ints_ref, xyz_ref = csv_of((VECTORS / case["expected"]).read_text())
        for key in ("packets", "pcapng"):
            chunk, stats = fast.correct_pcap(VECTORS / case["table"], VECTORS / case[key])
            assert np.array_equal(ints_of(chunk), ints_ref), case["name"]
            error = float(np.max(np.abs(chunk.xyz_m - xyz_ref))) if len(chunk) else 0.0
            assert error <= TOLERANCE_M, f"{case['name']}: {error * 1e3:.4f} mm"
            worst = max(worst, error)
            assert_same_as_c(chunk, VECTORS / case["table"], VECTORS / case[key])
            assert stats.points == len(chunk)
            assert stats.points + stats.no_return + stats.dual_duplicate + stats.disabled_laser \
                == 384 * stats.packets
    print(f"binding vs float64 reference, golden vectors: max |Δ| {worst * 1e3:.5f} mm")


def test_rounded_azimuth_mode_as_beamcal_correct_and_the_reference(manifest, simulated):
    """azimuth="rounded" is the firmware's BC_AZIMUTH_ROUNDED (beamcal-correct --azimuth rounded)
    and the reference decoded with packets.decode_packets(azimuth="rounded")."""
    differs = 0
    cases = [(VECTORS / c["table"], VECTORS / c["packets"]) for c in manifest["cases"]]
    cases.append((simulated / "factory.bcal", sorted((simulated / "scans").glob("*.pcap"))[0]))
    for table, capture in cases:
        corrector = fast.Corrector(table, azimuth="rounded")
        assert corrector.azimuth == "rounded"
        rounded = corrector.correct_pcap(capture)
        assert_same_as_c(rounded, table, capture, "--azimuth", "rounded")
        d = packets.decode_packets(pcap.read_udp_payloads(capture).payloads, azimuth="rounded")
        keep, xyz_ref = decoded_points(corrector.table, d)
        if len(rounded):
            assert np.max(np.abs(rounded.xyz_m - xyz_ref)) <= TOLERANCE_M, capture.name
        default = fast.Corrector(table).correct_pcap(capture)
        assert np.array_equal(ints_of(default), ints_of(rounded))   # azimuth_cdeg is ε in both
        differs += not np.array_equal(default.xyz_m, rounded.xyz_m)
    assert differs >= 1
    assert fast.Corrector(cases[0][0]).azimuth == "interpolated"
    with pytest.raises(ValueError, match="azimuth must be one of"):
        fast.Corrector(cases[0][0], azimuth="nearest")


def test_only_the_chosen_columns_are_computed(simulated):
    table = simulated / "factory.bcal"
    capture = sorted((simulated / "scans").glob("*.pcap"))[0]
    corrector = fast.Corrector(table)
    whole = corrector.correct_pcap(capture)
    few = fast.PointChunk.concatenate(corrector.stream(capture, chunk_packets=100,
                                                       columns=("intensity", "ring", "time_s")))
    # x, y, z always; ring and time_s bring the laser and firing offset they are made of
    assert few.names == ("x_m", "y_m", "z_m", "intensity", "laser", "ring", "time_offset_100ns",
                         "time_s")
    for name in few.names:
        assert np.array_equal(getattr(few, name), getattr(whole, name)), name
    with pytest.raises(AttributeError, match="'range_raw' was not computed"):
        few.range_raw
    assert few.array.dtype.names == few.names
    with pytest.raises(ValueError, match="unknown column"):
        corrector.stream(capture, columns=("x",))


def test_simulated_scan_chunking_and_sources(simulated):
    table = simulated / "factory.bcal"
    capture = sorted((simulated / "scans").glob("*.pcap"))[0]
    corrector = fast.Corrector(table)
    whole = corrector.correct_pcap(capture)
    assert len(whole) > 1000
    assert_same_as_c(whole, table, capture)
    # chunk size changes nothing (the whole capture is one chunk of ~7 MB of columns, which the
    # extension streams around the cache from an L1 buffer; 7-packet chunks are stored directly)
    small = fast.PointChunk.concatenate(corrector.stream(capture, chunk_packets=7))
    for name in fast.POINT_DTYPE.names:
        assert np.array_equal(getattr(small, name), getattr(whole, name), equal_nan=True), name
    # iterator of (capture time, payload) from the Python reader, and a (N, 1206) array
    stream = corrector.stream(pcap.iter_udp_payloads(capture), chunk_packets=50)
    from_iter = fast.PointChunk.concatenate(stream)
    assert np.array_equal(from_iter.xyz_m, whole.xyz_m)
    assert np.array_equal(from_iter.time_s, whole.time_s)
    read = pcap.read_udp_payloads(capture)
    array = np.frombuffer(b"".join(read.payloads), np.uint8).reshape(-1, 1206)
    from_array = corrector.correct_packets(array, capture_s=read.timestamps_s)
    assert np.array_equal(from_array.xyz_m, whole.xyz_m)
    # the reference
    d = packets.decode_packets(read.payloads)
    keep, xyz_ref = decoded_points(corrector.table, d)
    assert np.max(np.abs(whole.xyz_m - xyz_ref)) <= TOLERANCE_M
    # structured array and the ring (rank of the vertical angle, 0 lowest)
    array = whole.array
    assert array.dtype == fast.POINT_DTYPE and len(array) == len(whole)
    delta = corrector.table.vert_correction_rad
    assert np.all(np.diff(delta[np.argsort(corrector.ring_of_laser[:64])]) >= 0)


def test_calibration_table_object_gives_the_same_points(simulated):
    table = table_io.read_table(simulated / "factory.bcal")
    capture = sorted((simulated / "scans").glob("*.pcap"))[1]
    a = fast.Corrector(table).correct_pcap(capture)
    b = fast.Corrector(simulated / "factory.bcal").correct_pcap(capture)
    assert fast.Corrector(table).table_id == fast.Corrector(simulated / "factory.bcal").table_id
    assert np.array_equal(a.xyz_m, b.xyz_m)


def test_time_is_resolved_against_the_capture_time(simulated):
    capture = sorted((simulated / "scans").glob("*.pcap"))[0]
    chunk, stats = fast.correct_pcap(simulated / "factory.bcal", capture)
    ok = chunk.packets["status"] == 0
    packet_time = chunk.packets["time_s"][ok]
    assert np.all(np.abs(packet_time - chunk.packets["capture_s"][ok]) <= 1800)
    assert np.allclose(np.mod(packet_time, 3600) * 1e6, chunk.packets["gps_us"][ok], atol=1)
    assert stats.first_time_s <= chunk.time_s.min() <= chunk.time_s.max() <= stats.last_time_s + 1e-3


def test_hour_rollover_with_and_without_capture_times():
    gps_us = np.array([3_599_999_000, 3_599_999_800, 500, 1_300], np.uint32)
    capture = 7200.0 * 1000 + np.array([3599.999, 3599.9998, 3600.0005, 3600.0013]) + 0.2
    t = fast.resolve_gps_time_s(gps_us, capture)
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t), [800e-6, 700e-6, 800e-6])
    unwrap = fast._HourUnwrapper()
    t1 = np.concatenate([unwrap(gps_us[:2]), unwrap(gps_us[2:])])
    assert np.allclose(np.diff(t1), [800e-6, 700e-6, 800e-6])


def test_hour_rollover_in_the_extension_as_in_numpy():
    """The extension resolves packet times itself (bcf_correct_chunk): with capture times as
    resolve_gps_time_s, without them as _HourUnwrapper, across chunks and the top of the hour."""
    from downstream_data import synthetic_payloads
    payloads = synthetic_payloads(revolutions=1.5, gps_start_us=3_599_950_000, seed=3)
    corrector = fast.Corrector(VECTORS / "tables" / "factory_sztaki.bcal")
    gps = payloads[:, 1200:1204].copy().view("<u4")[:, 0]
    assert gps[0] > gps[-1]                                   # the stamps wrap inside
    for reference in (0.0, 1_700_000_000.0):
        stream = corrector.stream(payloads, chunk_packets=16, reference_unix_s=reference)
        times = np.concatenate([c.packets["time_s"] for c in stream])
        unwrap = fast._HourUnwrapper(reference)
        expected = np.concatenate([unwrap(gps[i:i + 16]) for i in range(0, len(gps), 16)])
        assert np.allclose(times, expected, rtol=0, atol=1e-6) and np.all(np.diff(times) > 0)
        assert stream.stats.first_time_s == times[0] and stream.stats.last_time_s == times[-1]
    capture = 1_699_999_200 + 3599.95 + 288e-6 * np.arange(len(payloads)) + 0.3
    chunk = corrector.correct_packets(payloads, capture_s=capture)
    assert np.array_equal(chunk.packets["time_s"], fast.resolve_gps_time_s(gps, capture))
    assert np.array_equal(chunk.packets["points"][chunk.packets["status"] == 0] > 0,
                          np.ones(len(payloads), bool))


def test_bad_inputs_are_named(tmp_path, manifest):
    good_table = VECTORS / "tables" / "identity.bcal"
    for entry in manifest["bad_tables"]:
        with pytest.raises(fast.FastError, match="invalid calibration table") as error:
            fast.Corrector(VECTORS / entry["file"])
        assert str(VECTORS / entry["file"]) in str(error.value)
        if entry["laser"] is not None:
            assert f"laser {entry['laser']}" in str(error.value) and entry["field"] in str(error.value)
    with pytest.raises(fast.FastError, match="invalid calibration table"):
        fast.Corrector(_corrupt_table(tmp_path))
    with pytest.raises(fast.FastError, match="cannot read"):
        fast.Corrector(tmp_path / "missing.bcal")
    text = tmp_path / "notes.pcap"
    text.write_text("this is not a capture\n" * 10)
    with pytest.raises(fast.FastError, match=str(text)):
        fast.correct_pcap(good_table, text)
    other = tmp_path / "other_port.pcap"
    good = (VECTORS / "packets" / "single_all_lasers.bin").read_bytes()[:1206]
    pcap.write_pcap(other, [good] * 2, [0.0, 0.1], dst_port=2370)
    with pytest.raises(fast.NoSensorData, match="no UDP datagrams to port 2368"):
        fast.correct_pcap(good_table, other)
    malformed = tmp_path / "malformed.pcap"
    pcap.write_pcap(malformed, [good[:1000]] * 3, [0.0, 0.1, 0.2])
    with pytest.raises(fast.NoSensorData, match="none of the 3 sensor datagrams"):
        fast.correct_pcap(good_table, malformed)


def _corrupt_table(tmp_path):
    data = bytearray((VECTORS / "tables" / "identity.bcal").read_bytes())
    data[-1] ^= 0xFF
    path = tmp_path / "corrupt.bcal"
    path.write_bytes(bytes(data))
    return path


def test_reused_buffers_never_overwrite_a_kept_chunk(simulated):
    capture = sorted((simulated / "scans").glob("*.pcap"))[0]
    corrector = fast.Corrector(simulated / "factory.bcal")
    whole = fast.Corrector(simulated / "factory.bcal").correct_pcap(capture)
    kept = [chunk for chunk in corrector.stream(capture, chunk_packets=64)]    # all alive
    assert np.array_equal(np.concatenate([k.x_m for k in kept]), whole.x_m)
    first = [chunk.x_m.copy() for chunk in corrector.stream(capture, chunk_packets=64)]
    xs = []
    for chunk in corrector.stream(capture, chunk_packets=64):   # each dropped: buffers reused
        xs.append(chunk.x_m.copy())
    assert all(np.array_equal(a, b) for a, b in zip(first, xs))
    assert len(corrector._buffers().sets) <= corrector._buffers().keep


def test_a_capture_cut_short_keeps_everything_before_the_cut(simulated, tmp_path):
    capture = sorted((simulated / "scans").glob("*.pcap"))[0]
    cut = tmp_path / "cut.pcap"
    data = capture.read_bytes()
    cut.write_bytes(data[:len(data) // 2 + 100])           # ends inside a record
    chunk, stats = fast.correct_pcap(simulated / "factory.bcal", cut)
    assert stats.frames_skipped.get("truncated_record") == 1 and stats.warnings
    whole, _ = fast.correct_pcap(simulated / "factory.bcal", capture)
    n = stats.datagrams
    assert np.array_equal(chunk.xyz_m, whole.xyz_m[whole.packet < n])


def _stream_on_threads(corrector_of, captures, expected):
    """Two threads per capture, each streaming it three times through corrector_of(key): every
    chunk equals the single-threaded points. Returns {key: the thread's buffer pool}."""
    import threading
    results, errors, pools = {}, [], {}

    def work(capture, key):
        try:
            corrector = corrector_of(key)
            for _ in range(3):
                chunk = fast.PointChunk.concatenate(corrector.stream(capture, chunk_packets=4096))
                results.setdefault(key, []).append(chunk)
            pools[key] = corrector._buffers()
        except Exception as error:  # noqa: BLE001 - re-raised in the test thread
            errors.append(error)

    threads = [threading.Thread(target=work, args=(c, (c, k))) for k in range(2) for c in captures]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == len(threads)
    for (capture, _), chunks in results.items():
        for chunk in chunks:
            for name in ("x_m", "y_m", "z_m", "intensity", "laser", "time_offset_100ns"):
                assert np.array_equal(getattr(chunk, name), getattr(expected[capture], name)), name
    return pools


def test_one_corrector_shared_by_threads_gives_each_its_own_points(simulated):
    """One Corrector used from several threads at once: each thread streams into its own output
    buffers (a shared pool could hand one free set to two threads) and gets the single-threaded
    points."""
    corrector = fast.Corrector(simulated / "factory.bcal")
    captures = sorted((simulated / "scans").glob("*.pcap"))[:2]
    expected = {c: corrector.correct_pcap(c) for c in captures}
    pools = _stream_on_threads(lambda key: corrector, captures, expected)
    assert len({id(pool) for pool in pools.values()}) == len(pools)
    assert corrector._buffers() not in pools.values()


def test_threads_correcting_at_the_same_time_get_their_own_points(simulated):
    """The C call runs without the GIL: two threads streaming large chunks (the streaming path,
    > 2 MiB of columns) at once each get exactly the single-threaded points (the path's
    per-datagram buffer is per call, not shared)."""
    table = simulated / "factory.bcal"
    captures = sorted((simulated / "scans").glob("*.pcap"))
    expected = {c: fast.Corrector(table).correct_pcap(c) for c in captures}
    _stream_on_threads(lambda key: fast.Corrector(table), captures, expected)
