"""PCD v0.7, binary: x y z intensity (float32), ring (uint16), time (float32, s after the first
firing of the capture's first scan), packed. All revolutions in one cloud (HEIGHT 1), or with
ExportOptions.organized one 64-row block per revolution stacked (HEIGHT 64·scans, NaN for no
return). The header needs the point count, so the body is written first and the header prepended.
"""
from __future__ import annotations

import os
import shutil

import numpy as np

from .cloud import cloud_records

PCD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                      ("ring", "<u2"), ("time", "<f4")])


def header_text(width: int, height: int) -> str:
    return ("# .PCD v0.7 - Point Cloud Data file format (beamcal)\n"
            "VERSION 0.7\nFIELDS x y z intensity ring time\nSIZE 4 4 4 4 2 4\n"
            "TYPE F F F F U F\nCOUNT 1 1 1 1 1 1\n"
            f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {width * height}\nDATA binary\n")


def read_pcd(path) -> np.ndarray:
    """A binary PCD written here, as PCD_DTYPE records ((HEIGHT, WIDTH) if organized)."""
    with open(path, "rb") as handle:
        fields = {}
        while True:
            line = handle.readline().decode("ascii").strip()
            if not line or line.startswith("#"):
                continue
            key, _, value = line.partition(" ")
            fields[key] = value
            if key == "DATA":
                break
        if fields["DATA"] != "binary" or fields["FIELDS"] != "x y z intensity ring time":
            raise ValueError(f"{path}: not a beamcal binary PCD")
        width, height = int(fields["WIDTH"]), int(fields["HEIGHT"])
        data = np.frombuffer(handle.read(), PCD_DTYPE, width * height)
    return data.reshape(height, width) if height > 1 else data


# A piece of a batch export (PcdWriter.start_piece): the scans' records with their time still
# relative to each scan's start, then one PIECE_SCAN_DTYPE row per scan, then the scan count
# (uint64) and PIECE_MAGIC. The capture-wide state (the first scan's start time and, organized,
# its width) is the merge's to apply: merge_pieces gives the same bytes as one PcdWriter.
PIECE_SCAN_DTYPE = np.dtype([("start_s", "<f8"), ("rows", "<u8"), ("width", "<u8")])
PIECE_MAGIC = b"BCPCDPC1"


def scan_pcd_records(scan, organized: bool) -> np.ndarray:
    """PCD_DTYPE records of one scan, time relative to the scan's start ((64, N) if organized)."""
    records = cloud_records(scan, organized)
    out = np.empty(records.shape, PCD_DTYPE)
    for name in PCD_DTYPE.names:
        out[name] = records[name]
    return out


class _Placer:
    """The capture-wide part of a PCD: times after the first scan's start, organized rows padded
    (or cut) to the first scan's width. One for PcdWriter and for the merge of pieces."""

    def __init__(self, organized: bool):
        self.organized = organized
        self.t0 = None
        self.width = None
        self.rows = 0
        self.points = 0

    def place(self, out: np.ndarray, start_s: float) -> np.ndarray:
        if self.t0 is None:
            self.t0 = start_s
        offset = np.float32(start_s - self.t0)
        out["time"] = out["time"] + offset
        if self.organized:
            # rows of equal width: pad the revolution to the first one's width (or cut it)
            width = self.width or out.shape[1]
            self.width = width
            padded = np.zeros((out.shape[0], width), PCD_DTYPE)
            for name in ("x", "y", "z", "intensity", "time"):
                padded[name] = np.nan
            padded["ring"] = out["ring"][:, :1]
            keep = min(width, out.shape[1])
            padded[:, :keep] = out[:, :keep]
            out = padded
            self.rows += out.shape[0]
        self.points += out.size
        return out

    def header(self) -> str:
        width, height = (self.width, self.rows) if self.organized else (self.points, 1)
        return header_text(width or 0, height)


def read_piece_scans(path) -> np.ndarray:
    """The PIECE_SCAN_DTYPE rows of a piece written by PcdWriter.start_piece."""
    with open(path, "rb") as handle:
        handle.seek(-16, os.SEEK_END)
        count_bytes, magic = handle.read(8), handle.read(8)
        if magic != PIECE_MAGIC:
            raise ValueError(f"{path}: not a PCD piece")
        count = int(np.frombuffer(count_bytes, "<u8")[0])
        handle.seek(-16 - count * PIECE_SCAN_DTYPE.itemsize, os.SEEK_END)
        return np.frombuffer(handle.read(count * PIECE_SCAN_DTYPE.itemsize), PIECE_SCAN_DTYPE)


def merge_pieces(parts, target, organized: bool) -> int:
    """One PCD of pieces (in capture order); the same file as one PcdWriter over the capture.
    The header is known from the pieces' scan indexes (points; organized: rows and the first
    scan's width), so the scans stream straight into the target, one at a time. Returns the
    points written."""
    indexes = [read_piece_scans(part) for part in parts]
    rows = [row for index in indexes for row in index]
    if organized:
        width = int(rows[0]["width"]) if rows else 0
        header = header_text(width, int(sum(int(r["rows"]) for r in rows)))
    else:
        header = header_text(int(sum(int(r["rows"]) for r in rows)), 1)
    placer = _Placer(organized)
    with open(target, "wb") as out:
        out.write(header.encode("ascii"))
        for part, scans in zip(parts, indexes):
            with open(part, "rb") as handle:
                for row in scans:
                    shape = (int(row["rows"]), int(row["width"])) if organized else (int(row["rows"]),)
                    count = int(np.prod(shape))
                    data = handle.read(count * PCD_DTYPE.itemsize)
                    scan = np.frombuffer(data, PCD_DTYPE, count).reshape(shape).copy()
                    out.write(np.ascontiguousarray(placer.place(scan, float(row["start_s"]))).tobytes())
    if placer.header() != header:
        raise ValueError(f"{target}: the pieces' scan indexes disagree with their scans")
    return placer.points


class PcdWriter:
    def __init__(self, path, options, meta):
        self.path = str(path)
        self.body_path = self.path + ".body"
        self.body = open(self.body_path, "wb")
        self.options = options
        self.placer = _Placer(options.organized)
        self.piece_scans = None

    @property
    def points(self) -> int:
        return self.placer.points

    def start_piece(self, scan_offset: int) -> None:
        """A piece of a capture (batch): the scans as they are and their index; merge_pieces
        applies the capture-wide time origin and width."""
        self.piece_scans = []

    def write_scan(self, scan) -> None:
        if len(scan) == 0:
            return
        out = scan_pcd_records(scan, self.options.organized)
        if self.piece_scans is not None:
            rows, width = (out.shape if out.ndim == 2 else (out.shape[0], 1))
            self.piece_scans.append((scan.start_time_s, rows, width))
        else:
            out = self.placer.place(out, scan.start_time_s)
        self.body.write(np.ascontiguousarray(out).tobytes())

    def close(self) -> None:
        self.body.close()
        if self.piece_scans is not None:
            with open(self.body_path, "ab") as body:
                body.write(np.array(self.piece_scans, PIECE_SCAN_DTYPE).tobytes())
                body.write(np.uint64(len(self.piece_scans)).tobytes() + PIECE_MAGIC)
            os.replace(self.body_path, self.path)
            return
        with open(self.path, "wb") as handle:
            handle.write(self.placer.header().encode("ascii"))
            with open(self.body_path, "rb") as body:
                shutil.copyfileobj(body, handle, 1 << 22)
        os.unlink(self.body_path)

    def abort(self) -> None:
        self.body.close()
