"""The Mid-360 codec: :class:`LivoxDecoder` turns data packets into frames (point clouds) and IMU samples.

The wire format is in :mod:`drivers.livox.wire`.

Design (BRIEF §1, docs/architecture.md):

* Sans-IO: :class:`LivoxDecoder` takes datagrams and host receive times through :meth:`~LivoxDecoder.feed`
  and returns the messages each datagram completed (the :mod:`drivers.codec` shape). No sockets, no clock: ``recv`` is passed in,
  so a recording replays bit-exactly.
* Per packet only the header is parsed in Python (one ``struct`` call, the checks, sequence and clock
  bookkeeping). The samples of a whole frame are converted in one numpy pass when the frame closes,
  which keeps the per-datagram cost a few microseconds (see :func:`drivers.livox.benchmark.bench`).
* Frames are cut by the sensor timestamp on a fixed grid of ``frame_period`` (frame k holds the packets
  whose first-point time lies in [k·P, (k+1)·P)), never by packet count, so a lost packet shortens a
  frame instead of shifting every later frame. A frame is closed once a packet at least
  ``reorder_window`` past its end has arrived, which lets slightly reordered packets still join their
  frame; later ones are dropped and counted (``late``). Per-point times in the published cloud are
  relative to the frame's earliest point (its ``stamp``) and may exceed the period by up to one
  packet's span, because packets are kept whole.
* udp_cnt is a wrapping u16: a forward gap counts lost packets, a backward step within the tracking
  window is reordering (it refunds the loss it caused), a repeated counter is a duplicate and is dropped.
* The sensor clock is mapped onto the host monotonic clock by :class:`ClockMapper` (minimum observed
  latency, with bounded drift). ``time_type`` (0 free-running since power-on, 1 PTP/gPTP, 2 GPS) is
  tracked per stream: a change makes the timestamps jump, so open frames are emitted, the frame grid
  restarts, and the new time base gets a fresh clock mapping instead of producing a jump in the host
  stamps. There is one mapping per time base, because the point and IMU streams come through different
  sockets and interleave the old and the new base around the switch. The grid and the mapping also
  restart when the sensor time runs backwards while udp_cnt goes forward (a reboot or a clock step).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from drivers.livox.mount import Mount
from drivers.livox.timing import ClockMapper, SeqTracker
from drivers.livox.wire import (
    DATA_IMU,
    HEADER,
    HEADER_SIZE,
    IMU_PERIOD_S,
    LINE_RATE_POINTS,
    POINT_DTYPES,
    POINTS_PER_PACKET,
    SAMPLE_SIZE,
    STANDARD_GRAVITY,
    TIME_TYPES,
    samples_to_xyz,
    samples_valid,
)
from runtime.messages import ImuSample, PointCloud


# -- frames -------------------------------------------------------------------------------------------


@dataclass
class Notice:
    """Something the device should log or show (time_type change, clock restart, counter resync)."""

    kind: str
    detail: str
    recv: float


@dataclass
class _FrameBuf:
    index: int
    bodies: Dict[int, List[Any]] = field(default_factory=dict)  # data_type -> [memoryview, ...]
    meta: Dict[int, List[Tuple[int, int, int]]] = field(default_factory=dict)  # (ts, interval, dot_num)
    packets: int = 0
    min_ts: int = 0
    last_recv: float = 0.0
    time_type: int = 0
    # the host-clock offset as of the frame's newest packet: the frame is stamped with the mapping that
    # was valid while its packets arrived, so a clock step seen afterwards (by either stream) cannot move it
    offset: Optional[float] = None


class LivoxDecoder:
    """The sans-IO codec of one Mid-360 (the :class:`drivers.codec.FlushingCodec` shape): a datagram in
    (:meth:`feed`), the messages it completed out; :meth:`poll` and :meth:`flush` close pending frames.

    Messages are :class:`runtime.messages.PointCloud` (one per frame, in ``frame_id`` after the mount
    transform), :class:`runtime.messages.ImuSample` (rotated into ``frame_id``) and :class:`Notice`.
    :meth:`counters` gives every rejection and stream statistic (names in :attr:`COUNTERS`);
    :attr:`last_packet` the receive time of the newest accepted datagram.
    """

    COUNTERS = (
        "packets",
        "point_packets",
        "imu_packets",
        "points",
        "zero_points",
        "frames",
        "lost",
        "reordered",
        "duplicates",
        "late",
        "overflow",
        "resyncs",
        "time_type_changes",
        "imu_time_type_changes",
        "time_jumps",
        "bad_short",
        "bad_version",
        "bad_length",
        "bad_data_type",
        "bad_dot_num",
        "bad_crc",
        "imu_lost",
        "imu_reordered",
        "imu_duplicates",
        "imu_warmup",
        "imu_nonmonotonic",
        "nonmonotonic",
    )

    def __init__(
        self,
        device: str = "livox",
        *,
        frame_period: float = 0.1,
        reorder_window: float = 0.002,
        mount: Mount = Mount(),
        frame_id: str = "base_link",
        imu_frame_id: str = "base_link",
        check_crc: bool = True,
        max_frame_points: Optional[int] = None,
        clock_drift: float = 2e-4,
        idle_close: float = 0.5,
        clock_warmup: int = 32,
    ) -> None:
        if frame_period <= 0:
            raise ValueError("frame_period must be > 0")
        if reorder_window < 0:
            raise ValueError("reorder_window must be >= 0")
        self.device = device
        self.period_ns = int(round(frame_period * 1e9))
        self.window_ns = int(round(reorder_window * 1e9))
        self.mount = mount
        self.frame_id = frame_id
        self.imu_frame_id = imu_frame_id
        self.check_crc = check_crc
        self.idle_close = idle_close
        self.clock_warmup = clock_warmup
        nominal = int(math.ceil(frame_period * LINE_RATE_POINTS))
        self.max_frame_points = max_frame_points if max_frame_points is not None else 4 * nominal + 4096
        self.clock_drift = clock_drift
        self._clocks: Dict[int, ClockMapper] = {}
        self.clock_starts = 0
        self.points_seq = SeqTracker()
        self.imu_seq = SeqTracker()
        self.c: Dict[str, int] = {k: 0 for k in self.COUNTERS}
        self.time_type: Optional[int] = None  # of the point stream
        self.imu_time_type: Optional[int] = None
        self.last_data_type: Optional[int] = None
        self._frames: Dict[int, _FrameBuf] = {}
        self._closed_index: Optional[int] = None  # highest frame index already emitted
        self._max_ts: Optional[int] = None  # newest point-packet timestamp (ns)
        self._imu_last_ts: Optional[int] = None
        self._imu_last_stamp: Optional[float] = None
        self._last_frame_stamp: Optional[float] = None  # host stamp of the last PointCloud published
        self._last_recv = -math.inf
        self._out: List[Any] = []

    # -- input ------------------------------------------------------------------------------------
    def feed(self, data: Union[bytes, bytearray, memoryview], recv: float) -> List[Any]:
        """Take one datagram received at host time ``recv``; the messages it completed, in order (a
        rejected datagram is counted and completes nothing)."""
        self._feed(data, recv)
        return self._take()

    @property
    def last_packet(self) -> float:
        """Receive time of the newest accepted datagram (-inf before the first)."""
        return self._last_recv

    def _feed(self, data: Union[bytes, bytearray, memoryview], recv: float) -> bool:
        c = self.c
        n = len(data)
        if n < HEADER_SIZE:
            c["bad_short"] += 1
            return False
        version, length, interval, dot_num, cnt, _fc, dtype, ttype, crc, ts = HEADER.unpack_from(data)
        if version != 0:
            c["bad_version"] += 1
            return False
        if length != n:
            c["bad_length"] += 1
            return False
        size = SAMPLE_SIZE.get(dtype)
        if size is None:
            c["bad_data_type"] += 1
            return False
        if dot_num * size != n - HEADER_SIZE:
            c["bad_dot_num"] += 1
            return False
        if crc and self.check_crc and zlib.crc32(memoryview(data)[28:]) != crc:
            c["bad_crc"] += 1
            return False
        c["packets"] += 1
        self._last_recv = recv
        if dtype == DATA_IMU:
            self._imu(data, cnt, ts, ttype, recv)
        else:
            self._points(data, dtype, interval, dot_num, cnt, ts, ttype, recv)
        return True

    # Each time base (time_type) has its own clock mapping. The point and IMU streams arrive on
    # different sockets, so around a switch (PTP acquired) they interleave old and new time bases;
    # with one mapping per base each packet is mapped by its own, and nothing jumps.
    def _clock(self, ttype: int) -> ClockMapper:
        cm = self._clocks.get(ttype)
        if cm is None:
            if len(self._clocks) >= 4:  # bounded: forget the oldest time base
                del self._clocks[next(iter(self._clocks))]
            cm = self._clocks[ttype] = ClockMapper(self.clock_drift)
            self.clock_starts += 1
        return cm

    def _carry_over(
        self, old_ttype: Optional[int], last_ns: Optional[int], last_cnt: Optional[int], ttype: int,
        ts_ns: int, cnt: int, period_s: float, recv: float,
    ) -> None:
        """Seed the new time base's mapping from the old one across consecutive packets.

        Why: when the sensor switches time base (PTP acquired) the new base's mapping would learn its
        offset from the first packets stamped in it; if the host loop was held just then, those all
        arrive late in one burst and the new base's stamps come out bunched at their receive times,
        then step (tests/test_livox_timebase_stall.py). The packets on either side of the switch are
        consecutive in udp_cnt, so the new packet's host time is the old base's mapping of the last
        old packet plus the counter gap times the packet period: never earlier than the truth, as the
        old offset is itself an upper bound, and a less delayed packet lowers it as usual.
        """
        if ttype in self._clocks or old_ttype is None or last_ns is None or last_cnt is None:
            return
        old = self._clocks.get(old_ttype)
        if old is None or old.offset is None:
            return
        gap = (cnt - last_cnt) & 0xFFFF
        if not 0 < gap <= 64:  # not consecutive: nothing to carry over
            return
        host = old.to_host(last_ns * 1e-9) + gap * period_s
        self._clock(ttype).seed(host - ts_ns * 1e-9, recv)

    def _changed(self, stream: str, old: Optional[int], new: int, recv: float) -> None:
        key = "time_type_changes" if stream == "point" else "imu_time_type_changes"
        self.c[key] += 1
        self._out.append(
            Notice(
                "time_type" if stream == "point" else "imu_time_type",
                f"{stream} stream time source changed from {TIME_TYPES.get(old, old)} to "
                f"{TIME_TYPES.get(new, new)}: "
                + ("frames and host-clock mapping restarted" if stream == "point" else "host-clock mapping restarted"),
                recv,
            )
        )

    def _restart_points(self, recv: float) -> None:
        """Emit the pending frames, then forget the point time base (a new frame grid)."""
        self._close_all(recv)
        self._closed_index = None
        self._max_ts = None

    def _imu(self, data: Any, cnt: int, ts: int, ttype: int, recv: float) -> None:
        c = self.c
        seq = self.imu_seq
        kind = seq.classify(cnt)
        in_order = kind in (SeqTracker.OK, SeqTracker.RESYNC, SeqTracker.FIRST)
        if in_order and ttype != self.imu_time_type:
            if self.imu_time_type is not None:
                self._carry_over(self.imu_time_type, self._imu_last_ts, seq.last, ttype, ts, cnt, IMU_PERIOD_S, recv)
                self._changed("IMU", self.imu_time_type, ttype, recv)
            self.imu_time_type = ttype
            self._imu_last_ts = None
            self._imu_last_stamp = None
        last = self._imu_last_ts
        if in_order and kind != SeqTracker.FIRST and last is not None and ts + self.window_ns < last:
            # the counter moved on but the sensor time ran backwards: a clock step or a reboot
            self._time_jump("IMU", f"IMU time stepped back {(last - ts) * 1e-9:.3f} s", ttype, recv)
            seq.reset(cnt)
            kind = SeqTracker.FIRST
        else:
            kind = seq.update(cnt)
        c["imu_lost"], c["imu_reordered"], c["imu_duplicates"] = seq.lost, seq.reordered, seq.duplicates
        if kind == SeqTracker.DUP:
            return
        if kind == SeqTracker.LATE:
            c["late"] += 1  # an IMU sample older than one already published would break stamp order
            return
        if kind == SeqTracker.RESYNC:
            self._resync("IMU", ttype, recv)
        c["imu_packets"] += 1
        self._imu_last_ts = ts
        sensor_s = ts * 1e-9
        clock = self._clock(ttype)
        clock.update(sensor_s, recv)
        # While a new mapping settles, its offset can still fall by the first packets' extra latency
        # (milliseconds): IMU samples are 5 ms apart, so they wait for it, and a sample that would
        # still step back in time is dropped (counted) rather than published out of order.
        if clock.samples < self.clock_warmup:
            c["imu_warmup"] += 1
            return
        stamp = clock.to_host(sensor_s)
        if self._imu_last_stamp is not None and stamp <= self._imu_last_stamp:
            c["imu_nonmonotonic"] += 1
            return
        self._imu_last_stamp = stamp
        g = struct.unpack_from("<6f", data, HEADER_SIZE)
        gyro = self.mount.rotate(g[0:3])
        acc = self.mount.rotate((g[3] * STANDARD_GRAVITY, g[4] * STANDARD_GRAVITY, g[5] * STANDARD_GRAVITY))
        self._out.append(
            ImuSample(
                stamp=stamp,
                recv=recv,
                device=self.device,
                frame_id=self.imu_frame_id,
                accel=acc,
                gyro=gyro,
            )
        )

    def _resync(self, what: str, ttype: int, recv: float) -> None:
        """The counter restarted (a reboot, or a silence longer than half the counter's range): the
        stream starts again, and so does its time base's host-clock mapping. Why the mapping too: a
        sensor that rebooted within seconds of its previous boot has a free-running clock already past
        the old one's last value, so no step back shows, yet its offset to the host moved by the
        time it was off; the minimum-offset mapper would take that in only at the drift rate, and
        every stamp would stay that far in the past. Re-learning costs a few warm-up samples."""
        self.c["resyncs"] += 1
        self._restart_stream(what, ttype, recv)
        self._out.append(
            Notice("resync", f"{what} udp_cnt jumped back beyond the window: stream and host-clock mapping restarted", recv)
        )

    def _restart_stream(self, stream: str, ttype: int, recv: float) -> None:
        """Start the stream afresh and forget its time base's mapping (the other stream re-learns it)."""
        if stream == "point":
            self._restart_points(recv)
        else:
            self._imu_last_ts = None
        if ttype in self._clocks:
            del self._clocks[ttype]

    def _time_jump(self, stream: str, detail: str, ttype: int, recv: float) -> None:
        self.c["time_jumps"] += 1
        self._restart_stream(stream, ttype, recv)  # the time base itself stepped
        self._out.append(Notice("time_jump", detail + ": host-clock mapping restarted", recv))

    def _points(
        self, data: Any, dtype: int, interval: int, dot_num: int, cnt: int, ts: int, ttype: int, recv: float
    ) -> None:
        c = self.c
        seq = self.points_seq
        kind = seq.classify(cnt)
        in_order = kind in (SeqTracker.OK, SeqTracker.RESYNC, SeqTracker.FIRST)
        if in_order and ttype != self.time_type:
            if self.time_type is not None:
                # the newest old-base packet's end (its time_interval is this packet's: one firmware)
                last_end = None if self._max_ts is None else self._max_ts + interval * 100
                self._carry_over(self.time_type, last_end, seq.last, ttype, ts + interval * 100, cnt,
                                 dot_num / LINE_RATE_POINTS, recv)
                self._restart_points(recv)
                self._changed("point", self.time_type, ttype, recv)
            self.time_type = ttype
        elif not in_order and ttype != self.time_type:
            seq.update(cnt)
            c["late"] += 1  # a reordered packet from before the time base changed: its frame is gone
            c["lost"], c["reordered"], c["duplicates"] = seq.lost, seq.reordered, seq.duplicates
            return
        max_ts = self._max_ts
        if in_order and kind != SeqTracker.FIRST and max_ts is not None and ts + self.window_ns < max_ts:
            self._time_jump("point", f"point time stepped back {(max_ts - ts) * 1e-9:.3f} s", ttype, recv)
            seq.reset(cnt)
            kind = SeqTracker.FIRST
            max_ts = None
        else:
            kind = seq.update(cnt)
        c["lost"], c["reordered"], c["duplicates"] = seq.lost, seq.reordered, seq.duplicates
        if kind == SeqTracker.DUP:
            return
        if kind == SeqTracker.RESYNC:
            self._resync("point", ttype, recv)
            max_ts = None
        c["point_packets"] += 1
        self.last_data_type = dtype
        if dot_num == 0:
            return
        # the packet is on the wire after its last point was measured: that is what recv bounds
        end_ts = ts + interval * 100
        clock = self._clock(ttype)
        clock.update(end_ts * 1e-9, recv)
        idx = ts // self.period_ns
        if self._closed_index is not None and idx <= self._closed_index:
            c["late"] += 1
            return
        fb = self._frames.get(idx)
        if fb is None:
            fb = self._frames[idx] = _FrameBuf(idx, min_ts=ts, time_type=ttype)
        elif ts < fb.min_ts:
            fb.min_ts = ts
        fb.offset = clock.offset
        if fb.packets * POINTS_PER_PACKET >= self.max_frame_points:
            c["overflow"] += 1
            return
        bodies = fb.bodies.get(dtype)
        if bodies is None:
            bodies = fb.bodies[dtype] = []
            fb.meta[dtype] = []
        bodies.append(memoryview(data)[HEADER_SIZE:])
        fb.meta[dtype].append((ts, interval, dot_num))
        fb.packets += 1
        fb.last_recv = recv
        if max_ts is None or ts > max_ts:
            self._max_ts = max_ts = ts
            limit = max_ts - self.window_ns
            # close every frame whose end (plus the reorder window) the stream has passed
            ready = [i for i in self._frames if (i + 1) * self.period_ns <= limit]
            if ready:
                for i in sorted(ready):
                    self._emit(self._frames.pop(i), recv)

    # -- time-driven and end-of-input closing -----------------------------------------------------
    def poll(self, now: float, idle: Optional[float] = None) -> List[Any]:
        """Close pending frames when no packet arrived for ``idle`` seconds (default ``idle_close``).

        The live device calls this from a timer, so the last frame before the sensor stops (standby,
        cable pulled) is still published. The threshold is deliberately much longer than a frame:
        after a loop stall the timer can fire before the datagrams queued in the socket buffer are
        read, and closing then would turn the rest of the frame into ``late`` drops. A stall longer
        than ``idle_close`` still does that (and is counted).
        """
        limit = self.idle_close if idle is None else idle
        if self._frames and now - self._last_recv >= limit:
            self._close_all(now)
        return self._take()

    def flush(self, recv: Optional[float] = None) -> List[Any]:
        """End of input: emit every pending frame (received at ``recv``, default each frame's last packet)."""
        self._close_all(recv)
        return self._take()

    def _close_all(self, recv: Optional[float]) -> None:
        for i in sorted(self._frames):
            fb = self._frames.pop(i)
            self._emit(fb, fb.last_recv if recv is None else max(recv, fb.last_recv))

    # -- frame conversion -------------------------------------------------------------------------
    def _emit(self, fb: _FrameBuf, recv: float) -> None:
        if self._closed_index is None or fb.index > self._closed_index:
            self._closed_index = fb.index
        t0 = fb.min_ts
        # After a clock-mapping (re)start the offset can still fall by the first packets' extra
        # latency after a frame was stamped with it (a power cycle: the link delays the first tens of
        # milliseconds). Consumers select by stamp and drop what is older than the last, so a frame
        # that would be stamped at or before the previous one is dropped here (counted), as the IMU
        # stream does, instead of being published out of order.
        stamp = t0 * 1e-9 + fb.offset if fb.offset is not None else self._clock(fb.time_type).to_host(t0 * 1e-9)
        if self._last_frame_stamp is not None and stamp <= self._last_frame_stamp:
            self.c["nonmonotonic"] += 1
            return
        self._last_frame_stamp = stamp
        xyz_parts, refl_parts, tag_parts, time_parts = [], [], [], []
        zero = 0
        for dtype, bodies in fb.bodies.items():
            # times relative to the frame's first point, taken in Python ints: the u64 timestamps may
            # exceed int64, but packets of one frame lie within one period of each other
            meta = np.array([(m[0] - t0, m[1], m[2]) for m in fb.meta[dtype]], dtype=np.int64)
            ts_col = meta[:, 0]
            if ts_col.shape[0] > 1 and np.any(ts_col[1:] < ts_col[:-1]):
                # reordered packets joined this frame: put them back in time order (packets, not points)
                order = np.argsort(ts_col, kind="stable")
                meta = meta[order]
                bodies = [bodies[i] for i in order]
            samples = np.frombuffer(b"".join(bodies), dtype=POINT_DTYPES[dtype])
            counts = meta[:, 2]
            base = meta[:, 0].astype(np.float64)
            step = meta[:, 1] * 100.0 / np.maximum(counts - 1, 1)
            if np.all(counts == counts[0]):
                k = int(counts[0])
                times = (base[:, None] + np.arange(k, dtype=np.float64)[None, :] * step[:, None]).ravel()
            else:
                starts = np.cumsum(counts) - counts
                within = np.arange(samples.shape[0], dtype=np.float64) - np.repeat(starts, counts)
                times = np.repeat(base, counts) + within * np.repeat(step, counts)
            valid = samples_valid(dtype, samples)
            nvalid = int(np.count_nonzero(valid))
            zero += samples.shape[0] - nvalid
            if nvalid != samples.shape[0]:
                samples = samples[valid]
                times = times[valid]
            xyz_parts.append(samples_to_xyz(dtype, samples))
            refl_parts.append(samples["reflectivity"])
            tag_parts.append(samples["tag"])
            time_parts.append(times)
        if len(xyz_parts) == 1:
            xyz, refl, tag, times = xyz_parts[0], refl_parts[0], tag_parts[0], time_parts[0]
            if refl.base is not None:
                refl, tag = refl.copy(), tag.copy()
        else:
            xyz = np.concatenate(xyz_parts)
            refl = np.concatenate(refl_parts)
            tag = np.concatenate(tag_parts)
            times = np.concatenate(time_parts)
            order = np.argsort(times, kind="stable")
            xyz, refl, tag, times = xyz[order], refl[order], tag[order], times[order]
        xyz = self.mount.apply(xyz)
        offsets = (times * 1e-9).astype(np.float32)
        c = self.c
        c["frames"] += 1
        c["points"] += xyz.shape[0]
        c["zero_points"] += zero
        self._out.append(
            PointCloud(
                stamp=stamp,
                recv=recv,
                device=self.device,
                frame_id=self.frame_id,
                xyz=xyz,
                reflectivity=refl,
                tag=tag,
                time_offsets=offsets,
            )
        )

    # -- output -----------------------------------------------------------------------------------
    def _take(self) -> List[Any]:
        out = self._out
        self._out = []
        return out

    @property
    def pending_frames(self) -> int:
        return len(self._frames)

    def counters(self) -> Dict[str, int]:
        """Counters plus the point stream's time_type (-1 before the first packet) and how often a
        host-clock mapping was (re)started beyond the first."""
        out = dict(self.c)
        out["time_type"] = -1 if self.time_type is None else self.time_type
        out["clock_resets"] = max(0, self.clock_starts - 1)
        return out
