"""Simulate a calibration campaign in a courtyard (like Figure 3 of Glennie & Lichti 2010) and write
real HDL-64E S2 captures of it.

Writes into --out: manifest.yaml (the field book: which pcap is which station/azimuth/tilt,
approximately, and the surveyed distance between the stations), scans/NAME.pcap (one per scan, UDP
port 2368), labels/NAME.npy (plane id per decoded return, in decode order), factory.xml (the
Velodyne db.xml the sensor "came with"), truth.yaml (the true Eq. (1) table with dist_scale) and
truth.json (true poses, planes, stations, configuration and seed). Deterministic for a --seed.

Presets (all the paper's network of 16 scans, ranges to ≈ 50 m): survey (the default, ≈ 4 M
returns), paper (≈ 1 M returns, the paper-size job of the benchmark) and small (≈ 85 k returns,
for tests). The surveyed baseline has σ 0.3 mm (--baseline-sigma): it fixes the scale, and every
mm of it adds ≈ 1.9 mm RMS to the point error over 2–100 m (≈ 4.3 mm at 100 m).
"""
from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
import time

from ..cli import UserError

HELP = "simulate a calibration site and write real HDL-64E S2 pcaps, labels and the truth"


def configure(parser) -> None:
    from ..simulation import DEFAULT_PRESET, PRESETS, STATION_LAYOUT
    parser.add_argument("--out", required=True, help="output directory (created)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--preset", choices=PRESETS, default=DEFAULT_PRESET,
                        help=f"network size (default {DEFAULT_PRESET}; see above)")
    parser.add_argument("--stations", type=int, metavar="N",
                        help=f"number of stations (2 … {len(STATION_LAYOUT)}, default 2)")
    parser.add_argument("--tilt", type=float, action="append", metavar="DEG",
                        help="tilt of the tilted scans; repeat for several (e.g. --tilt 30 "
                             "--tilt 90); level scans are always made (default 30)")
    parser.add_argument("--azimuth", type=float, action="append", metavar="DEG",
                        help="nominal azimuths; repeat (default 0 90 180 270)")
    parser.add_argument("--max-range", type=float, metavar="M", help="maximum range [m] (default 120)")
    parser.add_argument("--site-scale", type=float, metavar="K",
                        help="scale the courtyard horizontally (longer ranges), default 1")
    parser.add_argument("--revolutions", type=float,
                        help="head revolutions recorded per scan (survey and paper 4, small 1)")
    parser.add_argument("--packet-stride", type=int, metavar="N",
                        help="keep every N-th packet (survey 2, paper 8, small 24)")
    parser.add_argument("--range-sigma", type=float, metavar="M", help="range noise σ [m] (0.015)")
    parser.add_argument("--range-sigma-growth", type=float, metavar="P",
                        help="σ·max(1, cos 65°/cos α)^P beyond the knee (default 1, 0 = constant)")
    parser.add_argument("--encoder-sigma", type=float, metavar="DEG",
                        help="encoder angle noise σ [deg] (0.026)")
    parser.add_argument("--baseline-sigma", type=float, metavar="M",
                        help="σ of the measured distance between stations [m] (0.0003, a precise "
                             "total station); the scale of the calibration is only as good as "
                             "σ/distance")
    parser.add_argument("--factory", metavar="FILE",
                        help="factory table to start from (.yaml/.xml/.bcal; default the "
                             "HDL-64E S2.1 table 64e_s2.1-sztaki.yaml)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _positive(name, value, allow_zero=False):
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise UserError(f"{name} must be {'≥ 0' if allow_zero else '> 0'}, not {value}")


def build_config(args):
    """SimulationConfig from the preset and the command-line overrides."""
    import numpy as np
    from ..simulation import STATION_LAYOUT, SimulationConfig
    changes = {}
    if not 0 <= args.seed < 2 ** 63:
        raise UserError(f"--seed must be a non-negative integer, not {args.seed}")
    if args.stations is not None:
        if not 1 <= args.stations <= len(STATION_LAYOUT):
            raise UserError(f"--stations must be 1 … {len(STATION_LAYOUT)}, not {args.stations}")
        changes["station_count"] = args.stations
    if args.tilt:
        for t in args.tilt:
            if not -90.0 <= t <= 90.0:
                raise UserError(f"--tilt must be within ±90°, not {t}")
        changes["tilts_deg"] = tuple(sorted({0.0, *map(float, args.tilt)}))
    if args.azimuth:
        changes["azimuths_deg"] = tuple(float(a) % 360.0 for a in args.azimuth)
    for option, value, field, zero_ok in (
            ("--max-range", args.max_range, "max_range_m", False),
            ("--revolutions", args.revolutions, "revolutions", False),
            ("--range-sigma", args.range_sigma, "range_sigma_m", True),
            ("--range-sigma-growth", args.range_sigma_growth, "range_sigma_growth", True),
            ("--baseline-sigma", args.baseline_sigma, "baseline_sigma_m", False)):
        _positive(option, value, zero_ok)
        if value is not None:
            changes[field] = float(value)
    if args.encoder_sigma is not None:
        _positive("--encoder-sigma", args.encoder_sigma, True)
        changes["encoder_sigma_rad"] = float(np.deg2rad(args.encoder_sigma))
    if args.packet_stride is not None:
        if args.packet_stride < 1:
            raise UserError(f"--packet-stride must be ≥ 1, not {args.packet_stride}")
        changes["packet_stride"] = args.packet_stride
    if args.factory:
        if not pathlib.Path(args.factory).is_file():
            raise UserError(f"--factory {args.factory}: no such file")
        changes["factory_path"] = args.factory
    config = SimulationConfig.preset(args.preset, **changes)
    if args.site_scale is not None:
        _positive("--site-scale", args.site_scale)
        config = dataclasses.replace(config, site=dataclasses.replace(config.site, scale=args.site_scale))
    if config.max_range_m > 131.07:
        raise UserError(f"--max-range {config.max_range_m} m exceeds the 16-bit range field (131.07 m)")
    return config


def run(args) -> int:
    from .. import calfiles, simulation
    config = build_config(args)
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    say = (lambda message: None) if args.quiet else simulation.stderr_progress
    start = time.perf_counter()
    try:
        result = simulation.simulate_site(config, args.seed, progress=say)
    except calfiles.CalibrationFileError as error:
        raise UserError(f"factory table: {error}") from None
    simulated = time.perf_counter() - start
    try:
        simulation.write_campaign(result, out, preset=args.preset, progress=say)
    except OSError as error:
        raise UserError(f"cannot write into {out}: {error}") from None
    stale = sorted(set(p.name for p in (out / "scans").glob("*.pcap"))
                   - {pathlib.Path(s.info.pcap).name for s in result.scans})
    if stale:
        print(f"calibrate.py simulate: note: {out / 'scans'} also holds {len(stale)} pcaps of an "
              f"earlier run that manifest.yaml does not list (e.g. {stale[0]})", file=sys.stderr)
    say(f"simulated {len(result.observations)} returns in {simulated:.1f} s, wrote {out} in "
        f"{time.perf_counter() - start - simulated:.1f} s")
    return 0
