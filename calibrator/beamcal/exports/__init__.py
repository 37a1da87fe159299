"""Corrected captures in the formats downstream tools read, one revolution at a time.

    from beamcal.exports import export_capture, ExportOptions
    summary = export_capture("drive.pcap", "calibrated.bcal", "laz", "drive.laz")

Formats (FORMATS): rosbag2 (a ROS 2 bag directory, sqlite3, one sensor_msgs/PointCloud2 per
revolution), mcap (one file, ROS 2 PointCloud2 in CDR with its ros2msg schema: Foxglove opens
it), las / laz (LAS 1.4 point format 6), pcd (binary), parquet. Memory is bounded: points flow
chunk → revolution → writer. The output appears atomically (written under a hidden sibling
directory, renamed at the end); a failed export leaves nothing behind. ``summary`` counts
everything (packets, points, every drop by reason, scans, time span, table id).
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import pathlib
import shutil
import sys
import time
from typing import Optional

from ..fast import Corrector, FastError
from ..scans import DEFAULT_MAX_GAP_S, ScanAssembler

FORMAT_NAMES = ("rosbag2", "mcap", "las", "laz", "pcd", "parquet")
EXTENSIONS = {"rosbag2": "", "mcap": ".mcap", "las": ".las", "laz": ".laz", "pcd": ".pcd",
              "parquet": ".parquet"}
PCAP_RECORD_BYTES = 16 + 14 + 20 + 8 + 1206      # pcap record + Ethernet/IPv4/UDP + payload


class ExportError(ValueError):
    """An export that cannot be made (bad option, unwritable output)."""


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    frame_id: str = "velodyne"
    topic: str = "/velodyne_points"
    cut_cdeg: float = 0.0                 # revolution boundary (encoder angle)
    max_gap_s: float = DEFAULT_MAX_GAP_S
    organized: bool = False               # PointCloud2 / PCD as 64 × N with NaN for no return
    chunk_packets: int = 2048
    file_source_id: int = 0               # LAS header
    port: int = 2368
    azimuth: str = "interpolated"         # or "rounded": beamcal.fast.Corrector(azimuth=...)

    def key(self) -> dict:
        """The options that change an output (for batch resumption)."""
        return dataclasses.asdict(self)


def writer_class(fmt: str):
    if fmt == "rosbag2":
        from .ros import Rosbag2Writer
        return Rosbag2Writer
    if fmt == "mcap":
        from .ros import McapWriter
        return McapWriter
    if fmt in ("las", "laz"):
        from .las import LasWriter
        return LasWriter
    if fmt == "pcd":
        from .pcd import PcdWriter
        return PcdWriter
    if fmt == "parquet":
        from .parquet import ParquetWriter
        return ParquetWriter
    raise ExportError(f"unknown format {fmt!r}; use one of {', '.join(FORMAT_NAMES)}")


def close_quietly(writer) -> None:
    """Close a third-party writer after a failure: its own error on closing a broken file adds
    nothing, and the partial output is removed by the caller anyway."""
    try:
        writer.close()
    except Exception:   # noqa: BLE001
        pass


class Progress:
    """One line on stderr: fraction of the capture read, scans, points, rate."""

    def __init__(self, label: str, total_bytes: Optional[int], stream=None, enabled=True):
        self.label = label
        self.total_bytes = total_bytes
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval_s = 0.5 if self.tty else 10.0
        self.start = time.monotonic()
        self.last = self.start

    def update(self, datagrams: int, scans: int, points: int, final: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not final and now - self.last < self.interval_s):
            return
        self.last = now
        elapsed = max(now - self.start, 1e-9)
        part = ""
        if self.total_bytes:
            fraction = 1.0 if final else min(0.999, datagrams * PCAP_RECORD_BYTES / self.total_bytes)
            filled = int(fraction * 20)
            part = f"[{'#' * filled}{'.' * (20 - filled)}] {fraction * 100:5.1f}% "
        text = (f"{self.label}: {part}{scans} scans, {points / 1e6:.2f} M points, "
                f"{points / elapsed / 1e6:.1f} M points/s, {elapsed:.1f} s")
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


@contextlib.contextmanager
def atomic_output(out: pathlib.Path):
    """Yield a temporary path with out's name; on success it replaces out (file or directory)."""
    out = pathlib.Path(out)
    parent = out.parent if str(out.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise ExportError(f"{out}: directory {parent} does not exist")
    staging = parent / f".{out.name}.partial-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        target = staging / out.name
        yield target
        if not target.exists():
            raise ExportError(f"{out}: the writer produced nothing")
        if out.is_dir() and not out.is_symlink():
            old = parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(target, out)
            shutil.rmtree(old)
        else:
            os.replace(target, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _iso(t: Optional[float]) -> Optional[str]:
    if t is None:
        return None
    return datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="microseconds")


def preroll_datagrams(options: "ExportOptions") -> int:
    """Datagrams a piece of a capture reads before its own: longer than a scan-ending time gap
    at the sensor's 288 µs per packet, so the scan boundaries found there are the whole file's."""
    return int(options.max_gap_s / 288e-6) + 64


def owned_scans(stream, assembler, piece: Optional[tuple] = None, scan_offset: int = 0,
                after_chunk=None):
    """The scans of a stream, or with ``piece=(a, b)`` those whose first point is in a datagram
    a <= index < b, numbered from scan_offset; stops once a later piece's scan is complete."""
    first, stop = (0, None) if piece is None else piece
    number = scan_offset

    def owned(scan) -> Optional[bool]:
        """True: the piece's scan; False: an earlier piece's; None: a later piece's (stop)."""
        if piece is None:
            return True
        if len(scan) == 0:
            return False
        start = int(scan.columns["packet"].min())
        if start < first:
            return False
        return None if stop is not None and start >= stop else True

    def mine(scans):
        nonlocal number
        for scan in scans:
            verdict = owned(scan)
            if verdict is None:
                return True
            if verdict:
                if piece is not None:
                    scan.index = number
                    number += 1
                yield scan
        return False

    for chunk in stream:
        finished = yield from mine(assembler.push(chunk))
        if after_chunk is not None:
            after_chunk()
        if finished:
            return
    yield from mine(assembler.flush())


def count_scans(capture, table, options: "ExportOptions", piece: tuple) -> dict:
    """How many scans a piece of a capture owns (its counts too), without writing anything:
    the scan numbers of the pieces after it start after these."""
    options = options or ExportOptions()
    corrector = table if isinstance(table, Corrector) else Corrector(table, azimuth=options.azimuth)
    stream = _piece_stream(corrector, pathlib.Path(capture), options, piece)
    assembler = ScanAssembler(options.cut_cdeg, options.max_gap_s, corrector.laser_count)
    scans = sum(1 for _ in owned_scans(stream, assembler, piece))
    return {"scans": scans, "packets": stream.stats.packets}


def _piece_stream(corrector, capture, options, piece):
    if piece is None:
        return corrector.stream(capture, chunk_packets=options.chunk_packets, port=options.port)
    first, stop = int(piece[0]), None if piece[1] is None else int(piece[1])
    return corrector.stream(capture, chunk_packets=options.chunk_packets, port=options.port,
                            skip_datagrams=max(0, first - preroll_datagrams(options)),
                            count_range=(first, stop if stop is not None else 1 << 63),
                            require_data=first == 0)


def export_capture(capture, table, fmt: str, out, options: Optional[ExportOptions] = None,
                   progress: bool = False, progress_stream=None, piece: Optional[tuple] = None,
                   scan_offset: int = 0) -> dict:
    """Correct a pcap / pcapng with a table (.bcal path, CalibrationTable or Corrector) and
    write it as ``fmt`` to ``out``. Returns the summary (a JSON-able dict).

    ``piece=(a, b)``: only the scans whose first point is in a datagram a <= index < b (b None:
    to the end), for a capture exported in pieces (beamcal.exports.batch): the reading starts
    preroll_datagrams before a and goes on past b until the last such scan is complete; the
    counts are those of the datagrams a … b alone, so the pieces add up to the whole capture.
    Scan numbers start at ``scan_offset`` in a piece (count_scans of the pieces before it, or
    0 and the merge renumbers them)."""
    options = options or ExportOptions()
    cls = writer_class(fmt)
    capture = pathlib.Path(capture)
    if isinstance(table, Corrector):
        corrector = table
        if corrector.azimuth != options.azimuth:
            raise ExportError(f"the corrector's azimuth mode is {corrector.azimuth!r}, the "
                              f"options ask for {options.azimuth!r}")
    else:
        corrector = Corrector(table, azimuth=options.azimuth)
    out = pathlib.Path(out)
    started = time.monotonic()
    try:
        total = capture.stat().st_size
    except OSError:
        raise FastError(f"{capture}: no such file") from None
    meter = Progress(f"export {capture.name} → {fmt}", total, progress_stream, progress)
    if piece is not None:
        piece = (int(piece[0]), None if piece[1] is None else int(piece[1]))
    stream = _piece_stream(corrector, capture, options, piece)
    assembler = ScanAssembler(options.cut_cdeg, options.max_gap_s, corrector.laser_count)
    meta = {"source": capture.name, "table_id": f"{corrector.table_id:08x}",
            "table_label": corrector.label, "model": corrector.model}
    scans = complete = written_points = 0
    with atomic_output(out) as target:
        writer = cls(target, options, meta)
        if piece is not None and hasattr(writer, "start_piece"):
            # a piece of a batch export (beamcal.exports.batch): writers whose file carries
            # capture-wide state write what the merge task needs to join the pieces exactly
            writer.start_piece(scan_offset)
        try:
            for scan in owned_scans(stream, assembler, piece, scan_offset,
                                    lambda: meter.update(stream.stats.datagrams, scans,
                                                         stream.stats.points)):
                writer.write_scan(scan)
                scans += 1
                complete += scan.complete
                written_points += len(scan)
            writer.close()
        except BaseException:
            writer.abort()
            raise
    meter.update(stream.stats.datagrams, scans, stream.stats.points, final=True)
    stats = stream.stats
    elapsed = time.monotonic() - started
    size = _size(out)
    return {
        "source": str(capture), "output": str(out), "format": fmt,
        "table_id": f"{corrector.table_id:08x}", "table_label": corrector.label,
        "model": corrector.model,
        "frames": stats.frames, "datagrams": stats.datagrams, "packets": stats.packets,
        "points": stats.points,
        "drops": {"no_return": stats.no_return, "disabled_laser": stats.disabled_laser,
                  "dual_duplicate": stats.dual_duplicate, "malformed_packets": dict(stats.malformed),
                  "frames_skipped": dict(stats.frames_skipped)},
        "scans": scans, "complete_scans": complete, "gaps": assembler.gaps,
        "time_span": {"first_s": stats.first_time_s, "last_s": stats.last_time_s,
                      "first_utc": _iso(stats.first_time_s), "last_utc": _iso(stats.last_time_s),
                      "duration_s": (stats.last_time_s - stats.first_time_s)
                      if stats.first_time_s is not None else None},
        "warnings": list(stats.warnings),
        "written_points": written_points,
        "options": options.key(), "output_bytes": size, "elapsed_s": round(elapsed, 3),
        "points_per_s": round(stats.points / elapsed) if elapsed > 0 else None,
    }


def _size(path: pathlib.Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size
