"""Richbeam Lakibeam1 2D LiDAR: sans-IO packet codec, revolution assembler, clock mapping, raw splitter.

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

What this module does with them, and why:

* :func:`decode_packet` validates one datagram (length, factory word, every block flag, azimuths
  below 36000, block-to-block azimuth steps consistent within the packet) and decodes it with a few
  numpy operations over the whole packet: no Python loop over points. A block whose azimuth is
  0xFFFF or >= 36000 is dropped on its own (counted), the rest of the packet is kept.
* :class:`ScanAssembler` places every return into a **fixed angular grid** of ``N = 360° /
  resolution`` bins (bin ``b`` = device azimuth ``b × resolution``), so every published scan of a
  configuration has the same beam count and angles; a lost packet leaves its bins at NaN, it never
  shifts the grid or merges two turns (an azimuth between two grid angles goes to the nearest bin:
  at most half a resolution step off). Revolutions are cut where the unwrapped azimuth crosses a
  multiple of 360°, which finds the wrap wherever it falls (inside a packet or between two), never by
  looking for "azimuth == 0". Packet order is judged by the sensor timestamp (u32 µs, compared
  modulo 2^32 so its 71.6-minute wrap is harmless) together with the azimuth advance: the elapsed
  time says how many turns passed (so a stream pause of a whole turn is not merged into one scan),
  a timestamp going backwards by less than ``REORDER_WINDOW`` is reordering (further, or 32 times
  in a row, it is a restarted sensor clock: the stream is taken up afresh), an identical
  (timestamp, azimuth) as one of the last 64 packets is a duplicate, and ``max_gap`` s without a
  datagram also starts afresh.
  A revolution is rejected, with the reason counted, when it saw reordering, when it misses more than
  ``max_missing_packets`` packets' worth of bins, or when it is the partial turn the stream started
  in. A revolution is published as soon as its last bin arrives (no wait for the next packet).
* **Angles.** The device's azimuth convention is not documented (protocols.md §6: front direction and
  rotation sense unverified). This module follows Richbeam's own scan node, which maps azimuth θ to
  the LaserScan angle θ − 180° with angles increasing counter-clockwise (index 0 = azimuth 0 =
  −180°), so the 45°..315° window is centred on the front and the blind zone (centred on azimuth 0)
  is behind. Both facts are parameters (:class:`AzimuthConvention`: the sensor-frame angle of
  azimuth 0 and the rotation sense), to be corrected from a hardware check without code changes.
  The :class:`Mounting` (x, y, yaw in base_link, upside down = rolled 180° about the sensor's x axis,
  applied before yaw) is folded into one permutation of the grid, so downstream code only sees
  base_link angles: ``angle_min`` ≈ −π, increasing by the resolution, ranges from ``origin``.
* **Time.** Each beam's time offset comes from the packet timestamps (per-point spacing learned from
  timestamp and azimuth advances, robust to loss). The sensor clock is mapped onto the host clock by
  :class:`ClockMapper` (minimum-delay tracking with bounded drift), from receive times passed in:
  nothing here reads a clock, so replaying recorded bytes with their receive times reproduces every
  scan exactly.
* :class:`PayloadSplitter` cuts a raw byte stream of concatenated payloads (``scout decode`` input
  without a pcap) into packets, resynchronising on the documented markers after garbage in time
  linear in the input.
"""

from __future__ import annotations

import collections
import math
import struct
from dataclasses import dataclass
from typing import Any, Deque, Dict, List, NamedTuple, Optional, Set, Tuple, Union

import numpy as np

from runtime.messages import LaserScan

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
_J = np.arange(POINTS_PER_BLOCK, dtype=np.float64)
_N_IDX = np.arange(POINTS_PER_PACKET, dtype=np.float64)
_N_INT = np.arange(POINTS_PER_PACKET, dtype=np.int64)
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
        offsets = (rel_b[:, None] + _J[None, :] * (step_b / POINTS_PER_BLOCK)).reshape(-1)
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
    offsets = (rel_b[:, None] + _J[None, :] * (0.0 if math.isnan(st) else st)).reshape(-1)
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


class ClockMapper:
    """Maps sensor seconds onto host monotonic seconds from (sensor time, receive time) pairs.

    ``recv − sensor`` is the clock offset plus a network/stack delay that is never negative, so the
    smallest value seen is the best offset estimate. A new minimum is adopted at once; otherwise the
    estimate creeps up by at most ``drift`` seconds per sensor second (crystal drift, ~100 ppm), so a
    burst of late packets (a loop stall) cannot drag the stamps late. When every sample for
    ``reset_after`` sensor seconds sits more than ``jump`` above the estimate, steadily (not falling
    by more than ``jump`` meanwhile), the sensor clock was reset or jumped: the estimate restarts
    (counted in ``resets``). A falling excess is a socket backlog draining after a stall of this
    process, not a clock step: restarting on it would map the backlog's packets onto the moment they
    were read and squeeze seconds of scans into milliseconds of stamps (issue 10: the odometry's
    constant-velocity model then saw tens of m/s and the pose ran away).
    """

    def __init__(self, drift: float = 1e-4, jump: float = 0.05, reset_after: float = 0.5) -> None:
        self.drift = drift
        self.jump = jump
        self.reset_after = reset_after
        self.offset: Optional[float] = None
        self._last: Optional[float] = None
        self._above_since: Optional[float] = None
        self._above_ref = math.inf  # the excess offset when the window at _above_since began
        self.resets = 0

    def update(self, sensor_s: float, recv: float) -> None:
        d = recv - sensor_s
        if self.offset is None or self._last is None:
            self.offset = d
            self._last = sensor_s
            return
        elapsed = max(0.0, sensor_s - self._last)
        self._last = sensor_s
        if d <= self.offset:
            self.offset = d
            self._above_since = None
            return
        self.offset += min(d - self.offset, self.drift * elapsed)
        if d - self.offset > self.jump:
            if self._above_since is None or d < self._above_ref - self.jump:
                # the first sample above, or the excess fell by more than ``jump`` since the window
                # began (a backlog draining): start the window again
                self._above_since = sensor_s
                self._above_ref = d
            elif sensor_s - self._above_since >= self.reset_after:
                self.offset = d
                self._above_since = None
                self.resets += 1
        else:
            self._above_since = None

    def to_host(self, sensor_s: float) -> float:
        return sensor_s + (self.offset if self.offset is not None else 0.0)

    def reset(self) -> None:
        self.offset = None
        self._last = None
        self._above_since = None


@dataclass(frozen=True)
class Mounting:
    """Where the sensor sits in base_link: position (m), yaw (rad), and whether it is upside down.

    ``upside_down`` means rolled by 180° about the sensor's own x axis (its y and z flip), applied
    before ``yaw``. A sensor flipped about its y axis instead is the same plus ``yaw`` += π.
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    upside_down: bool = False


@dataclass(frozen=True)
class AzimuthConvention:
    """How device azimuth θ maps to an angle in the sensor's own frame: ``zero + sense·θ`` (rad).

    Default: Richbeam's scan node (θ − 180°, counter-clockwise); see the module docstring.
    """

    zero: float = -math.pi
    sense: int = 1  # +1: azimuth grows counter-clockwise seen from above; -1: clockwise


@dataclass(frozen=True)
class AssemblerParams:
    resolution: float = 0.25  # degrees per bin
    frequency: float = 25.0  # Hz, nominal (only the starting guess of the rotation rate)
    max_missing_packets: float = 2.0
    range_min: float = 0.05
    range_max: float = 100.0
    mounting: Mounting = Mounting()
    convention: AzimuthConvention = AzimuthConvention()
    device: str = "lakibeam"
    frame_id: str = "base_link"
    max_gap: float = 0.5  # s of receive-time silence after which the stream is taken up afresh
    step_tolerance: float = 0.1


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class ScanAssembler:
    """Datagrams in (:meth:`feed`), :class:`~runtime.messages.LaserScan` s out, counters in :meth:`counters` (the :class:`drivers.codec.FlushingCodec` shape).

    Deterministic given the same datagrams and receive times. Counters (all ints):

    * ``packets`` every datagram fed; ``accepted`` packets that went into the grid;
    * packet rejections: ``bad_length``, ``bad_factory``, ``bad_flag``, ``no_valid_azimuth``,
      ``azimuth_sequence``, ``resolution_mismatch``; ``bad_blocks`` blocks dropped inside kept packets;
    * sequencing: ``duplicates`` (dropped), ``reordered`` (late packets of the current turn: the turn
      is rejected), ``late`` (late packets of an already finished turn: dropped), ``azimuth_jumps``
      (azimuth advance inconsistent with the elapsed time: resync), ``clock_resets``, ``gaps``
      (silence longer than ``max_gap``: resync), ``timestamp_stalls`` (same timestamp, new azimuth);
    * revolutions: ``scans`` published; ``rejected_missing``, ``rejected_reordered``,
      ``rejected_partial`` (the first, partial turn after start or resync), ``turns_skipped``
      (whole turns without a single packet), ``missing_points`` (empty bins of published turns and
      of turns rejected for loss), ``overlap_points`` (points landing in a finished turn).
    """

    COUNTERS = (
        "packets", "accepted", "bad_length", "bad_factory", "bad_flag", "no_valid_azimuth", "azimuth_sequence",
        "resolution_mismatch", "bad_blocks", "duplicates", "reordered", "late", "azimuth_jumps", "clock_resets",
        "gaps", "timestamp_stalls", "scans", "rejected_missing", "rejected_reordered", "rejected_partial",
        "turns_skipped", "missing_points", "overlap_points",
    )  # fmt: skip

    RATE_BASELINE = 500_000.0  # µs
    REORDER_WINDOW = 250_000  # µs: a packet older than this is not reordering but a clock restart

    def __init__(self, params: AssemblerParams = AssemblerParams()) -> None:
        p = params
        units = p.resolution * 100.0
        self.bin_units = int(round(units))
        if abs(units - self.bin_units) > 1e-6 or self.bin_units <= 0 or AZIMUTH_UNITS % self.bin_units:
            raise ValueError(f"resolution {p.resolution} deg does not divide 360 deg in 0.01 deg units")
        self.params = p
        self.n = AZIMUTH_UNITS // self.bin_units
        self.c: Dict[str, int] = {k: 0 for k in self.COUNTERS}
        self.clock = ClockMapper()
        self._nominal_rate = self.n * p.frequency / 1e6  # bins per µs
        self._build_grid()
        # distance (mm, u16) -> range (m, float32) in one lookup, REP-117: NaN = not a measurement
        # (distance 0: the device sends it for the blind window, a missed echo and a too-weak return
        # alike, so it never says "nothing within range"; below range_min: not trustworthy), +inf =
        # a return beyond range_max (nothing within range). Only +inf may clear free space downstream.
        mm = np.arange(65536, dtype=np.float64) * 1e-3
        ok = (mm > 0) & (mm >= p.range_min) & (mm <= p.range_max)
        self._range_lut = np.where(ok, mm, np.where(mm > p.range_max, np.inf, np.nan)).astype(np.float32)
        self._valid_lut = ok.astype(np.float32)
        self._ranges = np.full(self.n, np.nan, dtype=np.float32)
        self._intens = np.zeros(self.n, dtype=np.float32)
        self._times = np.zeros(self.n, dtype=np.float64)
        self._got = np.zeros(self.n, dtype=bool)
        self._reset_stream()
        #: receive time of the packet that completed the newest scan (its ``recv``).
        self.last_complete_recv = math.nan
        self.measured_hz = math.nan

    # -- grid and mounting ---------------------------------------------------------------------
    def _build_grid(self) -> None:
        p = self.params
        res = 2.0 * math.pi / self.n
        s = -1 if p.mounting.upside_down else 1
        g = s * (1 if p.convention.sense >= 0 else -1)
        base = p.mounting.yaw + s * p.convention.zero  # base_link angle of bin 0
        n = self.n
        # bin b points at base + g·b·res. Output beam j has angle angle_min + j·res, increasing.
        if g > 0:
            k = int(math.ceil(round((-math.pi - base) / res, 9))) % n
            perm = (np.arange(n) + k) % n
            amin = _wrap(base + k * res)
        else:
            k = int(math.floor(round((base + math.pi) / res, 9))) % n
            perm = (k - np.arange(n)) % n
            amin = _wrap(base - k * res)
        if amin > math.pi - res / 2:  # rounding put it at +pi: same direction, write it as -pi
            amin -= 2.0 * math.pi
        self.perm = perm.astype(np.intp)
        self.angle_min = float(amin)
        self.angle_increment = float(res)
        self.origin = (float(p.mounting.x), float(p.mounting.y))

    def bin_azimuths(self) -> np.ndarray:
        """Device azimuth (degrees) of each output beam, for diagnostics and tests."""
        return self.perm * (self.bin_units / 100.0)

    # -- stream state --------------------------------------------------------------------------
    def _reset_stream(self) -> None:
        self._have = False
        self._ts_raw = 0
        self._t_unw = 0  # unwrapped µs of the last accepted packet's timestamp
        self._u_ref = 0  # unwrapped bin of the last accepted packet's reference point
        self._t_ref = 0.0
        self._az_ref = -1
        self._rate = self._nominal_rate
        self._rate_learned = False
        self._last_recv = -math.inf
        self._backwards = 0
        self._rev = 0  # the open turn, or the next one expected when none is open
        self._rev_open = False
        self._rev_partial = True
        self._clean = False  # the previous turn ended at a wrap: the next one starts at its start
        self._anchors: Deque[Tuple[float, int]] = collections.deque(maxlen=4096)
        self._recent: Deque[Tuple[int, int]] = collections.deque(maxlen=64)
        self._recent_set: Set[Tuple[int, int]] = set()
        self.clock.reset()
        self._clock_seed: Optional[float] = None

    def _clock_carry(self, timestamp: int, recv: float) -> Optional[float]:
        """The clock offset for a new stream starting at raw ``timestamp`` after a receive gap, carried
        over from the old mapping, or None when the sensor clock did not run on through the gap.

        A receive gap is usually this process stalling (the packets wait in the socket buffer) or the
        link going quiet; the sensor clock runs on. Restarting the mapping at the first packet read
        after a stall would take that packet's whole lateness as the offset, and the backlog behind it
        would then get stamps squeezed into the time it takes to read them (issue 10). The old mapping
        is kept when the sensor clock ran forward and the old mapping does not put the packet after
        its receive time (a restarted or stepped sensor clock fails this almost surely, and a wrong
        carry is undone by the mapper's own step detection within ``reset_after``).
        """
        off = self.clock.offset
        if off is None or not self._have:
            return None
        dt_raw = ((timestamp - self._ts_raw + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        carried = off + (self._t_unw + dt_raw) * 1e-6
        if dt_raw < 0 or carried > recv + self.clock.jump:
            return None
        return carried

    def _start_rev(self, rev: int, partial: bool) -> None:
        self._ranges.fill(np.nan)  # a bin no packet filled was never measured
        self._intens.fill(0.0)
        self._got.fill(False)
        self._rev = rev
        self._rev_open = True
        self._rev_partial = partial
        self._rev_tainted = False
        self._rev_t0: Optional[float] = None  # µs (unwrapped) estimate of bin 0's time

    # -- feeding -------------------------------------------------------------------------------
    def feed(self, data: Buffer, recv: float) -> List[LaserScan]:
        """One datagram and its host receive time; returns the scans it completed (usually 0 or 1)."""
        c = self.c
        c["packets"] += 1
        try:
            pk = decode_packet(data, self.params.step_tolerance)
        except PacketError as e:
            c[e.reason] += 1
            return []
        if pk.bad_blocks:
            c["bad_blocks"] += pk.bad_blocks
        step = pk.step
        if math.isnan(step):
            step = float(self.bin_units)
            offsets = pk.offsets + np.tile(_J * step, BLOCKS)
        else:
            offsets = pk.offsets
            if abs(step - self.bin_units) > 0.2 * self.bin_units:
                c["resolution_mismatch"] += 1
                return []
        return self._place(pk, offsets, recv)

    def _place(self, pk: Packet, offsets: np.ndarray, recv: float) -> List[LaserScan]:
        c = self.c
        out: List[LaserScan] = []
        n = self.n
        g_ref = int(round(pk.ref_azimuth / self.bin_units)) % n
        key = (pk.timestamp, pk.ref_azimuth)
        if self._have and recv - self._last_recv > self.params.max_gap:
            c["gaps"] += 1
            seed = self._clock_carry(pk.timestamp, recv)
            self._abandon(out, recv)
            self._reset_stream()
            self._clock_seed = seed
        if not self._have:
            t_unw = 0
            t_ref = float(pk.ref_block * POINTS_PER_BLOCK) / self._rate
            u_ref = g_ref
            self._rev = 0
        else:
            dt_raw = ((pk.timestamp - self._ts_raw + 0x80000000) & 0xFFFFFFFF) - 0x80000000
            if key in self._recent_set:
                c["duplicates"] += 1
                return out
            if dt_raw < 0:
                # UDP reorders by a few packets; far older, or many in a row, is a clock restart
                self._backwards += 1
                if dt_raw < -self.REORDER_WINDOW or self._backwards > 32:
                    c["clock_resets"] += 1
                    self._abandon(out, recv)
                    self._reset_stream()
                    return out + self._place(pk, offsets, recv)
                back = (self._u_ref - g_ref) % n
                if self._rev_open and self._u_ref - back >= self._rev * n:
                    c["reordered"] += 1
                    self._rev_tainted = True
                else:
                    c["late"] += 1
                return out
            self._backwards = 0
            if dt_raw > 2_000_000:  # two seconds of sensor time without packets: take it up afresh
                c["gaps"] += 1
                seed = self._clock_carry(pk.timestamp, recv)
                self._abandon(out, recv)
                self._reset_stream()
                self._clock_seed = seed
                return out + self._place(pk, offsets, recv)
            t_unw = self._t_unw + dt_raw
            t_ref = t_unw + pk.ref_block * POINTS_PER_BLOCK / self._rate
            fwd = (g_ref - self._u_ref) % n
            dt = t_ref - self._t_ref
            if dt_raw == 0:
                c["timestamp_stalls"] += 1
                k = 0
            else:
                p = dt * self._rate
                k = max(0, int(round((p - fwd) / n)))
                err = abs(fwd + k * n - p)
                if self._rate_learned and err > n / 4:
                    c["azimuth_jumps"] += 1
                    self._abandon(out, recv)
                    self._reset_stream()
                    return out + self._place(pk, offsets, recv)
            u_ref = self._u_ref + fwd + k * n
        # commit the sequencing state
        self._have = True
        self._ts_raw = pk.timestamp
        self._t_unw = t_unw
        self._t_ref = t_ref
        self._u_ref = u_ref
        self._az_ref = pk.ref_azimuth
        self._last_recv = recv
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(key)
        self._recent_set.add(key)
        c["accepted"] += 1
        # rotation rate (bins per µs) over a baseline of up to RATE_BASELINE µs: long enough that the
        # 1 µs timestamp quantum does not matter, short enough to follow a change of scan frequency
        anchors = self._anchors
        anchors.append((t_ref, u_ref))
        while len(anchors) > 2 and t_ref - anchors[0][0] > self.RATE_BASELINE:
            anchors.popleft()
        t_old, u_old = anchors[0]
        if t_ref - t_old > 0 and u_ref > u_old:
            self._rate = (u_ref - u_old) / (t_ref - t_old)
            self._rate_learned = True
        inv_rate = 1.0 / self._rate
        # clock mapping from the packet's last point (the packet leaves after it was measured)
        self.clock.update((t_unw + (POINTS_PER_PACKET - 1) * inv_rate) * 1e-6, recv)
        if self._clock_seed is not None:
            # the first packet after a receive gap: the mapping from before the gap still holds
            # when it places the packet earlier than its receive time alone does
            if self.clock.offset is not None and self._clock_seed < self.clock.offset:
                self.clock.offset = self._clock_seed
            self._clock_seed = None
        # every point's unwrapped bin and time
        if pk.uniform and pk.step == self.bin_units and pk.ref_azimuth % self.bin_units == 0:
            u = u_ref + _N_INT  # on the grid exactly: consecutive bins
            t = t_unw + _N_IDX * inv_rate
            d = pk.dist
            r = pk.rssi
        else:
            ok = ~np.isnan(offsets)
            u = u_ref + np.rint(offsets[ok] / self.bin_units).astype(np.int64)
            t = t_unw + _N_IDX[ok] * inv_rate
            d = pk.dist[ok]
            r = pk.rssi[ok]
        rev_lo = int(u[0] // n)
        rev_hi = int(u[-1] // n)
        if rev_lo < self._rev:
            old = u < self._rev * n
            c["overlap_points"] += int(old.sum())
            keep = ~old
            u, t, d, r = u[keep], t[keep], d[keep], r[keep]
            if u.size == 0:
                return out
            rev_lo = self._rev
        if self._rev_open and rev_lo > self._rev:
            self._close(out, recv)  # the wrap fell between the previous packet and this one
        if not self._rev_open:
            if self._clean and rev_lo > self._rev:
                c["turns_skipped"] += rev_lo - self._rev
            self._start_rev(rev_lo, partial=not self._clean)
        if rev_hi == rev_lo:
            self._write(u - rev_lo * n, t, d, r)
        else:  # the wrap is inside this packet
            split = int(np.searchsorted(u, (rev_lo + 1) * n))
            self._write(u[:split] - rev_lo * n, t[:split], d[:split], r[:split])
            self._close(out, recv)
            self._start_rev(rev_hi, partial=False)
            self._write(u[split:] - rev_hi * n, t[split:], d[split:], r[split:])
        if int(u[-1]) == (self._rev + 1) * n - 1:  # the turn's last bin is in: publish now
            self._close(out, recv)
        return out

    def _write(self, b: np.ndarray, t: np.ndarray, d: np.ndarray, r: np.ndarray) -> None:
        if b.size == 0:
            return
        self._ranges[b] = self._range_lut[d]
        self._intens[b] = r * self._valid_lut[d]
        self._times[b] = t
        self._got[b] = True
        if self._rev_t0 is None:
            self._rev_t0 = float(t[0] - b[0] / self._rate)

    def _abandon(self, out: List[LaserScan], recv: float) -> None:
        """The stream breaks off (gap, clock reset, jump): judge the open turn as it is."""
        if self._rev_open:
            self._close(out, recv)
        self._clean = False

    def _close(self, out: List[LaserScan], recv: float) -> None:
        """Judge the open turn; the next turn expected is the following one, starting at its start."""
        self._rev_open = False
        self._rev += 1
        self._clean = True
        c = self.c
        got = int(np.count_nonzero(self._got))
        missing = self.n - got
        if self._rev_tainted:
            c["rejected_reordered"] += 1
            return
        if missing > self.params.max_missing_packets * POINTS_PER_PACKET:
            if self._rev_partial:
                c["rejected_partial"] += 1
            else:
                c["rejected_missing"] += 1
                c["missing_points"] += missing
            return
        c["missing_points"] += missing
        c["scans"] += 1
        out.append(self._message(recv))

    def _message(self, recv: float) -> LaserScan:
        p = self.params
        n = self.n
        inv_rate = 1.0 / self._rate
        t0 = self._rev_t0 if self._rev_t0 is not None else 0.0
        pred = np.arange(n, dtype=np.float64) * inv_rate
        offs = np.where(self._got, self._times - t0, pred) * 1e-6
        perm = self.perm
        self.last_complete_recv = recv
        self.measured_hz = 1e6 * self._rate / n
        return LaserScan(
            stamp=self.clock.to_host(t0 * 1e-6),
            recv=recv,
            device=p.device,
            frame_id=p.frame_id,
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            range_min=p.range_min,
            range_max=p.range_max,
            ranges=self._ranges[perm],
            intensities=self._intens[perm],
            time_offsets=offs[perm].astype(np.float32),
            scan_time=n * inv_rate * 1e-6,
            origin=self.origin,
        )

    def counters(self) -> Dict[str, int]:
        """Every counter, plus ``missing_packets`` (= missing_points / 192, rounded: the bins of one
        lost packet may fall into two turns) and ``clock_resyncs`` of the clock mapper."""
        out = dict(self.c)
        out["missing_packets"] = int(round(self.c["missing_points"] / POINTS_PER_PACKET))
        out["clock_resyncs"] = self.clock.resets
        return out

    def rejected_revolutions(self) -> Dict[str, int]:
        c = self.c
        return {k: c[k] for k in ("rejected_missing", "rejected_reordered", "rejected_partial", "turns_skipped")}

    def flush(self, recv: float) -> List[LaserScan]:
        """End of input (decode/replay): judge the open turn by the same rules."""
        out: List[LaserScan] = []
        self._abandon(out, recv)
        return out


def nominal_packet_rate(frequency: float, resolution: float) -> float:
    """Packets per second at ``frequency`` Hz and ``resolution`` degrees (192 points per packet)."""
    return frequency * (360.0 / resolution) / POINTS_PER_PACKET


def describe_rejections(stats: Dict[str, Any]) -> str:
    """A one-line summary of nonzero rejection counters, for stderr and logs."""
    keys = [k for k in ScanAssembler.COUNTERS if k not in ("packets", "accepted", "scans")]
    parts = [f"{k}={stats[k]}" for k in keys if stats.get(k)]
    return ", ".join(parts) if parts else "none"
