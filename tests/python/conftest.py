"""Shared fixtures of the Python tests: paths, the golden vectors, the real factory tables."""
import json
import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "calibrator"))
sys.path.insert(0, str(ROOT / "tools"))

VECTORS = ROOT / "protocol" / "vectors"
# the real factory files of ../shared/data/factory, copied with their BSD-3 notice
FACTORY = VECTORS / "source"
FACTORY_YAML = sorted(FACTORY.glob("*.yaml"))
FACTORY_XML = sorted(FACTORY.glob("*.xml"))


@pytest.fixture(scope="session")
def manifest():
    return json.loads((VECTORS / "manifest.json").read_text())


@pytest.fixture(scope="session")
def root():
    return ROOT


def beamcal_build() -> pathlib.Path:
    return pathlib.Path(os.environ.get("BEAMCAL_BUILD", ROOT / "build"))
