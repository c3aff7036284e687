"""The Lakibeam1 revolution assembler: :class:`ScanAssembler` turns packets into fixed-grid
:class:`~runtime.messages.LaserScan` s (the wire format is in :mod:`drivers.lakibeam.wire`).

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
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, Deque, Dict, List, Optional, Set, Tuple, Union

import numpy as np

from drivers.lakibeam.clock import ClockMapper
from drivers.lakibeam.mounting import AzimuthConvention, Mounting
from drivers.lakibeam.wire import (
    AZIMUTH_UNITS,
    BLOCK_POINT_INDEX,
    BLOCKS,
    POINTS_PER_BLOCK,
    POINTS_PER_PACKET,
    Buffer,
    Packet,
    PacketError,
    decode_packet,
)
from runtime.messages import LaserScan

# every point of a packet: its index (float64, for times) and its bin offset (int64, on the grid)
_N_IDX = np.arange(POINTS_PER_PACKET, dtype=np.float64)
_N_INT = np.arange(POINTS_PER_PACKET, dtype=np.int64)

# what ScanAssembler._sequence says about a packet besides where it falls
_DROP = "drop"  # duplicate, reordered or late: nothing to place
_AGAIN = "again"  # the stream restarted: place the packet afresh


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
            offsets = pk.offsets + np.tile(BLOCK_POINT_INDEX * step, BLOCKS)
        else:
            offsets = pk.offsets
            if abs(step - self.bin_units) > 0.2 * self.bin_units:
                c["resolution_mismatch"] += 1
                return []
        return self._place(pk, offsets, recv)

    def _place(self, pk: Packet, offsets: np.ndarray, recv: float) -> List[LaserScan]:
        """Sequence one decoded packet in the stream, then write its points into the open turn(s).

        Steps: :meth:`_sequence` (gap, duplicate, reordering, clock restart, azimuth jump: where the
        packet falls, or that it is dropped or the stream restarts), :meth:`_commit` (the sequencing
        state, the rotation rate, the clock mapping), :meth:`_packet_points` (every point's unwrapped
        bin and time), :meth:`_fill` (cutting the points into revolutions).
        """
        out: List[LaserScan] = []
        key = (pk.timestamp, pk.ref_azimuth)
        if self._have and recv - self._last_recv > self.params.max_gap:
            self._restart_after_gap(pk.timestamp, out, recv)
        where = self._sequence(pk, key, out, recv)
        if where is _DROP:
            return out
        if where is _AGAIN:
            return out + self._place(pk, offsets, recv)
        assert isinstance(where, tuple)
        t_unw, t_ref, u_ref = where
        inv_rate = self._commit(pk, key, t_unw, t_ref, u_ref, recv)
        u, t, d, r = self._packet_points(pk, offsets, t_unw, u_ref, inv_rate)
        self._fill(u, t, d, r, out, recv)
        return out

    def _restart_after_gap(self, timestamp: int, out: List[LaserScan], recv: float) -> None:
        """A gap in the stream (receive silence or sensor time): judge the open turn, start afresh,
        and carry the clock mapping over when the sensor clock ran on (:meth:`_clock_carry`)."""
        self.c["gaps"] += 1
        seed = self._clock_carry(timestamp, recv)
        self._abandon(out, recv)
        self._reset_stream()
        self._clock_seed = seed

    def _restart(self, out: List[LaserScan], recv: float) -> str:
        """The stream broke (clock reset, azimuth jump): judge the open turn and take it up afresh."""
        self._abandon(out, recv)
        self._reset_stream()
        return _AGAIN

    def _sequence(
        self, pk: Packet, key: Tuple[int, int], out: List[LaserScan], recv: float
    ) -> Union[Tuple[int, float, int], str]:
        """Where ``pk`` falls in the stream: (unwrapped µs of its timestamp, µs of its reference point,
        unwrapped bin of its reference point), or ``_DROP`` (duplicate, reordered, late) or ``_AGAIN``
        (the stream restarted: place the packet afresh). Counts what it finds."""
        c = self.c
        n = self.n
        g_ref = int(round(pk.ref_azimuth / self.bin_units)) % n
        if not self._have:
            self._rev = 0
            return 0, float(pk.ref_block * POINTS_PER_BLOCK) / self._rate, g_ref
        dt_raw = ((pk.timestamp - self._ts_raw + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        if key in self._recent_set:
            c["duplicates"] += 1
            return _DROP
        if dt_raw < 0:
            # UDP reorders by a few packets; far older, or many in a row, is a clock restart
            self._backwards += 1
            if dt_raw < -self.REORDER_WINDOW or self._backwards > 32:
                c["clock_resets"] += 1
                return self._restart(out, recv)
            back = (self._u_ref - g_ref) % n
            if self._rev_open and self._u_ref - back >= self._rev * n:
                c["reordered"] += 1
                self._rev_tainted = True
            else:
                c["late"] += 1
            return _DROP
        self._backwards = 0
        if dt_raw > 2_000_000:  # two seconds of sensor time without packets: take it up afresh
            self._restart_after_gap(pk.timestamp, out, recv)
            return _AGAIN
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
                return self._restart(out, recv)
        return t_unw, t_ref, self._u_ref + fwd + k * n

    def _commit(self, pk: Packet, key: Tuple[int, int], t_unw: int, t_ref: float, u_ref: int, recv: float) -> float:
        """Accept ``pk``: the sequencing state, the rotation rate, the clock mapping; returns µs per bin."""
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
        self.c["accepted"] += 1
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
        return inv_rate

    def _packet_points(
        self, pk: Packet, offsets: np.ndarray, t_unw: int, u_ref: int, inv_rate: float
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every point's unwrapped bin, time (µs), distance (mm) and RSSI (points of dropped blocks left out)."""
        if pk.uniform and pk.step == self.bin_units and pk.ref_azimuth % self.bin_units == 0:
            u = u_ref + _N_INT  # on the grid exactly: consecutive bins
            t = t_unw + _N_IDX * inv_rate
            return u, t, pk.dist, pk.rssi
        ok = ~np.isnan(offsets)
        u = u_ref + np.rint(offsets[ok] / self.bin_units).astype(np.int64)
        t = t_unw + _N_IDX[ok] * inv_rate
        return u, t, pk.dist[ok], pk.rssi[ok]

    def _fill(
        self, u: np.ndarray, t: np.ndarray, d: np.ndarray, r: np.ndarray, out: List[LaserScan], recv: float
    ) -> None:
        """Write the points into the open turn, closing it where they cross into the next one."""
        c = self.c
        n = self.n
        rev_lo = int(u[0] // n)
        rev_hi = int(u[-1] // n)
        if rev_lo < self._rev:
            old = u < self._rev * n
            c["overlap_points"] += int(old.sum())
            keep = ~old
            u, t, d, r = u[keep], t[keep], d[keep], r[keep]
            if u.size == 0:
                return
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


def describe_rejections(stats: Dict[str, Any]) -> str:
    """A one-line summary of nonzero rejection counters, for stderr and logs."""
    keys = [k for k in ScanAssembler.COUNTERS if k not in ("packets", "accepted", "scans")]
    parts = [f"{k}={stats[k]}" for k in keys if stats.get(k)]
    return ", ".join(parts) if parts else "none"
