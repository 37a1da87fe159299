"""The firmware's float32 correction kernel from Python (cffi, API mode), chunked.

    from beamcal.fast import Corrector
    corrector = Corrector("calibrated.bcal")          # or a CalibrationTable; azimuth="rounded"
    stream = corrector.stream("drive.pcap")           # or packet bytes, or an iterable of payloads
    for chunk in stream:                              # bounded memory: chunk_packets at a time
        chunk.x_m, chunk.ring, chunk.time_s ...       # column arrays; chunk.array: structured
    stream.stats                                      # packets, points, drops by reason

``stream(..., columns=("x_m", "y_m", "z_m", "intensity"))`` computes only those columns (x, y, z
always; the kernel skips the others): what a consumer does not read costs nothing.

Azimuth: the firing angle of the points is ε + φ without rounding (default, "interpolated"), or
rounded to 0.01° as velodyne-decoder 3.1 does (``azimuth="rounded"``: the firmware's
BC_AZIMUTH_ROUNDED, ``beamcal-correct --azimuth rounded``, ``packets.decode_packets(azimuth=
"rounded")``); the azimuth_cdeg column is ε in both modes.

The extension ``_beamcal_fast`` is built by ``make build-python-ext`` (tools/build_fast.py) from
the CMake-built libbeamcal.a into BUILD/python/ (BUILD: $BEAMCAL_BUILD, default build/).
Points are the kernel's, bit for bit (the same as ``beamcal-correct --csv``); the float64
reference (beamcal.model) stays the truth in the tests. Pcaps are read by the firmware's libpcap
reader, so packet indices and drop counts are those of beamcal-correct.

Time: every packet carries GPS µs past the top of the hour. With a capture time (pcap record
stamps, or given) it is resolved to the absolute time nearest the capture time (each packet on
its own, so an hour rollover inside a capture is exact); without one, the hour count is unwrapped
along the stream from ``reference_unix_s`` (default 0: seconds since the first hour).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.machinery
import importlib.util
import os
import pathlib
import sys
import threading
from typing import Iterator, Optional

import numpy as np

from . import protocol_constants as pc
from .packets import AZIMUTH_INTERPOLATED, AZIMUTH_MODES, AZIMUTH_ROUNDED

PACKET_BYTES = pc.SENSOR_PACKET["packet_bytes"]
POINTS_PER_PACKET = pc.SENSOR_PACKET["points_per_packet"]
DATA_PORT = pc.SENSOR_PACKET["data_port"]
HOUR_S = 3600.0
# ≈ 98 k points, 1.6 MB of the bench's columns (2.1 MB with every kernel column): two chunks
# alive (the one the consumer holds, the one being made) stay in the cache. Streaming 8000
# packets (tools/bench_binding.py's, load 6.7), Mpts/s by chunk size 64 / 128 / 256 / 512 /
# 1000 / 2048 packets: the bench's columns 466 / 579 / 687 / 644 / 635 / 655, the same with
# the consumer summing x and z 285 / 350 / 429 / 319 / 327 / 349, every column 196 / 253 /
# 291 / 219 / 227 / 232 (it was 2048).
DEFAULT_CHUNK_PACKETS = 256

POINT_DTYPE = np.dtype([
    ("x_m", "<f4"), ("y_m", "<f4"), ("z_m", "<f4"),
    ("intensity", "u1"), ("laser", "u1"), ("ring", "u1"), ("block", "u1"),
    ("azimuth_cdeg", "<u2"), ("range_raw", "<u2"), ("time_offset_100ns", "<u2"),
    ("packet", "<u8"), ("time_s", "<f8")])
# one row per datagram, filled by the extension in the same pass as the points (the C struct
# bcf_packet: hence align=True); points: how many of the chunk's points are this datagram's
PACKET_DTYPE = np.dtype([("index", "<u8"), ("gps_us", "<u4"), ("capture_s", "<f8"),
                         ("time_s", "<f8"), ("status", "u1"), ("dual", "u1"),
                         ("points", "<u2")], align=True)

_ROOT = pathlib.Path(__file__).resolve().parents[2]
_EXTENSION = None


class FastError(ValueError):
    """Input the binding refuses (bad table, not a capture, no sensor data): names the file."""


class NoSensorData(FastError):
    """A capture without one valid HDL-64E S2 data packet."""


def extension_dirs() -> list:
    dirs = []
    if os.environ.get("BEAMCAL_FAST_DIR"):
        dirs.append(pathlib.Path(os.environ["BEAMCAL_FAST_DIR"]))
    if os.environ.get("BEAMCAL_BUILD"):
        dirs.append(pathlib.Path(os.environ["BEAMCAL_BUILD"]) / "python")
    dirs.append(_ROOT / "build" / "python")
    return dirs


def extension():
    """The compiled ``_beamcal_fast`` module (ffi, lib); a clear error if not built."""
    global _EXTENSION
    if _EXTENSION is not None:
        return _EXTENSION
    for directory in extension_dirs():
        for candidate in sorted(directory.glob("_beamcal_fast*.so")):
            loader = importlib.machinery.ExtensionFileLoader("_beamcal_fast", str(candidate))
            spec = importlib.util.spec_from_file_location("_beamcal_fast", candidate, loader=loader)
            module = importlib.util.module_from_spec(spec)
            loader.exec_module(module)
            try:
                matches = module.ffi.sizeof("bcf_packet") == PACKET_DTYPE.itemsize and \
                    module.ffi.offsetof("bcf_packet", "points") == PACKET_DTYPE.fields["points"][1]
            except module.ffi.error:            # an extension older than bcf_packet
                matches = False
            if not matches:
                raise ImportError(f"{candidate}: built from an older tools/build_fast.py (its "
                                  "bcf_packet is not PACKET_DTYPE): run `make build-python-ext`")
            _EXTENSION = module
            return module
    raise ImportError("beamcal.fast: the extension _beamcal_fast is not built (looked in "
                      + ", ".join(map(str, extension_dirs())) + "): run `make build-python-ext`")


def _text(ffi, pointer) -> str:
    return ffi.string(pointer).decode("utf-8", "replace") if pointer != ffi.NULL else ""


# ----------------------------------------------------------------------------- time

def resolve_gps_time_s(gps_us: np.ndarray, capture_s: np.ndarray) -> np.ndarray:
    """Absolute time [s] of GPS µs-past-the-hour stamps: the value ≡ gps (mod 1 h) nearest the
    capture time (each element on its own; valid while the clocks disagree by < 30 min)."""
    gps_s = np.asarray(gps_us, dtype=np.float64) * 1e-6
    capture_s = np.asarray(capture_s, dtype=np.float64)
    hour = np.round((capture_s - gps_s) / HOUR_S) * HOUR_S
    return hour + gps_s


class _HourUnwrapper:
    """GPS stamps without capture times: count hour rollovers along the stream."""

    def __init__(self, reference_unix_s: float = 0.0):
        self.reference_s = float(reference_unix_s)
        self.base_s = None
        self.last_s = None

    def __call__(self, gps_us: np.ndarray) -> np.ndarray:
        gps_s = np.asarray(gps_us, dtype=np.float64) * 1e-6
        if len(gps_s) == 0:
            return gps_s
        if self.base_s is None:
            self.base_s = float(resolve_gps_time_s(gps_s[:1] * 1e6, [self.reference_s])[0] - gps_s[0]) \
                if self.reference_s else 0.0
            self.last_s = float(gps_s[0])
        previous = np.concatenate([[self.last_s], gps_s[:-1]])
        wraps = np.cumsum(gps_s - previous < -HOUR_S / 2)
        out = self.base_s + gps_s + HOUR_S * wraps
        self.base_s += HOUR_S * float(wraps[-1])
        self.last_s = float(gps_s[-1])
        return out


# ----------------------------------------------------------------------------- results

@dataclasses.dataclass
class CorrectionStats:
    """Everything counted on one stream; nothing is dropped without a count here."""
    datagrams: int = 0            # sensor-port UDP payloads given to the kernel
    packets: int = 0              # of those, accepted (valid HDL-64E S2 data packets)
    points: int = 0
    no_return: int = 0
    disabled_laser: int = 0
    dual_duplicate: int = 0
    malformed: dict = dataclasses.field(default_factory=dict)      # reason -> datagrams
    frames: Optional[int] = None                                   # pcap records (pcap input)
    frames_skipped: dict = dataclasses.field(default_factory=dict)  # reason -> frames (pcap input)
    first_time_s: Optional[float] = None
    last_time_s: Optional[float] = None
    table_id: int = 0
    warnings: list = dataclasses.field(default_factory=list)   # e.g. a truncated last record

    @property
    def malformed_total(self) -> int:
        return int(sum(self.malformed.values()))

    def as_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["table_id"] = f"{self.table_id:08x}"
        out["malformed_total"] = self.malformed_total
        return out


class _Columns(dict):
    """The chunk's columns; derived ones (ring, time_s, packet) are computed on first access, so
    a consumer of x, y, z only pays for the kernel's own output."""

    def __init__(self, columns: dict, derive=None):
        super().__init__(columns)
        self._derive = derive or {}

    def __missing__(self, name):
        if name in self._derive:
            value = self._derive.pop(name)()
            self[name] = value
            return value
        raise KeyError(name)

    def __contains__(self, name):
        return dict.__contains__(self, name) or name in self._derive

    def materialise(self) -> "_Columns":
        for name in list(self._derive):
            self[name]
        return self

    def keys(self):
        self.materialise()
        return dict.keys(self)

    def items(self):
        self.materialise()
        return dict.items(self)

    def values(self):
        self.materialise()
        return dict.values(self)

    def __iter__(self):
        return iter(self.keys())


class PointChunk:
    """Points of consecutive packets as column arrays (views of one allocation).

    Columns: x_m, y_m, z_m (float32, sensor frame), intensity, laser, ring, block (uint8),
    azimuth_cdeg, range_raw, time_offset_100ns (uint16), packet (uint64, datagram index in the
    stream, as beamcal-correct's CSV), time_s (float64 absolute firing time). ``packets``: one
    PACKET_DTYPE row per datagram of the chunk (accepted or not), ``packet_base`` the stream
    index of its first row (``packets[point.packet - packet_base]`` is a point's packet)."""

    COLUMNS = POINT_DTYPE.names

    def __init__(self, columns, packets: np.ndarray, packet_base: int = 0, length=None):
        self.columns = columns if isinstance(columns, _Columns) else _Columns(columns)
        self.packets = packets
        self.packet_base = packet_base
        # every column has the length of x_m (a kernel column, never derived)
        self._length = len(dict.__getitem__(self.columns, "x_m")) if length is None else length

    def __getattr__(self, name):
        columns = self.__dict__.get("columns")
        if columns is not None and name in POINT_DTYPE.names:
            if name not in columns:
                raise AttributeError(f"column {name!r} was not computed (stream(columns=...))")
            return columns[name]
        raise AttributeError(name)

    def __len__(self) -> int:
        return self._length

    @property
    def xyz_m(self) -> np.ndarray:
        return np.stack([self.x_m, self.y_m, self.z_m], axis=1)

    @property
    def names(self) -> tuple:
        """The columns this chunk has, in POINT_DTYPE order."""
        return tuple(n for n in POINT_DTYPE.names if n in self.columns)

    @property
    def array(self) -> np.ndarray:
        """The points as one structured array of POINT_DTYPE (a copy; only the computed
        columns when the stream chose some)."""
        names = self.names
        dtype = POINT_DTYPE if len(names) == len(POINT_DTYPE.names) else \
            np.dtype([(n, POINT_DTYPE[n]) for n in names])
        out = np.empty(len(self), dtype)
        for name in names:
            out[name] = self.columns[name]
        return out

    def take(self, index) -> "PointChunk":
        return PointChunk({k: v[index] for k, v in self.columns.items()}, self.packets,
                          self.packet_base)

    def packet_dual(self) -> np.ndarray:
        """(N,) bool: the point comes from a dual-return packet."""
        if len(self.packets) == 0:
            return np.zeros(len(self), bool)
        return self.packets["dual"][(self.packet - np.uint64(self.packet_base)).astype(np.intp)] != 0

    @staticmethod
    def concatenate(chunks) -> "PointChunk":
        chunks = list(chunks)
        if not chunks:
            return PointChunk({n: np.empty(0, POINT_DTYPE[n]) for n in POINT_DTYPE.names},
                              np.empty(0, PACKET_DTYPE))
        columns = {n: np.concatenate([c.columns[n] for c in chunks]) for n in chunks[0].names}
        packets = np.concatenate([c.packets for c in chunks])
        base = chunks[0].packet_base
        if len(packets) and np.any(packets["index"] != base + np.arange(len(packets), dtype=np.uint64)):
            # not consecutive chunks of one stream: keep the packets of the points only
            return PointChunk(columns, np.empty(0, PACKET_DTYPE), 0)
        return PointChunk(columns, packets, base)


# ----------------------------------------------------------------------------- corrector

def _table_bytes(table) -> tuple:
    """(bytes, CalibrationTable, name) of a .bcal path, bytes or CalibrationTable."""
    from . import table_io
    from .model import CalibrationTable
    if isinstance(table, CalibrationTable):
        try:
            return table_io.table_to_bytes(table), table, "CalibrationTable"
        except table_io.TableError as error:
            raise FastError(f"invalid calibration table: {error}") from None
    if isinstance(table, (bytes, bytearray, memoryview)):
        return bytes(table), None, "table bytes"
    path = pathlib.Path(table)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise FastError(f"{path}: cannot read the calibration table: {error.strerror or error}") from None
    return data, None, str(path)


_KERNEL_COLUMNS = (("x_m", np.float32), ("y_m", np.float32), ("z_m", np.float32),
                   ("intensity", np.uint8), ("laser", np.uint8), ("block", np.uint8),
                   ("time_offset_100ns", np.uint16), ("azimuth_cdeg", np.uint16),
                   ("range_raw", np.uint16))
_DERIVED_COLUMNS = (("time_s", np.float64), ("packet", np.uint64), ("ring", np.uint8))
_REQUIRED_COLUMNS = ("x_m", "y_m", "z_m")
# a derived column needs this kernel column
_DERIVED_FROM = {"time_s": "time_offset_100ns", "ring": "laser", "packet": None}


def _column_set(columns) -> tuple:
    """(kernel columns to compute, derived columns to offer) of a ``columns=`` choice."""
    if columns is None or isinstance(columns, (str, tuple)):
        return _column_set_cached(columns)     # a stream per chunk of payloads: no re-parse
    return _column_set_uncached(columns)


@functools.lru_cache(maxsize=64)
def _column_set_cached(columns) -> tuple:
    return _column_set_uncached(columns)


def _column_set_uncached(columns) -> tuple:
    if columns is None:
        return tuple(n for n, _ in _KERNEL_COLUMNS), tuple(n for n, _ in _DERIVED_COLUMNS)
    if isinstance(columns, str):
        columns = (columns,)
    columns = tuple(columns)
    unknown = [c for c in columns if c not in POINT_DTYPE.names]
    if unknown:
        raise ValueError(f"unknown column(s) {', '.join(map(repr, unknown))}; the columns are "
                         + ", ".join(POINT_DTYPE.names))
    derived = tuple(n for n, _ in _DERIVED_COLUMNS if n in columns)
    wanted = set(columns) | set(_REQUIRED_COLUMNS) | {_DERIVED_FROM[d] for d in derived if _DERIVED_FROM[d]}
    return tuple(n for n, _ in _KERNEL_COLUMNS if n in wanted), derived


class _BufferPool:
    """Output columns for the kernel, reused once no chunk refers to them any more (fresh pages
    cost more than the kernel itself: page faults on every new 10 MB chunk)."""

    def __init__(self, keep: int = 3):
        self.keep = keep
        self.sets = []          # [(raw uint8 array, {name: view}, bcf_columns pointers)]
        self.lock = threading.Lock()

    def get(self, capacity: int, kernel_columns: tuple) -> tuple:
        """({name: array of capacity}, bcf_columns * with NULL for the columns not computed)."""
        with self.lock:
            columns, pointers = self._get(capacity)
        if len(kernel_columns) == len(_KERNEL_COLUMNS):
            return columns, pointers["all"]
        key = kernel_columns
        if key not in pointers:
            ffi = extension().ffi
            subset = ffi.new("bcf_columns *")
            for name in kernel_columns:
                setattr(subset, name, getattr(pointers["all"], name))
            pointers[key] = subset
        return columns, pointers[key]

    def get_for_chunk(self, capacity: int, kernel_columns: tuple) -> tuple:
        """get() for Corrector._chunk, which only slices the columns (new views: the chunk
        holds the set): the pool's own dict, no copy; the subset pointers by a dict lookup."""
        with self.lock:
            columns, pointers = self._get(capacity, copy=False)
        if len(kernel_columns) == len(_KERNEL_COLUMNS):
            return columns, pointers["all"]
        subset = pointers.get(kernel_columns)
        if subset is None:
            return self.get(capacity, kernel_columns)
        return columns, subset

    def _get(self, capacity: int, copy: bool = True) -> tuple:
        for raw, columns, pointers in self.sets:
            # free when only the pool refers to it: the list's tuple, `raw` here, getrefcount's
            # argument and the pool's own views (a chunk's views would add more)
            if sys.getrefcount(raw) == 3 + len(columns) and len(columns["x_m"]) >= capacity:
                if len(columns["x_m"]) == capacity:
                    return (dict(columns) if copy else columns), pointers
                return {k: v[:capacity] for k, v in columns.items()}, pointers
        # columns 64-byte aligned and staggered by 5 cache lines: columns whose starts were equal
        # modulo 4096 (a capacity of k * 1024 points) made every store of a point hit the same
        # L1 set in all nine streams (more ways than the cache has), halving the kernel's rate
        offsets, total = {}, 0
        for k, (name, dtype) in enumerate(_KERNEL_COLUMNS + _DERIVED_COLUMNS):
            total += (-total) % 4096 + 320 * k
            offsets[name] = total
            total += (capacity * np.dtype(dtype).itemsize + 63) // 64 * 64
        raw = np.empty(total, np.uint8)
        columns = {name: raw[offsets[name]:offsets[name] + capacity * np.dtype(dtype).itemsize].view(dtype)
                   for name, dtype in _KERNEL_COLUMNS + _DERIVED_COLUMNS}
        ffi = extension().ffi
        every = ffi.new("bcf_columns *")
        for name, _ in _KERNEL_COLUMNS:
            array = columns[name]
            setattr(every, name, ffi.cast(ffi.typeof(getattr(every, name)), array.ctypes.data))
        pointers = {"all": every}
        entry = (raw, columns, pointers)
        if len(self.sets) < self.keep:
            self.sets.append(entry)
        else:
            self.sets.pop(0)
            self.sets.append(entry)
        return columns, pointers


class _ChunkContext:
    """What the chunks of one stream share: the C time state (the hour count), the counters
    (zeroed by each bcf_correct_chunk) and the packet table the chunks' ``packets`` are rows of
    (a block of up to _PACKET_BLOCK rows at a time). Made once per stream: per chunk, these cffi
    allocations, a structured np.empty and the from_buffer calls were a fifth of the Python
    time of a chunk, which was itself a quarter of the binding's (tools/bench_binding.py)."""

    __slots__ = ("ffi", "time_state", "counters", "counts", "block", "block_ptr", "at")

    def __init__(self, ffi, reference_s: float):
        self.ffi = ffi
        self.time_state = ffi.new("bcf_time_state *", {"reference_s": reference_s})
        self.counters = ffi.new("bc_correct_counters *")
        # packets, points, no_return, disabled_laser, dual_duplicate: one unpack
        self.counts = ffi.cast("uint64_t *", self.counters)
        self.block = self.block_ptr = None
        self.at = 0

    def packet_rows(self, count: int) -> tuple:
        """(rows of PACKET_DTYPE, their bcf_packet pointer) for a chunk of count datagrams."""
        if self.block is None or self.at + count > len(self.block):
            self.block = np.empty(max(count, min(4 * count, _PACKET_BLOCK)), PACKET_DTYPE)
            self.block_ptr = self.ffi.from_buffer("bcf_packet[]", self.block)
            self.at = 0
        at = self.at
        self.at = at + count
        return self.block[at:at + count], self.block_ptr + at


# rows of the packet table allocated at a time, at most (a chunk's rows are a view of one
# block of up to 4 chunks' rows): 2048 rows are 80 KB, below malloc's mmap threshold (a larger
# block was fresh pages, page faults, on every stream)
_PACKET_BLOCK = 2048


class Corrector:
    """The firmware kernel initialised from one calibration table; ``azimuth``: "interpolated"
    (default) or "rounded" (see the module docstring)."""

    def __init__(self, table, azimuth: str = AZIMUTH_INTERPOLATED):
        if azimuth not in AZIMUTH_MODES:
            raise ValueError(f"azimuth must be one of {', '.join(AZIMUTH_MODES)}, not {azimuth!r}")
        self._pools = threading.local()
        ext = extension()
        self._ffi, self._lib = ext.ffi, ext.lib
        data, parsed, name = _table_bytes(table)
        self.name = name
        ffi, lib = self._ffi, self._lib
        self._table = ffi.new("bc_table *")
        diagnostic = ffi.new("bc_table_diagnostic *", {"laser": -1, "field": ffi.NULL})
        buffer = ffi.from_buffer(data)
        status = lib.bc_table_parse(buffer, len(data), self._table, diagnostic)
        if status != 0:
            where = ffi.new("char[96]")
            lib.bc_table_diagnostic_text(diagnostic, where, 96)
            raise FastError(f"{name}: invalid calibration table: {_text(ffi, lib.bc_strerror(status))}"
                            f"{_text(ffi, where)}")
        kernel = ffi.new("bc_kernel **")
        st = ffi.new("bc_status *")
        memory = lib.bcf_kernel_new(self._table, kernel, st)
        if memory == ffi.NULL:
            raise FastError(f"{name}: kernel init failed: {_text(ffi, lib.bc_strerror(st[0]))}")
        self._memory = ffi.gc(memory, lib.bcf_kernel_free)
        self._kernel = kernel[0]
        lib.bc_kernel_set_azimuth_mode(self._kernel, lib.BC_AZIMUTH_ROUNDED if azimuth == AZIMUTH_ROUNDED
                                       else lib.BC_AZIMUTH_INTERPOLATED)
        self.azimuth = AZIMUTH_ROUNDED if lib.bc_kernel_azimuth_mode(self._kernel) == \
            lib.BC_AZIMUTH_ROUNDED else AZIMUTH_INTERPOLATED
        self.kernel_path = _text(ffi, lib.bc_kernel_path(self._kernel))
        self.table_id = int(lib.bc_kernel_table_id(self._kernel))
        self.laser_count = int(self._table.laser_count)
        self.model = _text(ffi, lib.bc_model_name(self._table.model_id))
        self.label = _text(ffi, self._table.label)
        if parsed is None:
            from . import table_io
            parsed = table_io.table_from_bytes(data)
        self.table = parsed
        # ring: rank of the vertical angle, 0 = lowest beam (the velodyne ROS driver's order)
        ring = np.zeros(256, np.uint8)
        order = np.argsort(np.asarray(parsed.vert_correction_rad[:self.laser_count]), kind="stable")
        ring[order] = np.arange(self.laser_count, dtype=np.uint8)
        self.ring_of_laser = ring
        self._reasons = {}
        self._status_count = int(lib.BC_STATUS_COUNT)
        for code in range(int(lib.BC_STATUS_COUNT)):
            text = _text(ffi, lib.bc_strerror(code))
            self._reasons[code] = text.split(":", 1)[0] if ":" in text else text.replace(" ", "_")

    # --- one batch -----------------------------------------------------------------------
    def _buffers(self) -> _BufferPool:
        """This thread's output buffers: a pool shared by threads would hand one free set to two
        of them (a set counts as taken only once the chunk's views of it exist)."""
        pool = getattr(self._pools, "pool", None)
        if pool is None:
            pool = self._pools.pool = _BufferPool()
        return pool

    def _chunk(self, data, lengths, capture_s, stats, first_index, ctx: "_ChunkContext",
               columns=(tuple(n for n, _ in _KERNEL_COLUMNS), tuple(n for n, _ in _DERIVED_COLUMNS)),
               data_ptr=None, lengths_ptr=None) -> PointChunk:
        """Correct the datagrams in data (count, stride) uint8 (lengths: their true lengths,
        capture_s: their capture times or None) into one PointChunk; one call into C.
        data_ptr, lengths_ptr: cffi pointers to data and lengths when the caller has them (a
        stream's reused or sliced buffers), else made here."""
        ffi, lib = self._ffi, self._lib
        kernel_columns, derived_columns = columns
        count = data.shape[0]
        cols, out = self._buffers().get_for_chunk(count * POINTS_PER_PACKET, kernel_columns)
        packets, packets_ptr = ctx.packet_rows(count)
        time_state = ctx.time_state
        if capture_s is not None:
            packets["capture_s"] = capture_s
        time_state.capture_unknown = capture_s is None     # C sets NaN: no numpy fill
        if data_ptr is None:
            if not data.flags.c_contiguous:
                data = np.ascontiguousarray(data)
            data_ptr = ffi.from_buffer("uint8_t[]", data)
        if lengths_ptr is None:
            if lengths.dtype != np.uint32 or not lengths.flags.c_contiguous:
                lengths = np.ascontiguousarray(lengths, dtype=np.uint32)
            lengths_ptr = ffi.from_buffer("uint32_t[]", lengths)
        counters = ctx.counters                # zeroed by bcf_correct_chunk
        time_state.have_time = 0           # first / last of this call; the hour count carries on
        n = lib.bcf_correct_chunk(self._kernel, data_ptr, data.shape[1], lengths_ptr, count,
                                  first_index, out, counters, packets_ptr, time_state)
        accepted, points, no_return, disabled, duplicate = ffi.unpack(ctx.counts, 5)
        stats.datagrams += count
        stats.packets += accepted
        stats.points += points
        stats.no_return += no_return
        stats.disabled_laser += disabled
        stats.dual_duplicate += duplicate
        if accepted != count:
            for code, value in enumerate(ffi.unpack(counters.malformed, self._status_count)):
                if value:
                    reason = self._reasons[code]
                    stats.malformed[reason] = stats.malformed.get(reason, 0) + int(value)
        if time_state.have_time:
            first, last = float(time_state.first_s), float(time_state.last_s)
            stats.first_time_s = first if stats.first_time_s is None else min(stats.first_time_s, first)
            stats.last_time_s = last if stats.last_time_s is None else max(stats.last_time_s, last)
        columns = {name: cols[name][:n] for name in kernel_columns}
        if not derived_columns:
            return PointChunk(_Columns(columns), packets, first_index, n)

        def expand(name):
            result = cols[name][:n]
            pointer = {k: ffi.NULL for k, _ in _DERIVED_COLUMNS}
            pointer[name] = ffi.from_buffer(result)
            offsets = columns.get("time_offset_100ns")
            lasers = columns.get("laser")
            lib.bcf_expand(ffi.from_buffer("bcf_packet[]", packets), count,
                           ffi.NULL if offsets is None else ffi.from_buffer("uint16_t[]", offsets),
                           ffi.NULL if lasers is None else ffi.from_buffer("uint8_t[]", lasers),
                           ffi.from_buffer("uint8_t[]", self.ring_of_laser),
                           ffi.cast("double *", pointer["time_s"]),
                           ffi.cast("uint64_t *", pointer["packet"]),
                           ffi.cast("uint8_t *", pointer["ring"]))
            return result

        derive = {name: (lambda name=name: expand(name)) for name in derived_columns}
        return PointChunk(_Columns(columns, derive), packets, first_index, n)

    # --- public API ----------------------------------------------------------------------
    def correct_packets(self, payloads, capture_s=None) -> PointChunk:
        """All points of a few datagrams (bytes, a list of bytes, or a (N, 1206) uint8 array)."""
        return PointChunk.concatenate(self.stream(payloads, capture_s=capture_s))

    def correct_pcap(self, path, port: int = DATA_PORT) -> PointChunk:
        """All points of a (small) capture in one chunk; use stream() for large files."""
        return PointChunk.concatenate(self.stream(path, port=port))

    def stream(self, source, chunk_packets: int = DEFAULT_CHUNK_PACKETS, capture_s=None,
               port: int = DATA_PORT, reference_unix_s: float = 0.0,
               require_data: bool = True, columns=None, skip_datagrams: int = 0,
               count_range: Optional[tuple] = None) -> "PointStream":
        """Chunks of points of a pcap / pcapng path, packet bytes, a (N, 1206) uint8 array or an
        iterable of payloads (bytes, or (capture_s, bytes) pairs). See the module docstring for
        time; ``require_data``: raise NoSensorData at the end if no packet was valid;
        ``columns``: the point columns to compute (default all of POINT_DTYPE).

        A piece of a capture (pcap sources): ``skip_datagrams`` sensor datagrams are read past
        without correcting them (the points' packet indices stay those of the whole capture);
        with ``count_range=(a, b)`` only datagrams a <= index < b are counted in ``stats``, the
        others in ``outside_stats`` (so the pieces of a capture add up to the whole)."""
        if chunk_packets < 1:
            raise ValueError(f"chunk_packets must be ≥ 1, not {chunk_packets}")
        if skip_datagrams and isinstance(source, (bytes, bytearray, memoryview)) or \
                skip_datagrams < 0:
            raise ValueError("skip_datagrams: only for pcap sources, and ≥ 0")
        stream = PointStream(self, source, int(chunk_packets), capture_s, int(port),
                             reference_unix_s, require_data, _column_set(columns))
        stream.skip_datagrams = int(skip_datagrams)
        stream.count_range = tuple(count_range) if count_range is not None else None
        return stream


class PointStream:
    """An iterator of PointChunk over one source; ``stats`` fills as it runs."""

    def __init__(self, corrector: Corrector, source, chunk_packets, capture_s, port,
                 reference_unix_s, require_data, columns=None):
        self.corrector = corrector
        self.columns = columns or _column_set(None)
        self.source = source
        self.chunk_packets = chunk_packets
        self.capture_s = capture_s
        self.port = port
        self.require_data = require_data
        self.stats = CorrectionStats(table_id=corrector.table_id)
        self.outside_stats = CorrectionStats(table_id=corrector.table_id)
        self.skip_datagrams = 0
        self.count_range = None
        self.reference_unix_s = float(reference_unix_s)
        self.name = str(source) if isinstance(source, (str, os.PathLike)) else "payloads"

    def __iter__(self) -> Iterator[PointChunk]:
        if isinstance(self.source, (str, os.PathLike)):
            chunks = self._pcap_chunks(os.fspath(self.source))
        else:
            chunks = self._payload_chunks(self.source)
        index = self.skip_datagrams
        # the hour count of GPS stamps without capture times (in C), the counters and the
        # packet table, kept across chunks
        ctx = _ChunkContext(self.corrector._ffi, self.reference_unix_s)
        correct, columns = self.corrector._chunk, self.columns
        for data, lengths, capture, data_ptr, lengths_ptr in chunks:
            if self.count_range is None:            # the common case: no piece boundaries
                yield correct(data, lengths, capture, self.stats, index, ctx, columns,
                              data_ptr, lengths_ptr)
            else:
                for lo, hi, stats in self._pieces(index, data.shape[0]):
                    yield correct(data[lo:hi], lengths[lo:hi],
                                  None if capture is None else capture[lo:hi], stats,
                                  index + lo, ctx, columns)
            index += data.shape[0]
        if self.require_data and self.stats.packets + self.outside_stats.packets == 0:
            if self.stats.datagrams == 0:
                raise NoSensorData(f"{self.name}: no UDP datagrams to port {self.port}: "
                                   "not an HDL-64E S2 data capture?")
            raise NoSensorData(f"{self.name}: none of the {self.stats.datagrams} sensor datagrams is "
                               "a valid HDL-64E S2 data packet (another sensor model?)")

    def _pieces(self, index: int, count: int):
        """(lo, hi, stats) of a batch of datagrams index … index + count: cut at count_range."""
        if self.count_range is None:
            yield 0, count, self.stats
            return
        a, b = self.count_range
        cuts = sorted({0, count, *(min(max(x - index, 0), count) for x in (a, b))})
        for lo, hi in zip(cuts, cuts[1:]):
            inside = a <= index + lo < b
            yield lo, hi, self.stats if inside else self.outside_stats

    def _pcap_chunks(self, path: str):
        ffi, lib = self.corrector._ffi, self.corrector._lib
        if not os.path.isfile(path):
            raise FastError(f"{path}: no such file")
        errbuf = ffi.new("char[]", int(lib.BC_PCAP_ERRBUF_SIZE))
        reader = lib.bc_pcap_open(os.fsencode(path), errbuf)
        if reader == ffi.NULL:
            message = _text(ffi, errbuf)
            raise FastError(message if path in message else f"{path}: {message}")
        try:
            lib.bc_pcap_set_port_filter(reader, self.port)
            if self.skip_datagrams:
                skipped = lib.bcf_pcap_skip(reader, self.skip_datagrams)
                if skipped < 0:
                    raise FastError(f"{path}: {_text(ffi, lib.bc_pcap_error(reader))}")
            stride = PACKET_BYTES
            count = ffi.new("size_t *")
            # reused: a chunk keeps nothing of the raw datagrams
            data = np.empty((self.chunk_packets, stride), np.uint8)
            lengths = np.empty(self.chunk_packets, np.uint32)
            stamps = np.empty(self.chunk_packets, np.uint64)
            data_ptr = ffi.from_buffer("uint8_t[]", data)
            lengths_ptr = ffi.from_buffer("uint32_t[]", lengths)
            while True:
                rc = lib.bcf_pcap_read(reader, data_ptr, stride, self.chunk_packets,
                                       lengths_ptr, ffi.cast("uint64_t *", stamps.ctypes.data),
                                       count)
                n = int(count[0])
                self._pcap_counters(reader)
                if n:
                    yield data[:n], lengths[:n], stamps[:n] * 1e-9, data_ptr, lengths_ptr
                if rc < 0:
                    message = _text(ffi, lib.bc_pcap_error(reader))
                    if "truncated dump file" in message:
                        # a capture cut short (recorder stopped): the last record is counted,
                        # everything before it is good (as beamcal.pcap reads it)
                        skipped = self.stats.frames_skipped
                        skipped["truncated_record"] = skipped.get("truncated_record", 0) + 1
                        self.stats.warnings.append(f"{path}: {message}")
                        break
                    raise FastError(f"{path}: {message} (after {self.stats.frames} frames)")
                if rc == 0:
                    break
        finally:
            lib.bc_pcap_close(reader)

    def _pcap_counters(self, reader) -> None:
        ffi, lib = self.corrector._ffi, self.corrector._lib
        counters = lib.bc_pcap_get_counters(reader)
        self.stats.frames = int(counters.frames)
        self.stats.frames_skipped = {
            _text(ffi, lib.bc_pcap_reason_name(r)): int(counters.by_reason[r])
            for r in range(int(lib.BC_PCAP_REASON_COUNT)) if counters.by_reason[r]}

    def _payload_chunks(self, source):
        if isinstance(source, (bytes, bytearray, memoryview)):
            source = [bytes(source)]
        if isinstance(source, np.ndarray):
            if source.dtype != np.uint8 or source.ndim != 2:
                raise FastError(f"payload array must be (N, {PACKET_BYTES}) uint8, not "
                                f"{source.shape} {source.dtype}")
            capture = None if self.capture_s is None else np.asarray(self.capture_s, np.float64)
            # one lengths array for every chunk (read-only to the kernel)
            full = np.full(min(self.chunk_packets, len(source)), source.shape[1], np.uint32)
            ffi = self.corrector._ffi
            lengths_ptr = ffi.from_buffer("uint32_t[]", full)
            if not source.flags.c_contiguous:
                source = np.ascontiguousarray(source)
            base, stride = ffi.from_buffer("uint8_t[]", source), source.shape[1]
            for lo in range(0, len(source), self.chunk_packets):
                hi = min(lo + self.chunk_packets, len(source))
                yield (source[lo:hi], full[:hi - lo], None if capture is None else capture[lo:hi],
                       base + lo * stride, lengths_ptr)
            return
        capture_iter = None if self.capture_s is None else iter(np.asarray(self.capture_s, np.float64))
        batch, stamps = [], []
        for item in source:
            if isinstance(item, tuple):
                stamp, payload = item
            else:
                stamp = next(capture_iter) if capture_iter is not None else np.nan
                payload = item
            batch.append(bytes(payload))
            stamps.append(stamp)
            if len(batch) == self.chunk_packets:
                yield self._pack(batch, stamps) + (None, None)
                batch, stamps = [], []
        if batch:
            yield self._pack(batch, stamps) + (None, None)

    @staticmethod
    def _pack(batch: list, stamps: list) -> tuple:
        lengths = np.fromiter((len(p) for p in batch), np.uint32, len(batch))
        if np.all(lengths == PACKET_BYTES):
            data = np.frombuffer(b"".join(batch), np.uint8).reshape(len(batch), PACKET_BYTES)
        else:
            data = np.zeros((len(batch), PACKET_BYTES), np.uint8)
            for i, payload in enumerate(batch):
                m = min(len(payload), PACKET_BYTES)
                data[i, :m] = np.frombuffer(payload, np.uint8, m)
        capture = np.asarray(stamps, np.float64)
        return data, lengths, None if np.all(np.isnan(capture)) else capture


def correct_pcap(table, path, **options) -> tuple:
    """(PointChunk of every point, CorrectionStats) of a capture: a convenience for small files."""
    stream = Corrector(table).stream(path, **options)
    chunk = PointChunk.concatenate(stream)
    return chunk, stream.stats
