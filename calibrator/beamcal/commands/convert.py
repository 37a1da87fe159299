"""Convert a calibration table between formats, chosen by extension:

  .xml         Velodyne db.xml (degrees, centimetres)
  .yaml, .yml  ROS YAML (radians, metres) plus beamcal's per-laser dist_scale and top-level model
  .bcal        beamcal binary table (protocol/calibration-table.md), loaded by the firmware

Examples:
  calibrate.py convert factory.xml factory.bcal
  calibrate.py convert table.bcal table.yaml --model eq1

Unit mistakes (a db.xml in metres, a YAML in degrees) are refused naming the field and laser.
"""
from __future__ import annotations

import os

from ..calfiles import EXTENSIONS, CalibrationFileError, read_calibration, write_calibration
from ..cli import UserError
from ..model import MODELS

HELP = "convert a calibration table: db.xml <-> ROS YAML <-> .bcal (by extension)"


def configure(parser) -> None:
    parser.add_argument("src", metavar="SRC", help="input table (.xml, .yaml/.yml or .bcal)")
    parser.add_argument("dst", metavar="DST", help="output table (.xml, .yaml/.yml or .bcal)")
    parser.add_argument("--model", choices=MODELS,
                        help="set the model of the output (default: that of SRC); "
                             "factory_two_point needs s = 1 for every laser")
    parser.add_argument("--label", help="label stored in the output (.bcal: at most 32 bytes)")


def run(args) -> int:
    for path, role in ((args.src, "input"), (args.dst, "output")):
        ext = os.path.splitext(path)[1].lower()
        if ext not in EXTENSIONS:
            raise UserError(f"{path}: unknown {role} extension {ext or '(none)'!r}; "
                            f"use one of {', '.join(EXTENSIONS)}")
    if not os.path.isfile(args.src):
        raise UserError(f"{args.src}: no such file")
    try:
        table = read_calibration(args.src)
    except CalibrationFileError as error:
        raise UserError(str(error)) from None
    changes = {}
    if args.model:
        changes["model"] = args.model
    if args.label is not None:
        changes["label"] = args.label
    if changes:
        table = table.copy(**changes)
    try:
        table_id = write_calibration(table, args.dst)
    except CalibrationFileError as error:
        raise UserError(str(error)) from None
    summary = (f"{args.src} -> {args.dst}: {table.laser_count} lasers, model {table.model}, "
               f"{int(table.two_point.sum())} with two-point terms, {int(table.disabled.sum())} disabled")
    if table_id is not None:
        summary += f", table id {table_id:08x}"
    print(summary)
    return 0
