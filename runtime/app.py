"""The Scout process: builds devices and tasks from a config, runs them on one loop, stops in order.

``App`` is what devices and tasks get to reach the rest of the process: ``bus``, ``cfg``, ``control``
(register socket commands), ``devices`` (their health), ``supervisor``, ``stall`` (loop-stall probe),
``clock`` (the one time source of tasks), ``replay`` (no transports: input is fed by the replay), and
two hooks for status: ``status_providers[name] = fn`` adds a section to ``scout status``, and
``summary_providers[name] = fn`` adds a short piece to the one-line summary.

Services tasks offer each other are declared fields here, typed by the Protocols of
:mod:`runtime.services` (or the class): ``mapping`` (set by the mapping task), ``imu_relay`` (set by
the imu task), ``odometry_correction`` (set by the odometry task), ``sim`` (the simulated scenario of
the emulators). Each is None until its provider sets it; nothing else is attached to an App.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Set, Tuple

from runtime import registry
from runtime.bus import Bus
from runtime.control import ControlServer
from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType
from runtime.health import health_loop, snapshot, summary_line
from runtime.loop import StallProbe, loop_name
from runtime.sdnotify import Notifier, watchdog_interval
from runtime.services import DriveDirection, ImuEstimate, ImuRelay, MappingService, OdometryCorrection
from runtime.settings.sections import ScoutConfig
from runtime.supervisor import ORDER_SERVICE, Supervisor, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover - annotation only: the simulator is not needed to run a robot
    from runtime.sim.scenario import Scenario

log = logging.getLogger("scout.app")


class App:
    def __init__(self, cfg: ScoutConfig, notifier: Optional[Notifier] = None, replay: bool = False) -> None:
        self.cfg = cfg
        #: In replay mode devices get a context (health, publish) but no transport: recorded bytes are
        #: pushed through their ``feeder(ctx)`` by :mod:`runtime.replay_live` instead.
        self.replay: bool = replay
        #: The one clock of every task (input deadlines, session times, ages, autosave): host
        #: monotonic live; in replay the receive time of the last replayed record (set by
        #: :mod:`runtime.replay_live`), so tasks behave at the same point of the input as they did
        #: live. Wall-clock dates appear only in human-facing names (session folders, dates in
        #: session.json); process supervision (health, watchdog, restarts) keeps host time.
        self.clock: Callable[[], float] = time.monotonic
        self.bus = Bus(default_depth=cfg.bus.sensor_depth)
        rt = cfg.runtime
        self.supervisor = Supervisor(
            rt.restart_backoff_initial, rt.restart_backoff_max, rt.restart_limit, rt.restart_window
        )
        self.control = ControlServer(
            cfg.control.socket, cfg.control.max_request_bytes, cfg.control.max_clients, cfg.control.idle_timeout
        )
        self.stall = StallProbe(rt.stall_interval)
        self.notifier = notifier if notifier is not None else Notifier()
        self.devices: Dict[str, DeviceContext] = {}
        self.status_providers: Dict[str, Callable[[], Any]] = {}
        self.summary_providers: Dict[str, Callable[[], str]] = {}
        #: Tasks with internal queues register "am I caught up?" here; replay waits for all of them.
        self.idle_checks: List[Callable[[], bool]] = []
        #: (topic, subscriber) mailboxes that may hold messages while replay counts the process as idle:
        #: their task is waiting for more input first (odometry's scans while it waits for the IMU).
        self.waiting_on_input: Set[Tuple[str, str]] = set()
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self.started = time.monotonic()
        self.loop_name = "?"
        #: The simulated world/motion shared by emulator devices (runtime.sim.scenario.scenario_for).
        self.sim: Optional["Scenario"] = None
        #: The mapping session (runtime.tasks.mapping), when the config builds it.
        self.mapping: Optional[MappingService] = None
        #: The imu task's republishing state, for the odometry task's deterministic IMU wait.
        self.imu_relay: Optional[ImuRelay] = None
        #: The 2D odometry task's door for the SLAM back end's map->odom (the mapping session feeds it).
        self.odometry_correction: Optional[OdometryCorrection] = None
        #: The imu task's estimators, for the IMU devices' calibration commands (stillness, bias, yaw).
        self.imu_estimate: Optional[ImuEstimate] = None
        #: The decision task's travel direction, for the obstacle classifier's sector.
        self.drive: Optional[DriveDirection] = None
        self._built = False
        # Import every task module and this config's device modules now, before the loop's clock (the
        # stall probe) starts: the first import of scipy & co. takes about a second and used to run
        # inside run(), holding the loop ("unhealthy: loop stalled 600-1600 ms" at every start).
        self._task_modules = registry.task_modules()
        for dcfg in cfg.enabled_devices().values():
            registry.device(dcfg.type_name)
        self.control.register("status", self._cmd_status)
        self.control.register("shutdown", self._cmd_shutdown)

    # -- building ---------------------------------------------------------------------------------
    def build(self) -> None:
        """Create a supervised task per enabled device and per task module that wants to run."""
        if self._built:
            return
        self._built = True
        for name, dcfg in self.cfg.enabled_devices().items():
            mod = registry.device(dcfg.type_name)
            ctx = DeviceContext(self, name, dcfg)
            self.devices[name] = ctx
            if not self.replay:
                self.supervisor.add(_device_spec(mod, ctx))
        for mod in self._task_modules:
            for spec in mod.build(self) or []:
                self.supervisor.add(spec)

    def add_task(self, spec: TaskSpec) -> TaskState:
        return self.supervisor.add(spec)

    # -- running ----------------------------------------------------------------------------------
    async def run(self, ready: Optional[Callable[[], None]] = None) -> int:
        """Run until :meth:`request_stop` (or a signal); returns the process exit code."""
        loop = asyncio.get_running_loop()
        self.loop_name = loop_name(loop)
        self.started = time.monotonic()
        self.build()
        for sig in (signal.SIGTERM, signal.SIGINT) if threading.current_thread() is threading.main_thread() else ():
            try:
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - non-main thread
                pass
        await self.control.start()
        wd = watchdog_interval()
        self.supervisor.add(TaskSpec("stall-probe", lambda st: self.stall.run(), order=ORDER_SERVICE))
        self.supervisor.add(
            TaskSpec("health", lambda st: health_loop(self, self.cfg.health.status_interval, wd), order=ORDER_SERVICE)
        )
        self.supervisor.start()
        log.info(
            "scout started: profile %s, %d device(s), %d task(s), %s loop",
            self.cfg.profile,
            len(self.devices),
            len(self.supervisor.tasks),
            self.loop_name,
        )
        self.notifier.ready(summary_line(self))
        if ready is not None:
            ready()
        await self.stopping.wait()
        log.info("stopping (%s)", self.stop_reason or "requested")
        self.notifier.stopping()
        clean = await self.supervisor.shutdown(self.cfg.runtime.shutdown_timeout)
        await self.control.close()
        log.info("stopped%s", "" if clean else " (not cleanly: see above)")
        return 0 if clean else 1

    def request_stop(self, reason: str = "") -> None:
        if self.stopping.is_set():
            log.info("already stopping (%s ignored)", reason)
            return
        self.stop_reason = reason
        self.stopping.set()

    def status(self) -> Dict[str, Any]:
        return snapshot(self)

    async def _cmd_status(self, args: Dict[str, Any]) -> Dict[str, Any]:
        return self.status()

    async def _cmd_shutdown(self, args: Dict[str, Any]) -> str:
        self.request_stop("control socket")
        return "stopping"


def _device_spec(dt: DeviceType, ctx: DeviceContext) -> TaskSpec:
    return TaskSpec(
        name=f"device:{ctx.name}",
        run=lambda st: dt.run(ctx),
        order=dt.order,
        on_shutdown=(lambda: dt.shutdown(ctx)) if dt.has_shutdown else None,
        chain=dt.chain,
    )
