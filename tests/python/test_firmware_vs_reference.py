"""The C float32 kernel (`beamcal-correct`) against the float64 reference: ≤ 0.1 mm.

On every golden vector (pcap and pcapng, both models) and on a hypothesis property test over
random valid tables and random packets (ranges 0.9–131 m) written to pcap. The binary is
$BEAMCAL_BUILD/bin/beamcal-correct (the Makefile sets BEAMCAL_BUILD; default build/). Every test
runs once per kernel path (BEAMCAL_KERNEL_PATH), skipped where the binary or CPU lacks it; the
property test also checks that each path's points equal the generic path's (integer columns
exactly, coordinates within a few float32 ulps).
"""
import io
import os
import pathlib
import subprocess
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from beamcal import packets, pcap, table_io
from beamcal.model import FIELD_NAMES, CalibrationTable, decoded_points
from conftest import VECTORS, beamcal_build, examples

TOLERANCE_M = 1e-4
INT_COLUMNS = ["packet", "block", "laser", "azimuth_cdeg", "range_raw", "intensity"]


KERNEL_PATHS = ["generic", "avx2", "avx512", "avx512vbmi2", "neon"]


class CorrectBinary:
    """beamcal-correct run with BEAMCAL_KERNEL_PATH forced to one kernel path."""

    def __init__(self, binary: pathlib.Path, kernel_path: str):
        self.binary, self.kernel_path = binary, kernel_path
        self.env = dict(os.environ, BEAMCAL_KERNEL_PATH=kernel_path)

    def __str__(self):
        return str(self.binary)


def _kernel_paths(binary: pathlib.Path) -> dict:
    """{path: "yes" | "no: reason"} from `beamcal-correct --kernel-paths`."""
    out = subprocess.run([str(binary), "--kernel-paths"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    return dict(line.split(" ", 1) for line in out.splitlines() if line)


@pytest.fixture(scope="module", params=KERNEL_PATHS)
def correct_binary(request) -> CorrectBinary:
    """Every test of this module once per kernel path; a path this binary or CPU cannot run is
    skipped (with the reason), not passed."""
    binary = beamcal_build() / "bin" / "beamcal-correct"
    if not binary.is_file():
        pytest.fail(f"{binary} not found: run `make build` first (or set BEAMCAL_BUILD to a build "
                    "directory holding bin/beamcal-correct)")
    support = _kernel_paths(binary).get(request.param, "no: unknown to this binary")
    if support != "yes":
        pytest.skip(f"kernel path {request.param}: {support.removeprefix('no: ')}")
    return CorrectBinary(binary, request.param)


def run_correct(binary, table_path, capture_path, expect_ok=True, options=()):
    result = subprocess.run([str(binary), "--table", str(table_path), str(capture_path), "--csv", "-",
                             *options],
                            capture_output=True, text=True, timeout=60, env=binary.env)
    assert result.returncode >= 0, f"beamcal-correct crashed (signal {-result.returncode}): {result.stderr}"
    if expect_ok:
        assert result.returncode == 0, result.stderr
    return result


def parse_csv(text):
    lines = text.splitlines()
    assert lines[0] == ",".join(INT_COLUMNS + ["x", "y", "z"])
    if len(lines) == 1:
        return np.zeros((0, 6), np.int64), np.zeros((0, 3))
    data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2)
    return data[:, :6].astype(np.int64), data[:, 6:9]


def compare(ints_c, xyz_c, ints_ref, xyz_ref, what):
    assert len(ints_c) == len(ints_ref), f"{what}: {len(ints_c)} rows from C, {len(ints_ref)} expected"
    assert np.array_equal(ints_c, ints_ref), f"{what}: integer columns differ"
    error = float(np.max(np.abs(xyz_c - xyz_ref))) if len(xyz_c) else 0.0
    assert error <= TOLERANCE_M, f"{what}: max |Δ| {error * 1e3:.4f} mm"
    return error


def test_golden_vectors(correct_binary, manifest):
    worst = {}
    for case in manifest["cases"]:
        with open(VECTORS / case["expected"]) as handle:
            ints_ref, xyz_ref = parse_csv(handle.read())
        for key in ("packets", "pcapng"):
            result = run_correct(correct_binary, VECTORS / case["table"], VECTORS / case[key])
            ints_c, xyz_c = parse_csv(result.stdout)
            error = compare(ints_c, xyz_c, ints_ref, xyz_ref, f"{case['name']} ({key})")
            worst[case["model"]] = max(worst.get(case["model"], 0.0), error)
    print("C vs float64 reference on the golden vectors, max |Δ| per model [mm]:",
          {k: round(v * 1e3, 5) for k, v in worst.items()})


def test_golden_vectors_rounded_mode(correct_binary, manifest):
    """`--azimuth rounded` (velodyne-decoder's 0.01° rounding) against the float64 reference on
    the packets decoded with the same mode; the integer columns are those of the default."""
    for case in manifest["cases"]:
        table = table_io.read_table(VECTORS / case["table"])
        capture = VECTORS / case["packets"]
        ints_c, xyz_c = parse_csv(run_correct(correct_binary, VECTORS / case["table"], capture,
                                              options=("--azimuth", "rounded")).stdout)
        d = packets.decode_packets(pcap.read_udp_payloads(capture).payloads, azimuth="rounded")
        keep, xyz_ref = decoded_points(table, d)
        with open(VECTORS / case["expected"]) as handle:
            ints_ref, _ = parse_csv(handle.read())
        compare(ints_c, xyz_c, ints_ref, xyz_ref, f"{case['name']} (rounded)")


def test_bad_tables_are_refused_cleanly(correct_binary, manifest):
    capture = VECTORS / "packets" / "near_range.pcap"
    for entry in manifest["bad_tables"]:
        result = run_correct(correct_binary, VECTORS / entry["file"], capture, expect_ok=False)
        assert result.returncode != 0, entry["file"]
        assert "invalid calibration table" in result.stderr, result.stderr
        assert result.stdout.count("\n") <= 1, "no points from a refused table"
        if entry["laser"] is not None:
            assert f"laser {entry['laser']}" in result.stderr and entry["field"] in result.stderr


def test_future_minor_table_gives_the_same_points(correct_binary, manifest):
    capture = VECTORS / "packets" / "single_all_lasers.pcap"
    for entry in manifest["compatible_tables"]:
        a = run_correct(correct_binary, VECTORS / entry["file"], capture).stdout
        b = run_correct(correct_binary, VECTORS / entry["same_as"], capture).stdout
        assert a == b


def test_garbage_capture_is_an_error_not_a_crash(correct_binary, tmp_path):
    (tmp_path / "g.pcap").write_bytes(b"\xd4\xc3\xb2\xa1" + bytes(range(256)) * 3)
    result = run_correct(correct_binary, VECTORS / "tables" / "identity.bcal", tmp_path / "g.pcap",
                         expect_ok=False)
    assert result.returncode in (0, 1)


@pytest.mark.parametrize("content", ["malformed_only", "other_port_only"])
def test_capture_without_valid_sensor_packets_is_an_error(correct_binary, tmp_path, content):
    malformed = (VECTORS / "malformed" / "unknown_block_id.bin").read_bytes()
    path = tmp_path / f"{content}.pcap"
    if content == "malformed_only":
        pcap.write_pcap(path, [malformed] * 3, [0.0, 0.1, 0.2])
    else:
        good = (VECTORS / "packets" / "single_all_lasers.bin").read_bytes()[:1206]
        pcap.write_pcap(path, [good] * 2, [0.0, 0.1], dst_port=2370)
    result = run_correct(correct_binary, VECTORS / "tables" / "identity.bcal", path, expect_ok=False)
    assert result.returncode == 1, result.stderr
    assert str(path) in result.stderr
    assert ("none of the 3 sensor datagrams" in result.stderr if content == "malformed_only"
            else "no UDP datagrams to port 2368" in result.stderr)
    assert result.stdout.splitlines() == [",".join(INT_COLUMNS + ["x", "y", "z"])]


@st.composite
def random_tables(draw):
    n = 64
    seed = draw(st.integers(0, 2 ** 32 - 1))
    rng = np.random.default_rng(seed)
    model = draw(st.sampled_from(["eq1", "factory_two_point"]))
    wide = draw(st.booleans())          # anywhere within the protocol limits, or HDL-64E-like
    values = {}
    for name in FIELD_NAMES:
        low, high = table_io.LIMITS[name]
        values[name] = rng.uniform(low, high, n) if wide else None
    if not wide:
        values.update(dist_scale=rng.uniform(0.997, 1.002, n), dist_offset_m=rng.uniform(0.9, 1.6, n),
                      vert_correction_rad=rng.uniform(-0.44, 0.04, n), rot_correction_rad=rng.uniform(-0.13, 0.13, n),
                      horiz_offset_m=rng.choice([-0.026, 0.026], n) + rng.normal(0, 0.002, n),
                      vert_offset_m=rng.uniform(0.12, 0.22, n), dist_correction_x_m=rng.uniform(0.9, 1.7, n),
                      dist_correction_y_m=rng.uniform(0.9, 1.7, n))
    if model == "factory_two_point":
        values["dist_scale"] = np.ones(n)
    return CalibrationTable(model=model, two_point=rng.random(n) < 0.8, disabled=rng.random(n) < 0.05,
                            **values)


@st.composite
def random_packets(draw):
    seed = draw(st.integers(0, 2 ** 32 - 1))
    rng = np.random.default_rng(seed)
    p = draw(st.integers(1, 4))
    dual = draw(st.booleans())
    rr = rng.integers(450, 65536, (p, 12, 32))                        # 0.9 … 131.07 m
    rr = np.where(rng.random(rr.shape) < 0.4, rng.integers(450, 12520, rr.shape), rr)   # two-point region
    rr[rng.random(rr.shape) < 0.05] = 0
    column = np.repeat(np.arange(3), 4) if dual else np.repeat(np.arange(6), 2)
    rot = (rng.integers(0, 36000, (p, 1)) + rng.integers(0, 40, (p, 1)) * column) % 36000
    if dual:
        rr[:, 2::4] = np.where(rng.random((p, 3, 32)) < 0.3, rr[:, 0::4], rr[:, 2::4])
    return packets.encode_packets(rr, rng.integers(0, 256, rr.shape), rot,
                                  rng.integers(0, 3_600_000_000, p))


@settings(max_examples=examples(30), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=random_tables(), payloads=random_packets())
def test_property_random_tables_and_packets(correct_binary, table, payloads):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        table_io.write_table(table, tmp / "t.bcal")
        pcap.write_pcap(tmp / "p.pcap", payloads)
        result = run_correct(correct_binary, tmp / "t.bcal", tmp / "p.pcap")
    ints_c, xyz_c = parse_csv(result.stdout)
    d = packets.decode_packets(payloads)
    keep, xyz_ref = decoded_points(table, d)
    ints_ref = np.stack([d.packet[keep], d.block[keep], d.laser[keep], d.azimuth_cdeg[keep],
                         d.range_raw[keep], d.intensity[keep]], axis=1)
    error = compare(ints_c, xyz_c, ints_ref, xyz_ref, f"random {table.model} table, {len(payloads)} packets")
    key = f"{table.model}, {correct_binary.kernel_path}"
    _PROPERTY_WORST[key] = max(_PROPERTY_WORST.get(key, 0.0), error)
    if correct_binary.kernel_path != "generic":
        generic = CorrectBinary(correct_binary.binary, "generic")
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            table_io.write_table(table, tmp / "t.bcal")
            pcap.write_pcap(tmp / "p.pcap", payloads)
            ints_g, xyz_g = parse_csv(run_correct(generic, tmp / "t.bcal", tmp / "p.pcap").stdout)
        assert np.array_equal(ints_c, ints_g), "integer columns differ from the generic path"
        # neon (no FMA, like generic) must be equal, the FMA paths within a few float32 ulps of
        # the point's size (the CSV has 1e-9 m; tests/c/test_kernel_paths.c checks the bits)
        size = 8.0 + np.abs(xyz_g).sum(axis=1, keepdims=True)
        limit = 0.0 if correct_binary.kernel_path == "neon" else 6e-7 * size + 1e-8
        assert np.all(np.abs(xyz_c - xyz_g) <= limit), "coordinates differ from the generic path"


_PROPERTY_WORST = {}


def teardown_module():
    if _PROPERTY_WORST:
        print("\nC vs float64 reference, property test, max |Δ| per model [mm]:",
              {k: round(v * 1e3, 5) for k, v in _PROPERTY_WORST.items()})
