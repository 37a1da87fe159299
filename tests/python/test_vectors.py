"""The golden vectors: fresh (make_vectors --check), complete, self-consistent, small."""
import csv
import subprocess
import sys

import numpy as np

from beamcal import packets, pcap, table_io
from beamcal.model import decoded_points
from conftest import ROOT, VECTORS


def test_vectors_are_fresh():
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "make_vectors.py"), "--check"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_check_detects_a_changed_vector(tmp_path):
    import shutil
    copy = tmp_path / "vectors"
    shutil.copytree(VECTORS, copy)
    csv_path = copy / "expected" / "near_range__factory_sztaki.csv"
    lines = csv_path.read_text().splitlines()
    fields = lines[5].split(",")
    fields[-1] = f"{float(fields[-1]) + 1e-6:.9f}"
    lines[5] = ",".join(fields)
    csv_path.write_text("\n".join(lines) + "\n")
    (copy / "tables" / "bad" / "stray.bcal").write_bytes(b"x")
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "make_vectors.py"), "--check",
                             "--out", str(copy)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert "differs: expected/near_range__factory_sztaki.csv" in result.stderr
    assert "stray.bcal" in result.stderr


def test_small_and_complete(manifest):
    size = sum(p.stat().st_size for p in VECTORS.rglob("*") if p.is_file())
    assert size < 2_000_000
    names = {c["name"].split("__")[0] for c in manifest["cases"]}
    assert {"single_all_lasers", "encoder_wrap", "range_extremes", "dual_return", "near_range"} <= names
    assert {t["name"] for t in manifest["tables"]} == {"identity", "factory_sztaki", "perturbed_eq1"}
    for case in manifest["cases"]:
        for key in ("packets", "pcapng", "table", "expected", "bin"):
            assert key not in case or (VECTORS / case[key]).is_file(), (case["name"], key)
    assert {m["reason"] for m in manifest["malformed"]} == {"bad_length", "bad_block_id", "bad_rotation"}
    errors = {b["error"] for b in manifest["bad_tables"]}
    assert {"BC_ERR_TABLE_TOO_SHORT", "BC_ERR_TABLE_MAGIC", "BC_ERR_TABLE_CRC", "BC_ERR_TABLE_VERSION",
            "BC_ERR_TABLE_NOT_FINITE", "BC_ERR_TABLE_OUT_OF_RANGE", "BC_ERR_TABLE_SCALE_NOT_ONE"} <= errors
    enum = (ROOT / "firmware" / "include" / "beamcal" / "bc_error.h").read_text()
    for error in errors | {m["error"] for m in manifest["malformed"]}:
        assert error in enum


def test_vectors_cover_what_they_claim(manifest):
    def decoded(name):
        data = (VECTORS / "packets" / f"{name}.bin").read_bytes()
        return packets.split_fields(np.frombuffer(data, np.uint8).reshape(-1, 1206)), \
            packets.decode_packets(np.frombuffer(data, np.uint8).reshape(-1, 1206))
    raw, d = decoded("single_all_lasers")
    assert set(d.laser.tolist()) == set(range(64))
    raw, d = decoded("encoder_wrap")
    assert {35990, 35994, 35999, 0}.issubset(set(raw.rotation.ravel().tolist()))
    assert d.azimuth_cdeg.min() < 20 and d.azimuth_cdeg.max() > 35980
    raw, d = decoded("range_extremes")
    assert {0, 1, 450, 65535}.issubset(set(raw.range_raw.ravel().tolist()))
    raw, d = decoded("dual_return")
    assert d.dual.all() and d.dual_duplicate > 0 and d.no_return > 0
    raw, d = decoded("near_range")
    assert d.range_m.max() < 25.04 and d.range_m.min() >= 0.9


def test_expected_points_follow_the_reference(manifest):
    """Independent of make_vectors: read the pcap and the .bcal, decode, compare to the CSV."""
    for case in manifest["cases"]:
        table = table_io.read_table(VECTORS / case["table"])
        d = packets.decode_packets(pcap.read_udp_payloads(VECTORS / case["packets"]).payloads)
        keep, xyz = decoded_points(table, d)
        with open(VECTORS / case["expected"]) as handle:
            rows = list(csv.DictReader(handle))
        assert len(rows) == len(xyz) == case["points"], case["name"]
        got = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows])
        assert np.max(np.abs(got - xyz)) <= 1e-9
        ints = np.array([[int(r[k]) for k in ("packet", "block", "laser", "azimuth_cdeg", "range_raw", "intensity")] for r in rows])
        mine = np.stack([d.packet[keep], d.block[keep], d.laser[keep], d.azimuth_cdeg[keep],
                         d.range_raw[keep], d.intensity[keep]], axis=1)
        assert np.array_equal(ints, mine)
        total = case["points"] + case["no_return"] + case["dual_duplicate"] + case["disabled_laser"]
        assert total == 384 * case["valid_packets"]
        assert {k: v for k, v in d.rejected.items() if v} == case["rejected"]
