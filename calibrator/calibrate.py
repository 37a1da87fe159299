#!/usr/bin/env python3
"""beamcal command line (thin layer over the beamcal package). Run with --help."""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent


def _run() -> int:
    try:
        from beamcal.runtime import tune_process
        tune_process()          # before numpy is imported: one BLAS thread, glibc keeps freed memory
        from beamcal.cli import main
        return main()
    except ModuleNotFoundError as error:
        name = error.name or ""
        if name.startswith("beamcal.") or name == "beamcal._fast":
            raise
        # beamcal itself (editable, from pyproject.toml) and numpy, scipy, yaml, … are installed
        # into the project's venv by `make setup`
        venv = ROOT.parent / ".venv" / "bin" / "python"
        print(f"calibrate.py: error: Python module {name!r} is missing for {sys.executable}; "
              f"run 'make setup' and use {venv}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_run())
