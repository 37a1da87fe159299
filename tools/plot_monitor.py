#!/usr/bin/env python3
"""Plot the health monitor's estimates against time from beamcal-monitor --history.

    build/bin/beamcal-monitor drive.pcap --table T.bcal --history h.csv
    tools/plot_monitor.py h.csv --out monitor.png [--lasers 10,17] [--truth drive/truth.json]

Five panels: the per-window and smoothed estimates of delta, beta, D, s of the chosen lasers (default:
the four with the largest final statistic) and the common-mode delta, the CUSUM statistics with the
suspect/stale thresholds underneath; --truth marks the injected changes.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("history", type=pathlib.Path)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("monitor.png"))
    p.add_argument("--lasers", help="comma list (default: the four largest final statistics)")
    p.add_argument("--truth", type=pathlib.Path, help="truth.json of calibrate.py simulate-drive")
    p.add_argument("--h-suspect", type=float, default=12.0)
    p.add_argument("--h-stale", type=float, default=18.0)
    args = p.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(args.history)))
    if not rows:
        print(f"plot_monitor.py: {args.history}: no windows", file=sys.stderr)
        return 2
    t0 = float(rows[0]["time_s"]) - 1.0
    by = {}
    for r in rows:
        by.setdefault(int(r["laser"]), []).append(r)
    if args.lasers:
        lasers = [int(k) for k in args.lasers.split(",")]
    else:
        final = {k: float(v[-1]["statistic"]) for k, v in by.items() if k >= 0}
        lasers = sorted(final, key=final.get, reverse=True)[:4]
    fig, axes = plt.subplots(6, 1, figsize=(9, 14), sharex=True)
    cols = [("delta_deg", "δ [°]", 1.0), ("beta_deg", "β [°]", 1.0), ("D_m", "D [mm]", 1e3), ("s", "s [%]", 1e2)]
    for k in lasers:
        rs = by.get(k, [])
        t = np.array([float(r["time_s"]) - t0 for r in rs])
        for ax, (name, label, scale) in zip(axes[:4], cols):
            line, = ax.plot(t, [float(r[name]) * scale for r in rs], label=f"laser {k}")
            ax.plot(t, [float(r["window_" + name]) * scale for r in rs], ".", color=line.get_color(), alpha=0.4)
            ax.set_ylabel(label)
        axes[5].plot(t, [float(r["statistic"]) for r in rs], label=f"laser {k}")
    common = by.get(-1, [])
    tc = np.array([float(r["time_s"]) - t0 for r in common])
    axes[4].plot(tc, [float(r["delta_deg"]) for r in common], "k-", label="common δ (smoothed)")
    axes[4].plot(tc, [float(r["window_delta_deg"]) for r in common], "k.", alpha=0.4, label="per window")
    axes[4].set_ylabel("common δ [°]")
    axes[5].plot(tc, [float(r["statistic"]) for r in common], "k--", label="common")
    for h, style in ((args.h_suspect, ":"), (args.h_stale, "-")):
        axes[5].axhline(h, color="r", linestyle=style, linewidth=0.8)
    axes[5].set_yscale("symlog")
    axes[5].set_ylabel("CUSUM (log LR)")
    axes[5].set_xlabel("time [s]")
    if args.truth:
        for change in json.loads(args.truth.read_text()).get("changes", []):
            for ax in axes:
                ax.axvline(change["time_s"], color="0.5", linestyle="--", linewidth=0.8)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    axes[4].legend(fontsize=8)
    axes[5].legend(fontsize=8, ncol=5)
    fig.suptitle(f"beamcal-monitor: {args.history.name} (dots: per window; lines: smoothed)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
