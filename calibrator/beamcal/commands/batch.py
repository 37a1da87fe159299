"""Correct and export many drives on Dask distributed (beamcal.exports.batch).

    calibrate.py batch DIR_OR_PCAPS... --table T.bcal --format F --out OUTDIR [--workers N]
        [--scheduler ADDR]

Writes OUTDIR/<pcap stem>.<ext> (rosbag2: a <stem>.rosbag2 directory) and OUTDIR/<pcap stem>.json
(packets, points, drops, time span, table id), atomically, one Dask task per file (a capture
above --split-mb: one task per piece, then one that joins them; a rosbag2 of pieces is a split
bag, one sqlite3 file per piece). A local
cluster by default (one worker process per core, or --workers N); --scheduler ADDR uses an
existing cluster (its workers must import beamcal). Files already done with the same table,
options and software are skipped (--force redoes them); a failing file is reported and the others go on.
Progress per file and a final table on stderr. Exit status 0 when every file is done, 1 if any
failed, 2 for bad input (no captures, bad table).
"""
from __future__ import annotations

import sys

from ..cli import UserError
from .export import add_export_options, options_from

HELP = "correct and export many captures on Dask (local cluster or --scheduler ADDR)"


def configure(parser) -> None:
    from ..exports import FORMAT_NAMES
    parser.add_argument("inputs", nargs="+", metavar="DIR_OR_PCAPS",
                        help="capture files, or directories searched for *.pcap / *.pcapng")
    parser.add_argument("--format", required=True, choices=FORMAT_NAMES)
    parser.add_argument("--out", required=True, metavar="OUTDIR", help="output directory (created)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="local cluster workers (default: one per core)")
    parser.add_argument("--scheduler", metavar="ADDR",
                        help="address of an existing Dask scheduler (e.g. tcp://10.0.0.5:8786)")
    parser.add_argument("--threads", action="store_true",
                        help="local cluster of threads in this process instead of worker processes")
    parser.add_argument("--force", action="store_true", help="redo files already done")
    parser.add_argument("--split-mb", type=float, default=1024, metavar="MB",
                        help="a capture larger than this is exported as pieces of about MB "
                             "each, one task per piece, then joined (rosbag2: a split bag of "
                             "one file per piece; default 1024; 0: one task per file)")
    add_export_options(parser)


def run(args) -> int:
    from ..exports.batch import BatchError, run_batch
    options = options_from(args)
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be ≥ 1, not {args.workers}")
    if args.split_mb < 0:
        raise UserError(f"--split-mb must be ≥ 0, not {args.split_mb}")
    if args.workers is not None and args.scheduler:
        raise UserError("--workers is for the local cluster; with --scheduler the cluster has its own")
    try:
        report = run_batch(args.inputs, args.table, args.format, args.out, options,
                           workers=args.workers, scheduler=args.scheduler,
                           processes=not args.threads, force=args.force,
                           split_bytes=int(args.split_mb * 1e6) if args.split_mb > 0 else None)
    except (BatchError, OSError) as error:
        raise UserError(str(error)) from None
    print(report.table(), file=sys.stderr)
    return 1 if report.failed else 0
