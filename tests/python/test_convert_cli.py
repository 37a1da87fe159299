"""`calibrate.py convert SRC DST`: formats by extension, one-line summary, clear errors."""
import subprocess
import sys

import numpy as np
import yaml

from beamcal import cli, table_io
from beamcal.calfiles import read_calibration
from conftest import FACTORY, ROOT

CALIBRATE = ROOT / "calibrator" / "calibrate.py"


def convert(capsys, *args):
    code = cli.main(["convert", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_chain_through_every_format(tmp_path, capsys):
    src = FACTORY / "64e_s2.1-sztaki.xml"
    code, out, _ = convert(capsys, src, tmp_path / "a.bcal")
    assert code == 0
    table_id = table_io.table_id_of((tmp_path / "a.bcal").read_bytes())
    assert out.strip() == (f"{src} -> {tmp_path / 'a.bcal'}: 64 lasers, model factory_two_point, "
                           f"64 with two-point terms, 0 disabled, table id {table_id:08x}")
    assert convert(capsys, tmp_path / "a.bcal", tmp_path / "b.yaml")[0] == 0
    assert convert(capsys, tmp_path / "b.yaml", tmp_path / "c.xml")[0] == 0
    assert convert(capsys, tmp_path / "c.xml", tmp_path / "d.yml")[0] == 0
    a, d = read_calibration(src), read_calibration(tmp_path / "d.yml")
    for name in ("dist_offset_m", "vert_correction_rad", "rot_correction_rad", "horiz_offset_m",
                 "vert_offset_m", "dist_correction_x_m", "dist_correction_y_m"):
        assert np.max(np.abs(getattr(a, name) - getattr(d, name))) <= 1e-6, name


def test_model_option(tmp_path, capsys):
    code, out, _ = convert(capsys, FACTORY / "64e_s3-xiesc.yaml", tmp_path / "e.yaml", "--model", "eq1")
    assert code == 0 and "model eq1" in out
    assert yaml.safe_load((tmp_path / "e.yaml").read_text())["model"] == "eq1"


def test_errors_are_one_clear_line(tmp_path, capsys):
    code, out, err = convert(capsys, FACTORY / "64e_utexas.yaml", tmp_path / "x.csv")
    assert code == 2 and "unknown output extension '.csv'" in err and out == ""
    code, _, err = convert(capsys, tmp_path / "nothing.xml", tmp_path / "x.bcal")
    assert code == 2 and "no such file" in err
    (tmp_path / "dir.yaml").mkdir()
    code, _, err = convert(capsys, tmp_path / "dir.yaml", tmp_path / "x.bcal")
    assert code == 2 and "dir.yaml" in err
    (tmp_path / "garbage.bcal").write_bytes(b"\x00" * 100)
    code, _, err = convert(capsys, tmp_path / "garbage.bcal", tmp_path / "x.yaml")
    assert code == 2 and "bad magic" in err
    doc = yaml.safe_load((FACTORY / "64e_s2.1-sztaki.yaml").read_text())
    for laser in doc["lasers"]:
        laser["vert_correction"] = float(np.degrees(laser["vert_correction"]))
    (tmp_path / "deg.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = convert(capsys, tmp_path / "deg.yaml", tmp_path / "x.bcal")
    assert code == 2 and "laser 0: vert_correction" in err and "wrong units" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.bcal").exists()
    code, _, err = convert(capsys, FACTORY / "64e_utexas.yaml", tmp_path / "no" / "dir" / "x.bcal")
    assert code == 2 and "cannot write" in err


def test_script_entry_point(tmp_path):
    result = subprocess.run([sys.executable, str(CALIBRATE), "convert", str(FACTORY / "64e_utexas.yaml"),
                             str(tmp_path / "u.bcal")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "64 lasers, model eq1" in result.stdout and "table id" in result.stdout
    result = subprocess.run([sys.executable, str(CALIBRATE), "convert", "a.foo", "b.bcal"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "unknown input extension" in result.stderr
