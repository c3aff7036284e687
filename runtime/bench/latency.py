"""``scout bench latency``: Lakibeam packet -> ObstacleState -> DriveCommand -> bytes on the Arduino pty,
live, under full load; and the event loop's stall.

The rig is the rover demo profile (``runtime/sim/profiles/rover.toml``: its obstacles, decision, motor
link and mapping tasks) with a Lakibeam1 at 10 Hz / 0.25°, the Arduino firmware on a pty, and a Mid-360
at full rate (200 000 points/s and 200 Hz IMU) added, plus a mapping session. Two ways to run the
device twins (``--twins``):

* ``process`` (default): the twins in a child process of their own (:mod:`runtime.bench._twins`), and
  here the runtime with the *real* ``lakibeam``, ``livox`` and ``arduino`` drivers against their
  loopback sockets and pty, as on the robot, where the sensors' work is not on the board;
* ``inprocess``: the demo's emulator device types (``lakibeam-emulator``, ``livox-emulator``,
  ``arduino-emulator``) on the runtime's own loop, exactly as ``scout demo`` runs them. Pessimistic: the
  Mid-360 twin ray-casts 200 000 points/s in Python on the same loop.

The rover drives its scripted route through the simulated building; :class:`PopupWorld` puts a panel
0.55 m in front of it for ``--on`` s of every ``--period`` s (someone stepping in front of the rover):
CRITICAL -> STOP, then CLEAR -> the ramp starts again. Walls met along the route change the level too.

What is timed, per command: the event is a DriveCommand whose line the motor link wrote, decided from an
ObstacleState whose level differs from the previous state's (a scan that changed the picture). Its
latency runs from the ``recv`` of that scan (the host receive time of the datagram that completed it,
i.e. the scan's last packet) to the moment ``os.write`` of the line on the pty returned. The motor link
object is instrumented in place (its ``policy.want`` and ``_write``); nothing in the runtime is changed.
``chain`` counts the commands decided when their scan arrived (the budgeted figure); ``ramp_deferred``
the few whose first ramp step from STOP rounded to 0 PWM on arrival, so the line changed only at the
decision's next 50 ms tick (by design; reported, not budgeted). Ramp steps and heartbeats are not events.

The loop stall is the lateness of a 50 ms timer (:class:`runtime.bench._common.LagProbe`, the method of
:class:`runtime.loop.StallProbe`) over the measured window; ``loop_stall_excluding_cpu_wait_ms``
subtracts the time the loop's thread waited for a CPU (run-queue delay from /proc), which on a machine
shared with other work is most of the tail; the budget is checked against the raw figure.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import collections
import logging
import math
import tempfile
import time
from pathlib import Path
from typing import Any, Awaitable, Callable, Deque, Dict, List, Optional, Tuple

from runtime.bench._common import (
    LagProbe,
    check,
    free_udp_port,
    machine,
    private_loopback,
    proc_memory,
    rover_real_config,
    rover_rig_config,
    rover_scenario,
    summary_ms,
    verdict,
)
from runtime.bench._viewer import MODES as VIEWER_MODES
from runtime.commands.common import nonneg_float, positive_float

NAME = "latency"
BUDGET = "Lakibeam scan's last packet -> drive command written to the Arduino pty p99 <= 20 ms; loop stall p99 <= 10 ms (Mid-360 at full rate)"
EXPLICIT_ONLY = True  # a minute of the whole runtime under full load: only when asked for by name

LATENCY_BUDGET_MS = 20.0
STALL_BUDGET_MS = 10.0

log = logging.getLogger("scout.bench.latency")


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=60.0, help="measured time after the warm-up (default 60 s)")
    p.add_argument("--warmup", type=nonneg_float, default=5.0, help="seconds after all devices connect before measuring")
    p.add_argument("--period", type=positive_float, default=1.2, help="pop-up obstacle period (s)")
    p.add_argument("--on", type=nonneg_float, default=0.6, help="pop-up obstacle present this long per period (s)")
    p.add_argument("--no-mid360", action="store_true", help="without the Mid-360 twin (its load is the point)")
    p.add_argument("--no-mapping", action="store_true", help="without a mapping session")
    p.add_argument("--lio", nargs="?", const="thread", default="", choices=("thread", "process"),
                   help="with the 3D odometry task on the Mid-360 (the rover profile's [lio]; process twins "
                        "only), its registration on a worker thread (default) or in a child process")
    p.add_argument("--loop", default="auto", choices=("auto", "uvloop", "asyncio"), help="event loop")
    p.add_argument(
        "--twins",
        default="process",
        choices=("process", "inprocess"),
        help="process: the device twins in a child process, the runtime with the real drivers (as on the "
        "robot; default); inprocess: the demo's emulator device types on the runtime's own loop (pessimistic)",
    )
    p.add_argument(
        "--viewer",
        default="none",
        choices=("none",) + VIEWER_MODES,
        help="serve the live view ([viz] foxglove on 127.0.0.1, a free port) with a Foxglove client in its own "
        "process subscribed to every channel for the whole run: reading (it reads everything) or stalled (it "
        "subscribes, then stops reading: the server's backlog bound protects the loop); needs scout[foxglove]",
    )


class ChainEvent:
    """One timed command: when its line was written, from which scan, what it did."""

    __slots__ = ("t_write", "scan_recv", "action", "speed", "level", "prev_level", "immediate")

    def __init__(
        self, t_write: float, scan_recv: float, action: str, speed: int, level: str, prev_level: str, immediate: bool
    ) -> None:
        self.t_write = t_write
        self.scan_recv = scan_recv
        self.action = action
        self.speed = speed
        self.level = level
        self.prev_level = prev_level
        #: decided when its ObstacleState arrived (True), or at a later timer tick of the decision's
        #: ramp (False: the first ramp step from STOP rounded to 0 PWM on arrival)
        self.immediate = immediate

    @property
    def latency(self) -> float:
        return self.t_write - self.scan_recv


class RoverRig:
    """The whole runtime with the twins in this process, instrumented for the chain latency.

    ``await rig.run(body)`` builds and runs the App, waits for every device, instruments the motor
    link, starts the probes (and a mapping session), awaits ``body(rig)``, then stops the App.
    ``take_events()`` / ``lag.take()`` / ``take_queues()`` return what was measured since the last
    call, so the soak can cut the run into minutes.
    """

    def __init__(
        self,
        tmp: Path,
        mid360: bool = True,
        mapping: bool = True,
        loop: str = "auto",
        period: float = 1.2,
        on: float = 0.6,
        seed: int = 0,
        twins: str = "process",
        halts: int = 0,
        viewer: str = "none",
        lio: str = "",
    ) -> None:
        if twins not in ("process", "inprocess"):
            raise ValueError(f"twins: {twins!r} (process or inprocess)")
        if viewer not in ("none",) + VIEWER_MODES:
            raise ValueError(f"viewer: {viewer!r} (none, {', '.join(VIEWER_MODES)})")
        #: "none", or a Foxglove client of the live view for the whole run (:mod:`runtime.bench._viewer`)
        self.viewer_mode = viewer
        self.viewer: Any = None
        self.viewer_stats: Dict[str, Any] = {}
        self.tmp = tmp
        self.twins_mode = twins
        self.mid360 = mid360
        self.loop_kind = loop
        self.mapping = mapping
        self.lio = lio
        self.period = period
        self.on = on
        #: > 0: world-fixed obstacles per lap that the scripted rover halts for, instead of the pop-up
        self.halts = halts
        self.seed = seed
        self.cfg: Any = None
        self.sc: Any = None
        self.twins: Any = None
        self.twins_stats: Dict[str, Any] = {}
        if twins == "inprocess":
            self.cfg = rover_rig_config(tmp, mid360=mid360, mapping=mapping, loop=loop)
            self.sc = rover_scenario(period, on, seed=seed, halts=halts)
        self.app: Any = None
        self.lag = LagProbe(0.05)
        self.events: List[ChainEvent] = []
        self.problems: List[str] = []
        self.unmatched = 0
        self.connected_at = math.nan
        self._obs_sub: Any = None
        self._drive_sub: Any = None
        self._first_cmd: "collections.OrderedDict[float, Any]" = collections.OrderedDict()
        self._timed: "collections.OrderedDict[float, None]" = collections.OrderedDict()
        self._obs: "collections.OrderedDict[float, Tuple[float, str, str]]" = collections.OrderedDict()
        self._prev_level = "?"
        self._pending: Deque[Any] = collections.deque(maxlen=4)
        self._queue_max: Dict[str, int] = {}
        self._tasks: List[asyncio.Task] = []

    # -- instrumentation ----------------------------------------------------------------------------
    def _drain_obstacles(self) -> None:
        sub = self._obs_sub
        if sub is None:
            return
        for o in sub.drain():
            self._obs[o.stamp] = (o.recv, o.level, self._prev_level)
            self._prev_level = o.level
        while len(self._obs) > 256:
            self._obs.popitem(last=False)
        dsub = self._drive_sub
        if dsub is not None:
            first = self._first_cmd
            for d in dsub.drain():
                if d.stamp not in first:
                    first[d.stamp] = d
            while len(first) > 256:
                first.popitem(last=False)

    def _instrument(self, link: Any) -> None:
        orig_want = link.policy.want
        orig_write = link._write
        pending = self._pending

        def want(*a: Any, **k: Any) -> List[bytes]:
            lines = orig_want(*a, **k)
            if lines:
                pending.append(link.last_drive)
            return lines

        def write(lines: List[bytes], now: float) -> None:
            before = link.counters.get("write_refused", 0)
            orig_write(lines, now)
            t = time.monotonic()
            if not pending:
                return
            d = pending.pop()
            pending.clear()
            if d is None or link.counters.get("write_refused", 0) != before:
                return
            if not any(ln[:1] in (b"F", b"B") or ln.startswith(b"STOP") for ln in lines):
                return
            self._on_written(t, d)

        link.policy.want = want
        link._write = write

    def _on_written(self, t: float, d: Any) -> None:
        self._drain_obstacles()
        o = self._obs.get(d.stamp)
        if o is None:
            self.unmatched += 1
            return
        recv, level, prev = o
        if level == prev or d.stamp in self._timed:
            return  # not a change of the picture (a ramp step, a timer decision), or already timed
        self._timed[d.stamp] = None
        while len(self._timed) > 256:
            self._timed.popitem(last=False)
        immediate = self._first_cmd.get(d.stamp) is d
        self.events.append(ChainEvent(t, recv, d.action, d.speed, level, prev, immediate))

    async def _sample_queues(self) -> None:
        """Every 0.1 s, the fill of every mailbox on the bus (the maximum per window is kept)."""
        while True:
            for tname, topic in self.app.bus.topics().items():
                for sub in topic.subscribers:
                    key = f"{tname}->{sub.name}"
                    n = len(sub)
                    if n > self._queue_max.get(key, -1):
                        self._queue_max[key] = n
            self._drain_obstacles()
            await asyncio.sleep(0.1)

    # -- windows --------------------------------------------------------------------------------------
    def take_events(self) -> List[ChainEvent]:
        out, self.events = self.events, []
        return out

    def take_queues(self) -> Dict[str, int]:
        out, self._queue_max = self._queue_max, {}
        return out

    def drop_counters(self) -> Dict[str, int]:
        """Cumulative drop counts: every bus mailbox's, and the sensors' own loss counters."""
        out: Dict[str, int] = {}
        for tname, topic in self.app.bus.topics().items():
            for sub in topic.subscribers:
                out[f"bus:{tname}->{sub.name}"] = sub.dropped
        for name, ctx in self.app.devices.items():
            c = ctx.health.counters
            for k, v in c.items():
                if isinstance(v, int) and any(w in k for w in ("drop", "lost", "missing_packets", "rejected", "overflow")):
                    out[f"{name}:{k}"] = v
        return out

    # -- running --------------------------------------------------------------------------------------
    async def _wait_connected(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(c.health.state == "connected" for c in self.app.devices.values()):
                return
            await asyncio.sleep(0.05)
        late = {n: (c.health.state, c.health.detail) for n, c in self.app.devices.items() if c.health.state != "connected"}
        raise RuntimeError(f"devices not connected after {timeout:.0f} s: {late}")

    async def _motor_link(self, timeout: float) -> Any:
        from runtime.devices.arduino.link import link_for

        ctx = self.app.devices["motor"]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            link = link_for(ctx)
            if link is not None:
                return link
            await asyncio.sleep(0.01)
        raise RuntimeError("the motor link never started")

    async def _start_viewer(self, timeout: float) -> None:
        """The live view's port once its server listens, then the viewer process against it."""
        from runtime.bench._viewer import Viewer

        deadline = time.monotonic() + timeout
        while True:
            st = self.app.status_providers.get("viz")
            port = st()["port"] if st is not None else 0
            if port:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"the live view did not start within {timeout:.0f} s (the log says why)")
            await asyncio.sleep(0.05)
        self.viewer = await Viewer.spawn(port, self.viewer_mode, str(self.tmp), host=self.cfg.viz.host)

    async def viewer_served(self, topics: Tuple[str, ...], timeout: float) -> Dict[str, int]:
        """Wait until the viewer has received at least one message on each of ``topics``."""
        deadline = time.monotonic() + timeout
        while True:
            got = self.viewer.received()
            if all(got.get(t, 0) > 0 for t in topics):
                return got
            if time.monotonic() > deadline:
                raise RuntimeError(f"the viewer got nothing on some of {topics} within {timeout:.0f} s: {got}")
            await asyncio.sleep(0.1)

    def appearances(self) -> Optional[int]:
        """Pop-up obstacles so far (in-process twins only; the twins process reports it at the end)."""
        return getattr(self.sc.world, "appearances", None) if self.sc is not None else None

    async def _start_twins(self) -> None:
        from runtime.bench._twins import Twins

        self.twins = await Twins.spawn(
            str(self.tmp),
            motion="rover",
            arduino=True,
            lakibeam=f"{private_loopback(1)}:{free_udp_port()}",
            livox=private_loopback(2) if self.mid360 else "",
            popup="" if self.halts else f"{self.period},{self.on}",
            halts=self.halts,
            seed=self.seed,
        )
        self.cfg = rover_real_config(self.tmp, self.twins.endpoints, mapping=self.mapping, loop=self.loop_kind,
                                     lio=self.lio)

    async def run(self, body: Callable[["RoverRig"], Awaitable[None]]) -> int:
        if self.twins_mode == "process":
            await self._start_twins()
        try:
            return await self._run(body)
        finally:
            if self.twins is not None:
                self.twins_stats = await self.twins.stop()

    async def _run(self, body: Callable[["RoverRig"], Awaitable[None]]) -> int:
        from runtime.app import App

        if self.viewer_mode != "none":
            self.cfg = with_live_view(self.cfg)
        self.app = app = App(self.cfg)
        if self.sc is not None:
            app.sim = self.sc
        done: "asyncio.Future[None]" = asyncio.get_running_loop().create_future()

        async def script() -> None:
            try:
                link = await self._motor_link(10.0)
                self._instrument(link)
                self._obs_sub = app.bus.subscribe("obstacles", "bench-latency", depth=1024, policy="all")
                self._drive_sub = app.bus.subscribe("drive", "bench-latency", depth=1024, policy="all")
                await self._wait_connected(30.0)
                self.connected_at = time.monotonic()
                if self.viewer_mode != "none":
                    await self._start_viewer(30.0)
                if self.mapping and "map.start" in app.control.handlers:
                    await app.control.call("map.start", {})
                self._tasks = [asyncio.ensure_future(self.lag.run()), asyncio.ensure_future(self._sample_queues())]
                await body(self)
            except Exception as e:  # noqa: BLE001 - report, never hang the benchmark
                self.problems.append(f"{type(e).__name__}: {e}")
            finally:
                for t in self._tasks:
                    t.cancel()
                await asyncio.gather(*self._tasks, return_exceptions=True)
                if self.viewer is not None:
                    self.viewer_stats = await self.viewer.stop()
                if self.mapping and "map.discard" in app.control.handlers:
                    try:
                        await app.control.call("map.discard", {})
                    except Exception as e:  # noqa: BLE001
                        self.problems.append(f"map.discard: {e}")
                app.request_stop("benchmark finished")
                done.set_result(None)

        def ready() -> None:
            asyncio.ensure_future(script())

        if self.sc is not None:
            self.sc.t0 = time.monotonic()
            self.sc.world.t0 = self.sc.t0
        rc = await app.run(ready=ready)
        await done
        return rc

    def in_service(self) -> Dict[str, Any]:
        """The runtime's own latency windows, for the split of the chain."""
        st = self.app.status()
        lidar = st.get("lakibeam:lidar") or {}
        return {
            "scan_assembly_ms (last packet received -> scan published)": lidar.get("latency_ms"),
            "decision_ms (scan received -> STOP published)": (st.get("drive") or {}).get("obstacle_stop_latency_ms"),
            "motor_link_ms (DriveCommand -> line written)": (st.get("motor.motor") or {}).get("command_latency_ms"),
            "loop": st.get("loop"),
            "devices": {n: {"state": d.get("state"), "rate_hz": d.get("rate_hz")} for n, d in (st.get("devices") or {}).items()},
            "decision_counters": (st.get("drive") or {}).get("counters"),
            "tasks": {n: t.get("state") for n, t in (st.get("tasks") or {}).items()},
        }


def with_live_view(cfg: Any) -> Any:
    """``cfg`` with the live view on (``[viz] foxglove``), on 127.0.0.1 and any free port."""
    import msgspec

    return msgspec.structs.replace(cfg, viz=msgspec.structs.replace(cfg.viz, foxglove=True, host="127.0.0.1", port=0))


def event_summary(events: List[ChainEvent]) -> Dict[str, Any]:
    """``chain``: commands decided on their scan's arrival (the budgeted figure), split into STOPs and
    moves; ``ramp_deferred``: commands that changed only at the decision's next ramp tick (by design,
    reported for completeness)."""
    now = [e for e in events if e.immediate]
    return {
        "chain": summary_ms([e.latency for e in now]),
        "chain_to_stop": summary_ms([e.latency for e in now if e.action == "stop"]),
        "chain_to_move": summary_ms([e.latency for e in now if e.action != "stop"]),
        "ramp_deferred": summary_ms([e.latency for e in events if not e.immediate]),
    }


#: what a reading viewer must have received before the measured window opens (the Lakibeam's chain)
SERVED_TOPICS = ("/scan", "/drive")


async def measure(tmp: Path, args: argparse.Namespace) -> Dict[str, Any]:
    viewer = getattr(args, "viewer", "none")
    if viewer != "none":
        from runtime.bench import _viewer

        _viewer.require()  # the one line naming the extra, before anything starts
    rig = RoverRig(
        tmp,
        mid360=not getattr(args, "no_mid360", False),
        mapping=not getattr(args, "no_mapping", False),
        loop=getattr(args, "loop", "auto"),
        period=getattr(args, "period", 1.2),
        on=getattr(args, "on", 0.6),
        twins=getattr(args, "twins", "process"),
        viewer=viewer,
        lio=getattr(args, "lio", "") or "",
    )
    seconds = float(getattr(args, "seconds", 60.0))
    warmup = float(getattr(args, "warmup", 5.0))
    out: Dict[str, Any] = {}

    async def body(r: RoverRig) -> None:
        await asyncio.sleep(warmup)
        if r.viewer is not None and r.viewer.mode == "reading":
            await r.viewer_served(SERVED_TOPICS, 30.0)  # measure with a viewer that is being served
        seen0 = r.viewer.received() if r.viewer is not None else {}
        r.take_events()
        r.lag.take()
        r.take_queues()
        drops0 = r.drop_counters()
        pops0 = r.appearances()
        t0 = time.monotonic()
        await asyncio.sleep(seconds)
        out["measured_s"] = round(time.monotonic() - t0, 2)
        events = r.take_events()
        lag_samples = r.lag.take()
        drops1 = r.drop_counters()
        out["events"] = len(events)
        pops1 = r.appearances()
        out["obstacle_appearances"] = None if pops0 is None or pops1 is None else pops1 - pops0
        out["latency_ms"] = event_summary(events)
        out["loop_stall_ms"] = summary_ms(LagProbe.lags(lag_samples))
        out["loop_stall_excluding_cpu_wait_ms"] = summary_ms(LagProbe.own_lags(lag_samples))
        out["cpu_wait_share"] = round(sum(s[2] for s in lag_samples) / max(out["measured_s"], 1e-9), 3)
        out["max_queued"] = {k: v for k, v in sorted(r.take_queues().items()) if v > 1}
        out["drops"] = {k: v - drops0.get(k, 0) for k, v in drops1.items() if v - drops0.get(k, 0)}
        out["unmatched_writes"] = r.unmatched
        out["rss_mb"] = round(proc_memory().get("rss_mb", math.nan), 1)
        out["in_service"] = r.in_service()
        if r.viewer is not None:
            seen1 = r.viewer.received()
            out["viewer_received_in_window"] = {t: n - seen0.get(t, 0) for t, n in sorted(seen1.items())}
            out["live_view"] = r.app.status().get("viz")

    rc = await rig.run(body)
    if rig.problems:
        raise RuntimeError("; ".join(rig.problems))
    return _result(args, rig, rc, out, viewer)


def _result(args: argparse.Namespace, rig: RoverRig, rc: int, out: Dict[str, Any], viewer: str) -> Dict[str, Any]:
    """The benchmark's figures: the window's measurements with the verdicts and the rig described."""
    lat = (out.get("latency_ms") or {}).get("chain", {}).get("p99")
    stall = (out.get("loop_stall_ms") or {}).get("p99")
    res: Dict[str, Any] = {
        "budget_latency_p99_ms": LATENCY_BUDGET_MS,
        "latency_p99_ms": lat,
        "latency_verdict": verdict(lat, LATENCY_BUDGET_MS),
        "budget_stall_p99_ms": STALL_BUDGET_MS,
        "stall_p99_ms": stall,
        "stall_verdict": verdict(stall, STALL_BUDGET_MS),
        "exit_code": rc,
        "rig": {
            "mid360": not getattr(args, "no_mid360", False),
            "mapping": not getattr(args, "no_mapping", False),
            "lio": getattr(args, "lio", "") or "off",
            "popup_period_s": getattr(args, "period", 1.2),
            "popup_on_s": getattr(args, "on", 0.6),
            "twins": "in this process, on the runtime's loop (pessimistic)" if rig.twins_mode == "inprocess"
            else "in a child process; the runtime runs the real lakibeam/livox/arduino drivers",
        },
    }
    res.update(out)
    res["viewer"] = viewer_figures(viewer, rig, out)
    if rig.twins_stats:
        res["twins_counters"] = rig.twins_stats
    res["machine"] = machine()
    return res


def viewer_figures(mode: str, rig: RoverRig, out: Dict[str, Any]) -> Dict[str, Any]:
    """The viewer's side of the run: its mode, what it received in the window and in all, and the
    live view's own counters (sent = handed to the server; the server drops for a stalled client)."""
    if mode == "none":
        return {"mode": "none"}
    st = rig.viewer_stats
    win = out.get("viewer_received_in_window") or {}
    return {
        "mode": mode,
        "process": "a child process (runtime.bench._viewer), so its parsing does not hold this loop's GIL",
        "received_in_window": win,
        "received_in_window_total": sum(win.values()),
        "received_total": st.get("received"),
        "bytes_total": st.get("bytes"),
        "closed": st.get("closed"),
        "live_view": out.get("live_view"),
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime import log as logsetup
    from runtime.loop import run as run_loop

    logsetup.setup("warning")
    with tempfile.TemporaryDirectory(prefix="scout-bench-latency-") as d:
        return run_loop(measure(Path(d), args), getattr(args, "loop", "auto"))  # type: ignore[arg-type]


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The two budgets, judged the same with or without a viewer; the viewer's rows are figures (INFO)."""
    v = fig.get("viewer") or {"mode": "none"}
    rows = [check("viewer (Foxglove client of the live view)", v["mode"])]
    if v["mode"] != "none":
        rows.append(check("messages received by the viewer (measured window)", v.get("received_in_window_total"),
                          "messages"))
    return rows + [
        check("last packet -> drive command on the pty, p99", fig.get("latency_p99_ms"), "ms", limit=LATENCY_BUDGET_MS),
        check("loop stall p99", fig.get("stall_p99_ms"), "ms", limit=STALL_BUDGET_MS),
    ]
