"""The mapping session: the state machine, the live data path and the supervised coroutine.

``idle -> mapping -> saving -> idle`` (see :mod:`runtime.tasks.mapping`). Registered scans come from
one subscription and go through the same :class:`MapBuilder` the offline mapper uses: ``accept`` on
the loop (trajectory, gate, throttle), the grid integration on the map worker. Every grid operation
(integrate, clear, save) runs on that one worker thread, in submission order: the loop never waits
on a save, a save always sees a consistent map, and no lock is needed. Scans accepted while the
worker is held (a long save) wait in a bounded backlog (``queue_depth``, oldest dropped and counted).

On a rover (obstacle monitor / drive decision in the config) the session also records the obstacle
states and drive commands of the session, bounded (:class:`RecentLog`: the latest, at most 10 Hz), for
session.mcap's ``/obstacles`` and ``/drive``; they do not touch the map.

With ``[slam] enabled`` every registered scan of a session also goes to the SLAM back end on its
own thread (:class:`runtime.tasks.mapping.live_slam.SlamWorker`: loop search, solves and the grid
rebuild off the loop); a save then writes the optimised trajectory and the map rebuilt from the
corrected nodes, with the odometry's trajectory beside them as ``odometry.tum`` (as ``scout replay``).
The live grid follows the graph too: after a solve that moved the nodes the SLAM worker rebuilds the
grid from them on its thread (:meth:`SlamBackend.live_map`, bounded there) and the loop swaps it in
(:meth:`MappingSession.follow`); scans accepted after its newest node are inserted again at
corrected poses, and every later scan at its odometry pose composed with the correction (map->odom).
With ``[slam] feed_odometry`` that correction also goes to the odometry after every solve
(:meth:`MappingSession._feed_odometry`, through the loop), so its revisit archive stops following its
drift; a new graph (a new session) hands it None (the new graph's map frame is odom at its start).

All times are ``app.clock()`` (see :class:`runtime.app.App`), so a replay behaves as the live run did.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import datetime as _dt
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Deque, Dict, List, Optional, Tuple

import numpy as np

from algos.grid import OccupancyGrid
from drivers.formats import atomic
from drivers.formats.foxglove_schemas import SessionExtras
from runtime.aio import wait_event
from runtime.bus import Subscription
from runtime.control import CommandError
from runtime.messages import DriveCommand, ImuSample, LaserScan, MappingEvent, ObstacleState, RegisteredScan
from runtime.tasks.mapping import saving
from runtime.tasks.mapping import status as status_mod
from runtime.tasks.mapping.builder import MapBuilder, Pose, Trajectory, integrate
from runtime.tasks.mapping.history import RecentLog
from runtime.tasks.mapping.live_slam import SlamWorker
from runtime.tasks.mapping.slam import LiveMap, SlamBackend

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App
    from runtime.settings.mapping import MappingSettings
    from runtime.supervisor import TaskState

log = logging.getLogger("scout.mapping")

#: Longest wait of the loop between looks at the autosave and the consumers (s, host time).
IDLE_WAKE = 0.5


class MappingSession:
    """The mapping task's state; survives restarts of its coroutine (which the supervisor may do)."""

    def __init__(self, app: "App") -> None:
        self.app = app
        self.cfg: "MappingSettings" = app.cfg.mapping
        self.maps_dir = Path(self.cfg.maps_dir)
        self.counters: Dict[str, int] = collections.defaultdict(int)
        self.builder = MapBuilder(self.cfg, self.counters)
        #: The session's obstacle states and drive commands for session.mcap (a change of level /
        #: action is always kept).
        self.obstacles = RecentLog(key=lambda m: m.level)
        self.drive = RecentLog(key=lambda m: m.action)
        self.worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="scout-map")
        #: the SLAM back end's worker (``[slam] enabled``), one graph per session
        self.slam: Optional[SlamWorker] = None
        if app.cfg.slam.enabled:
            slam, odo = app.cfg.slam, app.cfg.odometry
            self.slam = SlamWorker(lambda: SlamBackend(slam, odo, per_scan=False), slam.queue_depth, after_node=self._after_node)
        #: the scans handed to the map worker lately, (stamp, scan, odometry pose), with the SLAM
        #: back end only: those after a rebuilt grid's newest node go into it again (follow)
        self._recent: Deque[Tuple[float, LaserScan, Pose]] = collections.deque(
            maxlen=app.cfg.slam.queue_depth + self.cfg.queue_depth)
        #: the last grid rebuilt from the graph that was swapped in (what it was built from)
        self.live_map: Optional[LiveMap] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self.running = False  # a session is collecting scans
        self.saving = 0  # saves in progress
        self.folder: Optional[Path] = None
        self.session_name = ""
        self.created_here: List[Path] = []
        self.started_wall: Optional[_dt.datetime] = None  # for people: session.json's "started"
        self.started_mono = 0.0  # app.clock() at the start
        self.stopped_mono = 0.0
        self.maps_dir_problem: Optional[str] = None
        self.last_error = ""
        self.last_save: Dict[str, Any] = {}
        self.recovered: Dict[str, List[str]] = {}
        self.next_autosave = math.inf
        #: Accepted scans waiting for the worker (only while it is held), oldest first.
        self.backlog: Deque[Tuple[LaserScan, Pose]] = collections.deque()
        self.last_scan_recv: Optional[float] = None
        self.save_lock = asyncio.Lock()
        self._transition = asyncio.Lock()
        self._wake = asyncio.Event()
        self._checked = False
        self._jobs: Deque["asyncio.Future[Any]"] = collections.deque()
        self._st: Optional["TaskState"] = None
        self._inbox: Optional[Subscription] = None
        self._autosave_task: Optional["asyncio.Future[Any]"] = None
        self._extent_logged = -math.inf

    # -- helpers ----------------------------------------------------------------------------------
    @property
    def grid(self) -> OccupancyGrid:
        return self.builder.grid

    @property
    def trajectory(self) -> Trajectory:
        return self.builder.trajectory

    @property
    def state(self) -> str:
        if self.saving:
            return "saving"
        return "mapping" if self.running else "idle"

    def end_time(self) -> float:
        """Now while mapping, else when the session stopped (App clock)."""
        now = self.app.clock()
        return now if self.running else (self.stopped_mono or now)

    def idle(self) -> bool:
        """Nothing waits for the workers (replay's idle check)."""
        return not self.backlog and not self._jobs and (self.slam is None or self.slam.idle())

    def event(self, event: str, path: str = "", error: str = "") -> None:
        now = self.app.clock()
        self.app.bus.publish(
            "mapping",
            MappingEvent(stamp=now, recv=now, event=event, state=self.state, session=self.session_name, path=path, error=error),  # type: ignore[arg-type]
        )

    def mcap_extras(self) -> SessionExtras:
        """session.mcap's scans, obstacle states and drive commands (copies: the save runs on the worker)."""
        ex = self.builder.extras()
        ex.obstacles, ex.drive = list(self.obstacles.items), list(self.drive.items)
        return ex

    def rover_topics(self) -> List[str]:
        """``obstacles`` / ``drive`` when the config runs the tasks that publish them."""
        cfg, motors = self.app.cfg, bool(self.app.cfg.motor_devices())
        return [t for t, on in (("obstacles", cfg.obstacles.enabled), ("drive", cfg.decision.enabled)) if on and motors]

    async def in_worker(self, fn: Any, *args: Any) -> Any:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.worker, fn, *args)

    async def check_maps_dir(self) -> Optional[str]:
        """Check (and create) ``maps_dir``, recover interrupted saves; remember and report a problem."""
        problem = await self.in_worker(atomic.check_writable, self.maps_dir)
        if problem is None:
            try:
                self.recovered = await self.in_worker(atomic.recover_all, self.maps_dir)
            except OSError as e:
                problem = f"{atomic.describe_oserror(e)} ({self.maps_dir})"
        for name, done in self.recovered.items():
            for d in done:
                log.warning("session %s: %s", name, d)
        if problem != self.maps_dir_problem:
            if problem:
                log.error("maps_dir is not usable: %s; mapping sessions cannot start until it is", problem)
                self.last_error = f"maps_dir: {problem}"
                self.event("error", str(self.maps_dir), problem)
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
            async with self.save_lock:  # a final save of the previous session may be running
                pass
            resume = self.cfg.on_start == "continue" and self.folder is not None and self.folder.is_dir()
            if resume:
                await self._resume()
            else:
                await self._new_session()
            self.backlog.clear()
            self.running = True
            self.last_error = ""
            iv = self.cfg.autosave_interval
            self.next_autosave = self.app.clock() + iv if iv > 0 else math.inf
            log.info("mapping %s session %s in %s", "resumed" if resume else "started", self.session_name, self.folder)
            self.event("started", str(self.folder))
            self._wake.set()
            return self.status()

    async def _new_session(self) -> None:
        """A new folder named by the wall-clock start (for people), a cleared map."""
        when = _dt.datetime.now()
        try:
            folder = await self.in_worker(atomic.new_session_folder, self.maps_dir, when)
        except atomic.MapSaveError as e:
            self.last_error = f"cannot create a session folder: {e.reason}"
            log.error("%s (%s)", self.last_error, e.path)
            self.event("error", e.path, e.reason)
            raise CommandError(self.last_error) from None
        self.folder = folder
        self.session_name = folder.name
        self.created_here.append(folder)
        self.started_wall = when.astimezone()
        self.started_mono = self.app.clock()
        await self.in_worker(self.builder.reset)
        await self._new_graph()
        self.obstacles.clear()
        self.drive.clear()
        self.counters.clear()

    async def _new_graph(self) -> None:
        """A new session's pose graph (on the SLAM worker, after the scans it was given)."""
        if self.slam is not None:
            await asyncio.wrap_future(self.slam.reset())
            self.builder.map_odom = None
            self._recent.clear()
            self.live_map = None
            self._feed_odometry(None)

    async def _resume(self) -> None:
        assert self.folder is not None
        try:
            await self.in_worker(atomic.point_latest, self.maps_dir, self.folder)
        except atomic.MapSaveError as e:
            log.warning("could not point latest at %s: %s", self.folder, e.reason)

    async def stop(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        async with self._transition:
            if not self.running:
                raise CommandError("not mapping")
            await self._drain()
            self.running = False
            self.stopped_mono = self.app.clock()
            self.next_autosave = math.inf
            log.info("mapping stopped: session %s, saving", self.session_name)
            try:
                result = await saving.save(self, "stop")
            finally:
                self.event("stopped", str(self.folder or ""))
            return result

    async def save(self, args: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        if self.folder is None or (not self.running and not self.trajectory and not self.grid.stats.scans):
            raise CommandError("no mapping session to save (start one with map.start)")
        return await saving.save(self, "snapshot")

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
            async with self.save_lock:
                folder = self.folder
                removed = False
                if folder in self.created_here:
                    removed = await self.in_worker(saving.remove_session, self.maps_dir, folder)
                await self.in_worker(self.grid.clear)
                await self._new_graph()
                self.trajectory.clear()
                self.backlog.clear()
                self.obstacles.clear()
                self.drive.clear()
                name = self.session_name
                self.folder = None
                log.warning("mapping session %s discarded%s", name, " and its folder deleted" if removed else "")
                self.event("discarded", str(folder))
                self.session_name = ""
                return {"state": self.state, "discarded": name, "folder_removed": removed}

    async def _drain(self) -> None:
        """Map every registered scan published before now: the inbox, the backlog, the worker's jobs."""
        if self._inbox is not None:
            for msg in self._inbox.drain():
                self._consume(msg)
        while self.backlog or self._jobs:
            self._pump()
            if self._jobs:
                await asyncio.wait(list(self._jobs))

    # -- data path --------------------------------------------------------------------------------
    def _consume(self, msg: Any) -> None:
        if isinstance(msg, RegisteredScan):
            self.on_registered(msg)
        elif isinstance(msg, ImuSample):
            self.builder.on_imu(msg)
        elif isinstance(msg, ObstacleState):
            if self.running:
                self.obstacles.add(msg)
        elif isinstance(msg, DriveCommand):
            if self.running:
                self.drive.add(msg)

    def on_registered(self, reg: RegisteredScan) -> None:
        """One registered scan: into the trajectory and, unless refused, towards the grid."""
        self.last_scan_recv = reg.recv
        if not self.running:
            return
        self.counters["scans_received"] += 1
        if self.slam is not None:
            self.slam.submit(reg)
        pose = self.builder.accept(reg)
        if pose is None:
            return
        if len(self.backlog) >= self.cfg.queue_depth:
            self.backlog.popleft()
            self.counters["dropped_queue_full"] += 1
        self.backlog.append((reg.scan, pose))
        self._pump()

    def _pump(self) -> None:
        """Hand backlog scans to the worker, at most ``queue_depth`` at once (in order)."""
        while self.backlog:
            if len(self._jobs) >= self.cfg.queue_depth:
                # The worker is busy (a long save, a starved process): scans wait in the bounded
                # backlog, not in the executor's unbounded queue.
                self.counters["worker_backlog"] += 1
                return
            scan, pose = self.backlog.popleft()
            if self.slam is not None:
                self._recent.append((scan.stamp, scan, pose))
            fut = asyncio.ensure_future(self.in_worker(integrate, self.grid, scan, self.builder.placed(pose)))
            self._jobs.append(fut)
            fut.add_done_callback(self._integrated)

    def _after_node(self, backend: SlamBackend) -> None:
        """On the SLAM worker's thread after each node: a rebuilt grid, when a solve moved the
        nodes, goes to the loop (:meth:`follow`)."""
        lm = backend.live_map(self.cfg)
        c = backend.odometry_correction() if self.app.cfg.slam.feed_odometry else None
        loop = self._loop
        if loop is not None and not loop.is_closed():
            if lm is not None:
                loop.call_soon_threadsafe(self.follow, lm)
            if c is not None:  # after the old graph's last one: _new_graph's None comes after its reset
                loop.call_soon_threadsafe(self._feed_odometry, c)

    def _feed_odometry(self, map_odom: Optional[np.ndarray]) -> None:
        """On the loop: the graph's map->odom to the odometry task (``app.odometry_correction``), which
        keys its revisit archive by the graph's places (:meth:`LaserOdometry.set_map_odom`)."""
        door = self.app.odometry_correction
        if door is not None and self.app.cfg.slam.feed_odometry:
            door.correct(map_odom)
            self.counters["odometry_corrections"] += 1

    def follow(self, lm: LiveMap) -> None:
        """Swap in the grid the SLAM worker rebuilt from the corrected nodes: it becomes the live
        grid (``map`` publications, status, the next save), the scans handed to the map worker
        after its newest node go into it again, and later scans at the corrected pose (the
        builder's ``map_odom``). Integrations still queued go to the old grid, which goes with
        them. A grid of a session that has ended is dropped (a new session has a new graph)."""
        if not self.running:
            self.counters["rebuilt_maps_dropped"] += 1
            return
        self.builder.grid = lm.grid
        self.builder.map_odom = lm.correction
        self.live_map = lm
        tail = [(scan, pose) for stamp, scan, pose in self._recent if stamp > lm.stamp]
        if len(self._recent) == self._recent.maxlen and self._recent[0][0] > lm.stamp:
            self.counters["rebuilt_map_scans_missed"] += 1  # older scans after its node fell out of _recent
        self._recent.clear()
        self.backlog.extendleft(reversed(tail))
        self.counters["map_rebuilds"] += 1
        self.counters["map_rebuild_tail"] += len(tail)
        self._pump()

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
        else:
            self._count_integration(fut.result())
        self._pump()

    def _count_integration(self, dt: Any) -> None:
        if dt is None:
            self.counters["empty_scans"] += 1
        elif isinstance(dt, tuple):
            # ("extent", pose): the scan would have grown the map beyond max_map_cells.
            self.counters["rejected_extent"] += 1
            now = self.app.clock()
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

    async def run(self, st: "TaskState") -> None:
        """The supervised coroutine: consumers of the registered scans (and the IMU for the rotation
        gate), autostart, autosave."""
        app = self.app
        cfg = self.cfg
        depth = app.cfg.bus.sensor_depth
        inbox = app.bus.subscribe(cfg.scan_topic, "mapping", depth=max(depth, 16), policy="all")
        subs = [inbox]
        if cfg.gate_rotation_rate > 0 and cfg.imu_topic:
            subs.append(app.bus.subscribe(cfg.imu_topic, "mapping", depth=max(depth, 32), policy="latest"))
        subs += [app.bus.subscribe(t, "mapping", depth=max(depth, 4), policy="latest") for t in self.rover_topics()]
        self._inbox = inbox
        self._loop = asyncio.get_running_loop()

        async def consume(sub: Subscription) -> None:
            async for msg in sub:
                self._consume(msg)

        self._st = st
        consumers: List["asyncio.Future[None]"] = []
        try:
            if not self._checked:
                # before consuming: scans published meanwhile wait in the inbox, so an autostarted
                # session maps from the first one on (not from wherever the check happened to end)
                await self._first_check()
            consumers = [asyncio.ensure_future(consume(s)) for s in subs]
            while True:
                for c in consumers:
                    if c.done():
                        c.result()  # re-raise a consumer's crash: the supervisor restarts us
                timeout = IDLE_WAKE
                if self.next_autosave < math.inf:
                    timeout = max(0.0, min(timeout, self.next_autosave - app.clock()))
                await wait_event(self._wake, timeout)
                self._wake.clear()
                st.beat()
                self._pump()
                if self.running and app.clock() >= self.next_autosave and not self.saving:
                    self.next_autosave = app.clock() + cfg.autosave_interval
                    self._autosave_task = asyncio.ensure_future(self._autosave())
        finally:
            self._inbox = None
            for c in consumers:
                c.cancel()
            for s in subs:
                s.close()

    async def _first_check(self) -> None:
        await self.check_maps_dir()
        if self.cfg.autostart and not self.running and not self.maps_dir_problem:
            try:
                await self.start()
            except CommandError as e:
                log.error("autostart failed: %s", e)

    async def _autosave(self) -> None:
        try:
            await saving.save(self, "autosave")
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
                async with self.save_lock:
                    pass
        finally:
            self.worker.shutdown(wait=False)
            if self.slam is not None:
                self.slam.close()

    # -- status -----------------------------------------------------------------------------------
    def status(self) -> Dict[str, Any]:
        return status_mod.status(self)

    def paused_for(self) -> float:
        return status_mod.paused_for(self)

    def summary(self) -> str:
        return status_mod.summary(self)
