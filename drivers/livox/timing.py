"""Per-stream bookkeeping of the Mid-360 decoder: udp_cnt sequencing (:class:`SeqTracker`: loss,
reordering, duplicates, restarts) and sensor-to-host clock mapping (:class:`ClockMapper`)."""

from __future__ import annotations

from typing import Optional


# -- sequence tracking --------------------------------------------------------------------------------


class SeqTracker:
    """udp_cnt bookkeeping of one stream (points or IMU): loss, reordering, duplicates.

    ``window`` counters behind the newest one are remembered as seen / missing in a 64 KiB table, so a
    late packet either fills a gap (refunding the loss it was counted as) or is recognised as a
    duplicate. A step back beyond the window means the counter restarted (reboot): it resyncs.
    """

    OK, FIRST, DUP, LATE, RESYNC = "ok", "first", "dup", "late", "resync"
    _UNKNOWN, _SEEN, _MISSING = 0, 1, 2

    def __init__(self, window: int = 512) -> None:
        if not 1 <= window < 32768:
            raise ValueError("window must be in 1..32767")
        self.window = window
        self.last: Optional[int] = None
        self._state = bytearray(65536)
        self.lost = 0
        self.reordered = 0
        self.duplicates = 0
        self.resyncs = 0

    def _mark(self, start: int, stop: int, value: int) -> None:
        """Set states for counters start..stop-1 (mod 65536, at most 65536 of them)."""
        count = stop - start
        if count <= 0:
            return
        start &= 0xFFFF
        end = start + count
        st = self._state
        if end <= 65536:
            st[start:end] = bytes([value]) * count
        else:
            st[start:] = bytes([value]) * (65536 - start)
            st[: end - 65536] = bytes([value]) * (end - 65536)

    def reset(self, cnt: Optional[int] = None) -> None:
        """Forget the history (after a restart); ``cnt`` becomes the newest counter when given."""
        self._state = bytearray(65536)
        self.last = cnt
        if cnt is not None:
            self._state[cnt] = self._SEEN

    def classify(self, cnt: int) -> str:
        """What ``cnt`` is, without recording it (ok, first, dup, late or resync)."""
        if self.last is None:
            return self.FIRST
        d = (cnt - self.last) & 0xFFFF
        if d == 0:
            return self.DUP
        if d < 32768:
            return self.OK
        behind = 65536 - d
        if behind > self.window:
            return self.RESYNC
        return self.DUP if self._state[cnt] == self._SEEN else self.LATE

    def update(self, cnt: int) -> str:
        """Record ``cnt``; returns its class (see :meth:`classify`)."""
        kind = self.classify(cnt)
        st = self._state
        if kind == self.OK:
            last = self.last
            assert last is not None
            d = (cnt - last) & 0xFFFF
            if d > 1:
                self.lost += d - 1
                # Only the gap's last `window` counters can ever be looked up again before the
                # counter comes round; every position inside the window is rewritten by the advance
                # that passes it, so entries from 65536 packets ago are never consulted.
                gap = min(d - 1, self.window)
                self._mark(last + d - gap, last + d, self._MISSING)
            st[cnt] = self._SEEN
            self.last = cnt
        elif kind == self.FIRST:
            self.reset(cnt)
        elif kind == self.DUP:
            self.duplicates += 1
        elif kind == self.LATE:
            self.reordered += 1
            if st[cnt] == self._MISSING:
                self.lost -= 1
            st[cnt] = self._SEEN
        else:  # RESYNC
            self.resyncs += 1
            self.reset(cnt)
        return kind


# -- clock mapping ------------------------------------------------------------------------------------


class ClockMapper:
    """Maps sensor seconds onto host monotonic seconds: ``host = sensor + offset``.

    Network and stack delays only ever add latency, so the smallest ``recv - sensor_time`` seen is the
    best estimate of the offset (the packet that was delayed least). The estimate follows a lower
    value at once and may rise by at most ``drift`` seconds per second (crystal drift is tens of ppm),
    so a burst of packets queued behind a stalled loop never drags the stamps late. Stamps are thus
    never later than the receive time. :meth:`reset` restarts it (time_type change, clock step).
    """

    def __init__(self, drift: float = 2e-4) -> None:
        self.drift = drift
        self.offset: Optional[float] = None
        self._last_recv = 0.0
        self.resets = 0
        self.samples = 0  # updates since the (re)start: the estimate settles over the first ones

    def update(self, sensor_s: float, recv: float) -> None:
        self.samples += 1
        d = recv - sensor_s
        off = self.offset
        if off is None:
            self.offset = d
        else:
            allowed = off + self.drift * max(0.0, recv - self._last_recv)
            self.offset = d if d < allowed else allowed
        self._last_recv = recv

    def seed(self, offset: float, recv: float) -> None:
        """Start from a known offset (carried over from another time base) instead of the first
        packet's: a packet that arrives late then cannot set it, only a less delayed one lower it."""
        self.offset = offset
        self._last_recv = recv

    def to_host(self, sensor_s: float) -> float:
        off = self.offset
        return sensor_s + (0.0 if off is None else off)

    def reset(self) -> None:
        if self.offset is not None:
            self.resets += 1
        self.offset = None
        self.samples = 0
