"""beamcal.runtime: the command line's process settings (one BLAS thread, glibc keeping freed
memory), each in a fresh interpreter since they only take effect before numpy is imported."""
import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json, os, sys
if {numpy_first}:
    import numpy
from beamcal.runtime import tune_process
applied = tune_process()
print(json.dumps({{"applied": applied, "openblas": os.environ.get("OPENBLAS_NUM_THREADS")}}))
"""


def _probe(numpy_first=False, **env):
    base = {k: v for k, v in os.environ.items()
            if k != "OPENBLAS_NUM_THREADS" and not k.startswith("MALLOC_")}
    base.update(env)
    p = subprocess.run([sys.executable, "-c", PROBE.format(numpy_first=numpy_first)], env=base,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_settings_are_applied_before_numpy():
    out = _probe()
    assert out["openblas"] == "1" and out["applied"]["OPENBLAS_NUM_THREADS"] == "1"
    assert out["applied"].get("mallopt", "").startswith("mmap_max=0")


def test_the_users_environment_is_kept():
    out = _probe(OPENBLAS_NUM_THREADS="3", MALLOC_ARENA_MAX="2")
    assert out["openblas"] == "3" and out["applied"] == {}


def test_nothing_claimed_once_numpy_is_loaded():
    # OpenBLAS reads its thread count when numpy loads it: setting it afterwards would be a lie
    out = _probe(numpy_first=True)
    assert "OPENBLAS_NUM_THREADS" not in out["applied"] and out["openblas"] is None


def test_the_command_line_runs_with_them(tmp_path):
    from conftest import ROOT
    p = subprocess.run([sys.executable, str(ROOT / "calibrator" / "calibrate.py"), "--help"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "usage" in p.stdout.lower(), p.stderr
