"""The mapper and the mapping session: scans + odometry -> occupancy grid -> session folders.

What it does:

* Subscribes ``mapping.scan_topic`` (``scan.deskewed``; ``mapping.fallback_scan_topic`` = ``scan`` while
  that one is silent), ``mapping.odom_topic`` (``odom``) and, for the rotation gate, ``imu.corrected``.
  Each scan is paired with the odometry pose at its stamp (interpolated between the two poses around
  it; it waits up to ``pair_timeout`` for odometry that is later than the scan, which is the normal
  case since the odometry task publishes after matching the scan) and integrated into the grid.
* The session state machine: ``idle -> mapping -> saving -> idle``. ``map.start`` creates a folder named
  by the start time under ``maps_dir`` (and points ``latest`` at it), ``map.stop`` saves and ends the
  session, ``map.save`` writes a snapshot and keeps mapping, ``map.discard`` ends it and deletes its
  folder, ``map.toggle`` is the button's short press. A snapshot is also written every
  ``autosave_interval`` s, and SIGTERM while mapping saves before exit (the ``on_shutdown`` hook).
* Every grid operation (integrate, clear, save) runs on one worker thread, in submission order: the
  loop never waits on a save, a save always sees a consistent map, and no lock is needed. Scans that
  arrive while a save holds the worker wait in a bounded queue (``queue_depth``).
* ``maps_dir`` is checked for writability (and interrupted saves are recovered) when the task starts;
  every failure says why (no space, permission, read-only) in status, in a MappingEvent and in the log.

:class:`OfflineMapper` is the same mapper without the loop, for ``scout replay``: feed it
``on_pose(scan, pose)`` and call :meth:`OfflineMapper.save`.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import datetime as _dt
import logging
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Deque, Dict, List, Optional, Tuple

import msgspec
import numpy as np

from algos.grid import GridParams, OccupancyGrid
from algos.scan_pose import RotationGate, interpolate_pose
from drivers.formats import atomic
from runtime import mapsave
from runtime.aio import wait_event
from runtime.control import CommandError
from runtime.messages import LaserScan, MappingEvent, Odometry
from runtime.supervisor import ORDER_SESSION, TaskSpec

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App
    from runtime.settings.mapping import MappingSettings

log = logging.getLogger("scout.mapping")

#: Mapping with no scan for this long shows as paused in status (the sensor went silent).
PAUSE_AFTER = 1.0


def grid_params(ms: "MappingSettings") -> GridParams:
    """The grid's parameters from the ``[mapping]`` table."""
    return GridParams(
        resolution=ms.resolution,
        p_hit=ms.p_hit,
        p_miss=ms.p_miss,
        p_min=ms.p_min,
        p_max=ms.p_max,
        max_range=ms.max_range,
        no_return_range=ms.no_return_range,
        tile_size=ms.tile_size,
        decay_time=ms.decay_time,
        max_cells=ms.max_map_cells,
    )


class Trajectory:
    """Stamped poses ``[stamp, x, y, yaw]`` in a growing array (amortised O(1) append, cheap copy)."""

    def __init__(self, capacity: int = 1024) -> None:
        self._buf = np.zeros((capacity, 4))
        self.n = 0

    def append(self, stamp: float, x: float, y: float, yaw: float) -> None:
        if self.n == self._buf.shape[0]:
            grown = np.zeros((self._buf.shape[0] * 2, 4))
            grown[: self.n] = self._buf[: self.n]
            self._buf = grown
        self._buf[self.n] = (stamp, x, y, yaw)
        self.n += 1

    def array(self) -> np.ndarray:
        """A copy of the poses so far (safe to hand to another thread)."""
        return self._buf[: self.n].copy()

    def last(self) -> Optional[Tuple[float, float, float, float]]:
        if not self.n:
            return None
        s, x, y, yaw = self._buf[self.n - 1]
        return float(s), float(x), float(y), float(yaw)

    def clear(self) -> None:
        self.n = 0

    def __len__(self) -> int:
        return self.n


class PosePairer:
    """Odometry history and the pose at a scan's stamp (sans-IO: stamps in, poses out).

    :meth:`pose_at` answers ``("pose", (x, y, yaw, rate))``, ``("wait", None)`` (odometry up to the
    stamp has not arrived yet; ask again later) or ``("drop", reason)``. ``waited`` is how long the
    caller has held the scan; past ``timeout`` the nearest pose within ``tolerance`` is used.
    """

    def __init__(self, tolerance: float, timeout: float, history: int = 512) -> None:
        self.tolerance = tolerance
        self.timeout = timeout
        self._odom: Deque[Tuple[float, float, float, float, float]] = collections.deque(maxlen=history)

    def add(self, stamp: float, x: float, y: float, yaw: float, rate: float = 0.0) -> None:
        if self._odom and stamp < self._odom[-1][0]:
            return  # out of order: odometry is a single stream, keep it monotonic
        if self._odom and stamp == self._odom[-1][0]:
            self._odom.pop()
        self._odom.append((stamp, x, y, yaw, rate))

    def clear(self) -> None:
        self._odom.clear()

    def newest(self) -> Optional[float]:
        return self._odom[-1][0] if self._odom else None

    def pose_at(self, t: float, waited: float) -> Tuple[str, Any]:
        od = self._odom
        if not od:
            return ("wait", None) if waited < self.timeout else ("drop", "no odometry")
        if t > od[-1][0]:
            if waited < self.timeout:
                return ("wait", None)
            s, x, y, yaw, w = od[-1]
            if t - s <= self.tolerance:
                return ("pose", (x, y, yaw, w))
            return ("drop", "no odometry at the scan's time")
        if t < od[0][0]:
            s, x, y, yaw, w = od[0]
            if s - t <= self.tolerance:
                return ("pose", (x, y, yaw, w))
            return ("drop", "scan older than the odometry history")
        # Binary search for the bracketing pair.
        lo, hi = 0, len(od) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if od[mid][0] <= t:
                lo = mid
            else:
                hi = mid
        a, b = od[lo], od[hi]
        if t == a[0]:
            return ("pose", (a[1], a[2], a[3], a[4]))
        if t == b[0]:
            return ("pose", (b[1], b[2], b[3], b[4]))
        x, y, yaw = interpolate_pose(t, a[0], a[1:4], b[0], b[1:4])
        return ("pose", (x, y, yaw, max(abs(a[4]), abs(b[4]))))


def _pose_tuple(pose: Any) -> Tuple[float, float, float]:
    """``(x, y, yaw)`` from a sequence, an Odometry, an object with ``x, y, yaw``, or one with a
    ``pose`` array (the 2D pipeline's PoseEstimate)."""
    if isinstance(pose, Odometry):
        return float(pose.position[0]), float(pose.position[1]), pose.yaw
    if hasattr(pose, "pose") and not isinstance(pose, (tuple, list, np.ndarray)):
        pose = pose.pose
    if hasattr(pose, "x") and hasattr(pose, "yaw"):
        return float(pose.x), float(pose.y), float(pose.yaw)
    arr = np.asarray(pose, dtype=np.float64).ravel()
    if arr.shape[0] < 3:
        raise ValueError(f"a 2D pose is (x, y, yaw), got {pose!r}")
    return float(arr[0]), float(arr[1]), float(arr[2])


class OfflineMapper:
    """Grid + trajectory for offline pipelines (``scout replay``): ``on_pose(scan, pose)`` per scan.

    ``pose`` is the base frame's ``(x, y, yaw)`` in the map frame (a sequence, an ``Odometry``, an
    object with ``x, y, yaw`` or with a ``pose`` array such as :class:`runtime.pipeline2d.PoseEstimate`,
    so ``pipeline.on_pose.append(mapper.on_pose)`` just works). :meth:`save` writes the session files
    into a folder.
    """

    def __init__(self, settings: "MappingSettings") -> None:
        self.settings = settings
        self.grid = OccupancyGrid(grid_params(settings))
        self.trajectory = Trajectory()
        self._last: Optional[Tuple[float, float, float]] = None

    def on_pose(self, scan: LaserScan, pose: Any) -> bool:
        x, y, yaw = _pose_tuple(pose)
        self.trajectory.append(scan.stamp, x, y, yaw)
        if not _moved_enough(self._last, (x, y, yaw), self.settings):
            return False
        ok = self.grid.integrate(
            (x, y, yaw),
            scan.ranges,
            scan.angles(),
            origin=scan.origin,
            range_min=scan.range_min,
            range_max=scan.range_max,
            stamp=scan.stamp,
        )
        if ok:
            self._last = (x, y, yaw)
        return ok

    def save(self, folder: Any, meta: Optional[Dict[str, Any]] = None) -> mapsave.SaveResult:
        s = self.settings
        return mapsave.save_session(
            folder,
            self.grid,
            self.trajectory.array(),
            meta,
            occupied_thresh=s.occupied_thresh,
            free_thresh=s.free_thresh,
            png=s.save_png,
            png_level=s.png_compression,
        )


def _moved_enough(
    last: Optional[Tuple[float, float, float]], pose: Tuple[float, float, float], s: "MappingSettings"
) -> bool:
    if last is None or s.min_travel <= 0:
        return True
    d = math.hypot(pose[0] - last[0], pose[1] - last[1])
    turn = abs((pose[2] - last[2] + math.pi) % (2 * math.pi) - math.pi)
    return d >= s.min_travel or (s.min_turn > 0 and turn >= s.min_turn)


class MappingSession:
    """The mapping task's state; survives restarts of its coroutine (which the supervisor may do)."""

    def __init__(self, app: "App") -> None:
        self.app = app
        self.cfg: "MappingSettings" = app.cfg.mapping
        self.maps_dir = Path(self.cfg.maps_dir)
        self.grid = OccupancyGrid(grid_params(self.cfg))
        self.trajectory = Trajectory()
        self.pairer = PosePairer(self.cfg.pair_tolerance, self.cfg.pair_timeout)
        self.gate = RotationGate(self.cfg.gate_rotation_rate)
        self.worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="scout-map")
        self.running = False  # a session is collecting scans
        self.saving = 0  # saves in progress
        self.folder: Optional[Path] = None
        self.session_name = ""
        self.created_here: List[Path] = []
        self.started_wall: Optional[_dt.datetime] = None
        self.started_mono = 0.0
        self.stopped_mono = 0.0
        self.maps_dir_problem: Optional[str] = None
        self.last_error = ""
        self.last_save: Dict[str, Any] = {}
        self.recovered: Dict[str, List[str]] = {}
        self.next_autosave = math.inf
        self.counters: Dict[str, int] = collections.defaultdict(int)
        self.pending: Deque[Tuple[LaserScan, float]] = collections.deque()
        self.last_scan_recv: Optional[float] = None
        self.last_primary: float = -math.inf
        self._last_integrated: Optional[Tuple[float, float, float]] = None
        self._save_lock = asyncio.Lock()
        self._transition = asyncio.Lock()
        self._wake = asyncio.Event()
        self._checked = False
        self._jobs: Deque["asyncio.Future[Any]"] = collections.deque()
        self._st: Any = None
        self._autosave_task: Optional["asyncio.Future[Any]"] = None
        self._extent_logged = -math.inf

    # -- helpers ----------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        if self.saving:
            return "saving"
        return "mapping" if self.running else "idle"

    def _event(self, event: str, path: str = "", error: str = "") -> None:
        now = time.monotonic()
        self.app.bus.publish(
            "mapping",
            MappingEvent(stamp=now, recv=now, event=event, state=self.state, session=self.session_name, path=path, error=error),  # type: ignore[arg-type]
        )

    async def _in_worker(self, fn: Any, *args: Any) -> Any:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.worker, fn, *args)

    async def check_maps_dir(self) -> Optional[str]:
        """Check (and create) ``maps_dir``, recover interrupted saves; remember and report a problem."""
        problem = await self._in_worker(atomic.check_writable, self.maps_dir)
        if problem is None:
            try:
                self.recovered = await self._in_worker(atomic.recover_all, self.maps_dir)
            except OSError as e:
                problem = f"{atomic.describe_oserror(e)} ({self.maps_dir})"
        for name, done in self.recovered.items():
            for d in done:
                log.warning("session %s: %s", name, d)
        if problem != self.maps_dir_problem:
            if problem:
                log.error("maps_dir is not usable: %s; mapping sessions cannot start until it is", problem)
                self.last_error = f"maps_dir: {problem}"
                self._event("error", str(self.maps_dir), problem)
            elif self.maps_dir_problem:
                log.info("maps_dir %s is usable again", self.maps_dir)
        self.maps_dir_problem = problem
        self._checked = True
        return problem

    # -- commands ---------------------------------------------------------------------------------
    async def start(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        async with self._transition:
            if self.running:
                return dict(self.status(), note="already mapping")
            problem = await self.check_maps_dir()
            if problem:
                raise CommandError(f"cannot start mapping: maps_dir {problem}")
            async with self._save_lock:  # a final save of the previous session may be running
                pass
            resume = self.cfg.on_start == "continue" and self.folder is not None and self.folder.is_dir()
            if not resume:
                when = _dt.datetime.now()
                try:
                    folder = await self._in_worker(atomic.new_session_folder, self.maps_dir, when)
                except atomic.MapSaveError as e:
                    self.last_error = f"cannot create a session folder: {e.reason}"
                    log.error("%s (%s)", self.last_error, e.path)
                    self._event("error", e.path, e.reason)
                    raise CommandError(self.last_error) from None
                self.folder = folder
                self.session_name = folder.name
                self.created_here.append(folder)
                self.started_wall = when.astimezone()
                self.started_mono = time.monotonic()
                await self._in_worker(self.grid.clear)
                self.trajectory.clear()
                self.counters.clear()
                self._last_integrated = None
            else:
                assert self.folder is not None
                try:
                    await self._in_worker(atomic.point_latest, self.maps_dir, self.folder)
                except atomic.MapSaveError as e:
                    log.warning("could not point latest at %s: %s", self.folder, e.reason)
            self.pairer.clear()
            self.pending.clear()
            self.running = True
            self.last_error = ""
            iv = self.cfg.autosave_interval
            self.next_autosave = time.monotonic() + iv if iv > 0 else math.inf
            log.info("mapping %s session %s in %s", "resumed" if resume else "started", self.session_name, self.folder)
            self._event("started", str(self.folder))
            self._wake.set()
            return self.status()

    async def stop(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        async with self._transition:
            if not self.running:
                raise CommandError("not mapping")
            await self._drain_pending()
            self.running = False
            self.stopped_mono = time.monotonic()
            self.next_autosave = math.inf
            log.info("mapping stopped: session %s, saving", self.session_name)
            try:
                result = await self._save("stop")
            finally:
                self._event("stopped", str(self.folder or ""))
            return result

    async def save(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        if self.folder is None or (not self.running and not self.trajectory and not self.grid.stats.scans):
            raise CommandError("no mapping session to save (start one with map.start)")
        return await self._save("snapshot")

    async def toggle(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        if self.running:
            return await self.stop(args)
        return await self.start(args)

    async def discard(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        async with self._transition:
            if self.folder is None:
                raise CommandError("no mapping session to discard")
            self.running = False
            self.next_autosave = math.inf
            async with self._save_lock:
                folder = self.folder
                removed = False
                if folder in self.created_here:
                    removed = await self._in_worker(_remove_session, self.maps_dir, folder)
                await self._in_worker(self.grid.clear)
                self.trajectory.clear()
                self.pending.clear()
                name = self.session_name
                self.folder = None
                log.warning("mapping session %s discarded%s", name, " and its folder deleted" if removed else "")
                self.session_name = name
                self._event("discarded", str(folder))
                self.session_name = ""
                return {"state": self.state, "discarded": name, "folder_removed": removed}

    async def _save(self, why: str) -> Dict[str, Any]:
        """Save the session folder on the worker; returns a summary or raises CommandError."""
        async with self._save_lock:
            folder = self.folder
            if folder is None:
                raise CommandError("no mapping session to save")
            self.saving += 1
            self._event("saving", str(folder))
            meta = self._meta(why)
            traj = self.trajectory.array()
            s = self.cfg
            t0 = time.monotonic()
            try:
                res = await self._in_worker(
                    _save_job, folder, self.grid, traj, meta, s.occupied_thresh, s.free_thresh, s.save_png, s.png_compression
                )
            except atomic.MapSaveError as e:
                self.saving -= 1
                self.counters["save_failures"] += 1
                self.last_error = f"save failed: {e.reason}"
                self.last_save = {"ok": False, "why": why, "error": e.reason, "path": e.path, "at": _now_iso()}
                log.error("saving session %s failed: %s (%s); the previous files are kept", self.session_name, e.reason, e.path)
                self._event("save_failed", str(folder), e.reason)
                raise CommandError(f"save failed: {e.reason} ({e.path})") from None
            except BaseException:
                self.saving -= 1
                raise
            self.saving -= 1
            dt = time.monotonic() - t0
            self.counters["saves"] += 1
            self.last_save = {
                "ok": True,
                "why": why,
                "path": str(folder),
                "at": _now_iso(),
                "duration_s": round(dt, 3),
                "width": res.width,
                "height": res.height,
                "timings_s": {k: round(v, 4) for k, v in res.timings.items()},
            }
            if self.last_error.startswith("save failed"):
                self.last_error = ""
            log.info(
                "saved session %s (%s, %d x %d cells, %.2f s) to %s", self.session_name, why, res.width, res.height, dt, folder
            )
            self._event("saved", str(folder))
            out = self.status()
            out.update({"path": str(folder), "files": sorted(res.files), "save_s": round(dt, 3)})
            return out

    async def _drain_pending(self) -> None:
        """Integrate the scans still waiting for odometry (at most ``pair_timeout`` more)."""
        deadline = time.monotonic() + self.cfg.pair_timeout
        while self.pending and time.monotonic() < deadline:
            await self._process(time.monotonic())
            if self.pending:
                await asyncio.sleep(0.01)
        await self._process(math.inf)
        if self._jobs:
            await asyncio.wait(list(self._jobs))

    # -- data path --------------------------------------------------------------------------------
    def on_scan(self, scan: LaserScan, primary: bool) -> None:
        now = time.monotonic()
        if primary:
            self.last_primary = now
        elif now - self.last_primary < self.cfg.fallback_after:
            return
        self.last_scan_recv = now
        if not self.running:
            return
        self.counters["scans_received"] += 1
        if len(self.pending) >= self.cfg.queue_depth:
            self.pending.popleft()
            self.counters["dropped_queue_full"] += 1
        self.pending.append((scan, now))
        self._wake.set()

    def on_odom(self, od: Odometry) -> None:
        x, y = float(od.position[0]), float(od.position[1])
        yaw = od.yaw
        wz = float(od.angular_velocity[2])
        self.pairer.add(od.stamp, x, y, yaw, wz)
        if self.cfg.gate_rotation_rate > 0:
            self.gate.add(od.stamp, wz)
        if self.running:
            last = self.trajectory.last()
            if last is None or od.stamp > last[0]:
                self.trajectory.append(od.stamp, x, y, yaw)
        self._wake.set()

    def on_imu(self, msg: Any) -> None:
        g = msg.gyro
        self.gate.add(msg.stamp, math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]))

    async def _process(self, now: float) -> None:
        """Pair the waiting scans, hand the ready ones to the worker (in order)."""
        while self.pending:
            if len(self._jobs) >= self.cfg.queue_depth:
                # The worker is busy (a long save, a starved process): scans wait in ``pending``
                # (bounded, oldest dropped and counted), not in the executor's unbounded queue.
                self.counters["worker_backlog"] += 1
                return
            scan, arrived = self.pending[0]
            verdict, val = self.pairer.pose_at(scan.stamp, now - arrived)
            if verdict == "wait":
                return
            self.pending.popleft()
            if verdict == "drop":
                self.counters["dropped_unpaired"] += 1
                continue
            if not self.running:
                continue
            x, y, yaw, rate = val
            if not self.gate.allow(scan.stamp, scan.stamp + max(scan.scan_time, 0.0), rate):
                self.counters["gated"] += 1
                continue
            if not _moved_enough(self._last_integrated, (x, y, yaw), self.cfg):
                self.counters["throttled"] += 1
                continue
            self._last_integrated = (x, y, yaw)
            fut = asyncio.ensure_future(self._in_worker(_integrate_job, self.grid, scan, (x, y, yaw)))
            self._jobs.append(fut)
            fut.add_done_callback(self._integrated)

    def _integrated(self, fut: "asyncio.Future[Any]") -> None:
        try:
            self._jobs.remove(fut)
        except ValueError:
            pass
        if fut.cancelled():
            return
        e = fut.exception()
        if e is not None:
            self.counters["integrate_errors"] += 1
            self.last_error = f"integration failed: {type(e).__name__}: {e}"
            log.error("integrating a scan failed: %s: %s", type(e).__name__, e)
            return
        dt = fut.result()
        if dt is None:
            self.counters["empty_scans"] += 1
        elif isinstance(dt, tuple):
            # ("extent", pose): the scan would have grown the map beyond max_map_cells.
            self.counters["rejected_extent"] += 1
            now = time.monotonic()
            if now - self._extent_logged >= 10.0:
                self._extent_logged = now
                x, y, _ = dt[1]
                log.warning(
                    "scan at (%.1f, %.1f) m not mapped: the map would grow beyond max_map_cells = %d "
                    "(a wild pose?); %d such scans so far",
                    x, y, self.grid.max_cells, self.counters["rejected_extent"],
                )
        else:
            self.counters["scans_integrated"] += 1
            if self._st is not None:
                self._st.step(dt)

    async def run(self, st: Any) -> None:
        """The supervised coroutine: consumers for each topic, pairing, integration, autosave."""
        app = self.app
        cfg = self.cfg
        depth = app.cfg.bus.sensor_depth
        subs = [
            (app.bus.subscribe(cfg.scan_topic, "mapping", depth=depth, policy="latest"), "scan"),
            (app.bus.subscribe(cfg.odom_topic, "mapping", depth=max(depth, 16), policy="all"), "odom"),
        ]
        if cfg.fallback_scan_topic and cfg.fallback_scan_topic != cfg.scan_topic:
            subs.append((app.bus.subscribe(cfg.fallback_scan_topic, "mapping", depth=depth, policy="latest"), "fallback"))
        if cfg.gate_rotation_rate > 0 and cfg.imu_topic:
            subs.append((app.bus.subscribe(cfg.imu_topic, "mapping", depth=max(depth, 32), policy="latest"), "imu"))

        async def consume(sub: Any, kind: str) -> None:
            async for msg in sub:
                if kind == "odom":
                    if isinstance(msg, Odometry):
                        self.on_odom(msg)
                elif kind == "imu":
                    self.on_imu(msg)
                elif isinstance(msg, LaserScan):
                    self.on_scan(msg, kind == "scan")

        consumers = [asyncio.ensure_future(consume(s, k)) for s, k in subs]
        self._st = st
        try:
            if not self._checked:
                await self.check_maps_dir()
                if cfg.autostart and not self.running and not self.maps_dir_problem:
                    try:
                        await self.start()
                    except CommandError as e:
                        log.error("autostart failed: %s", e)
            while True:
                for c in consumers:
                    if c.done():
                        c.result()  # re-raise a consumer's crash: the supervisor restarts us
                timeout = 0.05 if self.pending else 0.5
                now = time.monotonic()
                if self.next_autosave < math.inf:
                    timeout = max(0.0, min(timeout, self.next_autosave - now))
                await wait_event(self._wake, timeout)
                self._wake.clear()
                st.beat()
                await self._process(time.monotonic())
                if self.running and time.monotonic() >= self.next_autosave and not self.saving:
                    self.next_autosave = time.monotonic() + cfg.autosave_interval
                    self._autosave_task = asyncio.ensure_future(self._autosave())
        finally:
            for c in consumers:
                c.cancel()
            for s, _ in subs:
                s.close()

    async def _autosave(self) -> None:
        try:
            await self._save("autosave")
        except CommandError as e:
            log.warning("autosave: %s", e)

    async def on_shutdown(self) -> None:
        """SIGTERM/stop while mapping: finish the session with a final save, then stop the worker."""
        try:
            if self.running:
                log.info("shutting down while mapping: saving session %s first", self.session_name)
                try:
                    await self.stop()
                except CommandError as e:
                    log.error("final save at shutdown failed: %s", e)
            else:
                async with self._save_lock:
                    pass
        finally:
            self.worker.shutdown(wait=False)

    # -- status -----------------------------------------------------------------------------------
    def _meta(self, why: str) -> Dict[str, Any]:
        app = self.app
        end = time.monotonic() if self.running else (self.stopped_mono or time.monotonic())
        tasks = app.supervisor.snapshot() if hasattr(app, "supervisor") else {}
        return {
            "session": self.session_name,
            "saved_because": why,
            "started": self.started_wall.isoformat(timespec="seconds") if self.started_wall else None,
            "duration_s": round(end - self.started_mono, 3) if self.started_mono else None,
            "monotonic_at_start": self.started_mono,
            "versions": mapsave.versions(),
            "counters": dict(self.counters),
            "grid": {
                "resolution": self.cfg.resolution,
                "tiles": len(self.grid.tiles),
                "memory_bytes": self.grid.memory_bytes(),
                "gated_by_rotation": self.gate.skipped,
            },
            "timings": {"tasks": tasks, "loop_stall_ms": app.stall.lags.summary(1e3) if hasattr(app, "stall") else {}},
            "config": msgspec.to_builtins(app.cfg, enc_hook=str),
            "config_path": app.cfg.source,
        }

    def status(self) -> Dict[str, Any]:
        now = time.monotonic()
        b = self.grid.observed_bounds()
        r = self.cfg.resolution
        size = [(b[2] - b[0] + 1) * r, (b[3] - b[1] + 1) * r] if b else [0.0, 0.0]
        end = now if self.running else (self.stopped_mono or now)
        return {
            "state": self.state,
            "session": self.session_name,
            "folder": str(self.folder) if self.folder else "",
            "maps_dir": str(self.maps_dir),
            "maps_dir_problem": self.maps_dir_problem or "",
            "started": self.started_wall.isoformat(timespec="seconds") if self.started_wall else "",
            "duration_s": round(end - self.started_mono, 1) if self.started_mono and self.folder else 0.0,
            "scans_integrated": self.counters.get("scans_integrated", 0),
            "counters": dict(self.counters),
            "pending": len(self.pending),
            "last_scan_age_s": round(now - self.last_scan_recv, 3) if self.last_scan_recv is not None else None,
            "paused_s": round(self.paused_for(), 1),
            "map_size_m": [round(size[0], 2), round(size[1], 2)],
            "map_memory_mb": round(self.grid.memory_bytes() / 2**20, 2),
            "trajectory_poses": len(self.trajectory),
            "autosave_in_s": round(self.next_autosave - now, 1) if self.next_autosave < math.inf else None,
            "last_save": dict(self.last_save),
            "last_error": self.last_error,
            "recovered": self.recovered,
        }

    def paused_for(self) -> float:
        """Seconds without scans while mapping (the map waits for the sensor); 0 when scans flow."""
        if not self.running:
            return 0.0
        last = self.last_scan_recv if self.last_scan_recv is not None else self.started_mono
        age = time.monotonic() - last
        return age if age > PAUSE_AFTER else 0.0

    def summary(self) -> str:
        if self.maps_dir_problem:
            return f"map: maps_dir {self.maps_dir_problem}"
        if self.state == "idle":
            return "map: idle"
        paused = self.paused_for()
        extra = f", no scans for {paused:.0f} s" if paused else ""
        return f"map: {self.state} {self.session_name} ({self.counters.get('scans_integrated', 0)} scans{extra})"


def _integrate_job(grid: OccupancyGrid, scan: LaserScan, pose: Tuple[float, float, float]) -> Any:
    """Seconds the integration took; None for a scan without a usable beam; ``("extent", pose)`` when
    the grid refused it for growing the map beyond its ``max_cells``."""
    t0 = time.perf_counter()
    before = grid.stats.rejected_extent
    ok = grid.integrate(
        pose,
        scan.ranges,
        scan.angles(),
        origin=scan.origin,
        range_min=scan.range_min,
        range_max=scan.range_max,
        stamp=scan.stamp,
    )
    if ok:
        return time.perf_counter() - t0
    return ("extent", pose) if grid.stats.rejected_extent != before else None


def _save_job(
    folder: Path,
    grid: OccupancyGrid,
    traj: np.ndarray,
    meta: Dict[str, Any],
    occ: float,
    free: float,
    png: bool,
    level: int,
) -> mapsave.SaveResult:
    return mapsave.save_session(folder, grid, traj, meta, occupied_thresh=occ, free_thresh=free, png=png, png_level=level)


def _remove_session(maps_dir: Path, folder: Path) -> bool:
    """Delete a discarded session folder and repoint ``latest`` at the newest remaining one."""
    removed = False
    if folder.is_dir() and folder.parent.resolve() == maps_dir.resolve():
        shutil.rmtree(folder, ignore_errors=True)
        removed = not folder.exists()
    link = maps_dir / atomic.LATEST
    try:
        target = link.resolve() if link.is_symlink() else None
        if target is None or not target.exists():
            rest = atomic.session_folders(maps_dir)
            atomic.point_latest(maps_dir, rest[-1] if rest else None)
    except (OSError, atomic.MapSaveError) as e:
        log.warning("could not repoint %s: %s", link, e)
    return removed


def _now_iso() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def build(app: "App") -> List[TaskSpec]:
    if not app.cfg.mapping.enabled:
        return []
    session = MappingSession(app)
    app.mapping = session  # type: ignore[attr-defined]  # for tests and the demo
    app.idle_checks.append(lambda: not session.pending and not session._jobs)
    c = app.control
    c.register("map.start", session.start)
    c.register("map.stop", session.stop)
    c.register("map.save", session.save)
    c.register("map.toggle", session.toggle)
    c.register("map.discard", session.discard)

    async def _status(args: Dict[str, Any]) -> Dict[str, Any]:
        return session.status()

    c.register("map.status", _status)
    app.status_providers["mapping"] = session.status
    app.summary_providers["mapping"] = session.summary
    return [TaskSpec("mapping", session.run, order=ORDER_SESSION, on_shutdown=session.on_shutdown)]


__all__ = ["MappingSession", "OfflineMapper", "PosePairer", "Trajectory", "build", "grid_params"]
