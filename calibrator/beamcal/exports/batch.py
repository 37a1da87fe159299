"""Correct and export many drives on Dask distributed: one task per capture file, or per piece
of a large one.

    from beamcal.exports.batch import run_batch
    report = run_batch(["drives/"], "calibrated.bcal", "laz", "out/", workers=2)

For each capture (``*.pcap``, ``*.pcapng``; directories are searched recursively) the task writes
``OUT/<stem>.<ext>`` and then ``OUT/<stem>.json`` (the export summary: packets, points, drops by
reason, time span, table id, plus the job key), each atomically, the JSON last: a file with its
JSON is finished. Re-running skips the files whose JSON carries the same key (table id, format,
export options, source size and mtime, and the software: software_id()) and whose output is
present; anything else is redone.
A failing file (corrupt capture, no sensor data) is reported and the batch goes on; a killed
worker's task is retried by Dask on another worker. The table travels to the workers as bytes,
so ``scheduler=ADDR`` works with any cluster whose workers can import beamcal (and its built
extension).

A capture larger than ``split_bytes`` (default 1024 MB; every format: SPLIT_FORMATS) is exported
as pieces of consecutive datagrams, one task each
(export_capture(piece=...): each revolution belongs to the piece its first point is in, so
nothing is cut or doubled), into ``OUT/.<stem>.pieces-<key digest>/``, each piece with its own
JSON; a merge task then joins them into ``OUT/<stem>.<ext>`` (LAS records copied, the scan
numbers renumbered; Parquet row groups copied, renumbered; LAZ: the pieces compress in parallel,
numbering their scans after a first pass that counts each piece's scans, and the merge copies
their compressed chunks under one chunk table; mcap: the same first pass numbers the messages'
sequence, and the merge copies the pieces' compressed chunks and message indexes as they are
under one summary; rosbag2: the pieces' sqlite3 files become the storage files of one split
bag, as `ros2 bag record --max-bag-size` writes it, under one metadata.yaml; pcd: the pieces
keep each scan's time relative to its start and an index of their scans, and the merge applies
the capture's time origin and organized width, the bytes of a one-task export) and writes the
JSON, whose counts are the pieces' sums (checked: the points written equal the points counted).
A re-run redoes only the pieces that were not finished.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import struct
import sys
import time
import traceback
from typing import Optional, Sequence

import numpy as np

from . import EXTENSIONS, ExportOptions

CAPTURE_SUFFIXES = (".pcap", ".pcapng", ".cap")
SPLIT_FORMATS = ("las", "laz", "parquet", "rosbag2", "mcap", "pcd")
DEFAULT_SPLIT_BYTES = 1024 * 10**6          # calibrate.py batch --split-mb 1024
PIECE_SUFFIX = {"las": ".las", "laz": ".laz", "parquet": ".parquet", "rosbag2": ".rosbag2",
                "mcap": ".mcap", "pcd": ".pcd"}
# the pieces need the scan count of the pieces before them (count_piece): laz (scan numbers in
# the compressed points), mcap (message sequence numbers inside the compressed chunks)
COUNTED_FORMATS = ("laz", "mcap")
LASZIP_RECORD_ID = 22204
VARIABLE_CHUNKS = 0xFFFFFFFF
_CALIBRATOR_DIR = pathlib.Path(__file__).resolve().parents[2]


class BatchError(ValueError):
    """A batch that cannot start (no captures, clashing names, bad table)."""


def find_captures(inputs: Sequence) -> list:
    """Capture files of the inputs (files as given, directories searched), sorted per input."""
    found = []
    for item in inputs:
        path = pathlib.Path(item)
        if path.is_dir():
            found += sorted(p for p in path.rglob("*")
                            if p.is_file() and p.suffix.lower() in CAPTURE_SUFFIXES)
        elif path.is_file():
            found.append(path)
        else:
            raise BatchError(f"{path}: no such file or directory")
    if not found:
        raise BatchError("no capture files (*.pcap, *.pcapng) in " + ", ".join(map(str, inputs)))
    stems = {}
    for path in found:
        if path.stem in stems and stems[path.stem] != path.resolve():
            raise BatchError(f"two captures would write the same output {path.stem}: "
                             f"{stems[path.stem]} and {path}")
        stems[path.stem] = path.resolve()
    unique = list(dict.fromkeys(p.resolve() for p in found))
    return unique


def output_name(capture: pathlib.Path, fmt: str) -> str:
    return capture.stem + (EXTENSIONS[fmt] or ".rosbag2")


_SOFTWARE_ID = None


def software_id() -> str:
    """Digest of the software that turns a capture into its export: the version, every Python
    source of the beamcal package and the compiled kernel extension. A file exported by other
    software (an upgrade, a rebuilt kernel) is not "done": its points may differ."""
    global _SOFTWARE_ID
    if _SOFTWARE_ID is None:
        import beamcal
        from .. import fast
        digest = hashlib.sha256(f"beamcal {beamcal.__version__}\n".encode())
        package = pathlib.Path(beamcal.__file__).resolve().parent
        for path in sorted(package.rglob("*.py")):
            digest.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes())
        digest.update(pathlib.Path(fast.extension().__file__).read_bytes())
        _SOFTWARE_ID = digest.hexdigest()[:16]
    return _SOFTWARE_ID


def job_key(capture: pathlib.Path, table_id: str, fmt: str, options: ExportOptions) -> dict:
    stat = capture.stat()
    return {"table_id": table_id, "format": fmt, "options": options.key(),
            "source_bytes": stat.st_size, "source_mtime_ns": stat.st_mtime_ns, "software": software_id()}


def is_done(out_dir: pathlib.Path, capture: pathlib.Path, key: dict, fmt: str) -> bool:
    summary = out_dir / f"{capture.stem}.json"
    try:
        recorded = json.loads(summary.read_text())
    except (OSError, ValueError):
        return False
    return recorded.get("key") == key and recorded.get("status") == "ok" \
        and (out_dir / output_name(capture, fmt)).exists()


def _write_json_atomically(path: pathlib.Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    with open(tmp, "rb") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def run_one(capture: str, table_bytes: bytes, fmt: str, out_dir: str, options: dict,
            key: dict, skip_if_done: bool = True) -> dict:
    """The task: export one capture, then its JSON. Never raises for bad input: returns
    {"status": "failed", "error": ...} instead (a crash of the worker is Dask's to retry)."""
    if str(_CALIBRATOR_DIR) not in sys.path:
        sys.path.insert(0, str(_CALIBRATOR_DIR))
    from . import export_capture
    from ..fast import Corrector
    capture = pathlib.Path(capture)
    out_dir = pathlib.Path(out_dir)
    started = time.monotonic()
    result = {"source": str(capture), "status": "failed", "worker_pid": os.getpid()}
    if skip_if_done and is_done(out_dir, capture, key, fmt):
        # Dask recomputes a finished task whose result was held by a worker that died: the
        # file is there with its JSON, leave it untouched
        return json.loads((out_dir / f"{capture.stem}.json").read_text())
    try:
        summary = export_capture(capture, Corrector(table_bytes, azimuth=options.get("azimuth", "interpolated")), fmt,
                                 out_dir / output_name(capture, fmt), ExportOptions(**options))
        summary.update(status="ok", key=key, worker_pid=os.getpid(),
                       output=output_name(capture, fmt))
        _write_json_atomically(out_dir / f"{capture.stem}.json", summary)
        return summary
    except Exception as error:  # noqa: BLE001 - reported per file, the batch goes on
        _record_failure(result, error)
    result["elapsed_s"] = round(time.monotonic() - started, 3)
    return result


def key_digest(key: dict) -> str:
    return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]


def plan_pieces(capture: pathlib.Path, split_bytes: int) -> list:
    """[(a, b)] datagram ranges of a capture's pieces (b None: to the end), from its size: the
    sensor's datagrams are PCAP_RECORD_BYTES each in the file (an estimate for mixed traffic:
    the ranges still cover every datagram, some pieces just get more)."""
    from . import PCAP_RECORD_BYTES
    size = capture.stat().st_size
    count = -(-size // split_bytes)
    if count <= 1:
        return [(0, None)]
    per = -(-max(size - 24, 1) // PCAP_RECORD_BYTES // count)
    return [(k * per, (k + 1) * per if k < count - 1 else None) for k in range(count)]


def pieces_dir(out_dir: pathlib.Path, capture: pathlib.Path, key: dict) -> pathlib.Path:
    return out_dir / f".{capture.stem}.pieces-{key_digest(key)}"


def count_piece(capture: str, table_bytes: bytes, options: dict, first: int,
                stop: Optional[int]) -> dict:
    """The task that counts a piece's scans (laz: the pieces after it number theirs from there)."""
    if str(_CALIBRATOR_DIR) not in sys.path:
        sys.path.insert(0, str(_CALIBRATOR_DIR))
    from . import count_scans
    from ..fast import Corrector
    try:
        return dict(count_scans(capture, Corrector(table_bytes, azimuth=options.get("azimuth", "interpolated")),
                                ExportOptions(**options), (first, stop)), status="ok")
    except Exception as error:  # noqa: BLE001 - reported per file, the batch goes on
        return {"status": "failed", "error": f"{type(error).__name__}: {error}"}


def run_piece(capture: str, table_bytes: bytes, fmt: str, piece_dir: str, options: dict,
              key: dict, number: int, first: int, stop: Optional[int], *counts: dict) -> dict:
    """The task for one piece: its own file and JSON in piece_dir (skipped if already there).
    ``counts``: count_piece of the pieces before it (laz: the scan numbers start after theirs)."""
    if str(_CALIBRATOR_DIR) not in sys.path:
        sys.path.insert(0, str(_CALIBRATOR_DIR))
    from . import export_capture
    from ..fast import Corrector
    capture, piece_dir = pathlib.Path(capture), pathlib.Path(piece_dir)
    name = f"piece-{number:04d}"
    target, summary_path = piece_dir / (name + PIECE_SUFFIX[fmt]), piece_dir / f"{name}.json"
    failed = [c for c in counts if c.get("status") != "ok"]
    if failed:
        return {"source": str(capture), "status": "failed", "piece": number,
                "error": f"counting the scans: {failed[0].get('error')}"}
    scan_offset = sum(c["scans"] for c in counts)
    piece_key = dict(key, piece=[first, stop], scan_offset=scan_offset)
    try:
        recorded = json.loads(summary_path.read_text())
        if recorded.get("key") == piece_key and recorded.get("status") == "ok" and target.exists():
            return recorded
    except (OSError, ValueError):
        pass
    piece_dir.mkdir(parents=True, exist_ok=True)
    for entry in piece_dir.glob(f".{name}*"):            # staging of a killed worker
        if ".partial-" in entry.name or ".tmp-" in entry.name:
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)
    result = {"source": str(capture), "status": "failed", "piece": number, "worker_pid": os.getpid()}
    try:
        summary = export_capture(capture, Corrector(table_bytes, azimuth=options.get("azimuth", "interpolated")),
                                 fmt, target, ExportOptions(**options), piece=(first, stop),
                                 scan_offset=scan_offset)
        summary.update(status="ok", key=piece_key, piece=number, worker_pid=os.getpid())
        _write_json_atomically(summary_path, summary)
        return summary
    except Exception as error:  # noqa: BLE001 - reported per file, the batch goes on
        _record_failure(result, error)
    return result


def _record_failure(result: dict, error: Exception) -> None:
    """The error of a failed file or piece in its result (inside the except block: a bug also
    gets its traceback; the expected kinds, bad input or I/O, only their message)."""
    from . import ExportError
    from ..fast import FastError
    if isinstance(error, (FastError, ExportError, OSError)):
        result["error"] = str(error)
    else:
        result["error"] = f"{type(error).__name__}: {error}"
        result["traceback"] = traceback.format_exc(limit=5)


def _laz_layout(path):
    """(head bytes up to the points, laszip VLR record offset in head, chunk table, start of the
    chunk bytes, end of the chunk bytes, points, by return (15), bounds (6), legacy?)."""
    import lazrs
    with open(path, "rb") as f:
        head = bytearray(f.read(375))
        header_size = struct.unpack_from("<H", head, 94)[0]
        offset = struct.unpack_from("<I", head, 96)[0]
        count = struct.unpack_from("<I", head, 100)[0]
        f.seek(0)
        head = bytearray(f.read(offset))
        pos, record = header_size, None
        for _ in range(count):
            rid, length = struct.unpack_from("<HH", head, pos + 18)
            if rid == LASZIP_RECORD_ID and head[pos + 2:pos + 16] == b"laszip encoded":
                record = pos + 54
            pos += 54 + length
        if record is None:
            raise ValueError(f"{path}: no laszip VLR")
        vlr = lazrs.LazVlr(bytes(head[record:record + struct.unpack_from("<H", head, record - 34)[0]]))
        table_offset = struct.unpack_from("<q", f.read(8))[0]
        f.seek(offset)
        points = struct.unpack_from("<Q", head, 247)[0]
        table = [tuple(entry) for entry in lazrs.read_chunk_table(f, vlr)] if points else []
    if table and not vlr.uses_variable_size_chunks():
        # a fixed-size table holds no point counts (lazrs reports chunk_size for each): the last
        # chunk has the rest
        table[-1] = (points - vlr.chunk_size() * (len(table) - 1), table[-1][1])
    return head, record, vlr, table, offset + 8, table_offset


def concatenate_laz(parts, target):
    """One LAZ of LAZ files written alike (same header, scales, offsets, point format): their
    compressed chunks copied as they are, one chunk table of variable-size chunks."""
    import lazrs
    layouts = [_laz_layout(p) for p in parts]
    head, record = bytearray(layouts[0][0]), layouts[0][1]
    struct.pack_into("<I", head, record + 12, VARIABLE_CHUNKS)
    record_length = struct.unpack_from("<H", head, record - 34)[0]
    vlr = lazrs.LazVlr(bytes(head[record:record + record_length]))
    total = sum(struct.unpack_from("<Q", l[0], 247)[0] for l in layouts)
    by_return = np.sum([struct.unpack_from("<15Q", l[0], 255) for l in layouts], axis=0)
    with_points = [l for l in layouts if struct.unpack_from("<Q", l[0], 247)[0]]
    if with_points:
        bounds = np.array([struct.unpack_from("<6d", l[0], 179) for l in with_points])
        merged = [bounds[:, 0].max(), bounds[:, 1].min(), bounds[:, 2].max(), bounds[:, 3].min(),
                  bounds[:, 4].max(), bounds[:, 5].min()]
        struct.pack_into("<6d", head, 179, *merged)
    struct.pack_into("<Q", head, 247, int(total))
    struct.pack_into("<15Q", head, 255, *map(int, by_return))
    legacy = total < 2**32 and not by_return[5:].any()
    struct.pack_into("<I", head, 107, int(total) if legacy else 0)
    struct.pack_into("<5I", head, 111, *(map(int, by_return[:5]) if legacy else [0] * 5))
    table = []
    with open(target, "wb") as out:
        out.write(head)
        out.write(b"\0" * 8)
        for part, (_, _, _, chunks, start, end) in zip(parts, layouts):
            if not chunks:
                continue
            with open(part, "rb") as f:
                f.seek(start)
                remaining = end - start
                while remaining:
                    block = f.read(min(remaining, 1 << 22))
                    out.write(block)
                    remaining -= len(block)
            table += chunks
        table_offset = out.tell()
        lazrs.write_chunk_table(out, table, vlr)
        end = out.tell()
        out.seek(len(head))
        out.write(struct.pack("<q", table_offset))
    # no EVLRs after the points (the pieces have none)
    return end


def _merge_las(parts: list, target: pathlib.Path, compress: bool) -> None:
    import copy
    import laspy
    with laspy.open(parts[0]) as reader:
        header = copy.deepcopy(reader.header)
    backend = laspy.LazBackend.Lazrs if compress else None
    scans = 0
    with laspy.open(target, mode="w", header=header, do_compress=compress,
                    laz_backend=backend) as writer:
        for part in parts:
            with laspy.open(part) as reader:
                top = -1
                for points in reader.chunk_iterator(1 << 20):
                    source = np.asarray(points.point_source_id)
                    if len(source):
                        top = max(top, int(source.max()))
                    points.point_source_id = ((source.astype(np.int64) + scans) & 0xFFFF).astype(np.uint16)
                    writer.write_points(points)
                # the piece's scans are numbered 0 … n-1 (n ≤ 65536 per piece: 109 min at 10 Hz)
                scans += top + 1 if top >= 0 else 0


def _merge_parquet(parts: list, target: pathlib.Path) -> None:
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    writer, scans = None, 0
    try:
        for part in parts:
            handle = pq.ParquetFile(part)
            if writer is None:
                writer = pq.ParquetWriter(str(target), handle.schema_arrow, compression="zstd",
                                          compression_level=1, use_dictionary=False)
            top = -1
            for group in range(handle.num_row_groups):
                table = handle.read_row_group(group)
                scan = table.column("scan")
                if len(scan):
                    top = max(top, pc.max(scan).as_py())
                shifted = pc.add(scan, pa.scalar(scans, pa.uint32()))
                table = table.set_column(table.schema.get_field_index("scan"), "scan", shifted)
                writer.write_table(table)
            scans += top + 1
    finally:
        if writer is not None:
            writer.close()


def _merge_mcap(parts: list, target: pathlib.Path) -> None:
    """One MCAP of pieces written alike (one schema, one channel, the same metadata): the
    pieces' Chunk and MessageIndex records copied as they are (no decompression), the summary
    (schema, channel, statistics, chunk indexes at their new offsets, metadata index) rebuilt."""
    import zlib
    from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, MessageIndex,
                              Metadata, MetadataIndex, Opcode, RecordBuilder, Schema, Statistics,
                              SummaryOffset)
    from mcap.stream_reader import MAGIC_SIZE, StreamReader
    from mcap.reader import make_reader
    magic = b"\x89MCAP0\r\n"
    assert len(magic) == MAGIC_SIZE

    def record_bytes(record) -> bytes:
        builder = RecordBuilder()
        record.write(builder)
        return builder.end()

    schemas, channels, indexes, metadata_indexes = {}, {}, [], []
    stats = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                       metadata_count=0, chunk_count=0, message_start_time=0,
                       message_end_time=0, channel_message_counts={})
    with open(target, "wb") as out:
        out.write(magic)
        header = metadata = None
        for k, part in enumerate(parts):
            with open(part, "rb") as handle:
                summary = make_reader(handle).get_summary()
            schemas.update(summary.schemas)
            channels.update(summary.channels)
            piece = summary.statistics
            if piece.message_count:
                stats.message_start_time = piece.message_start_time if not stats.message_count \
                    else min(stats.message_start_time, piece.message_start_time)
                stats.message_end_time = max(stats.message_end_time, piece.message_end_time)
            stats.message_count += piece.message_count
            for channel, count in piece.channel_message_counts.items():
                stats.channel_message_counts[channel] = stats.channel_message_counts.get(channel, 0) + count
            chunk_start = chunk = None
            with open(part, "rb") as handle:
                for record in StreamReader(handle, emit_chunks=True).records:
                    if isinstance(record, Header):
                        if header is None:
                            header = record
                            out.write(record_bytes(record))
                    elif isinstance(record, Metadata):
                        if k == 0:
                            offset, data = out.tell(), record_bytes(record)
                            out.write(data)
                            metadata_indexes.append(MetadataIndex(offset=offset, length=len(data),
                                                                  name=record.name))
                            stats.metadata_count += 1
                        elif metadata is not None and record != metadata:
                            raise ValueError(f"{part}: its metadata differ from the first piece's")
                        metadata = record if k == 0 else metadata
                    elif isinstance(record, Chunk):
                        if chunk is not None:
                            indexes.append(chunk)
                        chunk_start, data = out.tell(), record_bytes(record)
                        out.write(data)
                        stats.chunk_count += 1
                        chunk = ChunkIndex(
                            message_start_time=record.message_start_time,
                            message_end_time=record.message_end_time,
                            chunk_start_offset=chunk_start, chunk_length=len(data),
                            message_index_offsets={}, message_index_length=0,
                            compression=record.compression, compressed_size=len(record.data),
                            uncompressed_size=record.uncompressed_size)
                    elif isinstance(record, MessageIndex):
                        offset, data = out.tell(), record_bytes(record)
                        out.write(data)
                        chunk.message_index_offsets[record.channel_id] = offset
                        chunk.message_index_length += len(data)
                    elif isinstance(record, DataEnd):
                        break
            if chunk is not None:
                indexes.append(chunk)
        out.write(record_bytes(DataEnd(data_section_crc=0)))
        stats.schema_count, stats.channel_count = len(schemas), len(channels)
        summary_start = out.tell()
        summary, offsets = bytearray(), []
        for opcode, records in ((Opcode.SCHEMA, schemas.values()), (Opcode.CHANNEL, channels.values()),
                                (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, indexes),
                                (Opcode.ATTACHMENT_INDEX, []), (Opcode.METADATA_INDEX, metadata_indexes)):
            start = len(summary)
            for record in records:
                summary += record_bytes(record)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=len(summary) - start))
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += record_bytes(offset)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start),
                         zlib.crc32(bytes(summary)))
        out.write(summary)
        out.write(record_bytes(Footer(summary_start=summary_start,
                                      summary_offset_start=summary_offset_start, summary_crc=crc)))
        out.write(magic)


def _merge_rosbag2(parts: list, target: pathlib.Path) -> None:
    """One split rosbag2 of piece bags (each one sqlite3 file): their storage files linked into
    one bag directory, as `ros2 bag record --max-bag-size` splits a bag, under one
    metadata.yaml (files in capture order, message counts summed, the time span joined)."""
    import yaml
    target.mkdir()
    infos, files, paths = [], [], []
    for k, part in enumerate(parts):
        info = yaml.safe_load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if info.get("compression_mode"):
            raise ValueError(f"{part}: a compressed bag (not written by beamcal)")
        for entry in info["files"]:
            name = f"{target.name}_{len(paths)}.db3"
            try:                # a link: the pieces stay whole until the merge has succeeded
                os.link(part / entry["path"], target / name)
            except OSError:
                shutil.copy2(part / entry["path"], target / name)
            files.append(dict(entry, path=name))
            paths.append(name)
        infos.append(info)
    merged = dict(infos[0])
    with_messages = [f for f in files if f["message_count"]]
    start = min((f["starting_time"]["nanoseconds_since_epoch"] for f in with_messages), default=
                infos[0]["starting_time"]["nanoseconds_since_epoch"])
    end = max((f["starting_time"]["nanoseconds_since_epoch"] + f["duration"]["nanoseconds"]
               for f in with_messages), default=start)
    merged.update(files=files, relative_file_paths=paths,
                  message_count=sum(i["message_count"] for i in infos),
                  starting_time={"nanoseconds_since_epoch": start},
                  duration={"nanoseconds": end - start})
    topics = {}
    for info in infos:
        for topic in info["topics_with_message_count"]:
            name = topic["topic_metadata"]["name"]
            if name in topics:
                topics[name]["message_count"] += topic["message_count"]
            else:
                topics[name] = dict(topic)
    merged["topics_with_message_count"] = list(topics.values())
    (target / "metadata.yaml").write_text(
        yaml.safe_dump({"rosbag2_bagfile_information": merged}, sort_keys=True))


def merge_pieces(capture: str, fmt: str, out_dir: str, piece_dir: str, key: dict,
                 *pieces: dict) -> dict:
    """The task that joins a capture's pieces into OUT/<stem>.<ext> and writes its JSON."""
    if str(_CALIBRATOR_DIR) not in sys.path:
        sys.path.insert(0, str(_CALIBRATOR_DIR))
    from . import atomic_output
    capture, out_dir, piece_dir = pathlib.Path(capture), pathlib.Path(out_dir), pathlib.Path(piece_dir)
    started = time.monotonic()
    failed = [p for p in pieces if p.get("status") != "ok"]
    if failed:
        return {"source": str(capture), "status": "failed", "elapsed_s": None,
                "error": f"piece {failed[0].get('piece')}: {failed[0].get('error')}"}
    try:
        pieces = sorted(pieces, key=lambda p: p["piece"])
        counted = sum(p["points"] for p in pieces)
        written = sum(p["written_points"] for p in pieces)
        if counted != written:
            raise ValueError(f"the pieces wrote {written} points but counted {counted}")
        if sum(p["packets"] for p in pieces) == 0:
            raise ValueError(f"{capture}: no valid HDL-64E S2 data packet in the capture")
        parts = [piece_dir / (f"piece-{p['piece']:04d}" + PIECE_SUFFIX[fmt]) for p in pieces]
        out = out_dir / output_name(capture, fmt)
        with atomic_output(out) as target:
            if fmt == "laz":
                concatenate_laz(parts, target)         # numbered by the pieces themselves
            elif fmt == "las":
                _merge_las(parts, target, compress=False)
            elif fmt == "parquet":
                _merge_parquet(parts, target)
            elif fmt == "mcap":
                _merge_mcap(parts, target)
            elif fmt == "rosbag2":
                _merge_rosbag2(parts, target)
            elif fmt == "pcd":
                from .pcd import merge_pieces as merge_pcd
                organized = bool(pieces[0]["options"].get("organized"))
                written = merge_pcd(parts, target, organized)
                # organized: rows padded or cut to the first scan's width, as one PcdWriter does
                if not organized and written != counted:
                    raise ValueError(f"the merged PCD holds {written} points of {counted}")
            else:
                raise ValueError(f"no merge for {fmt}")
        summary = _merged_summary(pieces, capture, out, fmt)
        summary.update(status="ok", key=key, worker_pid=os.getpid(),
                       output=output_name(capture, fmt), pieces=len(pieces),
                       elapsed_s=round(sum(p["elapsed_s"] for p in pieces)
                                       + time.monotonic() - started, 3),
                       merge_s=round(time.monotonic() - started, 3))
        _write_json_atomically(out_dir / f"{capture.stem}.json", summary)
        shutil.rmtree(piece_dir, ignore_errors=True)
        return summary
    except Exception as error:  # noqa: BLE001 - reported per file, the batch goes on
        return {"source": str(capture), "status": "failed", "elapsed_s": None,
                "error": f"merging the pieces: {type(error).__name__}: {error}"}


def _merged_summary(pieces: list, capture: pathlib.Path, out: pathlib.Path, fmt: str) -> dict:
    from . import _iso, _size
    last = pieces[-1]
    summary = {k: last[k] for k in ("table_id", "table_label", "model", "options")}
    # the last piece's reader went through every frame of the file
    summary.update(source=str(capture), output=str(out), format=fmt, frames=last["frames"])
    for name in ("datagrams", "packets", "points", "scans", "complete_scans", "gaps"):
        summary[name] = sum(p[name] for p in pieces)
    drops = {k: sum(p["drops"][k] for p in pieces) for k in ("no_return", "disabled_laser",
                                                            "dual_duplicate")}
    malformed = {}
    for p in pieces:
        for reason, n in p["drops"]["malformed_packets"].items():
            malformed[reason] = malformed.get(reason, 0) + n
    drops.update(malformed_packets=malformed, frames_skipped=last["drops"]["frames_skipped"])
    summary["drops"] = drops
    firsts = [p["time_span"]["first_s"] for p in pieces if p["time_span"]["first_s"] is not None]
    lasts = [p["time_span"]["last_s"] for p in pieces if p["time_span"]["last_s"] is not None]
    first, end = (min(firsts), max(lasts)) if firsts else (None, None)
    summary["time_span"] = {"first_s": first, "last_s": end, "first_utc": _iso(first),
                            "last_utc": _iso(end),
                            "duration_s": end - first if first is not None else None}
    summary["warnings"] = [w for p in pieces for w in p["warnings"]]
    summary["output_bytes"] = _size(out)
    return summary


@dataclasses.dataclass
class BatchReport:
    results: list            # one dict per capture: status ok / skipped / failed
    wall_s: float
    workers: int

    @property
    def failed(self) -> list:
        return [r for r in self.results if r["status"] == "failed"]

    def table(self) -> str:
        rows = [("file", "status", "packets", "points", "drops", "seconds", "MB")]
        for r in self.results:
            drops = r.get("drops") or {}
            dropped = (drops.get("no_return", 0) + drops.get("dual_duplicate", 0)
                       + drops.get("disabled_laser", 0)
                       + sum((drops.get("malformed_packets") or {}).values())) if drops else ""
            rows.append((pathlib.Path(r["source"]).name, r["status"], str(r.get("packets", "")),
                         str(r.get("points", "")), str(dropped),
                         f"{r['elapsed_s']:.1f}" if r.get("elapsed_s") is not None else "",
                         f"{r['output_bytes'] / 1e6:.1f}" if r.get("output_bytes") else ""))
        widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
        lines = ["  ".join(cell.ljust(w) if i < 2 else cell.rjust(w)
                           for i, (cell, w) in enumerate(zip(row, widths))) for row in rows]
        done = [r for r in self.results if r["status"] == "ok"]
        points = sum(r.get("points", 0) for r in done)
        lines.append(f"{len(done)} exported, {sum(r['status'] == 'skipped' for r in self.results)} "
                     f"skipped (already done), {len(self.failed)} failed; {points / 1e6:.2f} M points "
                     f"in {self.wall_s:.1f} s on {self.workers} worker(s)"
                     + (f" ({points / self.wall_s / 1e6:.2f} M points/s)" if self.wall_s > 0 and points else ""))
        for r in self.failed:
            lines.append(f"FAILED {r['source']}: {r.get('error', 'unknown error')}")
        return "\n".join(lines)


def _clean_stale_staging(out_dir: pathlib.Path, names: set) -> None:
    """Staging left by a killed worker (.NAME.partial-PID, .NAME.json.tmp-PID) of our outputs."""
    for entry in out_dir.iterdir():
        base = entry.name[1:].split(".partial-")[0].split(".tmp-")[0] if entry.name.startswith(".") else None
        if base in names and (".partial-" in entry.name or ".tmp-" in entry.name):
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def run_batch(inputs: Sequence, table, fmt: str, out_dir, options: Optional[ExportOptions] = None,
              workers: Optional[int] = None, scheduler: Optional[str] = None,
              processes: bool = True, progress_stream=None, force: bool = False,
              split_bytes: Optional[int] = DEFAULT_SPLIT_BYTES) -> BatchReport:
    """Export every capture of ``inputs``; see the module docstring."""
    from ..fast import Corrector, FastError
    if fmt not in EXTENSIONS:
        raise BatchError(f"unknown format {fmt!r}")
    options = options or ExportOptions()
    stream = progress_stream or sys.stderr
    table_bytes = table if isinstance(table, bytes) else pathlib.Path(table).read_bytes()
    try:
        table_id = f"{Corrector(table_bytes).table_id:08x}"      # refuse a bad table up front
    except FastError as error:
        raise BatchError(f"{table}: {error}") from None
    captures = find_captures(inputs)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = {output_name(c, fmt) for c in captures} | {f"{c.stem}.json" for c in captures}
    _clean_stale_staging(out_dir, names)
    results, todo = {}, []
    for capture in captures:
        key = job_key(capture, table_id, fmt, options)
        if not force and is_done(out_dir, capture, key, fmt):
            recorded = json.loads((out_dir / f"{capture.stem}.json").read_text())
            recorded.update(status="skipped", elapsed_s=None)
            results[capture] = recorded
        else:
            todo.append((capture, key))
    started = time.monotonic()
    n_workers = 0
    if todo:
        n_workers = _run_on_dask(todo, table_bytes, fmt, out_dir, options, workers, scheduler,
                                 processes, results, stream, len(captures), force, split_bytes)
    report = BatchReport(results=[results[c] for c in captures], wall_s=time.monotonic() - started,
                         workers=n_workers)
    _write_json_atomically(out_dir / "_batch.json", {
        "table_id": table_id, "format": fmt, "options": options.key(), "wall_s": report.wall_s,
        "workers": n_workers,
        "files": [{k: r.get(k) for k in ("source", "status", "packets", "points", "error")}
                  for r in report.results]})
    return report


def _run_on_dask(todo, table_bytes, fmt, out_dir, options, workers, scheduler, processes,
                 results, stream, total, force=False, split_bytes=None) -> int:
    import logging
    from dask.distributed import Client, LocalCluster, as_completed
    for name in ("distributed", "tornado", "asyncio"):       # the scheduler's INFO chatter
        logging.getLogger(name).setLevel(logging.WARNING)
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        workers = workers or os.cpu_count() or 1
        # spawned worker processes import beamcal from this checkout
        path = os.environ.get("PYTHONPATH", "")
        if str(_CALIBRATOR_DIR) not in path.split(os.pathsep):
            os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(_CALIBRATOR_DIR), path) if p)
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                               dashboard_address=None, memory_limit=0, silence_logs=40)
        client = Client(cluster)
    try:
        n_workers = len(client.scheduler_info().get("workers", {})) or (workers or 0)
        stream.write(f"batch: {len(todo)} of {total} captures to export on {n_workers} worker(s)"
                     f"{' at ' + scheduler if scheduler else ''}\n")
        futures = {}
        for capture, key in todo:
            digest = key_digest(key)
            plan = [(0, None)]
            if split_bytes and fmt in SPLIT_FORMATS:
                plan = plan_pieces(capture, split_bytes)
            for old in out_dir.glob(f".{capture.stem}.pieces-*"):   # pieces of other options
                if old.name != f".{capture.stem}.pieces-{digest}":
                    shutil.rmtree(old, ignore_errors=True)
            if len(plan) == 1:
                future = client.submit(run_one, str(capture), table_bytes, fmt, str(out_dir),
                                       options.key(), key, not force,
                                       key=f"beamcal-export-{capture.stem}-{digest}", pure=False)
            else:
                where = pieces_dir(out_dir, capture, key)
                if force:
                    shutil.rmtree(where, ignore_errors=True)
                counts = []
                if fmt in COUNTED_FORMATS:
                    # compressed in the pieces: each needs its first scan number before it starts
                    counts = [client.submit(count_piece, str(capture), table_bytes, options.key(),
                                            a, b, key=f"beamcal-count-{capture.stem}-{digest}-{k}",
                                            pure=False)
                              for k, (a, b) in enumerate(plan[:-1])]
                parts = [client.submit(run_piece, str(capture), table_bytes, fmt, str(where),
                                       options.key(), key, k, a, b, *counts[:k],
                                       key=f"beamcal-piece-{capture.stem}-{digest}-{k}", pure=False)
                         for k, (a, b) in enumerate(plan)]
                future = client.submit(merge_pieces, str(capture), fmt, str(out_dir), str(where),
                                       key, *parts, key=f"beamcal-merge-{capture.stem}-{digest}",
                                       pure=False)
                stream.write(f"batch: {capture.name}: {len(plan)} pieces\n")
            futures[future] = capture
        done = total - len(todo)
        for future in as_completed(futures):
            capture = futures[future]
            try:
                result = future.result()
            except Exception as error:  # noqa: BLE001 - e.g. KilledWorker after the retries
                result = {"source": str(capture), "status": "failed",
                          "error": f"{type(error).__name__}: {error}", "elapsed_s": None}
            future.release()
            results[capture] = result
            done += 1
            if result["status"] == "ok":
                line = (f"{result['points'] / 1e6:.2f} M points, {result['elapsed_s']:.1f} s")
            else:
                line = f"FAILED: {result.get('error')}"
            stream.write(f"batch: [{done}/{total}] {capture.name}: {line}\n")
            stream.flush()
        return n_workers
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
