#!/usr/bin/env python3
"""Throughput of the Python binding (beamcal.fast) against the C kernel and velodyne-decoder on
the same packets in the same run, and peak memory streaming a large capture.

    tools/bench_binding.py [--rounds R] [--seconds S] [--big-capture-mb MB] [--build DIR]

Each of R rounds (default 3):
1. ``beamcal-bench kernel --keep DIR`` (the C kernel, factory table, decode + correct into a
   cache-resident buffer, median pass of thread CPU time; the first round also measures
   velodyne-decoder's Python API, tools/bench_velodyne_decoder.py, on its packets);
2. in this process, for S seconds, interleaved passes over the same packets and table: one pass
   of beamcal-bench kernel's own loop (``bcf_bench_pass`` in the extension: the same
   libbeamcal.a, every datagram into one cache-resident 384-point buffer), one of the binding's
   C call alone (bcf_correct_chunk into the chunk's columns: what writing the output to memory
   costs the kernel, without Python), then one pass of the binding from Python (Corrector.stream over the (N, 1206) array in chunks of --chunk-packets, default fast.DEFAULT_CHUNK_PACKETS) with the
   columns beamcal-bench computes (x y z intensity laser time_offset: the headline
   ``binding_mpts_per_s``), one with every kernel column (also azimuth, raw range, block), one
   with the derived ring / time / packet columns as well. Each pass is timed in thread CPU time
   (this process has one thread: its CPU time), the statistic of beamcal-bench.
The headline ratio ``binding_vs_c_kernel`` is the median over the rounds of each round's median
of pass-pair ratios (binding pass / the C pass just before it: the same load on both, which a
comparison against a subprocess run seconds earlier on a shared machine is not);
``binding_vs_beamcal_bench`` is the binding's median pass over beamcal-bench's (subprocess)
median pass, per round, and ``c_in_process_vs_beamcal_bench`` shows that the in-process C
pass measures what beamcal-bench does. Then a capture of --big-capture-mb (default 1024; 0
skips) made of those packets is streamed through Corrector.stream with every column (libpcap
reader included): throughput and the process's peak RSS. Last line: one JSON object with
binding_mpts_per_s, c_kernel_mpts_per_s (beamcal-bench's), velodyne_decoder_mpts_per_s, the
ratios, the load averages and peak RSS.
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


CHUNK_PACKETS = None        # --chunk-packets; None: the binding's default (fast.DEFAULT_CHUNK_PACKETS)


def binding_pass(corrector, payloads, columns=None, derived=False) -> float:
    """Points per thread-CPU second of one binding pass (Corrector.stream over the working set
    in chunks of CHUNK_PACKETS, as a user's loop gets them)."""
    from beamcal import fast
    chunk_packets = CHUNK_PACKETS or fast.DEFAULT_CHUNK_PACKETS
    points, begin = 0, time.thread_time()
    for chunk in corrector.stream(payloads, chunk_packets=chunk_packets, columns=columns):
        points += len(chunk)
        if derived:
            chunk.time_s, chunk.ring, chunk.packet
    spent = time.thread_time() - begin
    return points / spent if spent > 0 else float("nan")


def c_pass(corrector, data, count, checksum) -> float:
    """Points per thread-CPU second of one pass of beamcal-bench kernel's loop, in-process."""
    begin = time.thread_time()
    points = corrector._lib.bcf_bench_pass(corrector._kernel, data, count, checksum)
    spent = time.thread_time() - begin
    if points != count * 384:
        raise RuntimeError(f"bcf_bench_pass: {points} points of {count} packets (refused ones?)")
    return points / spent if spent > 0 else float("nan")


def chunk_call(corrector, payloads):
    """One pass of the binding's own C call (bcf_correct_chunk, the bench's columns, into the
    pool's chunk-sized columns) timed without the Python around it: the C kernel writing its
    output where the binding's chunk lives (6 MB per pass), the cost the L1 loop does not have."""
    from beamcal import fast
    ffi, lib = corrector._ffi, corrector._lib
    count = len(payloads)
    kernel_columns = fast._column_set(BENCH_COLUMNS)[0]
    columns, out = corrector._buffers().get(count * 384, kernel_columns)
    packets = np.empty(count, fast.PACKET_DTYPE)
    packets["capture_s"] = np.nan
    lengths = np.full(count, payloads.shape[1], np.uint32)
    data, lp = ffi.from_buffer("uint8_t[]", payloads), ffi.from_buffer("uint32_t[]", lengths)
    pp = ffi.from_buffer("bcf_packet[]", packets)
    counters, state = ffi.new("bc_correct_counters *"), ffi.new("bcf_time_state *")

    step = CHUNK_PACKETS or fast.DEFAULT_CHUNK_PACKETS
    stride = payloads.shape[1]

    def run() -> float:
        points, begin = 0, time.thread_time()
        for lo in range(0, count, step):             # the binding's chunks, into one set
            points += lib.bcf_correct_chunk(corrector._kernel, data + lo * stride, stride,
                                            lp + lo, min(step, count - lo), lo, out, counters,
                                            pp + lo, state)
        spent = time.thread_time() - begin
        return points / spent if spent > 0 else float("nan")
    return run, columns


def interleaved(corrector, payloads, seconds: float) -> dict:
    """Per-pass rates of the C loop and the three binding variants, interleaved for `seconds`
    (at least 7 passes each); medians, best passes and the median of per-pass ratios."""
    ffi = corrector._ffi
    data = ffi.from_buffer("uint8_t[]", payloads)
    checksum = ffi.new("double *")
    chunk, keep = chunk_call(corrector, payloads)      # keep: the pool's columns stay its own
    kinds = {"c": lambda: c_pass(corrector, data, len(payloads), checksum),
             "chunk": chunk,
             "binding": lambda: binding_pass(corrector, payloads, BENCH_COLUMNS),
             "all": lambda: binding_pass(corrector, payloads),
             "derived": lambda: binding_pass(corrector, payloads, derived=True)}
    for run in kinds.values():                                                  # warm-up
        run()
    rates = {k: [] for k in kinds}
    start = time.monotonic()
    while time.monotonic() - start < seconds or len(rates["c"]) < 7:
        for kind, run in kinds.items():
            rates[kind].append(run())
    out = {}
    c = np.asarray(rates["c"])
    for kind, values in rates.items():
        values = np.asarray(values)
        out[kind] = float(np.nanmedian(values))
        out[kind + "_best"] = float(np.nanmax(values))
        if kind != "c":
            out[kind + "_ratio"] = float(np.nanmedian(values / c))
    out["passes"] = len(c)
    return out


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
    parser.add_argument("--chunk-packets", type=int,
                        help="the binding's chunk size (default: fast.DEFAULT_CHUNK_PACKETS)")
    args = parser.parse_args(argv)
    global CHUNK_PACKETS
    CHUNK_PACKETS = args.chunk_packets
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
                if not hasattr(corrector._lib, "bcf_bench_pass"):
                    sys.exit("bench_binding: the extension predates bcf_bench_pass: run "
                             "`make build-python-ext` (tools/build_fast.py)")
                vd_rate = (c_json.get("velodyne_decoder_mpts_per_s") or 0) * 1e6 or None
                model, path = c_json["model"], c_json.get("path")
            row = interleaved(corrector, payloads, args.seconds)
            row.update(bench=c_json["mpts_per_s"] * 1e6, bench_best=c_json["best_pass_mpts_per_s"] * 1e6,
                       load=load_before, load_after=load())
            row["binding_vs_bench"] = row["binding"] / row["bench"]
            row.update(cloud=(c_json.get("cloud_mpts_per_s") or 0) * 1e6)
            row["c_vs_bench"] = row["c"] / row["bench"]
            rounds.append(row)
            print(f"round {r + 1}: beamcal-bench kernel ({model}, {path}) {row['bench'] / 1e6:.0f} "
                  f"Mpts/s; in this process, {row['passes']} interleaved passes each: C loop "
                  f"{row['c'] / 1e6:.0f} Mpts/s ({row['c_vs_bench'] * 100:.0f} % of beamcal-bench), "
                  f"C into the chunk's columns {row['chunk'] / 1e6:.0f} ({row['chunk_ratio'] * 100:.0f} %), "
                  f"binding, the same columns {row['binding'] / 1e6:.0f} Mpts/s "
                  f"({row['binding_ratio'] * 100:.0f} % of the C pass beside it; "
                  f"{row['binding_vs_bench'] * 100:.0f} % of beamcal-bench), every kernel column "
                  f"{row['all'] / 1e6:.0f} ({row['all_ratio'] * 100:.0f} %), with ring/time/"
                  f"packet {row['derived'] / 1e6:.0f} ({row['derived_ratio'] * 100:.0f} %); "
                  f"best passes {row['binding_best'] / 1e6:.0f} vs {row['c_best'] / 1e6:.0f}; "
                  f"beamcal-bench into one cloud {row['cloud'] / 1e6:.0f}; "
                  f"load {load_before} -> {row['load_after']}", file=sys.stderr)

        def median(key):
            return float(np.median([row[key] for row in rounds]))

        rate, c_rate = median("binding"), median("bench")
        print(f"median of {len(rounds)} rounds: beamcal-bench kernel {c_rate / 1e6:.0f} Mpts/s, C "
              f"loop in this process {median('c') / 1e6:.0f}, binding {rate / 1e6:.0f} Mpts/s "
              f"(pass-pair ratio per round "
              + ", ".join(f"{row['binding_ratio'] * 100:.0f}" for row in rounds)
              + " %; against beamcal-bench "
              + ", ".join(f"{row['binding_vs_bench'] * 100:.0f}" for row in rounds)
              + " %); every column "
              + ", ".join(f"{row['all_ratio'] * 100:.0f}" for row in rounds)
              + " %; velodyne-decoder "
              + (f"{vd_rate / 1e6:.1f} Mpts/s (binding {rate / vd_rate:.1f} x, every column "
                 f"{median('all') / vd_rate:.1f} x)" if vd_rate else "not measured"), file=sys.stderr)
        result = {"binding_mpts_per_s": round(rate / 1e6, 1),
                  "binding_columns": list(BENCH_COLUMNS),
                  "binding_all_columns_mpts_per_s": round(median("all") / 1e6, 1),
                  "binding_with_derived_columns_mpts_per_s": round(median("derived") / 1e6, 1),
                  "c_kernel_mpts_per_s": round(c_rate / 1e6, 1),
                  "c_kernel_measure": "beamcal-bench kernel mpts_per_s (median pass, thread CPU)",
                  "c_kernel_in_process_mpts_per_s": round(median("c") / 1e6, 1),
                  "c_in_process_vs_beamcal_bench": round(median("c_vs_bench"), 3),
                  "c_into_chunk_columns_mpts_per_s": round(median("chunk") / 1e6, 1),
                  "c_into_chunk_columns_vs_c_kernel": round(median("chunk_ratio"), 3),
                  "beamcal_bench_cloud_mpts_per_s": round(median("cloud") / 1e6, 1) or None,
                  "binding_vs_c_into_chunk_columns": round(median("binding") / median("chunk"), 3),
                  "binding_vs_beamcal_bench_cloud":
                      round(rate / median("cloud"), 3) if median("cloud") else None,
                  "velodyne_decoder_mpts_per_s": round(vd_rate / 1e6, 2) if vd_rate else None,
                  "binding_vs_c_kernel": round(median("binding_ratio"), 3),
                  "binding_vs_c_kernel_per_round": [round(row["binding_ratio"], 3) for row in rounds],
                  "binding_vs_c_kernel_min": round(min(row["binding_ratio"] for row in rounds), 3),
                  "binding_vs_c_kernel_measure": "median of per-pass ratios, binding pass / the "
                                                 "in-process C pass before it (thread CPU time)",
                  "binding_vs_beamcal_bench": round(median("binding_vs_bench"), 3),
                  "binding_vs_beamcal_bench_per_round":
                      [round(row["binding_vs_bench"], 3) for row in rounds],
                  "binding_best_pass_mpts_per_s": round(median("binding_best") / 1e6, 1),
                  "c_kernel_best_pass_mpts_per_s": round(median("bench_best") / 1e6, 1),
                  "binding_all_columns_vs_c_kernel": round(median("all_ratio"), 3),
                  "binding_with_derived_vs_c_kernel": round(median("derived_ratio"), 3),
                  "binding_vs_velodyne_decoder": round(rate / vd_rate, 1) if vd_rate else None,
                  "binding_all_columns_vs_velodyne_decoder":
                      round(median("all") / vd_rate, 1) if vd_rate else None,
                  "rounds": len(rounds), "load_per_round": [row["load"] for row in rounds],
                  "passes_per_round": [row["passes"] for row in rounds],
                  "kernel_path": path, "packets": len(payloads), "seconds": args.seconds,
                  "chunk_packets": CHUNK_PACKETS or fast.DEFAULT_CHUNK_PACKETS}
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
