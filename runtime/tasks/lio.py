"""The 3D odometry task (``[lio] enabled = true``): Mid-360 clouds + its IMU -> 3D trajectory and map.

Subscribes ``cloud`` (PointCloud, per-point times in ``time_offsets`` relative to ``stamp``) with a
mailbox of one (latest wins: a frame that arrives while the previous one is still being registered
replaces the waiting one; the replaced frames are counted as ``skipped``) and ``imu.livox``
(ImuSample, every sample kept in a bounded window). A frame taken from the mailbox waits, at most
``[lio] max_imu_wait`` past its receive time, for the IMU sample at its last point (:class:`ImuHold`:
a loaded loop reads the IMU socket's backlog after the points'); frames arriving meanwhile wait in
the mailbox of one (latest wins), the held one is not replaced. Per processed frame, on a worker so
the event loop (and the safety chain on it) never waits for a registration (``[lio] worker``: a
thread, which shares the interpreter lock with the loop, or a child process, which does not):

1. the gyro bias and the level start come from the first ``still_samples`` IMU samples (the carrier
   holds still at start, as with the 2D handheld);
2. every point is moved to the frame's last point time with the IMU rotation (bias removed) and the
   last motion's translation (:func:`algos.deskew3d.deskew`); without IMU samples covering the frame
   (the wait ran out: ``imu_timeouts``; or the IMU is quiet), the last motion's rotation rate is used
   instead (``deskew_cv``);
3. the IMU propagates the prior from the last processed frame (:func:`algos.deskew3d.imu_motion`: the
   gyro's rotation, the level specific force integrated twice; frames skipped latest-wins leave gaps
   of seconds on a loaded host); :class:`runtime.pipeline3d.Pipeline3D` registers the frame and grows
   the cloud and the height-band grid.

After each processed frame the pose is published on ``odom.lio`` (:data:`TOPIC`): an
:class:`runtime.messages.Odometry` with the 6x6 covariance, the last motion's body-frame velocity and
rotation rate, and ``keyframe``; its ``stamp`` is the frame's reference time (the last point's).

Replay (``scout replay`` of a recording or a pcap): the task reads no clock (every time it uses is a
message's), keeps ``imu.livox`` drained between frames and reports itself busy while a frame is in
hand (``app.idle_checks``; idle while it waits for IMU records not replayed yet, its deadline measured
on the replay clock from the recorded receive times), so the replay feeds the next record only after
the registration; and
there every cloud is queued (policy ``all``), not latest-wins, so a slow host cannot skip a frame and
two replays of one input give the same trajectory.

At shutdown the session is saved (``cloud.pcd``, ``trajectory.tum`` in 3D, ``map.pgm``/``map.yaml``,
``map.png``, ``session.json``) in a new folder under ``[mapping] maps_dir``; the status section
``lio`` names it (``scout demo --profile handheld-3d`` scores it against the simulator).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import multiprocessing
import os
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, Deque, Dict, List, Optional, Tuple

import numpy as np

from algos.deskew3d import deskew, gravity_start, imu_motion, motion_rates
from algos.framecheck import largest_gap, time_coverage
from algos.odometry3d import Frame3D
from drivers.formats import atomic
from drivers.formats.poses3d import rotations_to_quat
from runtime import heap
from runtime.aio import wait_event
from runtime.messages import ImuSample, Odometry, PointCloud
from runtime.pipeline3d import Pipeline3D
from runtime.supervisor import ORDER_ALGO, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App

log = logging.getLogger("scout.lio")

#: The IMU mailbox: emptied into the loop's hold as samples arrive (4 s at the Mid-360's 200 Hz).
IMU_DEPTH = 800

#: IMU samples the runner keeps (and the loop holds while a frame registers): 20 s at 200 Hz, more
#: than the longest registration seen on a loaded 2-core host (6 s), so none is lost to a slow frame.
IMU_WINDOW = 4000

#: The topic of the 3D pose, one Odometry message per processed frame.
TOPIC = "odom.lio"

#: How far (s) the IMU samples may fall short of a frame's ends and still cover it (two IMU periods).
COVER_SLACK = 0.01

#: The window (s) whose fullest frame a frame's point count is compared with (``[lio] min_frame_share``):
#: long enough to span a stretch of partial frames, short enough to follow a sensor that sees less
#: (facing the sky, a closer wall cut by ``max_range``) within seconds.
FULL_WINDOW = 10.0

#: The bins (s) of a frame's time coverage (``[lio] min_frame_coverage``): about four Mid-360 point
#: packets (0.48 ms each), so a lost run of packets empties bins and a few lost alone do not.
COVERAGE_BIN = 0.002

#: A gap between consecutive IMU samples longer than this (s; four periods at the Mid-360's 200 Hz) is
#: a hole (samples lost): the propagations over one are counted (``imu_holes``).
IMU_HOLE = 0.02

#: A frame does not wait for the IMU when its newest sample is older than this (s) before the frame's
#: end: the IMU is off or down, and every frame would otherwise wait ``max_imu_wait`` for nothing.
IMU_QUIET = 1.0


def frame_end(cloud: PointCloud) -> float:
    """The time of a frame's last point (its stamp when it has none)."""
    return float(cloud.stamp) + (float(np.max(cloud.time_offsets)) if len(cloud.time_offsets) else 0.0)


class LioRunner:
    """The task's state and its per-frame work (no asyncio here: it runs on the worker thread or in
    the worker process)."""

    def __init__(self, lio: Any, mapping: Any) -> None:
        self.lio = lio
        self.mapping = mapping
        # process-wide, here because the runner is made in the process that registers (the worker
        # child, or the service for a thread worker; the offline bench): runtime.heap.configure's why
        heap.configure(lio.heap_mmap_threshold)
        self.imu: Deque[Tuple[float, np.ndarray, np.ndarray]] = collections.deque(maxlen=IMU_WINDOW)
        self.bias: Optional[np.ndarray] = None
        self.pipe: Optional[Pipeline3D] = None
        self.prev_ref: Optional[float] = None
        self.counters: Dict[str, int] = {"frames": 0, "skipped": 0, "deskew_imu": 0, "deskew_cv": 0,
                                         "waiting_still": 0, "partial": 0, "thin": 0, "imu_holes": 0,
                                         "heap_trims": 0}
        #: the frame time of the last heap trim (``[lio] heap_trim_interval``)
        self.trimmed_at: Optional[float] = None
        #: glibc's heap after the last trim (:func:`runtime.heap.heap_info`; {} before the first)
        self.heap: Dict[str, float] = {}
        #: ``(last point time, point count, time span)`` of the frames of the last :data:`FULL_WINDOW` s
        self.sizes: Deque[Tuple[float, int, float]] = collections.deque()
        self.session: str = ""
        self.last_cpu_ms = 0.0

    def add_imu(self, m: ImuSample) -> None:
        self.imu.append((float(m.stamp), np.asarray(m.gyro, dtype=np.float64), np.asarray(m.accel, dtype=np.float64)))
        if self.bias is None and len(self.imu) >= self.lio.still_samples:
            g = np.stack([s[1] for s in self.imu])
            a = np.stack([s[2] for s in self.imu])
            self.bias = g.mean(axis=0)
            self.pipe = Pipeline3D(self.lio, self.mapping, initial=gravity_start(a))

    def _imu_window(self, t0: float, t1: float) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """``(times, gyro, accel)`` of the samples covering ``[t0, t1]``, or None."""
        rows = [s for s in self.imu if t0 - COVER_SLACK <= s[0] <= t1 + COVER_SLACK]
        if len(rows) < 2 or rows[0][0] > t0 or rows[-1][0] < t1 - COVER_SLACK:
            return None
        return np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]), np.stack([r[2] for r in rows])

    def process(self, cloud: PointCloud) -> Optional[Frame3D]:
        """Deskew and register one frame (worker thread); None while waiting for the still start, and
        for a partial frame (:meth:`_partial`: not registered)."""
        offsets = np.asarray(cloud.time_offsets, dtype=np.float64)
        ts = float(cloud.stamp) + offsets
        t_ref = frame_end(cloud)
        partial = self._partial(t_ref, offsets)  # (while waiting too: the still start fills the window)
        if self.pipe is None:
            if not self.lio.use_imu:
                self.pipe, self.bias = Pipeline3D(self.lio, self.mapping), np.zeros(3)
            else:
                self.counters["waiting_still"] += 1
                return None
        if partial:
            self.counters["partial"] += 1
            self.counters["thin"] += partial == "thin"
            return None
        c0 = time.process_time()
        xyz = np.asarray(cloud.xyz, dtype=np.float64)
        odo = self.pipe.run.odometry
        dt_prev = odo.stamps[-1] - odo.stamps[-2] if len(odo.stamps) >= 2 else 0.0
        v, w = motion_rates(odo.delta, dt_prev)
        win = self._imu_window(float(ts.min()) if ts.size else t_ref, t_ref) if self.lio.use_imu else None
        motion = None
        if self.lio.deskew and win is not None:
            xyz = deskew(xyz, ts, t_ref, v, imu=(win[0], win[1], self.bias))
            self.counters["deskew_imu"] += 1
        elif self.lio.deskew:
            xyz = deskew(xyz, ts, t_ref, v, rotation_rate=w)
            self.counters["deskew_cv"] += 1
        if self.prev_ref is not None and self.lio.use_imu and t_ref > self.prev_ref:
            span = self._imu_window(self.prev_ref, t_ref)
            if span is not None:  # the IMU propagates the pose over the gap (rotation and position)
                motion = imu_motion(span[0], span[1], span[2], self.bias, odo.pose[:3, :3], self.prev_ref,
                                    t_ref)
                if largest_gap(span[0]) > IMU_HOLE:
                    # samples lost (none was, live under load: issue 17); the rates are interpolated
                    # across the hole, so the prediction over it is a guess: counted for status
                    self.counters["imu_holes"] += 1
        # a continuous stream with latest-wins gaps: the prior is per second (constant velocity without
        # the IMU)
        f = self.pipe.feed(xyz, t_ref, np.asarray(cloud.reflectivity, dtype=np.float64), time_scaled=True,
                           imu_motion=motion)
        self.prev_ref = t_ref
        self.counters["frames"] += 1
        self.last_cpu_ms = (time.process_time() - c0) * 1000.0
        if self.trimmed_at is None:
            self.trimmed_at = t_ref
        elif 0 < self.lio.heap_trim_interval <= t_ref - self.trimmed_at:
            self.trim_heap()
            self.trimmed_at = t_ref
        return f

    def trim_heap(self) -> None:
        """Give glibc's free heap back (:func:`runtime.heap.trim`; outside the frame's CPU figure) and
        note what the heap holds then (status ``heap_in_use_mb``, ``heap_free_mb``)."""
        if self.lio.heap_trim_interval <= 0:
            return
        heap.trim()
        self.counters["heap_trims"] += 1
        self.heap = heap.heap_info() or {}

    def _partial(self, t_ref: float, offsets: np.ndarray) -> str:
        """Whether a frame (its point times ``offsets``, s from its first point) is partial, and why
        (``""``: it is not): ``"few"``, fewer points than ``[lio] min_frame_share`` of the fullest
        frame of the last :data:`FULL_WINDOW` s, or ``"thin"``, point times covering less than
        ``min_frame_coverage`` of the frame period (the longest span of those frames: a full frame
        spans its period; :func:`algos.framecheck.time_coverage`). Why it waits for the next full
        frame: a partial frame (packets lost, a frame cut short on a loaded host; some of one packet)
        matches too little, is rejected, and a run of them held the pose while the carrier walked on,
        so the first full frame after was predicted metres off and locked onto the wrong place (issue
        17). The coverage rule is for a stream degraded as a whole (a starved twin sent at most 61 % of
        every frame for minutes: the fullest frame of 10 s was then partial too, and frames of 15 %
        passed the share rule). Skipped, it leaves a gap that the IMU propagates over, as a frame
        skipped latest-wins."""
        n = int(offsets.shape[0])
        span = float(offsets.max()) if n else 0.0
        self.sizes.append((t_ref, n, span))
        while self.sizes and self.sizes[0][0] < t_ref - FULL_WINDOW:
            self.sizes.popleft()
        share, cover = self.lio.min_frame_share, self.lio.min_frame_coverage
        if share > 0 and n < share * max(s[1] for s in self.sizes):
            return "few"
        period = max(s[2] for s in self.sizes)
        if cover > 0 and time_coverage(offsets, period, COVERAGE_BIN) < cover:
            return "thin"
        return ""

    def message(self, f: Frame3D, cloud: PointCloud) -> Odometry:
        """The ``odom.lio`` message of frame ``f``: pose in the gravity-aligned start frame
        (``odom``), covariance 6x6 in ROS order (x y z, then rotations about x y z: the registration's
        world-frame perturbation, which is ROS's parent-frame pose covariance), velocities in the
        body frame from the last frame-to-frame motion."""
        assert self.pipe is not None
        odo = self.pipe.run.odometry
        dt = odo.stamps[-1] - odo.stamps[-2] if len(odo.stamps) >= 2 else 0.0
        v, w = motion_rates(odo.delta, dt)
        q = rotations_to_quat(f.pose[None, :3, :3])[0]
        return Odometry(stamp=f.stamp, recv=cloud.recv, frame_id="odom", child_frame_id=cloud.frame_id,
                        position=(float(f.pose[0, 3]), float(f.pose[1, 3]), float(f.pose[2, 3])),
                        orientation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                        linear_velocity=(float(v[0]), float(v[1]), float(v[2])),
                        angular_velocity=(float(w[0]), float(w[1]), float(w[2])),
                        covariance=np.array(f.covariance, dtype=np.float64), keyframe=bool(f.keyframe))

    def step(self, imus: List[ImuSample], cloud: PointCloud) -> Tuple[Optional[Odometry], Dict[str, Any]]:
        """The worker's one call per frame: the IMU samples since the last, then the frame; the
        ``odom.lio`` message (None while waiting for the still start) and the status snapshot."""
        for m in imus:
            self.add_imu(m)
        f = self.process(cloud)
        return (None if f is None else self.message(f, cloud)), self.snapshot()

    def save(self, maps_dir: str, loop_counters: Optional[Dict[str, int]] = None) -> str:
        """Write the session (on the worker); the folder, or "" when nothing was processed.
        ``loop_counters``: what the loop side counted (:attr:`LioTask.counters`: frames replaced
        latest-wins, IMU waits and timeouts), for ``session.json``."""
        self.counters.update(loop_counters or {})
        if self.pipe is None or not len(self.pipe.run.odometry.track):
            return ""
        folder = atomic.new_session_folder(maps_dir)
        self.pipe.save(folder, {"kind": "lio", "counters": dict(self.counters)},
                       self.mapping.occupied_thresh, self.mapping.free_thresh)
        atomic.point_latest(maps_dir, folder)
        self.session = str(folder)
        self.trim_heap()  # the save's encoded files are garbage now
        return self.session

    def snapshot(self) -> Dict[str, Any]:
        out: Dict[str, Any] = dict(self.counters)
        out["session"] = self.session
        out["cpu_ms_last"] = round(self.last_cpu_ms, 2)
        out.update({f"heap_{k}": v for k, v in self.heap.items()})
        if self.pipe is not None:
            out["cpu_ms_median"] = round(self.pipe.cpu_median_ms(), 2)
            out["map_points"] = len(self.pipe.run.odometry.map)
            out["rejected"] = self.pipe.run.odometry.rejected  # too few matches: the prediction was kept
            out["map_trimmed"] = self.pipe.run.odometry.map.trimmed  # dropped by [lio] map_max_points
            out["cloud_points"] = len(self.pipe.run.cloud)
            out["cloud_voxel_m"] = self.pipe.run.cloud.voxel  # grown from [lio] cloud_voxel at the cap
            for k in ("recover_tries", "recovered", "map_resets"):  # a lost odometry's recovery (Pipeline3D)
                out[k] = self.pipe.run.counters[k]
        return out


#: The runner of a ``worker = "process"`` child (one per child process, made by its initializer).
_CHILD: Optional[LioRunner] = None


def _child_init(lio: Any, mapping: Any) -> None:
    global _CHILD
    if lio.worker_nice:
        # the child only: a lower priority for work that shares no lock with the loop lets the
        # scheduler run the loop first on a busy CPU (a niced thread held the lock while preempted)
        os.nice(int(lio.worker_nice))
    _CHILD = LioRunner(lio, mapping)


def _child_step(imus: List[ImuSample], cloud: PointCloud) -> Tuple[Optional[Odometry], Dict[str, Any]]:
    assert _CHILD is not None
    return _CHILD.step(imus, cloud)


def _child_save(maps_dir: str, loop_counters: Dict[str, int]) -> str:
    assert _CHILD is not None
    return _CHILD.save(maps_dir, loop_counters)


class ImuHold:
    """The loop side's IMU samples between frames, and the rule that decides which go with a frame.

    Why a frame waits: the Mid-360 sends points and IMU through two sockets, and a loaded loop can read
    a frame's closing point packet before the IMU packets of its last milliseconds (15 of 50 frames in
    CI beside two CPU hogs); without them the frame is deskewed with the last motion. So a frame waits
    until a sample at or after its last point's time has been received (5 ms later at 200 Hz),
    at most ``[lio] max_imu_wait`` past the frame's receive time (``cloud.recv``, on ``app.clock``).
    Frame and IMU stamps are both the sensor's time mapped by the decoder's one clock mapping per time
    base, so comparing them compares sensor times, not arrival order.

    What goes with the frame depends only on stamps and receive times (a replay gives the worker the
    same samples as the live run): the held samples received by the deadline, up to and including the
    first that reaches the frame's end; later ones stay for the next frame (both are prefixes of the
    stream, so the worker still gets every sample once, in order)."""

    def __init__(self) -> None:
        self.held: Deque[ImuSample] = collections.deque(maxlen=IMU_WINDOW)
        self.arrived = asyncio.Event()
        #: ``(recv, stamp)`` of the last sample given to the worker (the IMU's "last seen" once released)
        self.last_given: Optional[Tuple[float, float]] = None

    def add(self, m: ImuSample) -> None:
        self.held.append(m)
        self.arrived.set()

    def needed_until(self, cloud: PointCloud) -> Optional[float]:
        """The stamp a sample must reach to cover ``cloud`` (its last point's time), or None when
        the IMU has been quiet for :data:`IMU_QUIET` before the frame was received."""
        end = frame_end(cloud)
        newest = next((float(m.stamp) for m in reversed(self.held) if m.recv <= cloud.recv), None)
        if newest is None and self.last_given is not None and self.last_given[0] <= cloud.recv:
            newest = self.last_given[1]
        if newest is None or end - newest > IMU_QUIET:
            return None
        return end

    def covered(self, need: float, deadline: float) -> bool:
        """Whether a sample received by ``deadline`` reaches ``need``."""
        return any(m.stamp >= need and m.recv <= deadline for m in self.held)

    def release(self, need: Optional[float], deadline: float) -> List[ImuSample]:
        """The samples for the frame (see the class doc; ``need`` None: every one held)."""
        out: List[ImuSample] = []
        while self.held and (need is None or (self.held[0].recv <= deadline and (not out or out[-1].stamp < need))):
            out.append(self.held.popleft())
        if out:
            self.last_given = (float(out[-1].recv), float(out[-1].stamp))
        return out


class LioTask:
    """The loop side: the worker (a thread with the runner here, or a child process holding it), what
    the status shows (the last snapshot the worker returned) and the replay's busy flag."""

    def __init__(self, lio: Any, mapping: Any, clock: Any = time.monotonic) -> None:
        if lio.worker == "process":
            # spawn: a fresh interpreter (forking a process with running threads and a loop is unsafe)
            self.pool: Executor = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                      initializer=_child_init, initargs=(lio, mapping))
            self.step_fn: Any = _child_step
            self.save_fn: Any = _child_save
        else:
            runner = LioRunner(lio, mapping)
            self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scout-lio")
            self.step_fn, self.save_fn = runner.step, runner.save
        self.clock = clock
        self.snap: Dict[str, Any] = {"frames": 0}
        #: the loop side's counters: frames replaced latest-wins, frames that waited for the IMU, and
        #: those whose wait ran out (deskewed with the last motion, unless the samples in hand reach
        #: within COVER_SLACK of the frame's end)
        self.counters: Dict[str, int] = {"skipped": 0, "imu_waits": 0, "imu_timeouts": 0}
        #: how late the frames taken were received after their last point was measured (s, the newest
        #: and the largest): a starved loop read the point socket's backlog up to 11 s late beside two
        #: CPU hogs while the IMU's came at once (issue 17); the stamps stay right, the data is old
        self.age: Dict[str, float] = {"frame_age_s_last": 0.0, "frame_age_s_max": 0.0}
        self.session = ""
        #: True from taking a cloud until its result is published (the replay waits on it).
        self.busy = False
        #: While a frame waits for the IMU: its deadline on ``clock``.
        self.waiting_until: Optional[float] = None

    @property
    def skipped(self) -> int:
        return self.counters["skipped"]

    def status(self) -> Dict[str, Any]:
        return dict(self.snap, **self.counters, **self.age, session=self.session or self.snap.get("session", ""))

    def note_age(self, cloud: PointCloud) -> None:
        end = frame_end(cloud)
        age = round(float(cloud.recv) - end, 3)
        self.age["frame_age_s_last"] = age
        self.age["frame_age_s_max"] = max(self.age["frame_age_s_max"], age)

    def idle(self) -> bool:
        """For replay: no frame in hand, or one waiting for IMU samples not replayed yet while the
        replay clock is before its deadline."""
        w = self.waiting_until
        return not self.busy or (w is not None and self.clock() <= w)


async def _await_imu(app: "App", task: LioTask, hold: ImuHold, imus: Any, need: float, deadline: float) -> None:
    """Collect IMU samples until one received by ``deadline`` reaches ``need``, or until none can any
    more (the clock is past the deadline and the mailbox is empty). A frame arriving meanwhile waits in
    the mailbox of one (latest wins, counted as skipped); the held frame is not replaced: its wait is
    bounded by ``max_imu_wait``, shorter than a frame period."""
    task.waiting_until = deadline
    task.counters["imu_waits"] += 1
    waiting = ("cloud", "lio")  # the clouds queued behind (replay) wait with this one
    app.waiting_on_input.add(waiting)
    try:
        while True:
            for m in imus.drain():
                hold.add(m)
            if hold.covered(need, deadline):
                return
            if app.clock() > deadline and not len(imus):
                task.counters["imu_timeouts"] += 1
                return
            if app.replay:
                # the replay clock moves only as records are fed; the replay sees the task idle meanwhile
                await asyncio.sleep(0.0005)
                continue
            hold.arrived.clear()
            await wait_event(hold.arrived, max(deadline - app.clock(), 0.0) + 0.001)
    finally:
        task.waiting_until = None
        app.waiting_on_input.discard(waiting)


async def _run(app: "App", task: LioTask, state: TaskState) -> None:
    # Live: a mailbox of one, latest wins (the odometry keeps up at the rate it can). Replay: every
    # cloud queued, so the result does not depend on how fast the host registers.
    if app.replay:
        clouds = app.bus.subscribe("cloud", "lio", depth=app.cfg.bus.event_depth, policy="all")
    else:
        clouds = app.bus.subscribe("cloud", "lio", depth=1, policy="latest")
    imus = app.bus.subscribe("imu.livox", "lio-imu", depth=IMU_DEPTH, policy="all")
    hold = ImuHold()
    c = app.cfg.lio
    loop = asyncio.get_running_loop()

    async def hold_imu() -> None:
        # Keeps the IMU mailbox empty between frames (the replay sees it drained); the samples go to
        # the worker with the frames they cover. Only the loop thread touches ``hold``.
        while True:
            hold.add(await imus.get())

    holder = asyncio.ensure_future(hold_imu())
    try:
        while True:
            cloud = await clouds.get()
            task.busy = True
            try:
                for m in imus.drain():
                    hold.add(m)
                need = hold.needed_until(cloud) if c.use_imu else None
                deadline = float(cloud.recv) + c.max_imu_wait
                if need is not None and not hold.covered(need, deadline):
                    await _await_imu(app, task, hold, imus, need, deadline)
                batch = hold.release(need, deadline)
                task.counters["skipped"] = clouds.dropped
                task.note_age(cloud)
                t0 = time.perf_counter()
                msg, task.snap = await loop.run_in_executor(task.pool, task.step_fn, batch, cloud)
                if msg is not None:
                    app.bus.publish(TOPIC, msg)
                state.step(time.perf_counter() - t0)
            finally:
                task.busy = False
    finally:
        holder.cancel()
        clouds.close()
        imus.close()


def build(app: "App") -> List[TaskSpec]:
    c = app.cfg.lio
    if not c.enabled:
        return []
    task = LioTask(c, app.cfg.mapping, app.clock)
    app.status_providers["lio"] = task.status
    app.idle_checks.append(task.idle)
    app.summary_providers["lio"] = lambda: (f"lio {task.snap.get('frames', 0)} frames, {task.skipped} skipped, "
                                            f"{task.counters['imu_timeouts']} IMU timeouts")

    async def shutdown() -> None:
        try:
            task.session = await asyncio.get_running_loop().run_in_executor(
                task.pool, task.save_fn, app.cfg.mapping.maps_dir, dict(task.counters))
            if task.session:
                log.info("3D session saved in %s", task.session)
        except atomic.MapSaveError as e:
            log.error("3D session not saved: %s", e)
        finally:
            task.pool.shutdown(wait=False)

    return [TaskSpec("lio", lambda st: _run(app, task, st), order=ORDER_ALGO, on_shutdown=shutdown)]
