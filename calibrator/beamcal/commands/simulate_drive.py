"""Simulate a drive: an HDL-64E S2 on a vehicle driving a loop through a street scene (ground,
buildings, parked cars, poles, trees) at 0 … --v-max m/s with turns, written as a real sensor
pcap, with calibration changes injected at a chosen time (beamcal.drive).

Writes into --out: drive.pcap (1/--packet-stride of the packets in bursts of --packet-burst, UDP port 2368), office.bcal (the
table the monitor is given: the truth before any change), truth.yaml, truth.json (the changes and
the configuration).

    calibrate.py simulate-drive --out d --seconds 30 --change 10:17:delta:0.03
    calibrate.py simulate-drive --out d --change 5:all:delta:0.1      # common mode
    calibrate.py simulate-drive --out d --change 5:3,40:D:0.02        # several lasers

--change TIME:LASERS:PARAM:DELTA (repeatable): from TIME [s] on, the true PARAM (delta [deg],
beta [deg], D [m], s [relative, 0.002 = 0.2 %]) of LASERS (comma list, or all) is changed by DELTA.
"""
from __future__ import annotations

import sys

from ..cli import UserError

HELP = "simulate a drive (moving sensor, street scene) with injected calibration changes"


def _change(text: str):
    try:
        t, lasers, name, delta = text.split(":")
        lasers = "all" if lasers == "all" else [int(k) for k in lasers.split(",")]
        return float(t), lasers, name, float(delta)
    except ValueError as error:
        raise UserError(f"--change {text!r}: expected TIME:LASERS:PARAM:DELTA ({error})")


def configure(parser) -> None:
    import argparse
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--out", required=True, help="output directory (created)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--seconds", type=float, default=10.0, help="duration (default 10 s)")
    parser.add_argument("--v-max", type=float, default=15.0, help="top speed [m/s] (default 15)")
    parser.add_argument("--constant-speed", action="store_true", help="drive at --v-max throughout")
    parser.add_argument("--packet-stride", type=int, default=16,
                        help="write every n-th packet (default 16, the monitor's decimation)")
    parser.add_argument("--packet-burst", type=int, default=32,
                        help="in bursts of this many consecutive packets (default 32, the monitor's)")
    parser.add_argument("--start-arc", type=float, default=0.0, help="start position on the loop [m]")
    parser.add_argument("--change", action="append", default=[], metavar="T:LASERS:PARAM:DELTA",
                        help="inject a calibration change (see above); repeatable")


def run(args) -> int:
    from .. import drive
    changes = tuple(_change(c) for c in args.change)
    config = drive.DriveConfig(duration_s=args.seconds, v_max_m_s=args.v_max,
                               constant_speed=args.constant_speed, packet_stride=args.packet_stride,
                               packet_burst=args.packet_burst,
                               start_arc_m=args.start_arc, changes=changes)
    try:
        for c in changes:
            drive.normalise_change(c)
    except ValueError as error:
        raise UserError(str(error))
    result = drive.simulate_drive(config, seed=args.seed)
    paths = drive.write_drive(result, args.out)
    print(f"simulate-drive: {len(result.payloads)} packets, {result.returns} returns, "
          f"{len(changes)} change(s) → {paths['pcap']}, table {paths['table']}", file=sys.stderr)
    return 0
