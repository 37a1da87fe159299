#!/usr/bin/env python3
"""Throughput of the Python binding (beamcal.fast) against the C kernel and velodyne-decoder on
the same packets in the same run, and peak memory streaming a large capture.

    tools/bench_binding.py [--rounds R] [--seconds S] [--big-capture-mb MB] [--build DIR]

Each of R rounds (default 3) measures, back to back so the machine's load is the same:
1. ``beamcal-bench kernel --keep DIR`` (the C kernel, factory table, decode + correct into a
   cache-resident buffer, median pass of thread CPU time; the first round also measures
   velodyne-decoder's Python API, tools/bench_velodyne_decoder.py, on its packets);
2. the binding on the same packets and table from Python, the same statistic (median over passes
   of points / thread CPU time, one pass = Corrector.stream over the (N, 1206) array in one
   chunk): with the columns beamcal-bench computes (x y z intensity laser time_offset: the
   headline ``binding_mpts_per_s``), with every kernel column (also azimuth, raw range, block),
   and with the derived ring / time / packet columns as well.
Ratios are per round (same load); the JSON gives their median and minimum, and the ratio of
the best passes (the least disturbed ones) beside. Then a capture of
--big-capture-mb (default 1024; 0 skips) made of those packets is streamed through
Corrector.stream with every column (libpcap reader included): throughput and the process's peak
RSS. Last line: one JSON object with binding_mpts_per_s, c_kernel_mpts_per_s,
velodyne_decoder_mpts_per_s, the ratios, the load averages and peak RSS.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "calibrator"))


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"no JSON line in: {text[-500:]}")


BENCH_COLUMNS = ("x_m", "y_m", "z_m", "intensity", "laser", "time_offset_100ns")


def binding_rate(corrector, payloads, seconds: float, columns=None, derived=False) -> tuple:
    """(median, best) over passes of points per thread-CPU second; one chunk = the whole
    working set."""
    n = len(payloads)
    for chunk in corrector.stream(payloads, chunk_packets=n, columns=columns):       # warm-up
        pass
    rates, start = [], time.monotonic()
    while time.monotonic() - start < seconds or len(rates) < 5:
        points, begin = 0, time.thread_time()
        for chunk in corrector.stream(payloads, chunk_packets=n, columns=columns):
            points += len(chunk)
            if derived:
                chunk.time_s, chunk.ring, chunk.packet
        spent = time.thread_time() - begin
        if spent > 0:
            rates.append(points / spent)
    return float(np.median(rates)), float(np.max(rates))


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def big_capture(path: pathlib.Path, payloads: np.ndarray, megabytes: int) -> int:
    from beamcal import pcap
    block = path.with_suffix(".block.pcap")
    pcap.write_pcap(block, payloads)
    data = block.read_bytes()
    block.unlink()
    header, records = data[:24], data[24:]
    repeats = max(1, megabytes * (1 << 20) // len(records))
    with open(path, "wb") as handle:
        handle.write(header)
        for _ in range(repeats):
            handle.write(records)
    return repeats * len(payloads)


def c_kernel(build: pathlib.Path, packets: int, seconds: float, keep: pathlib.Path,
             velodyne_decoder: bool) -> dict:
    command = [str(build / "bin" / "beamcal-bench"), "kernel", "--packets", str(packets),
               "--seconds", str(seconds), "--keep", str(keep)]
    if not velodyne_decoder:
        command.append("--no-velodyne-decoder")
    return last_json(subprocess.run(command, capture_output=True, text=True, check=True).stdout)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--packets", type=int, default=1000)
    parser.add_argument("--big-capture-mb", type=int, default=1024)
    parser.add_argument("--build", default=str(ROOT / "build"))
    args = parser.parse_args(argv)
    from beamcal import calfiles, fast, table_io
    build = pathlib.Path(args.build)
    rounds = []
    with tempfile.TemporaryDirectory(prefix="bench_binding.") as tmp:
        tmp = pathlib.Path(tmp)
        corrector = vd_rate = None
        for r in range(args.rounds):
            load_before = load()
            c_json = c_kernel(build, args.packets, args.seconds, tmp, velodyne_decoder=r == 0)
            if corrector is None:
                table = calfiles.read_calibration(tmp / "calibration.yaml")
                table_io.write_table(table, tmp / "table.bcal")
                payloads = np.fromfile(tmp / "packets.bin", np.uint8).reshape(-1, 1206)
                corrector = fast.Corrector(tmp / "table.bcal")
                vd_rate = (c_json.get("velodyne_decoder_mpts_per_s") or 0) * 1e6 or None
                model, path = c_json["model"], c_json.get("path")
            row = {"c": c_json["mpts_per_s"] * 1e6, "c_best": c_json["best_pass_mpts_per_s"] * 1e6,
                   "load": load_before}
            row["binding"], row["binding_best"] = binding_rate(corrector, payloads, args.seconds,
                                                               BENCH_COLUMNS)
            row["all"], _ = binding_rate(corrector, payloads, args.seconds)
            row["derived"], _ = binding_rate(corrector, payloads, args.seconds, derived=True)
            rounds.append(row)
            print(f"round {r + 1}: C kernel (beamcal-bench, {model}, {path}) {row['c'] / 1e6:.0f} "
                  f"Mpts/s; binding, the same columns {row['binding'] / 1e6:.0f} Mpts/s "
                  f"({row['binding'] / row['c'] * 100:.0f} %), every kernel column "
                  f"{row['all'] / 1e6:.0f} ({row['all'] / row['c'] * 100:.0f} %), with ring/time/"
                  f"packet {row['derived'] / 1e6:.0f} ({row['derived'] / row['c'] * 100:.0f} %); "
                  f"best passes {row['binding_best'] / 1e6:.0f} vs {row['c_best'] / 1e6:.0f} "
                  f"({row['binding_best'] / row['c_best'] * 100:.0f} %); load {load_before}",
                  file=sys.stderr)

        def median(key):
            return float(np.median([row[key] for row in rounds]))

        def ratios(key, c="c"):
            return [row[key] / row[c] for row in rounds]

        rate, c_rate = median("binding"), median("c")
        print(f"median of {len(rounds)} rounds: C kernel {c_rate / 1e6:.0f} Mpts/s, binding "
              f"{rate / 1e6:.0f} Mpts/s (per-round ratio median "
              f"{np.median(ratios('binding')) * 100:.0f} %, min {min(ratios('binding')) * 100:.0f} %); "
              f"velodyne-decoder "
              + (f"{vd_rate / 1e6:.1f} Mpts/s (binding {rate / vd_rate:.1f} x, every column "
                 f"{median('all') / vd_rate:.1f} x)" if vd_rate else "not measured"), file=sys.stderr)
        result = {"binding_mpts_per_s": round(rate / 1e6, 1),
                  "binding_columns": list(BENCH_COLUMNS),
                  "binding_all_columns_mpts_per_s": round(median("all") / 1e6, 1),
                  "binding_with_derived_columns_mpts_per_s": round(median("derived") / 1e6, 1),
                  "c_kernel_mpts_per_s": round(c_rate / 1e6, 1),
                  "c_kernel_measure": "beamcal-bench kernel mpts_per_s (median pass)",
                  "velodyne_decoder_mpts_per_s": round(vd_rate / 1e6, 2) if vd_rate else None,
                  "binding_vs_c_kernel": round(float(np.median(ratios("binding"))), 3),
                  "binding_vs_c_kernel_min": round(min(ratios("binding")), 3),
                  "binding_best_pass_mpts_per_s": round(median("binding_best") / 1e6, 1),
                  "c_kernel_best_pass_mpts_per_s": round(median("c_best") / 1e6, 1),
                  "binding_vs_c_kernel_best_pass":
                      round(float(np.median(ratios("binding_best", "c_best"))), 3),
                  "binding_all_columns_vs_c_kernel": round(float(np.median(ratios("all"))), 3),
                  "binding_with_derived_vs_c_kernel": round(float(np.median(ratios("derived"))), 3),
                  "binding_vs_velodyne_decoder": round(rate / vd_rate, 1) if vd_rate else None,
                  "binding_all_columns_vs_velodyne_decoder":
                      round(median("all") / vd_rate, 1) if vd_rate else None,
                  "rounds": len(rounds), "load_per_round": [row["load"] for row in rounds],
                  "kernel_path": path, "packets": len(payloads), "seconds": args.seconds}
        if args.big_capture_mb > 0:
            path = tmp / "big.pcap"
            packets = big_capture(path, payloads, args.big_capture_mb)
            rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            start = time.monotonic()
            stream = corrector.stream(path)
            points = sum(len(chunk) for chunk in stream)
            wall = time.monotonic() - start
            peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            size_mb = path.stat().st_size / 1e6
            print(f"{size_mb:.0f} MB capture ({packets} packets): {points / 1e6:.1f} M points in "
                  f"{wall:.1f} s = {points / wall / 1e6:.1f} Mpts/s from the file; peak RSS "
                  f"{peak_mb:.0f} MB (before streaming {rss_before / 1024:.0f} MB); load {load()}",
                  file=sys.stderr)
            result.update(big_capture_mb=round(size_mb), big_capture_points=points,
                          big_capture_mpts_per_s=round(points / wall / 1e6, 1),
                          peak_rss_mb=round(peak_mb), rss_before_stream_mb=round(rss_before / 1024))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
