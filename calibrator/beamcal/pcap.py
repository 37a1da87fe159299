"""Pure-Python capture files: read UDP payloads from pcap / pcapng, write sensor captures.

Reader: classic pcap (either byte order, µs or ns timestamps) and pcapng (SHB, IDB, EPB, SPB and
the obsolete PB, several sections and interfaces, if_tsresol / if_tsoffset); link types
Ethernet (with stacked 802.1Q / 802.1ad tags), Linux cooked v1 and v2, raw IP, BSD loopback;
IPv4 (unfragmented) and IPv6 (with hop-by-hop / routing / destination-options headers).
Datagrams that are not UDP to the requested port are skipped and counted by reason. A
truncated last record is counted (``truncated_record``) and ends the read; garbage raises
PcapError naming the file and the byte offset.
"""
from __future__ import annotations

import dataclasses
import mmap
import os
import struct
from typing import Iterator, Optional, Sequence, Union

import numpy as np

from . import protocol_constants as pc

DATA_PORT = pc.SENSOR_PACKET["data_port"]
MAX_RECORD_BYTES = 1 << 18   # 256 KiB: larger "packets" mean a corrupt file

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
_RAW_ALIASES = (12, 14, LINKTYPE_RAW)   # DLT_RAW differs between platforms

_PCAP_MAGIC_US = 0xA1B2C3D4
_PCAP_MAGIC_NS = 0xA1B23C4D
_PCAPNG_SHB = 0x0A0D0D0A
_PCAPNG_BOM = 0x1A2B3C4D


class PcapError(ValueError):
    """A capture file that cannot be read (names the file and the byte offset)."""


@dataclasses.dataclass
class PcapPayloads:
    payloads: list               # [bytes] UDP payloads to the requested port, file order
    timestamps_s: np.ndarray     # (N,) float64 capture time [s since the epoch], NaN if unknown
    skipped: dict                # reason -> count


def _count(skipped: Optional[dict], reason: str) -> None:
    if skipped is not None:
        skipped[reason] = skipped.get(reason, 0) + 1


def _udp_from_ip(frame: memoryview, offset: int, version_hint: int, port: Optional[int],
                 skipped: Optional[dict]) -> Optional[bytes]:
    """UDP payload of an IP packet starting at offset, or None (counted) if not wanted."""
    if len(frame) < offset + 1:
        _count(skipped, "short_frame")
        return None
    version = frame[offset] >> 4 if version_hint == 0 else version_hint
    if version == 4:
        if len(frame) < offset + 20:
            _count(skipped, "short_frame")
            return None
        ihl = (frame[offset] & 0x0F) * 4
        total = struct.unpack_from(">H", frame, offset + 2)[0]
        flags_fragment = struct.unpack_from(">H", frame, offset + 6)[0]
        protocol = frame[offset + 9]
        if ihl < 20 or total < ihl:
            _count(skipped, "bad_ip_header")
            return None
        if protocol != 17:
            _count(skipped, "not_udp")
            return None
        if flags_fragment & 0x3FFF:       # more-fragments flag or a fragment offset
            _count(skipped, "ip_fragment")
            return None
        udp = offset + ihl
        end = min(offset + total, len(frame))
    elif version == 6:
        if len(frame) < offset + 40:
            _count(skipped, "short_frame")
            return None
        payload_length = struct.unpack_from(">H", frame, offset + 4)[0]
        next_header = frame[offset + 6]
        end = min(offset + 40 + payload_length, len(frame))
        udp = offset + 40
        while next_header in (0, 43, 60):   # hop-by-hop, routing, destination options
            if udp + 8 > end:
                _count(skipped, "short_frame")
                return None
            next_header, ext_len = frame[udp], frame[udp + 1]
            udp += (ext_len + 1) * 8
        if next_header == 44:
            _count(skipped, "ip_fragment")
            return None
        if next_header != 17:
            _count(skipped, "not_udp")
            return None
    else:
        _count(skipped, "not_ip")
        return None
    if udp + 8 > end:
        _count(skipped, "short_frame")
        return None
    dst_port, udp_length = struct.unpack_from(">HH", frame, udp + 2)
    if port is not None and dst_port != port:
        _count(skipped, "other_port")
        return None
    if udp_length < 8 or udp + udp_length > end:
        _count(skipped, "truncated_udp")    # snap length shorter than the datagram
        return None
    return bytes(frame[udp + 8:udp + udp_length])


def _udp_from_frame(linktype: int, frame: memoryview, port: Optional[int],
                    skipped: Optional[dict], big_endian_host: bool = False) -> Optional[bytes]:
    if linktype == LINKTYPE_ETHERNET:
        if len(frame) < 14:
            _count(skipped, "short_frame")
            return None
        offset = 12
        ethertype = struct.unpack_from(">H", frame, offset)[0]
        while ethertype in (0x8100, 0x88A8, 0x9100):
            offset += 4
            if len(frame) < offset + 2:
                _count(skipped, "short_frame")
                return None
            ethertype = struct.unpack_from(">H", frame, offset)[0]
        offset += 2
        version = {0x0800: 4, 0x86DD: 6}.get(ethertype)
        if version is None:
            _count(skipped, "not_ip")
            return None
        return _udp_from_ip(frame, offset, version, port, skipped)
    if linktype in (LINKTYPE_LINUX_SLL, LINKTYPE_LINUX_SLL2):
        header = 16 if linktype == LINKTYPE_LINUX_SLL else 20
        if len(frame) < header:
            _count(skipped, "short_frame")
            return None
        protocol = struct.unpack_from(">H", frame, 14 if linktype == LINKTYPE_LINUX_SLL else 0)[0]
        version = {0x0800: 4, 0x86DD: 6}.get(protocol)
        if version is None:
            _count(skipped, "not_ip")
            return None
        return _udp_from_ip(frame, header, version, port, skipped)
    if linktype in _RAW_ALIASES:
        return _udp_from_ip(frame, 0, 0, port, skipped)
    if linktype == LINKTYPE_IPV4:
        return _udp_from_ip(frame, 0, 4, port, skipped)
    if linktype == LINKTYPE_IPV6:
        return _udp_from_ip(frame, 0, 6, port, skipped)
    if linktype == LINKTYPE_NULL:
        if len(frame) < 4:
            _count(skipped, "short_frame")
            return None
        family = struct.unpack_from(">I" if big_endian_host else "<I", frame, 0)[0]
        if family == 2:
            return _udp_from_ip(frame, 4, 4, port, skipped)
        if family in (24, 28, 30):
            return _udp_from_ip(frame, 4, 6, port, skipped)
        _count(skipped, "not_ip")
        return None
    _count(skipped, f"linktype_{linktype}")
    return None


def _open_bytes(path):
    """(buffer, closer): an mmap of the file (or bytes for empty / unmappable files)."""
    handle = open(path, "rb")
    try:
        size = os.fstat(handle.fileno()).st_size
        if size == 0:
            handle.close()
            return b"", lambda: None
        mapped = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
    except (ValueError, OSError):
        data = handle.read()
        handle.close()
        return data, lambda: None

    def close():
        mapped.close()
        handle.close()
    return mapped, close


def iter_udp_payloads(path, port: Optional[int] = DATA_PORT,
                      skipped: Optional[dict] = None) -> Iterator[tuple]:
    """Yield (timestamp_s, payload bytes) of every UDP datagram to ``port`` (None: any port).

    ``skipped`` (a dict) receives the counts of frames that were not yielded, by reason.
    """
    try:
        buffer, close = _open_bytes(path)
    except OSError as error:
        raise PcapError(f"{path}: cannot open: {error.strerror or error}") from None
    try:
        data = memoryview(buffer)
        if len(data) < 4:
            raise PcapError(f"{path}: offset 0: file of {len(data)} bytes is not a pcap or pcapng capture")
        magic_le = struct.unpack_from("<I", data, 0)[0]
        if magic_le == _PCAPNG_SHB:
            yield from _iter_pcapng(path, data, port, skipped)
        elif magic_le in (_PCAP_MAGIC_US, _PCAP_MAGIC_NS) or \
                struct.unpack_from(">I", data, 0)[0] in (_PCAP_MAGIC_US, _PCAP_MAGIC_NS):
            yield from _iter_pcap(path, data, port, skipped)
        else:
            raise PcapError(f"{path}: offset 0: unknown magic 0x{magic_le:08x}: not a pcap or pcapng capture")
    finally:
        data = None
        try:
            close()
        except BufferError:       # a caller still holds a view; the GC closes it
            pass


def _iter_pcap(path, data: memoryview, port, skipped):
    if struct.unpack_from("<I", data, 0)[0] in (_PCAP_MAGIC_US, _PCAP_MAGIC_NS):
        endian = "<"
    else:
        endian = ">"
    magic = struct.unpack_from(endian + "I", data, 0)[0]
    scale = 1e-9 if magic == _PCAP_MAGIC_NS else 1e-6
    ticks_per_s = 1_000_000_000 if magic == _PCAP_MAGIC_NS else 1_000_000
    if len(data) < 24:
        _count(skipped, "truncated_record")
        return
    snaplen, network = struct.unpack_from(endian + "II", data, 16)
    linktype = network & 0x0FFFFFFF
    limit = max(snaplen, MAX_RECORD_BYTES)
    offset = 24
    record = struct.Struct(endian + "IIII")
    while offset < len(data):
        if offset + 16 > len(data):
            _count(skipped, "truncated_record")
            return
        seconds, fraction, captured, original = record.unpack_from(data, offset)
        if captured > limit or fraction >= ticks_per_s:
            raise PcapError(f"{path}: offset {offset}: corrupt record header (captured length "
                            f"{captured}, sub-second field {fraction}): garbage in the capture")
        start = offset + 16
        if start + captured > len(data):
            _count(skipped, "truncated_record")
            return
        frame = data[start:start + captured]
        payload = _udp_from_frame(linktype, frame, port, skipped, endian == ">")
        if payload is not None:
            yield seconds + fraction * scale, payload
        offset = start + captured


def _iter_pcapng(path, data: memoryview, port, skipped):
    offset = 0
    endian = "<"
    interfaces = []      # [(linktype, ticks_per_s, offset_s)]
    while offset < len(data):
        if offset + 12 > len(data):
            _count(skipped, "truncated_record")
            return
        block_type = struct.unpack_from(endian + "I", data, offset)[0]
        if struct.unpack_from("<I", data, offset)[0] == _PCAPNG_SHB:
            bom = data[offset + 8:offset + 12].tobytes()
            if bom == struct.pack("<I", _PCAPNG_BOM):
                endian = "<"
            elif bom == struct.pack(">I", _PCAPNG_BOM):
                endian = ">"
            else:
                raise PcapError(f"{path}: offset {offset}: pcapng section header with bad "
                                f"byte-order magic {bom.hex()}")
            block_type = _PCAPNG_SHB
            interfaces = []
        length = struct.unpack_from(endian + "I", data, offset + 4)[0]
        if length < 12 or length % 4 or length > MAX_RECORD_BYTES + 64 and block_type in (2, 3, 6):
            raise PcapError(f"{path}: offset {offset}: pcapng block of type 0x{block_type:08x}"
                            f" has invalid length {length}: garbage in the capture")
        if offset + length > len(data):
            _count(skipped, "truncated_record")
            return
        trailer = struct.unpack_from(endian + "I", data, offset + length - 4)[0]
        if trailer != length:
            raise PcapError(f"{path}: offset {offset}: pcapng block length {length} disagrees"
                            f" with its trailer {trailer}: corrupt capture")
        body = data[offset + 8:offset + length - 4]
        if block_type == 1:          # interface description
            if len(body) < 8:
                raise PcapError(f"{path}: offset {offset}: interface description block too short")
            linktype = struct.unpack_from(endian + "H", body, 0)[0]
            ticks, tsoffset = _idb_options(body[8:], endian)
            interfaces.append((linktype, ticks, tsoffset))
        elif block_type in (6, 2, 3):
            if block_type == 3:      # simple packet block: interface 0, no timestamp
                if len(body) < 4:
                    raise PcapError(f"{path}: offset {offset}: simple packet block too short")
                original = struct.unpack_from(endian + "I", body, 0)[0]
                interface, stamp, captured, start = 0, None, min(original, len(body) - 4), 4
            else:
                if len(body) < 20:
                    raise PcapError(f"{path}: offset {offset}: packet block too short")
                if block_type == 6:
                    interface, high, low, captured = struct.unpack_from(endian + "IIII", body, 0)
                else:
                    interface, _drops, high, low, captured = struct.unpack_from(endian + "HHIII", body, 0)
                stamp, start = (high << 32) | low, 20
                if start + captured > len(body):
                    raise PcapError(f"{path}: offset {offset}: packet block captured length "
                                    f"{captured} exceeds the block: corrupt capture")
            if interface >= len(interfaces):
                raise PcapError(f"{path}: offset {offset}: packet on undeclared interface {interface}")
            linktype, ticks, tsoffset = interfaces[interface]
            frame = body[start:start + captured]
            payload = _udp_from_frame(linktype, frame, port, skipped, endian == ">")
            if payload is not None:
                t = float("nan") if stamp is None else tsoffset + stamp / ticks
                yield t, payload
        offset += length


def _idb_options(options: memoryview, endian: str) -> tuple:
    ticks, tsoffset = 1_000_000, 0
    pos = 0
    while pos + 4 <= len(options):
        code, length = struct.unpack_from(endian + "HH", options, pos)
        value = options[pos + 4:pos + 4 + length]
        if code == 0:
            break
        if code == 9 and length >= 1:
            resolution = value[0]
            ticks = 2 ** (resolution & 0x7F) if resolution & 0x80 else 10 ** resolution
        elif code == 14 and length >= 8:
            tsoffset = struct.unpack_from(endian + "q", value, 0)[0]
        pos += 4 + ((length + 3) & ~3)
    return ticks, tsoffset


def read_udp_payloads(path, port: Optional[int] = DATA_PORT) -> PcapPayloads:
    """All UDP payloads to ``port`` of a pcap / pcapng file, with skip counters."""
    skipped: dict = {}
    payloads, stamps = [], []
    for stamp, payload in iter_udp_payloads(path, port, skipped):
        stamps.append(stamp)
        payloads.append(payload)
    return PcapPayloads(payloads=payloads, timestamps_s=np.array(stamps, dtype=np.float64),
                        skipped=skipped)


# ----------------------------------------------------------------------------- writer

def _checksum(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    total = int(np.frombuffer(data, dtype=">u2").astype(np.uint64).sum())
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


_SRC_IP4 = bytes([192, 168, 3, 43])     # the HDL-64E S2's factory address
_DST_IP4 = bytes([192, 168, 3, 255])
_SRC_IP6 = bytes.fromhex("fd000000000000000000000000000043")
_DST_IP6 = bytes.fromhex("fd000000000000000000000000000001")
_SRC_MAC = bytes.fromhex("6076880000a1")
_DST_MAC = bytes.fromhex("ffffffffffff")


def _ip_udp(payload: bytes, dst_port: int, ipv6: bool, ident: int) -> bytes:
    udp_length = 8 + len(payload)
    if ipv6:
        pseudo = _SRC_IP6 + _DST_IP6 + struct.pack(">IxxxB", udp_length, 17)
        header = struct.pack(">HHHH", DATA_PORT, dst_port, udp_length, 0)
        checksum = _checksum(pseudo + header + payload) or 0xFFFF
        udp = struct.pack(">HHHH", DATA_PORT, dst_port, udp_length, checksum) + payload
        ip = struct.pack(">IHBB", 6 << 28, udp_length, 17, 64) + _SRC_IP6 + _DST_IP6
        return ip + udp
    udp = struct.pack(">HHHH", DATA_PORT, dst_port, udp_length, 0) + payload
    header = struct.pack(">BBHHHBBH", 0x45, 0, 20 + udp_length, ident & 0xFFFF, 0x4000, 64, 17, 0)
    header += _SRC_IP4 + _DST_IP4
    header = header[:10] + struct.pack(">H", _checksum(header)) + header[12:]
    return header + udp


def _frame(payload: bytes, dst_port: int, linktype: int, ipv6: bool, vlan: Optional[int],
           ident: int) -> bytes:
    ip = _ip_udp(payload, dst_port, ipv6, ident)
    ethertype = 0x86DD if ipv6 else 0x0800
    if linktype == LINKTYPE_ETHERNET:
        tag = b"" if vlan is None else struct.pack(">HH", 0x8100, vlan & 0x0FFF)
        return _DST_MAC + _SRC_MAC + tag + struct.pack(">H", ethertype) + ip
    if linktype == LINKTYPE_LINUX_SLL:
        return struct.pack(">HHH", 0, 1, 6) + _SRC_MAC + b"\0\0" + struct.pack(">H", ethertype) + ip
    if linktype == LINKTYPE_LINUX_SLL2:
        return struct.pack(">HHIHBB", ethertype, 0, 2, 1, 0, 6) + _SRC_MAC + b"\0\0" + ip
    if linktype in (LINKTYPE_RAW, LINKTYPE_IPV4, LINKTYPE_IPV6):
        return ip
    raise ValueError(f"write_pcap: unsupported link type {linktype}")


def write_pcap(path, payloads, timestamps_s=None, dst_port: Union[int, Sequence[int]] = DATA_PORT,
               pcapng: bool = False, linktype: int = LINKTYPE_ETHERNET, ipv6: bool = False,
               vlan: Optional[int] = None, nanosecond: bool = False,
               big_endian: bool = False) -> int:
    """Write payloads as UDP datagrams (default IPv4 over Ethernet, 192.168.3.43 → broadcast).

    payloads: (N, L) uint8 array or a sequence of bytes; timestamps_s: (N,) seconds since the
    epoch (default 0.1 s + 288 µs steps); dst_port: one port or one per payload. The extra
    options exist for reader tests. Returns the number of records written.
    """
    if isinstance(payloads, np.ndarray) and payloads.ndim == 2:
        payloads = [row.tobytes() for row in payloads]
    payloads = [bytes(p) for p in payloads]
    n = len(payloads)
    if timestamps_s is None:
        timestamps_s = 0.1 + np.arange(n) / pc.SENSOR_PACKET["packets_per_second"]
    timestamps_s = np.broadcast_to(np.asarray(timestamps_s, dtype=np.float64), (n,))
    ports = np.broadcast_to(np.asarray(dst_port, dtype=np.int64), (n,))
    e = ">" if big_endian else "<"
    ticks = 1_000_000_000 if nanosecond else 1_000_000
    stamps = np.round(timestamps_s * ticks).astype(np.int64)
    frames = [_frame(p, int(ports[i]), linktype, ipv6, vlan, i) for i, p in enumerate(payloads)]
    out = []
    if pcapng:
        out.append(_ng_block(e, _PCAPNG_SHB, struct.pack(e + "IHHq", _PCAPNG_BOM, 1, 0, -1)))
        options = b""
        if nanosecond:
            options = struct.pack(e + "HHB3x", 9, 1, 9) + struct.pack(e + "HH", 0, 0)
        out.append(_ng_block(e, 1, struct.pack(e + "HHI", linktype, 0, 65535) + options))
        for stamp, frame in zip(stamps, frames):
            body = struct.pack(e + "IIIII", 0, int(stamp) >> 32, int(stamp) & 0xFFFFFFFF,
                               len(frame), len(frame)) + frame + b"\0" * (-len(frame) % 4)
            out.append(_ng_block(e, 6, body))
    else:
        magic = _PCAP_MAGIC_NS if nanosecond else _PCAP_MAGIC_US
        out.append(struct.pack(e + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype))
        for stamp, frame in zip(stamps, frames):
            seconds, fraction = divmod(int(stamp), ticks)
            out.append(struct.pack(e + "IIII", seconds, fraction, len(frame), len(frame)) + frame)
    data = b"".join(out)
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    with open(tmp, "wb") as handle:
        handle.write(data)
    os.replace(tmp, path)
    return n


def _ng_block(e: str, block_type: int, body: bytes) -> bytes:
    length = 12 + len(body)
    return struct.pack(e + "II", block_type, length) + body + struct.pack(e + "I", length)
