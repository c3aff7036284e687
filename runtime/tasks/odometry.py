"""The odometry task: LaserScan (+ bias-corrected IMU) -> deskew -> PL-ICP -> RegisteredScan.

Subscribes ``[odometry] scan_topic`` (``scan``, policy ``latest``: if matching falls behind, old scans
are dropped, never queued) and ``imu_topic`` (``imu.corrected``, the imu task's bias-corrected
samples; a deeper ``latest`` mailbox, drained before each scan). Each scan goes through
:class:`runtime.pipeline2d.Pipeline2D`, the same code ``scout replay`` runs:

* deskew with the gyro when its samples cover the scan (the task waits up to ``[deskew]
  max_imu_gap`` past the scan's receive time for the sample of the scan's last beam, which arrives a
  few ms after the scan), else with the constant-velocity model;
* the first guess from the IMU's yaw change since the previous scan (else constant velocity);
* PL-ICP against the keyframe map.

Determinism (why the IMU handling looks fussy): ``scout replay`` of a recording must reproduce the
live trajectory bit for bit, so what the pipeline sees for a scan may depend only on the recorded
bytes and receive times, never on thread or loop timing. Each scan therefore gets exactly the IMU
samples with ``stamp`` before the scan's last beam plus the first one at or after it (later ones are
held back for the next scan; the gyro buffer's horizon cut depends on the newest sample it holds),
counting only samples received (``recv``) by the scan's deadline ``scan.recv + max_imu_gap``.
Before deciding, the task waits until the imu task reports it has passed on everything it was given
(``app.imu_relay.settled()``, a typed service of the imu task; the imu task republishes
synchronously), so every sample received before the decision point has come through it. Time comes
from ``app.clock``: host monotonic live, the last replayed receive time in replay. Scans are
matched one at a time in order (one worker thread). What can still differ from a replay: a scan
dropped live because matching fell ``sensor_depth`` scans behind (counted in the bus stats).

Published per scan, once: a :class:`runtime.messages.RegisteredScan` on ``publish_topic``
(``scan.registered``): the deskewed scan with its pose in ``odom``, body twist, 3×3 covariance,
degenerate directions and keyframe flag, with the scan's ``stamp``/``recv``; the mapper consumes it
as it is (no join by timestamp). A gap of more than ``max_scan_gap`` between scans zeroes the
constant-velocity model (the motion during the gap is unknown). Control commands:
``odometry.status`` and ``odometry.reset`` (forget the map, restart at the origin).

The SLAM back end's map->odom (``[slam] feed_odometry``) comes in through ``app.odometry_correction``
(:meth:`OdometryRunner.correct`, on the loop: the mapping session hands it over from the SLAM worker's
thread with ``call_soon_threadsafe``). Only the newest one counts; the matching thread takes it at the
start of its next scan (:meth:`OdometryRunner.compute`), so it never changes under a running match,
and the odometry keeps its revisit archive at the graph's places (:meth:`LaserOdometry.set_map_odom`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from runtime.aio import wait_event
from runtime.messages import ImuSample, LaserScan
from runtime.pipeline2d import Pipeline2D
from runtime.supervisor import ORDER_ALGO, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App

log = logging.getLogger("scout.odometry")

#: Longest wait (s) for the imu task to pass on what it has been given, before deciding without it.
UPSTREAM_GRACE = 0.1

#: IMU samples held for the next scan at most (20 s at 100 Hz); older ones go to the pipeline.
MAX_HELD = 2048


class OdometryRunner:
    """State of the live task (also reachable for tests): the pipeline and its counters."""

    def __init__(self, app: "App") -> None:
        self.app = app
        self.cfg = app.cfg.odometry
        self.pipeline = Pipeline2D(self.cfg, app.cfg.deskew)
        self.device: Optional[str] = self.cfg.scan_device or None
        self.counters: Dict[str, int] = {"scans": 0, "published": 0, "other_devices": 0, "gaps": 0, "imu": 0,
                                         "resets": 0, "imu_waits": 0, "imu_timeouts": 0, "corrections": 0,
                                         "corrections_applied": 0}
        self.last_imu_stamp: Optional[float] = None
        self.last_scan_stamp: Optional[float] = None
        #: IMU samples received but not yet given to the pipeline (see the module doc), oldest first.
        self.held: Deque[ImuSample] = deque()
        #: (recv, stamp) of recent samples, for "had the IMU gone quiet when this scan arrived?"
        self.seen: Deque[Tuple[float, float]] = deque(maxlen=512)
        #: True between taking a scan and publishing its result (replay waits for it).
        self.busy = False
        #: Set by :meth:`add_imu` (the live wait for the IMU wakes on it).
        self.arrived = asyncio.Event()
        #: While waiting for the IMU to cover a scan: the deadline on ``app.clock``.
        self.waiting_until: Optional[float] = None
        #: The newest map->odom handed over (:meth:`correct`) with its number, and the number the
        #: matching thread applied last: one tuple swapped whole, so no update is lost between threads.
        self._correction: Tuple[int, Optional[np.ndarray]] = (0, None)
        self._correction_applied = 0

    def reset(self) -> None:
        self.pipeline = Pipeline2D(self.cfg, self.app.cfg.deskew)
        self.last_scan_stamp = None
        self.counters["resets"] += 1
        self._correction_applied = self._correction[0]  # the graph's frame belonged to the odometry before

    def correct(self, map_odom: Optional[Sequence[float]]) -> None:
        """The SLAM back end's newest map->odom (None: its graph is gone); on the loop."""
        c = None if map_odom is None else np.array(map_odom, dtype=np.float64).reshape(3)
        self._correction = (self._correction[0] + 1, c)
        self.counters["corrections"] += 1

    def add_imu(self, msg: Any) -> None:
        """Hold one bias-corrected sample until a scan needs it."""
        if isinstance(msg, ImuSample):
            self.held.append(msg)
            self.seen.append((msg.recv, msg.stamp))
            self.last_imu_stamp = msg.stamp
            self.counters["imu"] += 1
            self.arrived.set()
            if len(self.held) > MAX_HELD and not self.busy:  # no scans for a long time: bound memory
                self._give(self.held.popleft())

    def _give(self, msg: ImuSample) -> None:
        self.pipeline.add_imu(msg.stamp, float(msg.gyro[2]))

    def wants(self, scan: Any) -> bool:
        """Whether a message on the scan topic is one this task matches (the chosen device)."""
        if not isinstance(scan, LaserScan):
            return False
        if self.device is None:
            self.device = scan.device
        if scan.device != self.device:
            self.counters["other_devices"] += 1
            return False
        return True

    def compute(self, scan: LaserScan) -> Optional[Any]:
        """The pipeline step (thread-safe with respect to the loop: touches only the pipeline)."""
        self.counters["scans"] += 1
        n, c = self._correction
        if n != self._correction_applied:
            self._correction_applied = n
            self.pipeline.odometry.set_map_odom(c)
            self.counters["corrections_applied"] += 1
        if self.last_scan_stamp is not None and scan.stamp - self.last_scan_stamp > self.cfg.max_scan_gap:
            self.pipeline.odometry.twist[:] = 0.0
            self.counters["gaps"] += 1
        pe = self.pipeline.process(scan)
        if pe is not None:
            self.last_scan_stamp = scan.stamp
        return pe

    def process(self, scan: LaserScan) -> bool:
        """Run one scan through the pipeline and publish (on the calling thread), with the IMU samples
        held so far up to what it needs; False when the scan was not used."""
        if not self.wants(scan):
            return False
        need = self.imu_needed_until(scan)
        self.release(need if need is not None else math.inf, math.inf)
        return self.publish(scan, self.compute(scan))

    def publish(self, scan: LaserScan, pe: Optional[Any]) -> bool:
        """Publish the results of :meth:`compute` (call on the loop: the bus is not thread-safe)."""
        if pe is None:
            return False
        reg = self.pipeline.last_registered()
        assert reg is not None
        self.app.bus.publish(self.cfg.publish_topic, reg)
        self.counters["published"] += 1
        return True

    def imu_needed_until(self, scan: LaserScan) -> Optional[float]:
        """The stamp the gyro must reach to cover this scan's last beam (deskew and the rotation prior
        both read the gyro up to there); None when the IMU is not in use or had gone quiet (its newest
        sample received by the scan's receive time is more than 1 s older than the scan's end)."""
        if not self.cfg.imu_topic:
            return None
        end = scan.stamp + (float(scan.time_offsets.max()) if scan.time_offsets.shape[0] else 0.0)
        newest = None
        for recv, stamp in reversed(self.seen):
            if recv <= scan.recv:
                newest = stamp
                break
        if newest is None or end - newest > 1.0:
            return None
        return end

    def covered(self, need: float, deadline: float) -> bool:
        """Whether a sample received by ``deadline`` reaches ``need``."""
        return any(m.stamp >= need and m.recv <= deadline for m in self.held)

    def release(self, need: float, deadline: float) -> int:
        """Give the pipeline the held samples received by ``deadline`` with stamps before ``need``, and
        the first one at or after it; keep the rest. Returns how many were given."""
        keep: Deque[ImuSample] = deque()
        given = 0
        reached = False
        for m in self.held:
            if m.recv <= deadline and not reached:
                self._give(m)
                given += 1
                reached = m.stamp >= need
            else:
                keep.append(m)
        self.held = keep
        return given

    def status(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"device": self.device, "task": dict(self.counters)}
        out.update(self.pipeline.status())
        c = self.pipeline.odometry.map_odom  # the revisit archive's frame ([slam] feed_odometry)
        out["map_odom"] = None if c is None else [round(float(v), 4) for v in c]
        return out

    def summary(self) -> str:
        last = self.pipeline.last
        if last is None:
            return "odom: no scan yet"
        x, y, th = (float(v) for v in last.pose)
        c = self.pipeline.odometry.counters
        return f"odom ({x:.2f}, {y:.2f}, {th:.2f}) kf {c['keyframes']} fail {c['failed']}"

    def idle(self) -> bool:
        """For replay: nothing to do until more input arrives (no scan in hand, or one waiting for IMU
        samples that have not been replayed yet while the replay clock is before its deadline)."""
        if not self.busy:
            return True
        w = self.waiting_until
        return w is not None and self.app.clock() <= w


def _upstream_settled(app: "App") -> bool:
    """True when the imu task has republished on ``imu.corrected`` everything the devices gave it
    (or there is no imu task to wait for)."""
    relay = app.imu_relay
    return relay is None or relay.settled()


async def _await_imu(runner: OdometryRunner, imu: Any, need: float, deadline: float) -> None:
    """Collect IMU samples until one received by ``deadline`` reaches ``need``, or until no such
    sample can come any more (the clock is past the deadline and the imu task's input is empty)."""
    app = runner.app
    replay = app.replay
    runner.waiting_until = deadline
    runner.counters["imu_waits"] += 1
    waiting = (runner.cfg.scan_topic, "odometry")  # the next scans wait with this one
    app.waiting_on_input.add(waiting)
    try:
        while True:
            for m in imu.drain():
                runner.add_imu(m)
            if runner.covered(need, deadline):
                return
            now = app.clock()
            if now > deadline and ((_upstream_settled(app) and not len(imu)) or now > deadline + UPSTREAM_GRACE):
                runner.counters["imu_timeouts"] += 1
                return
            if replay:
                # The replay clock moves only as records are fed; replay sees us idle meanwhile.
                await asyncio.sleep(0.0005)
                continue
            remaining = deadline - app.clock()
            runner.arrived.clear()
            if not await wait_event(runner.arrived, max(remaining, 0.001)):
                await asyncio.sleep(0)
    finally:
        runner.waiting_until = None
        app.waiting_on_input.discard(waiting)


async def _run(runner: OdometryRunner, state: TaskState) -> None:
    app = runner.app
    cfg = runner.cfg
    scans = app.bus.subscribe(cfg.scan_topic, "odometry", depth=app.cfg.bus.sensor_depth, policy="latest")
    imu = app.bus.subscribe(cfg.imu_topic, "odometry", depth=512, policy="latest") if cfg.imu_topic else None
    wait_max = app.cfg.deskew.max_imu_gap
    # One worker thread: scans are matched in order, and the loop keeps serving sensors and the
    # motor link while a match runs (numpy releases the GIL in its kernels; the rest is shared
    # by the interpreter's switch interval).
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="scout-odometry") if cfg.executor else None

    async def hold_imu() -> None:
        # Keeps the mailbox empty between scans (so it never overflows, and replay sees it drained);
        # only the loop thread touches ``held``. While a scan is in hand the scan path drains instead.
        assert imu is not None
        while True:
            m = await imu.get()
            runner.add_imu(m)

    holder = asyncio.ensure_future(hold_imu()) if imu is not None else None
    try:
        while True:
            scan = await scans.get()
            runner.busy = True
            try:
                if not runner.wants(scan):
                    continue
                need: Optional[float] = None
                deadline = scan.recv + wait_max
                if imu is not None:
                    # Every IMU sample received before the scan must be in hand before deciding
                    # (bounded: an imu task that is down or restarting must not hold odometry up).
                    while not _upstream_settled(app) and app.clock() < scan.recv + UPSTREAM_GRACE:
                        await asyncio.sleep(0.0005)
                    for m in imu.drain():
                        runner.add_imu(m)
                    need = runner.imu_needed_until(scan)
                    if need is not None and not runner.covered(need, deadline):
                        await _await_imu(runner, imu, need, deadline)
                if need is None:  # IMU unused or quiet: only what had arrived with the scan
                    runner.release(scan.stamp, scan.recv)
                else:
                    runner.release(need, deadline)
                t0 = time.perf_counter()
                if pool is not None:
                    pe = await asyncio.get_running_loop().run_in_executor(pool, runner.compute, scan)
                else:
                    pe = runner.compute(scan)
                runner.publish(scan, pe)
                state.step(time.perf_counter() - t0)
            finally:
                runner.busy = False
    finally:
        if holder is not None:
            holder.cancel()
        scans.close()
        if imu is not None:
            imu.close()
        if pool is not None:
            pool.shutdown(wait=False)


def build(app: "App") -> List[TaskSpec]:
    if not app.cfg.odometry.enabled:
        return []
    runner = OdometryRunner(app)
    app.odometry_correction = runner
    app.status_providers["odometry"] = runner.status
    app.summary_providers["odometry"] = runner.summary
    app.idle_checks.append(runner.idle)

    async def _status(args: Dict[str, Any]) -> Dict[str, Any]:
        return runner.status()

    async def _reset(args: Dict[str, Any]) -> str:
        runner.reset()
        return "odometry reset"

    if "odometry.status" not in app.control.handlers:
        app.control.register("odometry.status", _status)
        app.control.register("odometry.reset", _reset)
    return [TaskSpec("odometry", lambda st: _run(runner, st), order=ORDER_ALGO)]
