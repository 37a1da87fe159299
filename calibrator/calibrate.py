#!/usr/bin/env python3
"""beamcal command line (thin layer over the beamcal package). Run with --help."""
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from beamcal.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
