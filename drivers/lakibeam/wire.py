"""Richbeam Lakibeam1 2D LiDAR packets on the wire: validation, decode, encoding, raw splitting.

Wire facts (../shared/protocols.md §1, from Richbeam's ROS drivers and SDK): one UDP payload is 1206
bytes: 12 data blocks of 100 bytes, then a u32 LE timestamp in µs (offset 1200) and a u16 LE factory
word 0x4037 (offset 1204). A block is: u16 flag 0xEEFF, u16 azimuth in 0.01° (0..35999), then 16
points of {u16 Dist_1 mm, u8 RSSI_1, u16 Dist_2, u8 RSSI_2}. Distance 0 = no valid return (also every
beam of the blind window outside ``scan_range``): it becomes NaN, never +inf, because it does not
say that nothing was within range (REP-117: NaN invalid, +inf no return within range; a mapper
clears free space along +inf beams, and clearing along the blind window's beams erased the walls
behind the sensor, issue 14); a distance beyond ``range_max`` is +inf. Only the first
echo is used (the second one is undocumented). Points in a block are evenly spaced; the packet
timestamp is the time of its first point and points follow at the inter-packet interval / 192.

* :func:`decode_packet` validates one datagram (length, factory word, every block flag, azimuths
  below 36000, block-to-block azimuth steps consistent within the packet) and decodes it with a few
  numpy operations over the whole packet: no Python loop over points. A block whose azimuth is
  0xFFFF or >= 36000 is dropped on its own (counted), the rest of the packet is kept.
* :class:`PayloadSplitter` cuts a raw byte stream of concatenated payloads (``scout decode`` input
  without a pcap) into packets, resynchronising on the documented markers after garbage in time
  linear in the input.
"""

from __future__ import annotations

import math
import struct
from typing import List, NamedTuple, Optional, Union

import numpy as np

PACKET_SIZE = 1206
BLOCKS = 12
BLOCK_SIZE = 100
POINTS_PER_BLOCK = 16
POINTS_PER_PACKET = BLOCKS * POINTS_PER_BLOCK
FACTORY = 0x4037
BLOCK_FLAG = 0xEEFF
AZIMUTH_UNITS = 36000  # 0.01° per unit
FREQUENCIES = (10, 20, 25, 30)
RESOLUTIONS = (0.25, 0.1)

_POINT_DT = np.dtype([("d1", "<u2"), ("r1", "u1"), ("d2", "<u2"), ("r2", "u1")])
BLOCK_DT = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("points", _POINT_DT, (POINTS_PER_BLOCK,))])
assert BLOCK_DT.itemsize == BLOCK_SIZE
_TAIL = struct.Struct("<IH")
#: 0..15, a point's index inside its block (float64): the in-block azimuth offsets are this times the step
BLOCK_POINT_INDEX = np.arange(POINTS_PER_BLOCK, dtype=np.float64)
_FLAG_BYTES = struct.pack("<H", BLOCK_FLAG)
_FACTORY_BYTES = struct.pack("<H", FACTORY)

Buffer = Union[bytes, bytearray, memoryview]


class PacketError(ValueError):
    """A datagram the codec refuses; ``reason`` is the counter it is filed under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class Packet(NamedTuple):
    """One validated packet.

    ``ref_block`` is the first block with a usable azimuth and ``ref_azimuth`` its azimuth (0.01°);
    ``offsets`` (192,) float64 are each point's azimuth minus ``ref_azimuth`` in 0.01° units (NaN for
    points of dropped blocks; points before ``ref_block`` are NaN too); ``step`` is the azimuth step
    between consecutive points (0.01°). ``dist`` (192,) uint16 mm and ``rssi`` (192,) uint8 are the
    first echo, point ``n`` = block ``n // 16``, point ``n % 16``.
    """

    timestamp: int
    ref_block: int
    ref_azimuth: int
    step: float
    offsets: np.ndarray
    dist: np.ndarray
    rssi: np.ndarray
    bad_blocks: int
    #: every block exactly one (equal) step after the previous one: the offsets are exact multiples
    uniform: bool = False


def decode_packet(data: Buffer, step_tolerance: float = 0.1) -> Packet:
    """Validate and decode one 1206-byte payload; raises :class:`PacketError` with a reason.

    ``step_tolerance`` is the allowed relative deviation of each block-to-block azimuth step from
    the packet's median step (a block out of sequence means a corrupt or spliced packet).
    """
    if len(data) != PACKET_SIZE:
        raise PacketError("bad_length", str(len(data)))
    ts, factory = _TAIL.unpack_from(data, 1200)
    if factory != FACTORY:
        raise PacketError("bad_factory", f"0x{factory:04x}")
    words = np.frombuffer(data, "<u2", BLOCKS * BLOCK_SIZE // 2)
    if not (words[0::50] == BLOCK_FLAG).all():
        raise PacketError("bad_flag")
    az = words[1::50].astype(np.int64)
    blocks = np.frombuffer(data, BLOCK_DT, BLOCKS)
    pts = blocks["points"]
    if az.max() < AZIMUTH_UNITS:
        d = (az[1:] - az[:-1]) % AZIMUTH_UNITS
        lo, hi = int(d.min()), int(d.max())
        if lo == hi:  # the normal case: every block one step further
            step_b = float(lo)
        else:
            step_b = float(np.sort(d)[5])
            if np.abs(d - step_b).max() > max(2.0, step_tolerance * step_b):
                raise PacketError("azimuth_sequence")
        if step_b <= 0:
            raise PacketError("azimuth_sequence")
        rel_b = (az - az[0]) % AZIMUTH_UNITS
        offsets = (rel_b[:, None] + BLOCK_POINT_INDEX[None, :] * (step_b / POINTS_PER_BLOCK)).reshape(-1)
        uniform = lo == hi
        return Packet(int(ts), 0, int(az[0]), step_b / POINTS_PER_BLOCK, offsets, pts["d1"].reshape(-1), pts["r1"].reshape(-1), 0, uniform)
    valid = az < AZIMUTH_UNITS
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        raise PacketError("no_valid_azimuth")
    m = int(idx[0])
    rel_b = ((az - az[m]) % AZIMUTH_UNITS).astype(np.float64)
    if idx.size >= 2:
        gaps = np.diff(idx)
        d = (np.diff(az[idx]) % AZIMUTH_UNITS) / gaps
        step_b = float(np.median(d))
        if step_b <= 0 or np.abs(d - step_b).max() > max(2.0, step_tolerance * step_b):
            raise PacketError("azimuth_sequence")
    else:
        step_b = math.nan  # one usable block: the step is taken from the assembler's grid
    rel_b[~valid] = np.nan
    st = step_b / POINTS_PER_BLOCK
    # with a single usable block the in-block spacing is unknown here: the assembler adds j·step
    offsets = (rel_b[:, None] + BLOCK_POINT_INDEX[None, :] * (0.0 if math.isnan(st) else st)).reshape(-1)
    return Packet(int(ts), m, int(az[m]), st, offsets, pts["d1"].reshape(-1), pts["r1"].reshape(-1), int(BLOCKS - idx.size), False)


def encode_packet(
    azimuths: np.ndarray,
    dist_mm: np.ndarray,
    rssi: np.ndarray,
    timestamp: int,
    dist2_mm: Optional[np.ndarray] = None,
    rssi2: Optional[np.ndarray] = None,
) -> bytes:
    """Build one payload: ``azimuths`` (12,) in 0.01°, ``dist_mm``/``rssi`` (12, 16) or (192,).

    Used by the emulator and tests; the layout is the one :func:`decode_packet` reads.
    """
    out = np.zeros(BLOCKS, dtype=BLOCK_DT)
    out["flag"] = BLOCK_FLAG
    out["azimuth"] = np.asarray(azimuths, dtype=np.int64).reshape(BLOCKS)
    out["points"]["d1"] = np.asarray(dist_mm).reshape(BLOCKS, POINTS_PER_BLOCK)
    out["points"]["r1"] = np.asarray(rssi).reshape(BLOCKS, POINTS_PER_BLOCK)
    if dist2_mm is not None:
        out["points"]["d2"] = np.asarray(dist2_mm).reshape(BLOCKS, POINTS_PER_BLOCK)
    if rssi2 is not None:
        out["points"]["r2"] = np.asarray(rssi2).reshape(BLOCKS, POINTS_PER_BLOCK)
    return out.tobytes() + _TAIL.pack(timestamp & 0xFFFFFFFF, FACTORY)


def looks_like_packet(buf: Buffer, at: int = 0) -> bool:
    """The documented markers (12 block flags, factory word) are where a packet at ``at`` has them."""
    if len(buf) - at < PACKET_SIZE:
        return False
    for k in range(BLOCKS):
        o = at + k * BLOCK_SIZE
        if buf[o] != 0xFF or buf[o + 1] != 0xEE:
            return False
    return buf[at + 1204] == 0x37 and buf[at + 1205] == 0x40


class PayloadSplitter:
    """Cuts a byte stream of concatenated 1206-byte payloads into packets, resyncing after garbage.

    Bytes that cannot start a packet are dropped and counted in ``rejected_bytes``. Each byte is
    examined a bounded number of times (a read position moves forward, the buffer is compacted once
    per :meth:`feed`), so the worst case is linear in the input and the buffer never holds more than
    one packet's worth beyond the newest chunk.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejected_bytes = 0
        self.packets = 0

    def feed(self, chunk: Buffer) -> List[bytes]:
        buf = self._buf
        buf += chunk
        out: List[bytes] = []
        pos = 0
        n = len(buf)
        while n - pos >= PACKET_SIZE:
            if looks_like_packet(buf, pos):
                out.append(bytes(buf[pos : pos + PACKET_SIZE]))
                pos += PACKET_SIZE
                continue
            nxt = buf.find(_FLAG_BYTES, pos + 1)
            if nxt < 0:
                keep_from = max(pos + 1, n - 1)  # a trailing 0xFF may start the next flag
                self.rejected_bytes += keep_from - pos
                pos = keep_from
                break
            self.rejected_bytes += nxt - pos
            pos = nxt
        del buf[:pos]
        self.packets += len(out)
        return out

    def pending(self) -> int:
        """Bytes held back waiting for the rest of a packet."""
        return len(self._buf)

    def finish(self) -> int:
        """End of input: whatever is left cannot be a packet; returns and counts those bytes."""
        n = len(self._buf)
        self.rejected_bytes += n
        self._buf.clear()
        return n


def nominal_packet_rate(frequency: float, resolution: float) -> float:
    """Packets per second at ``frequency`` Hz and ``resolution`` degrees (192 points per packet)."""
    return frequency * (360.0 / resolution) / POINTS_PER_PACKET
