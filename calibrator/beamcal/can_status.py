"""Decode and encode the beamcald CAN status frames (protocol/can-status.md) with cantools and the DBC.

Operators: ``python -m beamcal.can_status --candump FILE`` prints every beamcal frame of a candump log
(``candump -l`` or the default ``candump`` format, ``-`` for stdin) with its checksum verdict;
``--listen IFACE`` does the same for live frames through python-can (SocketCAN). Exit status 1 when
a beamcal frame had a bad checksum or length, 2 for unusable input.

Library: :func:`decode_frame` turns (id, data) into a :class:`DecodedFrame`; :func:`encode_status`
is the reference encoder (same rounding and saturation as the C ``bc_can_encode_status``);
:class:`SnapshotAssembler` groups the four frames of one publish cycle (same rolling counter) into
one status dict with the field names of the C ``bc_can_status``.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import pathlib
import re
import sys
from typing import Iterable, Iterator, Optional

import cantools

DBC_PATH = pathlib.Path(os.environ.get(
    "BEAMCAL_DBC", pathlib.Path(__file__).resolve().parents[2] / "protocol" / "beamcal.dbc"))
STATES = ("starting", "running", "degraded", "error")
COUNTER_SIGNAL, CRC_SIGNAL = "counter", "crc"

# (message, signal) -> (bc_can_status field, divisor applied before the DBC scale)
SIGNAL_FIELDS = {
    ("BEAMCAL_STATUS", "table_id"): ("table_id", 1.0),
    ("BEAMCAL_STATUS", "state"): ("state", 1.0),
    ("BEAMCAL_STATUS", "reload_refused"): ("reload_refused", 1.0),
    ("BEAMCAL_STATUS", "uptime"): ("uptime_s", 1.0),
    ("BEAMCAL_RATES", "packet_rate"): ("packet_rate_hz", 1.0),
    ("BEAMCAL_RATES", "points_rate"): ("points_rate_per_s", 1000.0),
    ("BEAMCAL_RATES", "rpm"): ("rpm", 1.0),
    ("BEAMCAL_LOSS", "kernel_drops"): ("kernel_drops", 1.0),
    ("BEAMCAL_LOSS", "malformed_packets"): ("malformed_packets", 1.0),
    ("BEAMCAL_LOSS", "rotation_gaps"): ("rotation_gaps", 1.0),
    ("BEAMCAL_LOSS", "send_errors"): ("send_errors", 1.0),
    ("BEAMCAL_LATENCY", "latency_p50"): ("latency_p50_us", 1.0),
    ("BEAMCAL_LATENCY", "latency_p99"): ("latency_p99_us", 1.0),
    ("BEAMCAL_LATENCY", "gps_status"): ("gps_status", 1.0),
    ("BEAMCAL_LATENCY", "time_jumps"): ("time_jumps", 1.0),
}
INTEGER_FIELDS = {"table_id", "kernel_drops", "malformed_packets", "rotation_gaps", "send_errors", "time_jumps"}
GPS_STATUS = ("unknown", "none", "pps", "nmea", "locked", "invalid")


@functools.lru_cache(maxsize=None)
def database(path: str = str(DBC_PATH)):
    """The CAN database (cached)."""
    return cantools.database.load_file(path, strict=True)


#: sent by the calibration health monitor (firmware/monitor), not part of the daemon's status cycle
MONITOR_MESSAGES = ("BEAMCAL_MONITOR",)


def status_cycle_messages() -> list:
    """The messages of the daemon's publish cycle (bc_can_encode_status), in id order."""
    return sorted((m for m in database().messages if m.name not in MONITOR_MESSAGES),
                  key=lambda m: m.frame_id)


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check '123456789' = 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(frame_id: int, data: bytes) -> int:
    """The checksum of byte 7: CRC-8 over id low byte, id high byte, data bytes 0-6."""
    return crc8_sae_j1850(bytes([frame_id & 0xFF, (frame_id >> 8) & 0xFF]) + bytes(data[:7]))


def raw_value(value: float, scale: float, raw_max: int) -> int:
    """floor(value / scale + 0.5) clamped to 0..raw_max; NaN and negatives give 0 (as in C)."""
    value = float(value)
    if not value > 0.0:
        return 0
    scaled = value / scale + 0.5
    if not scaled < float(raw_max) + 1.0:
        return raw_max
    return min(int(scaled), raw_max)


def _field_raw(field: str, value, divisor: float, signal) -> int:
    raw_max = (1 << signal.length) - 1
    if field == "state":
        state = STATES.index(value) if isinstance(value, str) else int(value)
        return state if 0 <= state < len(STATES) else STATES.index("error")
    if field == "reload_refused":
        return 1 if value else 0
    if field == "gps_status":
        code = GPS_STATUS.index(value) if isinstance(value, str) else int(value)
        return code if 0 <= code < len(GPS_STATUS) else GPS_STATUS.index("invalid")
    if field in INTEGER_FIELDS:
        value = int(value)
        if value < 0:
            raise ValueError(f"{field} must not be negative, got {value}")
        return min(value, raw_max)
    return raw_value(float(value) / divisor, signal.scale, raw_max)


def encode_status(status: dict) -> list[tuple[int, bytes]]:
    """The frames of one publish cycle for a dict with the fields of the C bc_can_status
    (missing fields are 0, state defaults to 'starting'); returns [(frame_id, 8 bytes)] in id order."""
    counter = int(status.get("counter", 0)) & 0x0F
    frames = []
    for message in status_cycle_messages():
        raw = {COUNTER_SIGNAL: counter, CRC_SIGNAL: 0}
        for signal in message.signals:
            key = (message.name, signal.name)
            if key in SIGNAL_FIELDS:
                field, divisor = SIGNAL_FIELDS[key]
                raw[signal.name] = _field_raw(field, status.get(field, 0), divisor, signal)
        data = bytearray(message.encode(raw, scaling=False, strict=True))
        data[7] = frame_crc(message.frame_id, data)
        frames.append((message.frame_id, bytes(data)))
    return frames


@dataclasses.dataclass
class DecodedFrame:
    frame_id: int
    name: str
    data: bytes
    signals: dict                   # physical values in DBC units, state as its name
    counter: Optional[int] = None
    crc_ok: bool = False
    error: Optional[str] = None     # bad length or checksum, in words
    timestamp: Optional[float] = None
    channel: Optional[str] = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def describe(self) -> str:
        head = f"({self.timestamp:.6f}) " if self.timestamp is not None else ""
        head += f"{self.channel} " if self.channel else ""
        head += f"{self.name} 0x{self.frame_id:03X}"
        if self.error and not self.signals:
            return f"{head} ERROR {self.error}"
        message = database().get_message_by_frame_id(self.frame_id)
        parts = []
        for signal in message.signals:
            if signal.name in (COUNTER_SIGNAL, CRC_SIGNAL):
                continue
            value = self.signals[signal.name]
            if signal.name == "table_id":
                text = f"0x{int(value):08X}"
            elif isinstance(value, float):
                text = f"{value:.10g}"
            else:
                text = str(value)
            parts.append(f"{signal.name}={text}{' ' + signal.unit if signal.unit else ''}")
        verdict = "crc=ok" if self.crc_ok else f"crc=BAD ({self.error})"
        return f"{head} counter={self.counter} {verdict} " + " ".join(parts)

    def as_json(self) -> dict:
        return {"t": self.timestamp, "channel": self.channel, "id": self.frame_id, "name": self.name,
                "data": self.data.hex().upper(), "counter": self.counter, "crc_ok": self.crc_ok,
                "error": self.error, "signals": self.signals}


def is_beamcal_id(frame_id: int) -> bool:
    try:
        database().get_message_by_frame_id(frame_id)
    except KeyError:
        return False
    return True


def decode_frame(frame_id: int, data: bytes, timestamp: float = None,
                 channel: str = None) -> Optional[DecodedFrame]:
    """Decode one frame; None if frame_id is not a beamcal id. Checks DLC and checksum."""
    if not is_beamcal_id(frame_id):
        return None
    message = database().get_message_by_frame_id(frame_id)
    data = bytes(data)
    frame = DecodedFrame(frame_id, message.name, data, {}, timestamp=timestamp, channel=channel)
    if len(data) != message.length:
        frame.error = f"length {len(data)}, expected {message.length}"
        return frame
    values = message.decode(data, decode_choices=False, scaling=True)
    frame.counter = int(values.pop(COUNTER_SIGNAL))
    received = int(values.pop(CRC_SIGNAL))
    expected = frame_crc(frame_id, data)
    frame.crc_ok = received == expected
    if not frame.crc_ok:
        frame.error = f"checksum 0x{received:02X}, expected 0x{expected:02X}"
    if "state" in values:
        state = int(values["state"])
        values["state"] = STATES[state] if state < len(STATES) else f"reserved({state}) = error"
    if "reload_refused" in values:
        values["reload_refused"] = bool(values["reload_refused"])
    if "gps_status" in values:
        code = int(values["gps_status"])
        values["gps_status"] = GPS_STATUS[code] if code < len(GPS_STATUS) else f"reserved({code}) = invalid"
    frame.signals = values
    return frame


def to_status_fields(frame: DecodedFrame) -> dict:
    """The bc_can_status fields carried by one decoded frame, in the C struct's units."""
    out = {}
    for name, value in frame.signals.items():
        field, divisor = SIGNAL_FIELDS[(frame.name, name)]
        if field in INTEGER_FIELDS:
            value = int(value)
        elif field not in ("state", "reload_refused", "gps_status"):
            value = float(value) * divisor
        out[field] = value
    return out


class SnapshotAssembler:
    """Collects frames; yields one status dict per complete publish cycle (all frames with
    the same counter and a valid checksum), with 'counter' and 'frames' keys added."""

    def __init__(self):
        self._pending: dict = {}
        self._count = len(status_cycle_messages())

    def add(self, frame: DecodedFrame) -> Optional[dict]:
        if frame is None or not frame.ok or frame.name in MONITOR_MESSAGES:
            return None
        group = self._pending.setdefault(frame.counter, {})
        group[frame.frame_id] = frame
        if len(group) < self._count:
            return None
        del self._pending[frame.counter]
        status = {"counter": frame.counter, "frames": len(group)}
        for member in group.values():
            status.update(to_status_fields(member))
        return status


_LOG_LINE = re.compile(r"^\s*\((?P<t>[0-9.]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})#(?P<data>[0-9A-Fa-f]*)\s*$")
_PLAIN_LINE = re.compile(r"^\s*(?:\((?P<t>[0-9.]+)\)\s+)?(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})\s+"
                         r"\[(?P<dlc>\d)\]\s*(?P<data>(?:[0-9A-Fa-f]{2}\s*)*)$")


def parse_candump_line(line: str):
    """(timestamp or None, channel, frame_id, data) for a candump log or default-format line;
    None for a blank or comment line; ValueError naming the problem otherwise."""
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    match = _LOG_LINE.match(text)
    if match:
        hexdata = match["data"]
        if len(hexdata) % 2:
            raise ValueError(f"odd number of hex digits in data '{hexdata}'")
        data = bytes.fromhex(hexdata)
    else:
        match = _PLAIN_LINE.match(text)
        if not match:
            raise ValueError("not a candump line (expected '(t) can0 6B0#0102...' or 'can0 6B0 [8] 01 02 ...')")
        data = bytes.fromhex(match["data"].replace(" ", ""))
        if len(data) != int(match["dlc"]):
            raise ValueError(f"[{match['dlc']}] but {len(data)} data bytes")
    timestamp = float(match["t"]) if match["t"] else None
    return timestamp, match["ch"], int(match["id"], 16), data


def decode_candump(lines: Iterable[str], errors: list = None) -> Iterator[DecodedFrame]:
    """Decoded beamcal frames of a candump text; other ids are skipped; bad lines are appended
    to errors as 'line N: reason' (if a list is given)."""
    for number, line in enumerate(lines, 1):
        try:
            parsed = parse_candump_line(line)
        except ValueError as error:
            if errors is not None:
                errors.append(f"line {number}: {error}")
            continue
        if parsed is None:
            continue
        timestamp, channel, frame_id, data = parsed
        frame = decode_frame(frame_id, data, timestamp, channel)
        if frame is not None:
            yield frame


def _emit(frame: DecodedFrame, as_json: bool) -> None:
    print(json.dumps(frame.as_json()) if as_json else frame.describe(), flush=True)


def _listen(channel: str, interface: str, count: int, as_json: bool) -> int:
    import can  # python-can; only needed for live frames

    try:
        bus = can.Bus(channel=channel, interface=interface)
    except (OSError, can.CanError, ValueError) as error:
        print(f"can_status: error: cannot open {interface} interface '{channel}': {error}", file=sys.stderr)
        return 2
    bad = seen = 0
    try:
        while count <= 0 or seen < count:
            message = bus.recv(timeout=1.0)
            if message is None:
                continue
            frame = decode_frame(message.arbitration_id, message.data, message.timestamp, channel)
            if frame is None:
                continue
            seen += 1
            bad += 0 if frame.ok else 1
            _emit(frame, as_json)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 1 if bad else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m beamcal.can_status", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--candump", metavar="FILE", help="candump log to decode ('-' = stdin)")
    source.add_argument("--listen", metavar="IFACE", help="decode live frames from this channel")
    parser.add_argument("--interface", default="socketcan", help="python-can interface for --listen")
    parser.add_argument("--count", type=int, default=0, help="with --listen: stop after N beamcal frames")
    parser.add_argument("--json", action="store_true", help="one JSON object per frame")
    args = parser.parse_args(argv)
    if args.listen:
        return _listen(args.listen, args.interface, args.count, args.json)
    try:
        stream = sys.stdin if args.candump == "-" else open(args.candump, encoding="utf-8", errors="replace")
    except OSError as error:
        print(f"can_status: error: cannot read candump file '{args.candump}': {error.strerror}", file=sys.stderr)
        return 2
    errors: list = []
    frames = bad = 0
    with stream:
        for frame in decode_candump(stream, errors):
            frames += 1
            bad += 0 if frame.ok else 1
            _emit(frame, args.json)
    for error in errors[:20]:
        print(f"can_status: skipped {error}", file=sys.stderr)
    print(f"can_status: {frames} beamcal frames, {bad} with a bad checksum or length, "
          f"{len(errors)} unreadable lines", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
