"""The Arduino motor link as a Scout device: ``arduino`` (a real port) and ``arduino-emulator``.

The link subscribes ``drive`` (DriveCommand from the decision task) and turns it into lines on the
serial port through :class:`drivers.arduino.LinkPolicy`, which owns every rule about *what* is written
(STOP first after connect, ready only after a banner or a heartbeat reply, commands only on change,
heartbeats otherwise). This module decides *whether the process is fit to keep the rover moving*
(``alive``) and moves the bytes:

``alive`` is true only while all of these hold, checked at every write:

* the loop is live: the stall probe reports no stall beyond ``[motor] stall_limit`` (a blocked loop
  writes nothing at all, which is the point: the firmware's 1000 ms watchdog then stops the motor);
* the decision is live: the newest DriveCommand arrived within ``[motor] drive_timeout``;
* perception is fresh: that command's ``stamp`` (the time of the perception it was decided from) is
  within ``[motor] perception_timeout``;
* no supervised task of the safety chain is marked failed, the process is not stopping, and
  ``[motor] enabled`` is true.

When ``alive`` turns false the policy writes STOP once and then withholds heartbeats.

Shutdown: the device is in shutdown group 0 (:data:`runtime.supervisor.ORDER_MOTOR`), so its
``shutdown(ctx)`` runs before anything else stops: it latches the policy (only STOP from then on),
writes STOP, waits until the kernel has taken it and, briefly, for the firmware's acknowledgement.
Last resorts: if the link's coroutine dies from an exception, STOP is written synchronously to the fd
before the port closes; an ``atexit`` hook does the same for every open link if the interpreter exits
some other way. ``kill -9`` and hangs are left to the firmware watchdog (nothing can run then).
"""

from __future__ import annotations

import asyncio
import atexit
import logging
import math
import sys
import time
import weakref
from typing import Any, Dict, List, Optional

from drivers import arduino as codec
from drivers.serial_link import SerialLink
from runtime.aio import wait_event
from runtime.devices.base import DeviceContext
from runtime.messages import DriveCommand
from runtime.stats import Window

from .config import ArduinoConfig

log = logging.getLogger("scout.motor")

# -- process-wide last resort ------------------------------------------------------------------------

_LIVE: "weakref.WeakSet[MotorLink]" = weakref.WeakSet()


def _atexit_stop() -> None:
    """Interpreter exit with links still open (an exception escaped the loop, sys.exit elsewhere):
    write STOP straight to each fd."""
    for link in list(_LIVE):
        link.last_resort("interpreter exit")


atexit.register(_atexit_stop)


class MotorLink:
    """One Arduino link: serial transport + reply parser + policy + the alive gate."""

    def __init__(self, ctx: DeviceContext, port: Optional[str] = None) -> None:
        self.ctx = ctx
        self.cfg: ArduinoConfig = ctx.config  # type: ignore[assignment]
        self.app = ctx.app
        self.motor = ctx.app.cfg.motor
        self.port = port or self.cfg.port
        self.policy = codec.LinkPolicy(self.cfg.heartbeat_period, self.cfg.boot_wait)
        self.feed = feeder(ctx)
        self.parser = self.feed.parser
        self.serial = SerialLink(
            self.port,
            self.cfg.baud,
            self._on_data,
            on_connect=self._on_connect,
            on_lost=self._on_lost,
            backoff_initial=self.cfg.backoff_initial,
            backoff_max=self.cfg.backoff_max,
            name=ctx.name,
        )
        self.last_drive: Optional[DriveCommand] = None
        self.not_alive_reason = "no drive command yet"
        self.counters: Dict[str, int] = {"write_refused": 0, "reply_timeouts": 0, "last_resort_stops": 0}
        self.last_tx: List[tuple] = []  # (time, line) ring for status/debugging
        #: DriveCommand published -> its line handed to the kernel, for commands that changed the line.
        self.command_latency = Window(512)
        self._stop_acked: Optional[asyncio.Event] = None
        self._waiter: Optional[asyncio.Future] = None
        self._connected_since = math.inf
        _LIVE.add(self)

    # -- alive gate ---------------------------------------------------------------------------------
    def alive(self, now: float) -> bool:
        why = self._why_not_alive(now)
        self.not_alive_reason = why
        return not why

    def _why_not_alive(self, now: float) -> str:
        if not self.motor.enabled:
            return "motor disabled in config"
        if self.app.stopping.is_set():
            return "shutting down"
        stall = max(self.app.stall.current, self.app.stall.stalled_for())
        if stall > self.motor.stall_limit:
            return f"loop stalled {stall * 1e3:.0f} ms"
        d = self.last_drive
        if d is None:
            return "no drive command yet"
        if now - d.recv > self.motor.drive_timeout:
            return f"drive commands stale ({now - d.recv:.2f} s)"
        if now - d.stamp > self.motor.perception_timeout:
            return "perception stale" if math.isfinite(d.stamp) else "no perception yet"
        failed = self.app.supervisor.failed(chain_only=True)
        failed = [f for f in failed if f != f"device:{self.ctx.name}"]
        if failed:
            return "chain task failed: " + ", ".join(failed)
        return ""

    # -- serial callbacks -----------------------------------------------------------------------------
    def _on_connect(self) -> None:
        now = time.monotonic()
        self.parser.reset()
        self._connected_since = now
        self.ctx.health.connected(self.port)
        self._write(self.policy.connect(now), now)
        self._kick()

    def _on_lost(self, reason: str) -> None:
        self.policy.disconnect()
        self.parser.reset()
        self._connected_since = math.inf
        self.ctx.health.lost(reason)

    def _on_data(self, data: bytes, recv: float) -> None:
        evs = self.feed(data, recv, "")
        if not evs:
            return
        out: List[bytes] = []
        for ev in evs:
            was_ready = self.policy.ready
            out += self.policy.on_event(ev, recv)
            if isinstance(ev, codec.WatchdogStop):
                self.ctx.log.warning("Arduino reports %r: %s", ev.text, self.policy.last_fault)
                self.ctx.health.detail = f"{self.port}; fault: {self.policy.last_fault}"
            elif isinstance(ev, codec.BootBanner):
                self.ctx.log.info("Arduino booted: %r", ev.text)
            elif isinstance(ev, codec.ModeReport) and ev.mode == "rc":
                if not ev.ignored or self.policy.counts.get("ModeReport", 0) <= 1:
                    self.ctx.log.warning("Arduino is in RC mode (channel 5): serial commands are ignored")
            elif isinstance(ev, codec.CommandAck) and ev.op == "STOP" and self._stop_acked is not None:
                self._stop_acked.set()
            if self.policy.ready and not was_ready:
                self.ctx.log.info("motor link ready (%s)", type(ev).__name__)
        # A reply may owe lines (STOP after a banner) or make a wanted command allowed (now ready).
        now = time.monotonic()
        out += self.policy.poll(now, self.alive(now)) if self.policy.ready else []
        self._write(out, now)
        self._kick()

    # -- writing --------------------------------------------------------------------------------------
    def _write(self, lines: List[bytes], now: float) -> None:
        for line in lines:
            if not self.serial.write(line):
                self.counters["write_refused"] += 1
            self.last_tx.append((round(now, 4), line.decode("ascii").strip()))
        if len(self.last_tx) > 16:
            del self.last_tx[:-16]

    def _kick(self) -> None:
        """Wake the timer now (a reply or a command may have changed what is owed)."""
        w = self._waiter
        if w is not None:
            _resolve(w)

    def last_resort(self, why: str) -> bool:
        """Synchronous STOP to the fd (exception / exit paths). Safe to call more than once."""
        self.policy.shut = True
        if not self.serial.connected:
            return False
        ok = self.serial.write_sync(codec.encode(codec.STOP))
        self.counters["last_resort_stops"] += 1
        try:
            log.warning("motor link %s: STOP written synchronously (%s)", self.ctx.name, why)
        except Exception:  # noqa: BLE001 - logging may be torn down at exit
            pass
        return ok

    # -- the coroutines -------------------------------------------------------------------------------
    async def run(self) -> None:
        self._stop_acked = asyncio.Event()
        sub = self.app.bus.subscribe("drive", f"device:{self.ctx.name}", depth=self.app.cfg.bus.sensor_depth)
        self.app.status_providers[f"motor.{self.ctx.name}"] = self.snapshot
        tasks = [
            asyncio.ensure_future(self.serial.run()),
            asyncio.ensure_future(self._consume(sub)),
            asyncio.ensure_future(self._timer()),
        ]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
            for t in done:
                t.result()  # re-raise the bug that ended it
            raise RuntimeError("motor link coroutine ended unexpectedly")
        except asyncio.CancelledError:
            if not self.policy.shut:
                self.last_resort("cancelled without shutdown")
            raise
        except BaseException:
            self.last_resort(f"exception: {sys.exc_info()[1]!r}")
            raise
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            sub.close()
            _LIVE.discard(self)

    async def _consume(self, sub: Any) -> None:
        while True:
            msg = await sub.get()
            for extra in sub.drain():
                msg = extra
            self.last_drive = msg
            now = time.monotonic()
            cmd = codec.command_for(msg.action, msg.speed)
            servos = codec.servo_commands(msg.servo1, msg.servo2)
            lines = self.policy.want(cmd, now, self.alive(now), servos)
            if lines:
                self._write(lines, now)
                self.command_latency.add(time.monotonic() - msg.recv)
            self._kick()

    async def _timer(self) -> None:
        """Heartbeats and the alive gate's own deadlines (stale drive/perception, stall)."""
        period = self.cfg.heartbeat_period
        check = min(0.05, period / 2.0)
        loop = asyncio.get_running_loop()
        while True:
            now = time.monotonic()
            self._write(self.policy.poll(now, self.alive(now)), now)
            self._reply_watch(now)
            self.ctx.health.set_counters(self._counters())
            wait = min(check, max(0.0, self.policy.next_deadline() - time.monotonic()))
            # A plain future + call_later rather than asyncio.wait_for, whose timeout path can turn a
            # concurrent cancellation into a TimeoutError (Python <= 3.11) and so never stop this loop.
            fut = self._waiter = loop.create_future()
            handle = loop.call_later(wait, _resolve, fut)
            try:
                await fut
            finally:
                handle.cancel()
                self._waiter = None

    def _reply_watch(self, now: float) -> None:
        """Writing but hearing nothing for ``reply_timeout``: the port is wedged; reopen it."""
        if not self.serial.connected or self.policy.withheld_since is not None:
            return
        since = max(self.policy.last_reply_at, self._connected_since + self.cfg.boot_wait)
        if now - since > self.cfg.reply_timeout and self.policy.last_write > since:
            self.counters["reply_timeouts"] += 1
            self.serial.reopen(reason=f"no reply for {now - since:.1f} s")

    async def shutdown(self) -> None:
        """Latch STOP, write it, wait for the kernel to take it and (briefly) for the ack."""
        now = time.monotonic()
        if self._stop_acked is not None:
            self._stop_acked.clear()
        lines = self.policy.shutdown(now)
        if not lines:
            log.warning("motor link %s: not connected at shutdown; the firmware watchdog stops the motor", self.ctx.name)
            return
        self._write(lines, now)
        t = self.motor.stop_timeout
        if not await self.serial.drain(t):
            self.last_resort("STOP not drained at shutdown")
            return
        if self._stop_acked is not None and self.policy.ready:
            if await wait_event(self._stop_acked, t):
                self.ctx.log.info("STOP acknowledged by the Arduino at shutdown")
            else:
                self.ctx.log.warning("STOP written at shutdown but not acknowledged within %.1f s", t)

    # -- status ---------------------------------------------------------------------------------------
    def _counters(self) -> Dict[str, int]:
        out = dict(self.parser.counters())
        out.update({k: v for k, v in self.policy.counts.items() if isinstance(v, int)})
        out.update(self.counters)
        out["faults"] = self.policy.faults
        for k in ("connects", "disconnects", "open_failures", "write_overflows", "bytes_out"):
            out[f"serial_{k}"] = self.serial.counters.get(k, 0)
        return out

    def snapshot(self) -> Dict[str, Any]:
        now = time.monotonic()
        snap = self.policy.snapshot(now)
        snap["port"] = self.port
        snap["connected"] = self.serial.connected
        snap["alive"] = self.alive(now)
        snap["not_alive_reason"] = self.not_alive_reason
        d = self.last_drive
        snap["drive"] = None if d is None else {
            "action": d.action,
            "speed": d.speed,
            "reason": d.reason,
            "age_s": round(now - d.recv, 3),
        }
        snap["last_tx"] = list(self.last_tx[-8:])
        snap["command_latency_ms"] = self.command_latency.summary(1e3)
        snap["counters"] = self._counters()
        return snap


def _resolve(fut: "asyncio.Future[None]") -> None:
    if not fut.done():
        fut.set_result(None)


class ReplyFeeder:
    """The device's input path (recording/replay contract): raw tap, reply parser, health. Live and
    replay run the same code; only the live link acts on the events it returns."""

    def __init__(self, ctx: DeviceContext) -> None:
        self.ctx = ctx
        self.parser = codec.ReplyParser(getattr(ctx.config, "max_line", codec.DEFAULT_MAX_LINE))

    def __call__(self, data: bytes, recv: float, source: str = "") -> List[codec.Event]:
        self.ctx.raw(data, recv, source)
        evs = self.parser.feed(data, recv)
        if evs:
            self.ctx.health.seen(recv, len(evs))
        self.ctx.health.set_counters(self.parser.counters())
        return evs


def feeder(ctx: DeviceContext) -> ReplyFeeder:
    return ReplyFeeder(ctx)


_LINKS: "weakref.WeakKeyDictionary[Any, MotorLink]" = weakref.WeakKeyDictionary()

def link_for(ctx: DeviceContext) -> Optional[MotorLink]:
    return _LINKS.get(ctx)
