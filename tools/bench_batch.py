#!/usr/bin/env python3
"""Batch benchmark and fault drill for `calibrate.py batch` on this machine.

    tools/bench_batch.py [--files 8] [--revolutions 40] [--format laz] [--big-revolutions 300]
                         [--keep DIR]

1. Speed-up: the same N synthetic drives (and one corrupt capture, which every batch must report
   and skip: exit status 1, the others done) exported with --workers 1 and --workers 2 (fresh
   output directories), wall time of each and the ratio.
2. A worker killed mid-batch: a 2-worker batch is started, one worker process (a grandchild of
   this script, by its pid) is killed with SIGKILL once the first file is finished; the batch
   must still finish every file (Dask retries the lost task), the files finished before the kill
   untouched.
3. The batch itself killed mid-run (SIGKILL of the calibrate.py process group this script
   started), then re-run: the re-run exports only the files without their JSON.
4. One large drive (--big-revolutions) alone: one task (--split-mb 0, --workers 1) against four
   pieces on two workers (--split-mb a quarter of its size): the speed-up within one file, and the
   two outputs compared point for point (rosbag2 / mcap: message for message).
   ``--large-only rosbag2,mcap,pcd`` runs only this step, for each format given.
Last line: JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "calibrator"))
sys.path.insert(0, str(ROOT / "tests" / "python"))
TABLE = ROOT / "protocol" / "vectors" / "tables" / "factory_sztaki.bcal"


def batch_command(drives, out, fmt, workers, *extra):
    return [sys.executable, str(ROOT / "calibrator" / "calibrate.py"), "batch", str(drives),
            "--table", str(TABLE), "--format", fmt, "--out", str(out), "--workers", str(workers),
            *extra]


def run_batch(drives, out, fmt, workers, *extra) -> tuple:
    start = time.monotonic()
    result = subprocess.run(batch_command(drives, out, fmt, workers, *extra), capture_output=True,
                            text=True)
    return time.monotonic() - start, result


def summary_line(result) -> str:
    lines = [line for line in result.stderr.splitlines() if " exported, " in line]
    return lines[-1] if lines else result.stderr.strip()[-300:]


def corrupt_reported(result) -> bool:
    """Exit 1 with the corrupt capture (and nothing else) reported as failed."""
    failed = [line for line in result.stderr.splitlines() if line.startswith("FAILED ")]
    return result.returncode == 1 and len(failed) == 1 and "corrupt.pcap" in failed[0]


def finished(out: pathlib.Path) -> dict:
    return {p.stem: p.stat().st_mtime_ns for p in out.glob("*.json") if not p.name.startswith("_")}


def descendants(pid: int) -> list:
    import psutil
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _same_points(a: pathlib.Path, b: pathlib.Path) -> bool:
    if a.suffix in (".las", ".laz"):
        import laspy
        import numpy as np
        return bool(np.array_equal(laspy.read(a).points.array, laspy.read(b).points.array))
    if a.suffix == ".parquet":
        import pyarrow.parquet as pq
        return pq.read_table(a).equals(pq.read_table(b))
    if a.suffix == ".rosbag2" or a.is_dir():
        from rosbags.rosbag2 import Reader

        def messages(path):
            with Reader(path) as reader:
                return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        return messages(a) == messages(b)
    if a.suffix == ".mcap":
        from mcap.reader import make_reader

        def messages(path):
            with open(path, "rb") as handle:
                return [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                        for _, ch, m in make_reader(handle).iter_messages()]
        return messages(a) == messages(b)
    return a.read_bytes() == b.read_bytes()


def large_file(folder: pathlib.Path, fmt: str, revolutions: float) -> dict:
    """One large drive: one task (--split-mb 0, 1 worker) against four pieces on two workers."""
    from downstream_data import synthetic_drive
    big = folder / "big"
    big.mkdir(exist_ok=True)
    if not (big / "long.pcap").exists():
        synthetic_drive(big / "long.pcap", revolutions=revolutions, seed=99)
    big_mb = (big / "long.pcap").stat().st_size / 1e6
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    one_wall, one = run_batch(big, folder / f"big_one_{fmt}", fmt, 1, "--split-mb", "0")
    split_mb = f"{big_mb / 4 + 0.01:.2f}"
    pieces_wall, pieces = run_batch(big, folder / f"big_pieces_{fmt}", fmt, 2, "--split-mb", split_mb)
    if one.returncode or pieces.returncode:
        print(one.stderr[-1000:] + pieces.stderr[-1000:], file=sys.stderr)
        raise SystemExit(1)
    a = json.loads((folder / f"big_one_{fmt}" / "long.json").read_text())
    b = json.loads((folder / f"big_pieces_{fmt}" / "long.json").read_text())
    same = _same_points(folder / f"big_one_{fmt}" / a["output"], folder / f"big_pieces_{fmt}" / b["output"])
    print(f"{fmt}: one {big_mb:.0f} MB drive ({a['points'] / 1e6:.1f} M points): one task "
          f"{one_wall:.1f} s, {b.get('pieces')} pieces on 2 workers {pieces_wall:.1f} s (merge "
          f"{b.get('merge_s')} s): {one_wall / pieces_wall:.2f} x; same points: {same}; load "
          f"before {load}", file=sys.stderr)
    return {"format": fmt, "mb": round(big_mb), "points": a["points"], "pieces": b.get("pieces"),
            "one_task_s": round(one_wall, 1), "pieces_2_workers_s": round(pieces_wall, 1),
            "speedup": round(one_wall / pieces_wall, 2), "merge_s": b.get("merge_s"),
            "same_points": same, "counts_equal": a["points"] == b["points"]
            and a["drops"] == b["drops"], "load_before": load}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=8)
    parser.add_argument("--revolutions", type=float, default=40)
    parser.add_argument("--format", default="laz")
    parser.add_argument("--big-revolutions", type=float, default=300)
    parser.add_argument("--keep", metavar="DIR")
    parser.add_argument("--large-only", metavar="FORMATS",
                        help="only step 4, for each of these comma-separated formats")
    args = parser.parse_args(argv)
    from downstream_data import synthetic_drive
    report = {}
    with tempfile.TemporaryDirectory(prefix="bench_batch.") as tmp:
        folder = pathlib.Path(args.keep or tmp)
        if args.large_only:
            report["large_file"] = [large_file(folder, fmt, args.big_revolutions)
                                    for fmt in args.large_only.split(",")]
            print(json.dumps(report))
            return 0
        drives = folder / "drives"
        drives.mkdir(parents=True, exist_ok=True)
        for i in range(args.files):
            synthetic_drive(drives / f"drive{i:02d}.pcap", revolutions=args.revolutions, seed=i)
        size = sum(p.stat().st_size for p in drives.glob("*.pcap"))
        (drives / "corrupt.pcap").write_bytes(b"\xd4\xc3\xb2\xa1" + bytes(range(256)) * 64)
        print(f"{args.files} drives, {size / 1e6:.0f} MB, and corrupt.pcap; load "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", file=sys.stderr)
        walls, reported = {}, []
        for workers in (1, 2):
            wall, result = run_batch(drives, folder / f"out{workers}", args.format, workers)
            if not corrupt_reported(result):
                print(result.stderr[-2000:], file=sys.stderr)
                return 1
            reported.append(True)
            walls[workers] = wall
            print(f"--workers {workers}: {wall:.1f} s", file=sys.stderr)
        print(summary_line(result), file=sys.stderr)
        report["corrupt_capture_reported_and_skipped"] = all(reported)
        report["speedup_2_vs_1"] = round(walls[1] / walls[2], 2)
        report["wall_s"] = {str(k): round(v, 1) for k, v in walls.items()}
        print(f"speed-up 2 workers vs 1: {walls[1] / walls[2]:.2f} x", file=sys.stderr)

        # 2. a worker killed mid-batch
        out = folder / "out_kill_worker"
        process = subprocess.Popen(batch_command(drives, out, args.format, 2),
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True)
        while not finished(out) and process.poll() is None:
            time.sleep(0.05)
        before = finished(out)
        workers = [p for p in descendants(process.pid)
                   if any("spawn_main" in part or "multiprocessing" in part for part in p.cmdline())]
        victim = workers[-1].pid if workers else None
        if victim:
            os.kill(victim, signal.SIGKILL)
        _, err = process.communicate(timeout=1800)
        after = finished(out)
        kept = all(after.get(k) == v for k, v in before.items())
        report["worker_kill"] = {"killed_pid": victim, "finished_before_kill": len(before),
                                 "exit_status": process.returncode, "files_done": len(after),
                                 "finished_files_untouched": kept}
        print(f"worker {victim} killed after {len(before)} file(s): batch exit {process.returncode}, "
              f"{len(after)}/{args.files} done, earlier files untouched: {kept}", file=sys.stderr)

        # 3. the whole batch killed, then re-run
        out = folder / "out_kill_batch"
        process = subprocess.Popen(batch_command(drives, out, args.format, 2),
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   start_new_session=True)
        while len(finished(out)) < max(1, args.files // 3) and process.poll() is None:
            time.sleep(0.05)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        before = finished(out)
        wall, result = run_batch(drives, out, args.format, 2)
        summary = summary_line(result)
        after = finished(out)
        report["batch_kill"] = {"finished_before_kill": len(before), "rerun_exit": result.returncode,
                                "files_done": len(after), "rerun_summary": summary,
                                "finished_files_untouched": all(after.get(k) == v for k, v in before.items())}
        print(f"batch killed after {len(before)} file(s); re-run: {summary}", file=sys.stderr)

        # 4. one large drive: one task against pieces on two workers
        report["large_file"] = large_file(folder, args.format, args.big_revolutions)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
