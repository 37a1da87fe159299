"""HDL-64E S2 data packets (protocol/sensor-packet.md): encode, validate, decode to flat arrays,
firing times and the encoder angle ε rule shared with the firmware.

Everything is vectorised over packets; layouts and constants come from protocol_constants.
"""
from __future__ import annotations

import dataclasses
from typing import Iterable, Union

import numpy as np

from . import protocol_constants as pc

_P = pc.SENSOR_PACKET
PACKET_BYTES = _P["packet_bytes"]
BLOCKS = _P["block_count"]
BLOCK_BYTES = _P["block_bytes"]
LASERS_PER_BLOCK = _P["lasers_per_block"]
BLOCK_ID_UPPER = _P["block_id_upper"]
BLOCK_ID_LOWER = _P["block_id_lower"]
ROTATION_UNITS = _P["rotation_units_per_rev"]
GPS_OFFSET = _P["gps_timestamp_offset"]
STATUS_TYPE_OFFSET = _P["status_type_offset"]
STATUS_VALUE_OFFSET = _P["status_value_offset"]
COLUMN_US = _P["firing_column_us"]
GROUP_US = _P["firing_group_us"]
PATTERN_US = np.array(_P["firing_pattern_us"], dtype=np.float64)
DATA_PORT = _P["data_port"]

#: reject-reason names, in protocol.json's order, and the name of each firmware status
REJECT_REASONS = tuple(r["name"] for r in _P["reject_reasons"])
_REASON_OF_STATUS = {r["status"]: r["name"] for r in _P["reject_reasons"]}
BAD_LENGTH = _REASON_OF_STATUS["BC_ERR_PACKET_LENGTH"]
BAD_BLOCK_ID = _REASON_OF_STATUS["BC_ERR_PACKET_BLOCK_ID"]
BAD_ROTATION = _REASON_OF_STATUS["BC_ERR_PACKET_ROTATION"]
#: the firing angle used for points (sensor-packet.md): ε + φ without rounding (default), or the
#: velodyne-decoder 3.1 rounding to 0.01° (ε alone), for agreement with it
AZIMUTH_MODES = tuple(_P["azimuth_modes"])
AZIMUTH_INTERPOLATED, AZIMUTH_ROUNDED = AZIMUTH_MODES
#: block id expected at each block position (upper/lower alternate in both return modes)
EXPECTED_BLOCK_ID = np.where(np.arange(BLOCKS) % 2 == 0, BLOCK_ID_UPPER, BLOCK_ID_LOWER).astype(np.uint16)


def firing_time_us(block, position, dual=False) -> np.ndarray:
    """t(b, j) [µs] after the packet's first firing (float64, broadcasting over the arguments)."""
    block = np.asarray(block, dtype=np.int64)
    position = np.asarray(position, dtype=np.int64)
    column = np.where(np.asarray(dual, dtype=bool), block // 4, block // 2)
    return COLUMN_US * column + GROUP_US * (position // 4) + PATTERN_US[position % 4]


def _timing_s_f32(column, position) -> np.ndarray:
    """f32(t·1e-6) of the single-return firing table for a column index (velodyne-decoder's
    buildTimings: float64 µs sum, times 1e-6, rounded to binary32)."""
    column = np.asarray(column, dtype=np.int64)
    position = np.asarray(position, dtype=np.int64)
    t_us = COLUMN_US * column + GROUP_US * (position // 4) + PATTERN_US[position % 4]
    return (t_us * 1e-6).astype(np.float32)


def _lround(values: np.ndarray) -> np.ndarray:
    """C lround: round half away from zero (exact for binary32 inputs)."""
    v = np.asarray(values, dtype=np.float64)
    return (np.sign(v) * np.floor(np.abs(v) + 0.5)).astype(np.int64)


def encoder_angle_cdeg(rotation, dual) -> np.ndarray:
    """ε [0.01°] of every slot, (P, 12, 32) int64 in 0…35999, by the rule of sensor-packet.md.

    rotation: (P, 12) block rotations; dual: (P,) bool return mode of each packet.
    """
    return encoder_angle(rotation, dual)[0]


def encoder_angle(rotation, dual) -> tuple:
    """(ε, φ) of every slot by the rule of sensor-packet.md: ε (P, 12, 32) int64 in 0…35999 and
    the fraction φ (P, 12, 32) float32 [0.01°], |φ| ≤ 1/2 + 2⁻⁷: the interpolated firing angle
    without the 0.01° rounding is ε + φ (φ = step − n in binary32, exact).
    """
    rotation = np.asarray(rotation).astype(np.int64).reshape(-1, BLOCKS)
    dual = np.broadcast_to(np.asarray(dual, dtype=bool), (rotation.shape[0],))
    diff = (rotation[:, BLOCKS - 1] - rotation[:, 0] + ROTATION_UNITS) % ROTATION_UNITS
    duration_s = np.where(dual, _timing_s_f32(2, 0), _timing_s_f32(5, 0)) - _timing_s_f32(0, 0)
    rate = diff.astype(np.float32) / duration_s.astype(np.float32)          # binary32 division
    block = np.arange(BLOCKS)
    position = np.arange(LASERS_PER_BLOCK)
    # dt: firing time minus the first firing of the column, both binary32 (same for both modes,
    # since the dual column c fires like single-return column c)
    column_single = block // 2
    column_dual = block // 4
    dt_single = (_timing_s_f32(column_single[:, None], position[None, :])
                 - _timing_s_f32(column_single[:, None], 0))
    dt_dual = (_timing_s_f32(column_dual[:, None], position[None, :])
               - _timing_s_f32(column_dual[:, None], 0))
    dt = np.where(dual[:, None, None], dt_dual[None], dt_single[None]).astype(np.float32)
    # dual: the strongest block (b mod 4 < 2) gives the rotation of both returns
    source = np.where(block % 4 < 2, block, block - 2)
    block_rotation = np.where(dual[:, None], rotation[:, source], rotation)
    a = block_rotation.astype(np.float32)[:, :, None] + (rate[:, None, None] * dt)  # no FMA
    a = a.astype(np.float32)
    shifted = (a + np.float32(ROTATION_UNITS)).astype(np.float32)
    unwrapped = _lround(shifted)                      # ε + 36000 (+ 36000 past a wrap)
    step = (rate[:, None, None] * dt).astype(np.float32)
    n = unwrapped - ROTATION_UNITS - block_rotation[:, :, None]
    frac = (step - n.astype(np.float32)).astype(np.float32)
    return np.mod(unwrapped, ROTATION_UNITS), frac


def encode_packets(range_raw, intensity, rotation, gps_timestamp_us, block_id=None,
                   status=None, status_type=None, status_value=None) -> np.ndarray:
    """(P, 1206) uint8 payloads from per-slot arrays (see sensor-packet.md for the layout).

    The two status bytes: ``status`` (P, 2), or ``status_type`` and ``status_value`` (P,) each
    (e.g. the unit-parameter rotation of beamcal.unit_params.status_bytes); zeros by default.
    """
    range_raw = np.asarray(range_raw, dtype=np.uint16).reshape(-1, BLOCKS, LASERS_PER_BLOCK)
    n = range_raw.shape[0]
    intensity = np.asarray(intensity, dtype=np.uint8).reshape(n, BLOCKS, LASERS_PER_BLOCK)
    rotation = np.asarray(rotation, dtype=np.uint16).reshape(n, BLOCKS)
    gps = np.asarray(gps_timestamp_us, dtype=np.uint32).reshape(n)
    if block_id is None:
        block_id = np.broadcast_to(EXPECTED_BLOCK_ID, (n, BLOCKS))
    block_id = np.asarray(block_id, dtype=np.uint16).reshape(n, BLOCKS)
    status = np.zeros((n, 2), np.uint8) if status is None else np.asarray(status, np.uint8).reshape(n, 2)
    if status_type is not None or status_value is not None:
        status = status.copy()
        if status_type is not None:
            status[:, 0] = np.broadcast_to(np.asarray(status_type, np.uint8), (n,))
        if status_value is not None:
            status[:, 1] = np.broadcast_to(np.asarray(status_value, np.uint8), (n,))

    out = np.zeros((n, PACKET_BYTES), dtype=np.uint8)
    blocks = out[:, :BLOCKS * BLOCK_BYTES].reshape(n, BLOCKS, BLOCK_BYTES)
    blocks[:, :, 0] = block_id & 0xFF
    blocks[:, :, 1] = block_id >> 8
    blocks[:, :, 2] = rotation & 0xFF
    blocks[:, :, 3] = rotation >> 8
    slots = blocks[:, :, 4:].reshape(n, BLOCKS, LASERS_PER_BLOCK, 3)
    slots[..., 0] = range_raw & 0xFF
    slots[..., 1] = range_raw >> 8
    slots[..., 2] = intensity
    out[:, GPS_OFFSET:GPS_OFFSET + 4] = gps.astype("<u4").view(np.uint8).reshape(n, 4)
    out[:, STATUS_TYPE_OFFSET] = status[:, 0]
    out[:, STATUS_VALUE_OFFSET] = status[:, 1]
    return out


@dataclasses.dataclass
class RawPackets:
    """Fields of valid packets, (P, …) arrays, without any decoding rule applied."""
    block_id: np.ndarray         # (P, 12) uint16
    rotation: np.ndarray         # (P, 12) uint16 [0.01°]
    range_raw: np.ndarray        # (P, 12, 32) uint16 [2 mm]
    intensity: np.ndarray        # (P, 12, 32) uint8
    gps_timestamp_us: np.ndarray  # (P,) uint32
    status: np.ndarray           # (P, 2) uint8


def split_fields(payloads: np.ndarray) -> RawPackets:
    """Raw field arrays of (P, 1206) uint8 payloads (explicit little-endian byte reads)."""
    payloads = np.asarray(payloads, dtype=np.uint8).reshape(-1, PACKET_BYTES)
    n = payloads.shape[0]
    blocks = payloads[:, :BLOCKS * BLOCK_BYTES].reshape(n, BLOCKS, BLOCK_BYTES).astype(np.uint16)
    slots = blocks[:, :, 4:].reshape(n, BLOCKS, LASERS_PER_BLOCK, 3)
    gps = payloads[:, GPS_OFFSET:GPS_OFFSET + 4].astype(np.uint32)
    return RawPackets(
        block_id=(blocks[:, :, 0] | (blocks[:, :, 1] << 8)).astype(np.uint16),
        rotation=(blocks[:, :, 2] | (blocks[:, :, 3] << 8)).astype(np.uint16),
        range_raw=(slots[..., 0] | (slots[..., 1] << 8)).astype(np.uint16),
        intensity=slots[..., 2].astype(np.uint8),
        gps_timestamp_us=gps[:, 0] | (gps[:, 1] << 8) | (gps[:, 2] << 16) | (gps[:, 3] << 24),
        status=payloads[:, STATUS_TYPE_OFFSET:STATUS_VALUE_OFFSET + 1].copy())


@dataclasses.dataclass
class DecodedPoints:
    """One entry per emitted return, in wire order (packet, then block, then position).

    ``packet`` is the index into the decoder's input (rejected datagrams keep their index).
    ``no_return`` counts slots of valid packets with distance 0; ``dual_duplicate`` the last
    returns of dual-return pairs equal to their strongest return (emitted once). As in
    bc_correct_counters: len + no_return + dual_duplicate == 384 · valid packets.
    """
    packet: np.ndarray
    block: np.ndarray
    laser: np.ndarray
    position: np.ndarray
    azimuth_cdeg: np.ndarray      # ε, int64: the rounded angle (both modes)
    range_raw: np.ndarray
    intensity: np.ndarray
    time_offset_us: np.ndarray
    dual: np.ndarray
    rejected: dict
    no_return: int
    dual_duplicate: int = 0
    packet_count: int = 0                 # datagrams given to the decoder
    valid_packets: np.ndarray = None      # (packet_count,) bool
    gps_timestamp_us: np.ndarray = None   # (packet_count,) uint32, 0 for rejected ones
    #: φ [0.01°] of each return (float64 of the binary32 value; 0 in the rounded mode): the
    #: firing angle used for the points is ε + φ
    azimuth_frac: np.ndarray = None
    azimuth_mode: str = AZIMUTH_INTERPOLATED

    def __len__(self) -> int:
        return len(self.range_raw)

    @property
    def range_m(self) -> np.ndarray:
        return self.range_raw.astype(np.float64) * _P["distance_unit_m"]

    @property
    def encoder_cdeg(self) -> np.ndarray:
        """The firing angle used for the points [0.01°], float64: ε + φ (ε in the rounded mode)."""
        if self.azimuth_frac is None:
            return self.azimuth_cdeg.astype(np.float64)
        return self.azimuth_cdeg.astype(np.float64) + self.azimuth_frac

    @property
    def encoder_rad(self) -> np.ndarray:
        return self.encoder_cdeg * (np.pi / 18000.0)


def reject_reasons(payloads) -> np.ndarray:
    """Per packet of a (P, 1206) array (or its RawPackets): '' if valid, else bad_block_id /
    bad_rotation."""
    raw = payloads if isinstance(payloads, RawPackets) else split_fields(payloads)
    reason = np.full(raw.rotation.shape[0], "", dtype=object)
    bad_rotation = np.any(raw.rotation >= ROTATION_UNITS, axis=1)
    bad_id = np.any(raw.block_id != EXPECTED_BLOCK_ID[None, :], axis=1)
    reason[bad_rotation] = BAD_ROTATION
    reason[bad_id] = BAD_BLOCK_ID
    return reason


def _as_array(payloads) -> tuple:
    """(P_valid_length, 1206) array, indices of those in the input, count of bad lengths, total."""
    if isinstance(payloads, np.ndarray) and payloads.ndim == 2:
        if payloads.shape[1] != PACKET_BYTES:
            return np.zeros((0, PACKET_BYTES), np.uint8), np.zeros(0, np.intp), payloads.shape[0], payloads.shape[0]
        return payloads.astype(np.uint8, copy=False), np.arange(payloads.shape[0]), 0, payloads.shape[0]
    if isinstance(payloads, (bytes, bytearray, memoryview)):
        payloads = [payloads]
    payloads = list(payloads)
    keep = [i for i, p in enumerate(payloads) if len(p) == PACKET_BYTES]
    array = np.frombuffer(b"".join(bytes(payloads[i]) for i in keep), dtype=np.uint8)
    return array.reshape(len(keep), PACKET_BYTES), np.array(keep, dtype=np.intp), len(payloads) - len(keep), len(payloads)


def decode_packets(payloads: Union[np.ndarray, Iterable[bytes]],
                   azimuth: str = AZIMUTH_INTERPOLATED) -> DecodedPoints:
    """Validate and decode sensor payloads; invalid datagrams are counted in ``rejected``.

    azimuth: "interpolated" (default: ``encoder_cdeg`` = ε + φ) or "rounded" (velodyne-decoder's
    0.01° rounding: φ = 0); ``azimuth_cdeg`` is ε in both."""
    if azimuth not in AZIMUTH_MODES:
        raise ValueError(f"azimuth mode {azimuth!r}: not one of {', '.join(AZIMUTH_MODES)}")
    array, index, bad_length, total = _as_array(payloads)
    rejected = {reason: 0 for reason in REJECT_REASONS}
    rejected[BAD_LENGTH] = int(bad_length)
    raw = split_fields(array)
    reason = reject_reasons(raw)
    for name in (BAD_BLOCK_ID, BAD_ROTATION):
        rejected[name] = int(np.sum(reason == name))
    ok = reason == ""
    if not ok.all():
        raw = RawPackets(**{f.name: getattr(raw, f.name)[ok] for f in dataclasses.fields(RawPackets)})
    index = index[ok]
    n = len(index)
    valid = np.zeros(total, dtype=bool)
    valid[index] = True
    gps = np.zeros(total, dtype=np.uint32)
    gps[index] = raw.gps_timestamp_us

    parts = [_decode_chunk(raw, index, lo, min(lo + _CHUNK, n)) for lo in range(0, n, _CHUNK)]
    parts = parts or [_decode_chunk(raw, index, 0, 0)]
    fields = {k: np.concatenate([part[k] for part in parts]) for k in parts[0] if not k.startswith("_")}
    if azimuth == AZIMUTH_ROUNDED:
        fields["azimuth_frac"] = np.zeros_like(fields["azimuth_frac"])
    return DecodedPoints(
        azimuth_mode=azimuth,
        **fields, rejected=rejected,
        no_return=int(sum(part["_no_return"] for part in parts)),
        dual_duplicate=int(sum(part["_duplicate"] for part in parts)),
        packet_count=total, valid_packets=valid, gps_timestamp_us=gps)


_CHUNK = 4096      # packets per pass: bounds the temporary (P, 12, 32) arrays
_BLOCK = np.arange(BLOCKS)
_LASER_GRID = (np.arange(LASERS_PER_BLOCK)[None, :] + np.where(_BLOCK % 2 == 1, LASERS_PER_BLOCK, 0)[:, None])
_TIME_SINGLE = firing_time_us(_BLOCK[:, None], np.arange(LASERS_PER_BLOCK)[None, :], False)
_TIME_DUAL = firing_time_us(_BLOCK[:, None], np.arange(LASERS_PER_BLOCK)[None, :], True)
_STRONGEST_OF = np.where(_BLOCK % 4 < 2, _BLOCK, _BLOCK - 2)


def _decode_chunk(raw: RawPackets, index: np.ndarray, lo: int, hi: int) -> dict:
    rotation, range_raw = raw.rotation[lo:hi], raw.range_raw[lo:hi]
    p = hi - lo
    dual = rotation[:, 0] == rotation[:, 2]
    if p:
        azimuth, frac = encoder_angle(rotation, dual)
    else:
        azimuth = np.zeros((0, BLOCKS, LASERS_PER_BLOCK), np.int64)
        frac = np.zeros((0, BLOCKS, LASERS_PER_BLOCK), np.float32)
    is_last = (_BLOCK % 4 >= 2)[None, :, None] & dual[:, None, None]
    duplicate = is_last & (range_raw == range_raw[:, _STRONGEST_OF, :]) & (range_raw != 0)
    emit = (range_raw != 0) & ~duplicate
    shape = (p, BLOCKS, LASERS_PER_BLOCK)
    dual_slot = np.broadcast_to(dual[:, None, None], shape)
    time_us = np.where(dual_slot, _TIME_DUAL[None], _TIME_SINGLE[None])
    return {
        "packet": np.broadcast_to(index[lo:hi, None, None].astype(np.int64), shape)[emit],
        "block": np.broadcast_to(_BLOCK[None, :, None].astype(np.int64), shape)[emit],
        "laser": np.broadcast_to(_LASER_GRID[None].astype(np.int64), shape)[emit],
        "position": np.broadcast_to(np.arange(LASERS_PER_BLOCK, dtype=np.int64)[None, None, :], shape)[emit],
        "azimuth_cdeg": azimuth[emit].astype(np.int64),
        "azimuth_frac": frac[emit].astype(np.float64),
        "range_raw": range_raw[emit].astype(np.int64),
        "intensity": raw.intensity[lo:hi][emit].astype(np.uint8),
        "time_offset_us": time_us[emit],
        "dual": dual_slot[emit],
        "_no_return": int(np.count_nonzero(range_raw == 0)),
        "_duplicate": int(np.count_nonzero(duplicate)),
    }
