"""Benchmark of the adjustment (time and peak memory per job size).

Runs tools/bench_adjustment.py of this repository (the benchmark lives there; this command only
locates it and passes the arguments through), e.g.

    calibrate.py bench                    # its default sizes
    calibrate.py bench -- --help          # its own options
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib

from ..cli import UserError

HELP = "benchmark the adjustment (delegates to tools/bench_adjustment.py)"


def configure(parser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER, metavar="ARGS",
                        help="arguments for tools/bench_adjustment.py (after --)")


def _tool_path() -> pathlib.Path:
    here = pathlib.Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "tools" / "bench_adjustment.py"
        if candidate.is_file():
            return candidate
    raise UserError("tools/bench_adjustment.py not found next to this checkout")


def load_tool():
    path = _tool_path()
    spec = importlib.util.spec_from_file_location("beamcal_bench_adjustment", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(args) -> int:
    module = load_tool()
    if not hasattr(module, "main"):
        raise UserError(f"{module.__file__} has no main(argv)")
    argv = list(args.args or [])
    if argv[:1] == ["--"]:
        argv = argv[1:]
    return int(module.main(argv) or 0)
