#!/usr/bin/env python3
"""Detection study of the calibration health monitor (issue 12) on simulated drives.

    tools/monitor_study.py OUT --trials 20 --seconds 62 [--build build] [--jobs 2] [--reuse]

Per case (one laser delta +0.03 deg, beta +0.05 deg, D +2 cm, s +0.2 %, common delta +0.1 deg; the same
at a third of the size; clean drives), per trial: a drive of --seconds (seed = trial, random
laser, the change at 2 s, random start on the loop), beamcal-monitor over it, and from its history:
the first window with the changed laser (or the common mode) stale, the first stale of any other
laser (a wrong laser), the states at the end. Writes OUT/study.json and prints the table.

Per seed the clean drive is simulated once and every one-laser case re-casts only the changed
laser's firings from it (drive.simulate_drive(base=...): the same pcap as a full simulation, at
~1/64 of the ray casting); --reuse keeps the drives already in OUT and only reruns the monitor
(a new monitor version on the same drives). Every history.csv has the per-window estimates and
sigmas of every laser: tools/monitor_study.py --arl OUT fits the false-alarm rate from them.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import csv
import dataclasses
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


def drive_config(case: str, size: float, seed: int, seconds: float, change_s: float = 2.0):
    """(the drive's configuration, the changed laser) of a trial."""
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
    return config, laser


def trial(out: pathlib.Path, build: pathlib.Path, case: str, size: float, seed: int, seconds: float,
          change_s: float = 2.0, base: dict | None = None, reuse: bool = False,
          monitor_args: tuple = (), simulate_only: bool = False) -> dict:
    """One trial; base: {"drive": the clean DriveResult of this seed or None} (filled on first
    use, shared by the cases of one seed)."""
    config, laser = drive_config(case, size, seed, seconds, change_s)
    folder = out / f"{case}_{size:g}_{seed}"
    if not (reuse and (folder / "truth.json").exists()):          # written last
        base = {} if base is None else base
        if case == "common_delta" and base.get("drive") is None:
            result = drive.simulate_drive(config, seed=seed)       # every laser changes: in full
        else:
            if base.get("drive") is None:
                base["drive"] = drive.simulate_drive(dataclasses.replace(config, changes=()), seed=seed)
            result = base["drive"] if case == "clean" else drive.simulate_drive(config, seed=seed, base=base["drive"])
        drive.write_drive(result, folder)
    if simulate_only:
        return {"case": case, "size": size, "seed": seed, "simulated": str(folder)}
    subprocess.run([str(build / "bin" / "beamcal-monitor"), str(folder / "drive.pcap"), "--table",
                    str(folder / "office.bcal"), "--history", str(folder / "history.csv"),
                    "--json", str(folder / "monitor.json"), "--quiet", *monitor_args], check=True)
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
    p.add_argument("--first-seed", type=int, default=1, help="seeds first-seed .. first-seed + trials - 1")
    p.add_argument("--jobs", type=int, default=1, help="seeds run in parallel (processes)")
    p.add_argument("--reuse", action="store_true", help="keep the drives already in OUT (rerun the monitor only)")
    p.add_argument("--simulate-only", action="store_true", help="write the drives, run no monitor")
    p.add_argument("--monitor-args", default="", help="extra beamcal-monitor options (one string)")
    p.add_argument("--from-log", type=pathlib.Path,
                   help="only print the table of the trial lines (JSON, one per line) a run printed")
    p.add_argument("--arl", action="store_true",
                   help="only fit the false-alarm rate from OUT's clean drives (peaks over threshold)")
    args = p.parse_args(argv)
    if args.arl:
        print(json.dumps(false_alarm_fit(args.out), indent=1))
        return 0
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
    work = dict(out=args.out, build=args.build, plan=plan, seconds=args.seconds, reuse=args.reuse,
                monitor_args=tuple(args.monitor_args.split()), simulate_only=args.simulate_only)
    seeds = range(args.first_seed, args.first_seed + args.trials)
    if args.jobs > 1:
        with concurrent.futures.ProcessPoolExecutor(args.jobs) as pool:
            for rs in pool.map(run_seed, seeds, [work] * len(seeds)):
                results += rs
    else:
        for seed in seeds:
            results += run_seed(seed, work)
    results.sort(key=lambda r: ([c for c, _ in plan].index(r["case"]), r["seed"]))
    if args.simulate_only:
        print(f"simulated {len(results)} drives in {time.time() - start:.0f} s")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "study.json").write_text(json.dumps({"trials": results, "seconds": args.seconds,
                                                     "wall_s": time.time() - start}, indent=1))
    table(plan, results, args.seconds)
    return 0


def _series_peaks(series: list) -> list:
    """The peak of every excursion of a statistic above 0 (from 0 back to 0, or to the end)."""
    peaks, peak = [], 0.0
    for v in series + [0.0]:
        if v > 0:
            peak = max(peak, v)
        elif peak > 0:
            peaks.append(peak)
            peak = 0.0
    return peaks


def excursion_peaks(history: pathlib.Path, by_laser: dict | None = None) -> tuple:
    """(peaks, laser-windows, windows): per laser the peak of every excursion of its CUSUM
    statistic (the largest of its eight one-sided CUSUMs) above 0, from 0 back to 0 (or to the
    end of the drive), and how many laser-windows and windows were watched; by_laser (if given)
    collects each laser's peaks."""
    rows = list(csv.DictReader(open(history)))
    per_laser: dict = {}
    for r in rows:
        k = int(r["laser"])
        if k >= 0 and r["state"] != "no_data":
            per_laser.setdefault(k, []).append(float(r["statistic"]))
    peaks = []
    for k, series in per_laser.items():
        mine = _series_peaks(series)
        peaks.extend(mine)
        if by_laser is not None:
            by_laser.setdefault(k, []).extend(mine)
    windows = len({r["time_s"] for r in rows})
    return peaks, sum(len(v) for v in per_laser.values()), windows


def false_alarm_fit(out: pathlib.Path, h_stale: float = 18.0, u: float = 3.0) -> dict:
    """The false-alarm rate of the per-laser channel from the clean drives in OUT, by peaks over
    threshold: the excursions of every laser's CUSUM statistic are independent renewals (the CUSUM
    restarts at 0), so stale alarms are the excursions whose peak reaches h_stale; their rate is
    (excursions above u per hour) x P(peak >= h_stale | peak >= u), the tail probability from a
    generalised Pareto fit to the peaks above u (maximum likelihood, scipy.stats.genpareto), with
    a 90 % interval of the fitted tail from a parametric bootstrap. Per hour of driving: all the
    monitor's lasers together."""
    from scipy import stats
    peaks, laser_windows, windows, by_laser = [], 0, 0, {}
    drives = sorted(out.glob("clean_0_*/history.csv"))
    for h in drives:
        p, lw, w = excursion_peaks(h, by_laser)
        peaks += p
        laser_windows += lw
        windows += w
    peaks = np.array(peaks)
    hours = windows / 3600.0                          # 1 s windows
    above = peaks[peaks >= u] - u
    res = {"drives": len(drives), "hours": hours, "laser_windows": laser_windows,
           "excursions": int(len(peaks)), "above_u": int(len(above)), "u": u, "h_stale": h_stale,
           "stale_observed": int(np.count_nonzero(peaks >= h_stale)),
           "max_peak": float(peaks.max()) if len(peaks) else 0.0}
    if len(above) >= 10:
        c, _, scale = stats.genpareto.fit(above, floc=0.0)
        tail = float(stats.genpareto.sf(h_stale - u, c, 0.0, scale))
        rng = np.random.default_rng(12)
        boot = []
        for _ in range(200):
            sample = stats.genpareto.rvs(c, 0.0, scale, size=len(above), random_state=rng)
            cb, _, sb = stats.genpareto.fit(sample, floc=0.0)
            boot.append(stats.genpareto.sf(h_stale - u, cb, 0.0, sb))
        rate_u = len(above) / hours
        res.update({"gpd_shape": float(c), "gpd_scale": float(scale), "tail_p": tail,
                    "excursions_above_u_per_h": rate_u, "false_stales_per_h": rate_u * tail,
                    "false_stales_per_h_90": [rate_u * float(np.quantile(boot, 0.05)),
                                              rate_u * float(np.quantile(boot, 0.95))]})
        # The exponential tail (GPD shape 0): with the CUSUM steps clipped (3 per window) the
        # peaks sit on multiples of the clip (3, 6, 9, 12) and the free-shape fit can degenerate
        # (scale -> 0); the mean excess over u is then the estimate that uses them all
        mean_excess = float(np.mean(above))
        tail0 = float(np.exp(-(h_stale - u) / mean_excess))
        boot0 = [np.exp(-(h_stale - u) / rng.exponential(mean_excess, len(above)).mean()) for _ in range(2000)]
        res.update({"exp_mean_excess": mean_excess, "exp_tail_p": tail0,
                    "exp_false_stales_per_h": rate_u * tail0,
                    "exp_false_stales_per_h_90": [rate_u * float(np.quantile(boot0, 0.05)),
                                                  rate_u * float(np.quantile(boot0, 0.95))]})
    # Per laser (a pooled tail hides one laser driven by a bias: laser 9 at 564120a, 7.5 stales per
    # hour observed against 0.021 from the pooled fit): each laser's own exponential tail, the rate
    # the sum over lasers; a laser with fewer than 5 peaks above u takes the pooled mean excess
    per_laser = {}
    for k, ps in sorted(by_laser.items()):
        ps = np.array(ps)
        ab = ps[ps >= u] - u
        me = float(np.mean(ab)) if len(ab) >= 5 else res.get("exp_mean_excess", float("nan"))
        per_laser[int(k)] = {"excursions": int(len(ps)), "above_u": int(len(ab)), "max_peak": float(ps.max()) if len(ps) else 0.0,
                             "mean_excess": me, "stales_per_h": len(ab) / hours * float(np.exp(-(h_stale - u) / me)) if len(ab) and me > 0 else 0.0}
    res["per_laser_max_peak"] = {k: round(v["max_peak"], 2) for k, v in per_laser.items()}
    res["per_laser_false_stales_per_h"] = float(sum(v["stales_per_h"] for v in per_laser.values()))
    worst = sorted(per_laser.items(), key=lambda kv: -kv[1]["stales_per_h"])[:5]
    res["per_laser_worst"] = {k: v for k, v in worst}
    return res


def run_seed(seed: int, work: dict) -> list:
    """Every case of one seed (the clean drive simulated once, the cases re-cast from it)."""
    base = {}
    out = []
    for case, size in work["plan"]:
        out.append(trial(work["out"], work["build"], case, size, seed, work["seconds"], base=base,
                         reuse=work["reuse"], monitor_args=work["monitor_args"],
                         simulate_only=work["simulate_only"]))
        print(json.dumps(out[-1]), flush=True)
    return out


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
