"""Property-based fuzzing of the Python parsers of untrusted input (the C parsers have libFuzzer
harnesses in firmware/fuzz/): a mutated or truncated input is either parsed into something
well-formed or refused with the parser's own error type — never another exception."""
import pathlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from beamcal import calfiles, pcap, stream
from conftest import examples

VECTORS = pathlib.Path(__file__).resolve().parents[2] / "protocol" / "vectors"
SEED_PCAPS = [VECTORS / "packets" / "dual_return.pcap", VECTORS / "packets" / "dual_return.pcapng"]
SEED_CALIBRATIONS = [VECTORS / "source" / "64e_s2.1-sztaki.yaml", VECTORS / "source" / "64e_s2.1-sztaki.xml"]
FUZZ = settings(max_examples=examples(100), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _mutate(data: bytes, cut: int, flips) -> bytes:
    out = bytearray(data[: max(0, len(data) - cut)])
    for position, value in flips:
        if out:
            out[position % len(out)] = value
    return bytes(out)


_flips = st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=8)


@FUZZ
@given(seed=st.sampled_from(SEED_PCAPS), cut=st.integers(0, 400), flips=_flips)
def test_pcap_reader_refuses_or_parses(tmp_path, seed, cut, flips):
    path = tmp_path / f"fuzz{seed.suffix}"
    path.write_bytes(_mutate(seed.read_bytes(), cut, flips))
    try:
        result = pcap.read_udp_payloads(path)
    except pcap.PcapError as error:
        assert str(path) in str(error)
        return
    assert len(result.payloads) == len(result.timestamps_s)
    assert all(isinstance(p, bytes) for p in result.payloads)
    assert all(count >= 0 for count in result.skipped.values())


@FUZZ
@given(count=st.integers(0, 40), cut=st.integers(0, 700), flips=_flips)
def test_stream_decoder_refuses_or_parses(count, cut, flips):
    points = np.zeros(count, dtype=stream.POINT_DTYPE)
    points["laser_id"] = np.arange(count) % 64
    data = _mutate(stream.encode_datagram(points, sequence=7, table_id=0x1234), cut, flips)
    try:
        datagram = stream.decode_datagram(data)
    except stream.StreamError:
        return
    assert len(datagram.points) <= (len(data) - stream.MIN_HEADER_BYTES) // stream.POINT_BYTES  # a 1.0 header is 32 B


@FUZZ
@given(seed=st.sampled_from(SEED_CALIBRATIONS), cut=st.integers(0, 3000), flips=_flips)
def test_calibration_files_refuse_or_parse(tmp_path, seed, cut, flips):
    path = tmp_path / f"fuzz{seed.suffix}"
    path.write_bytes(_mutate(seed.read_bytes(), cut, flips))
    try:
        table = calfiles.read_calibration(path)
    except calfiles.CalibrationFileError as error:
        assert str(path) in str(error)
        return
    assert table.laser_count >= 1
    assert np.all(np.isfinite(table.parameters()))


def test_yaml_flags_must_be_booleans(tmp_path):
    text = (VECTORS / "source" / "64e_s2.1-sztaki.yaml").read_text()
    path = tmp_path / "quoted.yaml"
    path.write_text(text.replace("two_pt_correction_available: true", "two_pt_correction_available: 'false'", 1))
    try:
        calfiles.read_calibration(path)
    except calfiles.CalibrationFileError as error:
        assert "two_pt_correction_available" in str(error) and "laser" in str(error)
    else:
        raise AssertionError("a quoted 'false' was read as a flag")

