"""Decoder of the corrected-point stream (protocol/point-stream.md): what beamcald forwards.

Layouts come from protocol_constants (generated from protocol/protocol.json); readers honour larger
header_bytes / point_bytes as the spec asks.
"""
from __future__ import annotations

import dataclasses
import struct

import numpy as np

from . import protocol_constants as pc

_SPEC = pc.POINT_STREAM
MAGIC = _SPEC["magic"].encode("ascii")
HEADER_BYTES = _SPEC["header_bytes"]           # 48 (1.1), what encode_datagram writes
MIN_HEADER_BYTES = _SPEC["min_header_bytes"]   # 32 (1.0), still read
POINT_BYTES = _SPEC["point_bytes"]
FLAG_DUAL_RETURN = _SPEC["flag_dual_return"]
FLAG_END_OF_PACKET = _SPEC["flag_end_of_packet"]
FLAG_GPS_STATUS_SHIFT = _SPEC["flag_gps_status_shift"]
FLAG_GPS_STATUS_MASK = _SPEC["flag_gps_status_mask"]
FLAG_TIME_JUMP = _SPEC["flag_time_jump"]
#: GPS status codes of flags bits 2-4 (1.1), by name
GPS_STATUS = {name: _SPEC[f"gps_status_{name}"] for name in ("unknown", "none", "pps", "nmea", "locked", "invalid")}
GPS_STATUS_NAME = {code: name for name, code in GPS_STATUS.items()}
_TYPES = {"u8": "u1", "u16": "<u2", "u32": "<u4", "u64": "<u8", "f32": "<f4", "char[4]": "S4"}
#: numpy dtype of one point; itemsize may be padded to point_bytes when a datagram says so
POINT_DTYPE = np.dtype({"names": [f["name"] for f in _SPEC["point"]],
                        "formats": [_TYPES[f["type"]] for f in _SPEC["point"]],
                        "offsets": [f["offset"] for f in _SPEC["point"]],
                        "itemsize": POINT_BYTES})
_HEADER = struct.Struct("<4sBBHIIQIHBB")      # the 1.0 part
_HEADER_1_1 = struct.Struct("<Q8x")          # sensor_time_ns at offset 32, 8 reserved bytes
assert _HEADER.size == MIN_HEADER_BYTES and _HEADER.size + _HEADER_1_1.size == HEADER_BYTES


class StreamError(ValueError):
    """A datagram that is not a valid corrected-point datagram (the reason is in the message)."""


@dataclasses.dataclass
class Datagram:
    version: tuple
    sequence: int
    table_id: int
    receive_time_ns: int
    sensor_time_us: int
    flags: int
    points: np.ndarray  # structured, POINT_DTYPE fields
    sensor_time_ns: int = 0  # 1.1: resolved sensor time (ns since the epoch); 0 in 1.0 or unresolved

    @property
    def gps_status(self) -> str:
        """'unknown', 'none', 'pps', 'nmea', 'locked' or 'invalid' (1.1; 'unknown' in 1.0)."""
        return GPS_STATUS_NAME.get((self.flags & FLAG_GPS_STATUS_MASK) >> FLAG_GPS_STATUS_SHIFT, "invalid")

    @property
    def time_jump(self) -> bool:
        return bool(self.flags & FLAG_TIME_JUMP)


def decode_datagram(data: bytes) -> Datagram:
    """One datagram → header fields + structured point array. Raises StreamError."""
    if len(data) < MIN_HEADER_BYTES:
        raise StreamError(f"datagram of {len(data)} B is shorter than the {MIN_HEADER_BYTES} B header")
    (magic, major, minor, header_bytes, sequence, table_id, receive_ns, sensor_us,
     count, point_bytes, flags) = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise StreamError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if major != _SPEC["version_major"]:
        raise StreamError(f"unsupported stream version {major}.{minor}")
    if header_bytes < MIN_HEADER_BYTES or point_bytes < POINT_BYTES or (minor >= 1 and header_bytes < HEADER_BYTES):
        raise StreamError(f"header_bytes {header_bytes} / point_bytes {point_bytes} too small for version {major}.{minor}")
    if len(data) < header_bytes + count * point_bytes:
        raise StreamError(f"datagram of {len(data)} B too short for {count} points of {point_bytes} B")
    dtype = np.dtype({"names": POINT_DTYPE.names,
                      "formats": [POINT_DTYPE.fields[n][0] for n in POINT_DTYPE.names],
                      "offsets": [POINT_DTYPE.fields[n][1] for n in POINT_DTYPE.names],
                      "itemsize": point_bytes})
    points = np.frombuffer(data, dtype=dtype, count=count, offset=header_bytes).copy()
    sensor_ns = 0
    if minor >= 1:
        (sensor_ns,) = _HEADER_1_1.unpack_from(data, MIN_HEADER_BYTES)
    else:
        flags &= FLAG_DUAL_RETURN | FLAG_END_OF_PACKET  # bits 2-7 reserved in 1.0
    return Datagram((major, minor), sequence, table_id, receive_ns, sensor_us, flags, points, sensor_ns)


def encode_datagram(points: np.ndarray, *, sequence: int = 0, table_id: int = 0,
                    receive_time_ns: int = 0, sensor_time_us: int = 0, flags: int = 0,
                    sensor_time_ns: int = 0) -> bytes:
    """The inverse of decode_datagram (for tests and tools); points is a POINT_DTYPE-like array."""
    body = np.zeros(len(points), dtype=POINT_DTYPE)
    for name in POINT_DTYPE.names:
        body[name] = points[name]
    header = _HEADER.pack(MAGIC, _SPEC["version_major"], _SPEC["version_minor"], HEADER_BYTES,
                          sequence & 0xFFFFFFFF, table_id, receive_time_ns, sensor_time_us,
                          len(points), POINT_BYTES, flags) + _HEADER_1_1.pack(sensor_time_ns)
    return header + body.tobytes()


def sequence_gaps(sequences) -> int:
    """Number of datagrams missing from a run of sequence numbers (wrapping at 2³²), in arrival order."""
    seq = np.asarray(sequences, dtype=np.uint64)
    if len(seq) < 2:
        return 0
    step = (seq[1:].astype(np.int64) - seq[:-1].astype(np.int64)) % (1 << 32)
    return int(np.sum(np.where((step > 0) & (step < (1 << 31)), step - 1, 0)))


# ----------------------------------------------------------------------------- receive and verify

HOUR_100NS = 3_600_000_000 * 10


def point_keys(datagrams) -> tuple:
    """Concatenated points of datagrams (structured) and their firing-time keys [0.1 µs past the
    hour] (sensor_time_us·10 + time_offset_100ns), which identify a return together with its laser."""
    if not datagrams:
        return np.zeros(0, POINT_DTYPE), np.zeros(0, np.int64)
    points = np.concatenate([np.asarray(d.points[list(POINT_DTYPE.names)]).astype(POINT_DTYPE) for d in datagrams])
    keys = np.concatenate([np.int64(d.sensor_time_us) * 10 + d.points["time_offset_100ns"].astype(np.int64)
                           for d in datagrams]) % HOUR_100NS
    return points, keys


def reference_points(table, pcap_path):
    """float64 reference points of every return of a sensor capture with a table, with the same
    keys as point_keys: (xyz (N, 3), laser (N,), key (N,))."""
    from . import model, packets, pcap
    decoded = packets.decode_packets(pcap.read_udp_payloads(pcap_path).payloads)
    keep, xyz = model.decoded_points(table, decoded)  # drops disabled lasers, as the firmware does
    key = (decoded.gps_timestamp_us[decoded.packet].astype(np.int64) * 10
           + np.round(np.asarray(decoded.time_offset_us) * 10).astype(np.int64)) % HOUR_100NS
    return xyz, decoded.laser[keep].astype(np.int64), key[keep]


def verify(datagrams, table, pcap_path, table_id=None, sample: int = 20000, seed: int = 0) -> dict:
    """Compare a received stream with the float64 reference of ``table`` on the input capture:
    counts, sequence gaps, table ids, and the 3-D difference of a sample of matched points."""
    xyz_ref, laser_ref, key_ref = reference_points(table, pcap_path)
    points, keys = point_keys(datagrams)
    seqs = [d.sequence for d in datagrams]
    ids = sorted({d.table_id for d in datagrams})
    out = {"datagrams": len(datagrams), "points_out": int(len(points)), "points_reference": int(len(key_ref)),
           "sequence_gaps": sequence_gaps(seqs), "table_ids": [f"0x{i:08x}" for i in ids]}
    if table_id is not None:
        out["table_id_ok"] = ids == [table_id]
    combined_ref = key_ref * 64 + laser_ref
    order = np.argsort(combined_ref, kind="stable")
    sorted_ref = combined_ref[order]
    combined = keys * 64 + points["laser_id"].astype(np.int64)
    rng = np.random.default_rng(seed)
    pick = np.arange(len(points)) if len(points) <= sample else np.sort(rng.choice(len(points), sample, replace=False))
    at = np.clip(np.searchsorted(sorted_ref, combined[pick]), 0, max(len(sorted_ref) - 1, 0))
    found = sorted_ref[at] == combined[pick] if len(sorted_ref) else np.zeros(len(pick), bool)
    got = np.stack([points["x_m"], points["y_m"], points["z_m"]], axis=1)[pick][found].astype(np.float64)
    ref = xyz_ref[order[at[found]]]
    diff = np.linalg.norm(got - ref, axis=1)
    out.update({"points_checked": int(np.count_nonzero(found)), "points_unmatched": int(np.count_nonzero(~found)),
                "max_diff_m": float(diff.max()) if len(diff) else float("nan"),
                "rms_diff_m": float(np.sqrt(np.mean(diff ** 2))) if len(diff) else float("nan"),
                "lost_points": int(len(key_ref) - len(points))})
    return out


def receive(host: str, port: int, idle_s: float = 2.0, max_s: float = 60.0, ready=None) -> list:
    """Receive datagrams on host:port until idle_s without traffic after the first one (or max_s)."""
    import socket
    import time
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        sock.bind((host, port))
        if ready:
            ready()
        out, start, last = [], time.monotonic(), None
        while True:
            now = time.monotonic()
            if now - start > max_s or (last is not None and now - last > idle_s):
                return out
            sock.settimeout(min(0.2, idle_s))
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            last = time.monotonic()
            try:
                out.append(decode_datagram(data))
            except StreamError:
                out.append(None)
    finally:
        sock.close()


def main(argv=None) -> int:
    """``python -m beamcal.stream sink|check``: the demo's receiver / offline checker; prints one JSON line."""
    import argparse
    import json
    import sys
    from . import table_io
    parser = argparse.ArgumentParser(prog="python -m beamcal.stream", description=main.__doc__)
    parser.add_argument("mode", choices=("sink", "check"))
    parser.add_argument("--listen", default="127.0.0.1:2369", help="sink: HOST:PORT to receive on")
    parser.add_argument("--stream-pcap", help="check: a pcap of the corrected stream (beamcald --out-pcap)")
    parser.add_argument("--table", required=True, help="the .bcal the daemon runs")
    parser.add_argument("--pcap", required=True, help="the sensor capture that was replayed")
    parser.add_argument("--idle", type=float, default=2.0)
    parser.add_argument("--max-seconds", type=float, default=60.0)
    parser.add_argument("--ready-file", help="sink: touch this file once bound")
    args = parser.parse_args(argv)
    with open(args.table, "rb") as handle:
        data = handle.read()
    table = table_io.table_from_bytes(data)
    table_id = table_io.table_id_of(data)
    if args.mode == "sink":
        host, _, port = args.listen.rpartition(":")
        ready = (lambda: open(args.ready_file, "w").close()) if args.ready_file else None
        datagrams = receive(host.strip("[]"), int(port), args.idle, args.max_seconds, ready)
    else:
        from . import pcap
        if not args.stream_pcap:
            parser.error("check needs --stream-pcap")
        datagrams = []
        for payload in pcap.read_udp_payloads(args.stream_pcap, port=None).payloads:
            try:
                datagrams.append(decode_datagram(payload))
            except StreamError:
                datagrams.append(None)
    bad = sum(d is None for d in datagrams)
    result = verify([d for d in datagrams if d is not None], table, args.pcap, table_id)
    result["malformed_datagrams"] = bad
    print(json.dumps(result), flush=True)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
