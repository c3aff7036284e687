"""The decision task: obstacle state -> DriveCommand on ``drive``, with the failsafe (issue 6).

It subscribes ``obstacles`` and publishes a DriveCommand on every obstacle state (so an obstacle that
enters the critical zone turns into STOP in the same loop pass) and on its own timer (``[decision]
tick``), which is what notices that nothing is arriving. STOP is commanded, whatever the mode, when:

* perception is stale: no ObstacleState whose data arrived (``recv``) within ``stale_after`` — the
  timer sleeps exactly until that deadline, so the STOP is written at ``stale_after`` after the last
  perception, not a tick later;
* the state is CRITICAL (the policy table, whose CRITICAL entry must be STOP);
* the loop stalled for longer than ``stall_limit`` (``app.stall``);
* a supervised task of the safety chain is marked failed (``app.supervisor.failed(chain_only=True)``);
* the process is stopping (its ``on_shutdown`` publishes STOP and latches).

Each DriveCommand's ``stamp`` is the stamp of the perception it was decided from (``-inf`` when there
has been none), so the motor link can refuse to keep the rover moving on old data even if this task
kept running; ``recv`` is when the decision was made.

Control commands (``scout drive ...``): ``drive.stop`` (hold STOP until resume), ``drive.resume``
(back to the policy), ``drive.forward`` / ``drive.backward`` with ``{"speed": N}`` (manual, still
capped by the policy and stopped by every failsafe), ``drive.status``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import time
import weakref
from typing import TYPE_CHECKING, Any, Dict, List, Optional

from algos.decision import Action, DriveDecision, Policy, Ramp
from runtime.control import CommandError
from runtime.messages import DriveCommand, ObstacleState
from runtime.settings.convert import to_params
from runtime.stats import Window
from runtime.supervisor import ORDER_MOTOR, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App
    from runtime.settings.decision import DecisionSettings

log = logging.getLogger("scout.decision")

#: Device types that consume ``drive``: the safety chain is built only when one is configured.

_STATES: "weakref.WeakKeyDictionary[Any, DecisionState]" = weakref.WeakKeyDictionary()


def _reason_key(reason: str) -> str:
    """A reason without its numbers, for counting: 'loop stall 450 ms' -> 'loop stall'."""
    return re.sub(r"\s+", " ", re.sub(r"\([^)]*\)|[-+]?\d+(\.\d+)?\s*m?s\b", "", reason)).strip(" :;")


def state_for(app: "App") -> Optional["DecisionState"]:
    return _STATES.get(app)


def drive_decision(c: "DecisionSettings") -> DriveDecision:
    """The decision core of a ``[decision]`` section (policy, ramp, limits, start mode)."""
    policy = Policy.from_strings({"CRITICAL": c.critical, "MODERATE": c.moderate, "FRIENDLY": c.friendly, "CLEAR": c.clear})
    ramp = to_params(c, Ramp, names={"accel": "accel_limit", "decel": "decel_limit"})
    return to_params(
        c,
        DriveDecision,
        names={"max_manual_speed": "manual_max_speed"},
        policy=policy,
        ramp=ramp,
        mode="hold" if c.start_mode == "hold" else "auto",
    )


class DecisionState:
    """Everything the task keeps across restarts (mode survives a crash; the ramp restarts at 0)."""

    def __init__(self, app: "App") -> None:
        c = app.cfg.decision
        self.app = app
        self.cfg = c
        self.core = drive_decision(c)
        self.last_obs: Optional[ObstacleState] = None
        self.last_cmd: Optional[DriveCommand] = None
        self.last_update = app.clock()
        #: When the travel direction last changed: obstacle states whose data is older than this were
        #: classified for the other sector and do not count.
        self.direction_since = -math.inf
        self.shutting_down = False
        self.failsafe: List[str] = []
        self.counters: Dict[str, int] = {"published": 0, "changes": 0, "failsafe_stops": 0}
        self.stop_reasons: Dict[str, int] = {}
        #: For STOPs caused by an obstacle: scan data arrival (ObstacleState.recv) -> STOP published.
        self.obstacle_stop_latency = Window(512)

    def direction(self) -> str:
        """The direction the rover travels (its obstacle sector): forward unless backing up."""
        return self.core.direction()

    # -- the decision -----------------------------------------------------------------------------
    def failsafe_reasons(self, now: float) -> List[str]:
        out: List[str] = []
        app = self.app
        if self.shutting_down or app.stopping.is_set():
            out.append("shutting down")
        obs = self.last_obs
        if obs is None:
            out.append("perception stale (no obstacle state yet)")
        elif now - obs.recv > self.cfg.stale_after:
            out.append(f"perception stale ({(now - obs.recv) * 1e3:.0f} ms)")
        elif obs.recv < self.direction_since:
            out.append("waiting for perception of the new travel direction")
        stall = max(app.stall.current, app.stall.stalled_for())
        if stall > self.cfg.stall_limit:
            out.append(f"loop stall {stall * 1e3:.0f} ms")
        failed = app.supervisor.failed(chain_only=True)
        if failed:
            out.append("chain task failed: " + ", ".join(failed))
        return out

    def decide(self, now: float) -> DriveCommand:
        reasons = self.failsafe_reasons(now)
        self.failsafe = reasons
        dt = min(max(0.0, now - self.last_update), 0.25)
        self.last_update = now
        obs = self.last_obs
        level = obs.level if obs is not None else None
        d = self.core.update(level, reasons, dt)
        a = d.command
        stamp = obs.stamp if obs is not None else -math.inf
        cmd = DriveCommand(stamp=stamp, recv=now, action=a.action, speed=a.speed, reason=d.reason)  # type: ignore[arg-type]
        prev = self.last_cmd
        if prev is None or (prev.action, prev.speed) != (cmd.action, cmd.speed):
            self.counters["changes"] += 1
            if cmd.action == "stop" and (prev is None or prev.action != "stop"):
                if reasons:
                    self.counters["failsafe_stops"] += 1
                key = _reason_key(reasons[0] if reasons else d.reason)
                self.stop_reasons[key] = self.stop_reasons.get(key, 0) + 1
                if not reasons and obs is not None and obs.level == "CRITICAL":
                    self.obstacle_stop_latency.add(now - obs.recv)
                log.info("STOP: %s", d.reason)
        self.last_cmd = cmd
        return cmd

    def publish(self, now: float) -> DriveCommand:
        cmd = self.decide(now)
        self.app.bus.publish("drive", cmd)
        self.counters["published"] += 1
        return cmd

    def set_direction_change(self, before: str, now: float) -> None:
        if self.core.direction() != before:
            self.direction_since = now

    # -- status ---------------------------------------------------------------------------------------
    def snapshot(self) -> Dict[str, Any]:
        now = self.app.clock()
        obs = self.last_obs
        c = self.last_cmd
        return {
            "mode": self.core.mode,
            "manual_speed": self.core.manual_speed,
            "direction": self.core.direction(),
            "command": None if c is None else str(Action(c.action, c.speed)),
            "reason": None if c is None else c.reason,
            "failsafe": list(self.failsafe),
            "level": None if obs is None else obs.level,
            "perception_age_s": None if obs is None else round(now - obs.recv, 3),
            "ramp": round(self.core.ramp.value, 1),
            "counters": dict(self.counters),
            "stop_reasons": dict(self.stop_reasons),
            "obstacle_stop_latency_ms": self.obstacle_stop_latency.summary(1e3),
        }

    def summary(self) -> str:
        c = self.last_cmd
        if c is None:
            return ""
        s = f"drive {Action(c.action, c.speed)} ({self.core.mode})"
        if self.failsafe:
            s += " FAILSAFE"
        return s


async def _run(st: DecisionState, state: TaskState) -> None:
    app = st.app
    sub = app.bus.subscribe("obstacles", "decision", depth=app.cfg.bus.sensor_depth, policy="latest")
    st.core.ramp.stop()
    st.last_update = app.clock()
    tick = st.cfg.tick
    getter: Optional[asyncio.Future] = None
    next_tick = app.clock()
    try:
        while True:
            now = app.clock()
            if now >= next_tick:
                t0 = time.perf_counter()
                st.publish(now)
                state.step(time.perf_counter() - t0)
                next_tick = now + tick
            deadline = next_tick
            if st.last_obs is not None:
                # Wake exactly when the perception turns stale, so STOP is not a tick late.
                stale_at = st.last_obs.recv + st.cfg.stale_after + 1e-4
                if stale_at > now:
                    deadline = min(deadline, stale_at)
            if getter is None:
                getter = asyncio.ensure_future(sub.get())
            done, _ = await asyncio.wait({getter}, timeout=max(0.0, deadline - app.clock()))
            if getter in done:
                msg = getter.result()
                getter = None
                for newer in sub.drain():
                    msg = newer
                t0 = time.perf_counter()
                st.last_obs = msg
                st.publish(app.clock())
                state.step(time.perf_counter() - t0)
            elif st.last_obs is not None and app.clock() >= st.last_obs.recv + st.cfg.stale_after:
                if st.last_cmd is not None and st.last_cmd.action != "stop":
                    st.publish(app.clock())
    finally:
        if getter is not None:
            getter.cancel()
        sub.close()


async def _on_shutdown(st: DecisionState) -> None:
    st.shutting_down = True
    st.publish(st.app.clock())


def build(app: "App") -> List[TaskSpec]:
    if not app.cfg.decision.enabled or not app.cfg.motor_devices():
        return []
    st = DecisionState(app)
    _STATES[app] = st
    app.drive = st  # the obstacle classifier asks which sector to watch
    app.status_providers["drive"] = st.snapshot
    app.summary_providers["drive"] = st.summary

    def _mode_result() -> Dict[str, Any]:
        return {"mode": st.core.mode, "manual_speed": st.core.manual_speed, "failsafe": list(st.failsafe)}

    async def cmd_stop(args: Dict[str, Any]) -> Dict[str, Any]:
        before = st.core.direction()
        st.core.hold()
        st.set_direction_change(before, app.clock())
        st.publish(app.clock())
        log.info("drive held by control command")
        return _mode_result()

    async def cmd_resume(args: Dict[str, Any]) -> Dict[str, Any]:
        before = st.core.direction()
        st.core.resume()
        st.set_direction_change(before, app.clock())
        st.publish(app.clock())
        log.info("drive resumed (policy)")
        return _mode_result()

    def _manual(direction: str) -> Any:
        async def handler(args: Dict[str, Any]) -> Dict[str, Any]:
            speed = args.get("speed")
            if isinstance(speed, float) and speed.is_integer():
                speed = int(speed)
            if not isinstance(speed, int) or isinstance(speed, bool):
                raise CommandError(f'drive.{direction} needs {{"speed": N}} with an integer N in 0..255')
            before = st.core.direction()
            try:
                st.core.manual(direction, speed)
            except ValueError as e:
                raise CommandError(str(e)) from None
            st.set_direction_change(before, app.clock())
            st.publish(app.clock())
            log.info("drive manual %s %d", direction, speed)
            return _mode_result()

        return handler

    async def cmd_status(args: Dict[str, Any]) -> Dict[str, Any]:
        return st.snapshot()

    app.control.register("drive.stop", cmd_stop)
    app.control.register("drive.resume", cmd_resume)
    app.control.register("drive.forward", _manual("forward"))
    app.control.register("drive.backward", _manual("backward"))
    app.control.register("drive.status", cmd_status)
    return [
        TaskSpec(
            "decision",
            lambda state: _run(st, state),
            order=ORDER_MOTOR,
            on_shutdown=lambda: _on_shutdown(st),
            critical=True,
            chain=True,
        )
    ]
