"""``calibrate.py`` / ``python -m beamcal``: one sub-command per module in beamcal.commands.

Each command module defines ``HELP`` (one line), ``configure(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS = ("convert", "simulate", "run", "bench", "export", "batch", "simulate-drive")


class UserError(Exception):
    """A problem with the user's input: printed as one clear line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calibrate.py",
        description="beamcal: planar-feature self-calibration of a Velodyne HDL-64E S2 "
                    "(Glennie & Lichti 2010) and conversion of calibration tables.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"beamcal.commands.{name.replace('-', '_')}")
        command = sub.add_parser(name, help=module.HELP, description=module.__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
        module.configure(command)
        command.set_defaults(_run=module.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(message)s", stream=sys.stderr)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as error:
        print(f"calibrate.py {args.command}: error: {error}", file=sys.stderr)
        return 2
