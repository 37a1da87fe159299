"""protocol/protocol.json is the single source: the generated C and Python copies are fresh."""
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

GENERATED = ("firmware/include/beamcal/bc_protocol.h", "calibrator/beamcal/protocol_constants.py")


def _check(root):
    return subprocess.run([sys.executable, str(root / "tools" / "gen_protocol.py"), "--check"],
                          capture_output=True, text=True, timeout=60)


def test_generated_files_are_fresh():
    result = _check(ROOT)
    assert result.returncode == 0, result.stderr


def _copy_tree(tmp_path):
    for rel in ("tools/gen_protocol.py", "protocol/protocol.json") + GENERATED:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    return tmp_path


@pytest.mark.parametrize("generated", GENERATED)
def test_a_hand_edited_copy_is_detected(tmp_path, generated):
    root = _copy_tree(tmp_path)
    assert _check(root).returncode == 0
    path = root / generated
    path.write_text(path.read_text().replace("1206", "1207", 1))
    result = _check(root)
    assert result.returncode == 1
    assert f"stale generated file: {generated}" in result.stderr


def test_a_changed_source_is_detected(tmp_path):
    root = _copy_tree(tmp_path)
    spec = root / "protocol" / "protocol.json"
    spec.write_text(spec.read_text().replace('"data_port": 2368', '"data_port": 2370'))
    result = _check(root)
    assert result.returncode == 1
    for generated in GENERATED:
        assert generated in result.stderr
