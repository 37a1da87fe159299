#!/usr/bin/env python3
"""Throughput of velodyne-decoder (the pip package, 3.1) on raw HDL-64E S2 packets.

    tools/bench_velodyne_decoder.py --packets FILE.bin --calibration FILE.yaml [--seconds S]
                                    [--api scan|stream] [--serve]

FILE.bin: N concatenated 1206-byte payloads. Decodes the same packets repeatedly for S seconds
(after one warm-up pass) and prints a human line on stderr, then ONE JSON line on stdout (the
last line of the output): points_per_s, packets, seconds, velodyne_decoder_version, ...

--api scan (default): ScanDecoder.decode() on the whole packet list per pass, returning its
native 32-byte point structs (as_pcl_structs=True: no per-point copy into Python), i.e. its C++
decode + correction with the least Python overhead. --api stream: StreamDecoder.decode() per
packet, as a live application would call it (Python call overhead per packet included).
Range filtering is opened wide so that every non-zero return is a point, as in beamcal-bench.

--serve (beamcal-bench kernel): after the set-up and the warm-up pass, one JSON line
{"ready": true, ...}; then for every line "pass" on stdin one pass and one JSON line
{"rate": points/s, "points": n} (CPU time of the process); on "quit" or end of input the usual
summary lines. So the caller interleaves the passes with its own, round by round, under the
same load.
"""
import argparse
import importlib.metadata
import json
import pathlib
import sys
import time

import numpy as np

PACKET_BYTES = 1206


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--packets", required=True, type=pathlib.Path)
    parser.add_argument("--calibration", required=True, type=pathlib.Path, help="ROS YAML")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--api", choices=("scan", "stream"), default="scan")
    parser.add_argument("--serve", action="store_true", help="one pass per 'pass' line on stdin")
    args = parser.parse_args(argv)
    try:
        import velodyne_decoder as vd
    except ImportError as error:
        print(f"bench_velodyne_decoder: velodyne-decoder is not installed: {error}", file=sys.stderr)
        return 2
    try:
        data = args.packets.read_bytes()
    except OSError as error:
        print(f"bench_velodyne_decoder: {args.packets}: {error.strerror or error}", file=sys.stderr)
        return 2
    if not data or len(data) % PACKET_BYTES:
        print(f"bench_velodyne_decoder: {args.packets}: {len(data)} bytes is not a whole number of"
              f" {PACKET_BYTES}-byte packets", file=sys.stderr)
        return 2
    try:
        calibration = vd.Calibration.read(str(args.calibration))
    except Exception as error:      # its C++ reader raises RuntimeError / YAML errors
        print(f"bench_velodyne_decoder: {args.calibration}: {error}", file=sys.stderr)
        return 2
    payloads = np.frombuffer(data, dtype=np.uint8).reshape(-1, PACKET_BYTES)
    config = vd.Config(model=vd.Model.HDL64E_S2, calibration=calibration,
                       min_range=-1e6, max_range=1e6)
    stamp_step = 1.0 / 3472.17
    # an opaque C++ vector: no conversion of the Python list on every call
    packet_list = vd.PacketVector([vd.VelodynePacket(k * stamp_step, row) for k, row in enumerate(payloads)])

    if args.api == "scan":
        decoder = vd.ScanDecoder(config)

        def one_pass() -> int:
            _, cloud = decoder.decode(packet_list, as_pcl_structs=True)
            return len(cloud)
    else:
        rows = [row for row in payloads]

        def one_pass() -> int:
            decoder = vd.StreamDecoder(config)
            total = 0
            for k, row in enumerate(rows):
                result = decoder.decode(k * stamp_step, row, as_pcl_structs=True)
                if result is not None:
                    total += len(result[1])
            result = decoder.finish(as_pcl_structs=True)
            if result is not None:
                total += len(result[1])
            return total

    points_per_pass = one_pass()          # warm-up, and the point count
    # glibc gives the first few 12 MB clouds fresh mappings (page faults: half the rate) until
    # its mmap threshold adapts to them; the steady state is what a long run sees
    for _ in range(4):
        one_pass()
    version = importlib.metadata.version("velodyne-decoder")

    # the same statistic as beamcal-bench's own columns: the median pass in CPU time (of the
    # process, so any thread of its reader counts), not wall time, which a loaded machine inflates
    def timed_pass() -> float:
        cpu = time.process_time()
        points = one_pass()
        return points / max(time.process_time() - cpu, 1e-9)

    passes, rates = 0, []
    start = time.perf_counter()
    elapsed = 0.0
    if args.serve:
        print(json.dumps({"ready": True, "points_per_pass": points_per_pass,
                          "velodyne_decoder_version": version, "api": args.api}), flush=True)
        for line in sys.stdin:
            if line.strip() != "pass":
                break
            rates.append(timed_pass())
            passes += 1
            print(json.dumps({"rate": rates[-1], "points": points_per_pass}), flush=True)
        elapsed = time.perf_counter() - start
        if not rates:
            rates.append(timed_pass())
            passes += 1
    while not args.serve and (elapsed < args.seconds or passes == 0):
        rates.append(timed_pass())
        passes += 1
        elapsed = time.perf_counter() - start
    rate = float(np.median(rates))
    print(f"velodyne-decoder {version} ({args.api}): {len(payloads)} packets, {points_per_pass} points"
          f" per pass, {passes} passes in {elapsed:.2f} s: {rate / 1e6:.2f} Mpts/s"
          f" ({rate / 1333312:.1f}x the sensor rate)", file=sys.stderr, flush=True)
    print(json.dumps({"points_per_s": rate, "packets": int(len(payloads)), "seconds": elapsed,
                      "velodyne_decoder_version": version, "api": args.api, "passes": passes,
                      "points_per_pass": points_per_pass}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
