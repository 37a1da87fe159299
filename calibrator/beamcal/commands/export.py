"""Correct a drive with a calibration table and write it where downstream tools read it.

    calibrate.py export DRIVE.pcap --table T.bcal --format F --out OUT

F: rosbag2 (a ROS 2 bag directory, one sensor_msgs/PointCloud2 per revolution, fields x y z
intensity ring time with PCL's padded layout), mcap (the same messages in one MCAP file, opens in
Foxglove), las / laz (LAS 1.4 point format 6: GpsTime, return number, point source id = revolution),
pcd (binary), parquet (every column). Corrected by the firmware kernel (beamcal.fast), exactly as
beamcal-correct; revolutions are cut at --cut-deg. Progress on stderr; a summary (counts of every
drop, time span, table id) on stdout as JSON with --summary-json. OUT appears atomically; bad input
(not a capture, no HDL-64E S2 data, a refused table) exits 2 with the reason.
"""
from __future__ import annotations

import json
import pathlib
import sys

from ..cli import UserError

HELP = "correct a capture and export it: rosbag2, mcap, las, laz, pcd or parquet"


def add_export_options(parser) -> None:
    from ..exports import ExportOptions
    d = ExportOptions()
    parser.add_argument("--table", required=True, metavar="T.bcal", help="calibration table (.bcal)")
    parser.add_argument("--cut-deg", type=float, default=d.cut_cdeg / 100, metavar="DEG",
                        help="encoder angle where a revolution ends (default 0: the azimuth wrap)")
    parser.add_argument("--frame-id", default=d.frame_id, help=f"PointCloud2 frame id (default {d.frame_id})")
    parser.add_argument("--topic", default=d.topic, help=f"ROS topic (default {d.topic})")
    parser.add_argument("--organized", action="store_true",
                        help="PointCloud2 / PCD as 64 × N (ring × firing) with NaN for no return")
    parser.add_argument("--file-source-id", type=int, default=d.file_source_id, metavar="N",
                        help="LAS header file source id (default 0)")
    parser.add_argument("--max-gap", type=float, default=d.max_gap_s, metavar="S",
                        help=f"a time gap longer than this ends a revolution (default {d.max_gap_s})")
    parser.add_argument("--azimuth", choices=("interpolated", "rounded"), default=d.azimuth,
                        help="firing angle: interpolated (default, as beamcal-correct) or rounded "
                             "to 0.01 deg as velodyne-decoder 3.1 (beamcal-correct --azimuth rounded)")


def options_from(args):
    from ..exports import ExportOptions
    if not 0 <= args.cut_deg < 360:
        raise UserError(f"--cut-deg must be in [0, 360), not {args.cut_deg}")
    if not 0 <= args.file_source_id <= 65535:
        raise UserError(f"--file-source-id must be 0 … 65535, not {args.file_source_id}")
    if not args.max_gap > 0:
        raise UserError(f"--max-gap must be > 0, not {args.max_gap}")
    return ExportOptions(frame_id=args.frame_id, topic=args.topic, cut_cdeg=args.cut_deg * 100,
                         organized=args.organized, file_source_id=args.file_source_id,
                         max_gap_s=args.max_gap, azimuth=args.azimuth)


def load_corrector(path, azimuth="interpolated"):
    from ..fast import Corrector, FastError
    try:
        return Corrector(path, azimuth=azimuth)
    except ImportError as error:
        raise UserError(str(error)) from None
    except FastError as error:
        raise UserError(str(error)) from None


def configure(parser) -> None:
    from ..exports import FORMAT_NAMES
    parser.add_argument("capture", metavar="DRIVE.pcap", help="pcap or pcapng capture of the sensor")
    parser.add_argument("--format", required=True, choices=FORMAT_NAMES)
    parser.add_argument("--out", required=True, metavar="OUT", help="output file (rosbag2: directory)")
    add_export_options(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--summary-json", metavar="FILE", help="write the summary as JSON ('-': stdout)")


def run(args) -> int:
    from ..exports import ExportError, export_capture
    from ..fast import FastError
    options = options_from(args)
    corrector = load_corrector(args.table, options.azimuth)
    if not pathlib.Path(args.capture).is_file():
        raise UserError(f"{args.capture}: no such file")
    try:
        summary = export_capture(args.capture, corrector, args.format, args.out, options,
                                 progress=not args.quiet)
    except (FastError, ExportError) as error:
        raise UserError(str(error)) from None
    drops = summary["drops"]
    malformed = sum(drops["malformed_packets"].values())
    print(f"{args.capture} -> {args.out} ({args.format}): {summary['scans']} scans "
          f"({summary['complete_scans']} complete), {summary['points']} points from "
          f"{summary['packets']} packets; dropped: {drops['no_return']} no-return, "
          f"{drops['dual_duplicate']} dual duplicates, {drops['disabled_laser']} of disabled lasers, "
          f"{malformed} malformed packets; table {summary['table_id']}; "
          f"{summary['output_bytes'] / 1e6:.1f} MB in {summary['elapsed_s']:.1f} s",
          file=sys.stderr if args.summary_json == "-" else sys.stdout)
    for warning in summary["warnings"]:
        print(f"calibrate.py export: warning: {warning}", file=sys.stderr)
    if args.summary_json:
        text = json.dumps(summary, indent=1)
        if args.summary_json == "-":
            print(text)
        else:
            pathlib.Path(args.summary_json).write_text(text + "\n")
    return 0
