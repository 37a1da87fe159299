#!/usr/bin/env python3
"""Detection study of the calibration health monitor (issue 12) on simulated drives.

    tools/monitor_study.py OUT --trials 20 --seconds 62 [--build build]

Per case (one laser delta +0.03 deg, beta +0.05 deg, D +2 cm, s +0.2 %, common delta +0.1 deg; the same
at a third of the size; clean drives), per trial: a drive of --seconds (seed = trial, random
laser, the change at 2 s, random start on the loop), beamcal-monitor over it, and from its history:
the first window with the changed laser (or the common mode) stale, the first stale of any other
laser (a wrong laser), the states at the end. Writes OUT/study.json and prints the table.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "calibrator"))
from beamcal import drive  # noqa: E402

CASES = [("delta", 0.03), ("beta", 0.05), ("D", 0.02), ("s", 0.002), ("common_delta", 0.1)]


def trial(out: pathlib.Path, build: pathlib.Path, case: str, size: float, seed: int, seconds: float,
          change_s: float = 2.0) -> dict:
    rng = np.random.default_rng([seed, 99])
    laser = int(rng.integers(0, 64))
    if case == "clean":
        changes = ()
    elif case == "common_delta":
        changes = ((change_s, "all", "delta", size),)
    else:
        changes = ((change_s, [laser], case, size),)
    config = drive.DriveConfig(duration_s=seconds, v_max_m_s=float(rng.uniform(8, 20)),
                               start_arc_m=float(rng.uniform(0, 600)), changes=changes)
    folder = out / f"{case}_{size:g}_{seed}"
    drive.write_drive(drive.simulate_drive(config, seed=seed), folder)
    subprocess.run([str(build / "bin" / "beamcal-monitor"), str(folder / "drive.pcap"), "--table",
                    str(folder / "office.bcal"), "--history", str(folder / "history.csv"),
                    "--json", str(folder / "monitor.json"), "--quiet"], check=True)
    rows = list(csv.DictReader(open(folder / "history.csv")))
    t0 = float(rows[0]["time_s"]) - 1.0
    target = -1 if case == "common_delta" else (laser if case != "clean" else None)
    first_right, first_wrong, wrong = None, None, set()
    for r in rows:
        t = float(r["time_s"]) - t0
        if r["state"] != "stale":
            continue
        k = int(r["laser"])
        if k == target:
            first_right = t if first_right is None else first_right
        else:
            wrong.add(k)
            first_wrong = t if first_wrong is None else first_wrong
    final = {int(r["laser"]): r["state"] for r in rows if float(r["time_s"]) == float(rows[-1]["time_s"])}
    return {"case": case, "size": size, "seed": seed, "seconds": seconds, "laser": laser if case not in ("clean", "common_delta") else None,
            "detected_s": None if first_right is None else first_right - change_s,
            "wrong_stale_at_s": first_wrong, "wrong_lasers": sorted(wrong),
            "target_final": final.get(target) if target is not None else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=pathlib.Path)
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seconds", type=float, default=62.0)
    p.add_argument("--build", type=pathlib.Path, default=ROOT / "build")
    p.add_argument("--cases", default="all", help="comma list of delta,beta,D,s,common_delta,clean,third")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply every change size (1/3: the sizes that must not be stale)")
    p.add_argument("--from-log", type=pathlib.Path,
                   help="only print the table of the trial lines (JSON, one per line) a run printed")
    args = p.parse_args(argv)
    if args.from_log:
        results = [json.loads(line) for line in args.from_log.read_text().splitlines() if line.startswith("{")]
        plan = list(dict.fromkeys((r["case"], r["size"]) for r in results))
        table(plan, results, args.seconds)
        return 0
    wanted = set(args.cases.split(",")) if args.cases != "all" else None
    plan = []
    for case, size in CASES:
        size *= args.scale
        if wanted is None or case in wanted:
            plan.append((case, size))
        if wanted is None or "third" in wanted:
            plan.append((case, size / 3))
    if wanted is None or "clean" in wanted:
        plan.append(("clean", 0.0))
    results = []
    start = time.time()
    for case, size in plan:
        for seed in range(1, args.trials + 1):
            results.append(trial(args.out, args.build, case, size, seed, args.seconds))
            print(json.dumps(results[-1]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "study.json").write_text(json.dumps({"trials": results, "seconds": args.seconds,
                                                     "wall_s": time.time() - start}, indent=1))
    table(plan, results, args.seconds)
    return 0


def table(plan, results, seconds: float = 62.0) -> None:
    """Per case: detections (the right laser or the common mode stale within 60 s of the change),
    the median and largest delay, drives with another laser stale, and false stales per hour (every
    other laser that went stale, over the driving time of the case: seconds per trial)."""
    print(f"\n{'case':>14} {'size':>8} {'n':>3} {'right stale ≤60 s':>18} {'median delay':>12} {'max':>6} "
          f"{'any wrong laser stale':>22} {'false stales/h':>14}")
    for case, size in plan:
        rs = [r for r in results if r["case"] == case and r["size"] == size]
        ok = [r for r in rs if r["detected_s"] is not None and r["detected_s"] <= 60.0]
        delays = [r["detected_s"] for r in ok]
        wrong = [r for r in rs if r["wrong_lasers"]]
        hours = sum(r.get("seconds", seconds) for r in rs) / 3600.0
        per_hour = sum(len(r["wrong_lasers"]) for r in rs) / hours if hours else float("nan")
        print(f"{case:>14} {size:>8.4g} {len(rs):>3} {len(ok):>8}/{len(rs):<9} "
              f"{(np.median(delays) if delays else float('nan')):>12.1f} {(max(delays) if delays else float('nan')):>6.1f} "
              f"{len(wrong):>12}/{len(rs):<9} {per_hour:>14.0f}")


if __name__ == "__main__":
    sys.exit(main())
