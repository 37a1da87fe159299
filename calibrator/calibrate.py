#!/usr/bin/env python3
"""beamcal command line (thin layer over the beamcal package). Run with --help."""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))


def _run() -> int:
    try:
        from beamcal.cli import main
        return main()
    except ModuleNotFoundError as error:
        if (error.name or "").startswith("beamcal"):
            raise
        # numpy, scipy, yaml, … are installed into the project's venv by `make setup`
        venv = ROOT.parent / ".venv" / "bin" / "python"
        print(f"calibrate.py: error: Python module {error.name!r} is missing for {sys.executable}; "
              f"run 'make setup' and use {venv}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_run())
