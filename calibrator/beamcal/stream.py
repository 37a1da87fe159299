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
HEADER_BYTES = _SPEC["header_bytes"]
POINT_BYTES = _SPEC["point_bytes"]
FLAG_DUAL_RETURN = _SPEC["flag_dual_return"]
FLAG_END_OF_PACKET = _SPEC["flag_end_of_packet"]
_TYPES = {"u8": "u1", "u16": "<u2", "u32": "<u4", "u64": "<u8", "f32": "<f4", "char[4]": "S4"}
#: numpy dtype of one point; itemsize may be padded to point_bytes when a datagram says so
POINT_DTYPE = np.dtype({"names": [f["name"] for f in _SPEC["point"]],
                        "formats": [_TYPES[f["type"]] for f in _SPEC["point"]],
                        "offsets": [f["offset"] for f in _SPEC["point"]],
                        "itemsize": POINT_BYTES})
_HEADER = struct.Struct("<4sBBHIIQIHBB")
assert _HEADER.size == HEADER_BYTES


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


def decode_datagram(data: bytes) -> Datagram:
    """One datagram → header fields + structured point array. Raises StreamError."""
    if len(data) < HEADER_BYTES:
        raise StreamError(f"datagram of {len(data)} B is shorter than the {HEADER_BYTES} B header")
    (magic, major, minor, header_bytes, sequence, table_id, receive_ns, sensor_us,
     count, point_bytes, flags) = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise StreamError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if major != _SPEC["version_major"]:
        raise StreamError(f"unsupported stream version {major}.{minor}")
    if header_bytes < HEADER_BYTES or point_bytes < POINT_BYTES:
        raise StreamError(f"header_bytes {header_bytes} / point_bytes {point_bytes} too small")
    if len(data) < header_bytes + count * point_bytes:
        raise StreamError(f"datagram of {len(data)} B too short for {count} points of {point_bytes} B")
    dtype = np.dtype({"names": POINT_DTYPE.names,
                      "formats": [POINT_DTYPE.fields[n][0] for n in POINT_DTYPE.names],
                      "offsets": [POINT_DTYPE.fields[n][1] for n in POINT_DTYPE.names],
                      "itemsize": point_bytes})
    points = np.frombuffer(data, dtype=dtype, count=count, offset=header_bytes).copy()
    return Datagram((major, minor), sequence, table_id, receive_ns, sensor_us, flags, points)


def encode_datagram(points: np.ndarray, *, sequence: int = 0, table_id: int = 0,
                    receive_time_ns: int = 0, sensor_time_us: int = 0, flags: int = 0) -> bytes:
    """The inverse of decode_datagram (for tests and tools); points is a POINT_DTYPE-like array."""
    body = np.zeros(len(points), dtype=POINT_DTYPE)
    for name in POINT_DTYPE.names:
        body[name] = points[name]
    header = _HEADER.pack(MAGIC, _SPEC["version_major"], _SPEC["version_minor"], HEADER_BYTES,
                          sequence & 0xFFFFFFFF, table_id, receive_time_ns, sensor_time_us,
                          len(points), POINT_BYTES, flags)
    return header + body.tobytes()


def sequence_gaps(sequences) -> int:
    """Number of datagrams missing from a run of sequence numbers (wrapping at 2³²), in arrival order."""
    seq = np.asarray(sequences, dtype=np.uint64)
    if len(seq) < 2:
        return 0
    step = (seq[1:].astype(np.int64) - seq[:-1].astype(np.int64)) % (1 << 32)
    return int(np.sum(np.where((step > 0) & (step < (1 << 31)), step - 1, 0)))
