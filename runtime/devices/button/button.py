"""One button: classifier, actions (the mapping commands, in-process), feedback, supervision, and
the record/replay feeder.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

from drivers.button import InputEventDecoder, key_levels, parse_sysfs_value
from runtime.aio import wait_event
from runtime.control import CommandError
from runtime.devices.base import DeviceContext
from runtime.devices.contract import Feed
from runtime.messages import MappingEvent

from .config import ButtonConfig, EvdevButtonConfig, Pcf8574ButtonConfig, SysfsButtonConfig
from .gpio import SysfsGpio
from .press import Feedback, PressClassifier

log = logging.getLogger("scout.button")

# ---------------------------------------------------------------------------------------------
# The runner
# ---------------------------------------------------------------------------------------------


class Button:
    """One button device: classifier, actions, feedback, and the level source of its type."""

    def __init__(self, ctx: DeviceContext, clock: Callable[[], float] = time.monotonic) -> None:
        self.ctx = ctx
        self.cfg: ButtonConfig = ctx.config  # type: ignore[assignment]
        self.clock = clock
        self.classifier = PressClassifier(self.cfg.debounce, self.cfg.long_press)
        self.feedback = Feedback()
        self.led: Optional[SysfsGpio] = None
        self.buzzer: Optional[SysfsGpio] = None
        self.expander: Any = None
        self._wake = asyncio.Event()
        self._actions: List["asyncio.Future[Any]"] = []
        self.pending_actions: List[str] = []  # when no loop runs (replay): what would be called
        self._out_state: Tuple[Optional[bool], Optional[bool]] = (None, None)
        self.last_detail = ""
        self._out_problem: Dict[str, str] = {}

    # -- classification and actions ---------------------------------------------------------------
    def handle(self, events: List[str], t: float) -> None:
        for ev in events:
            h = self.ctx.health
            if ev == "press":
                h.count("presses")
            elif ev == "short":
                h.count("short_presses")
                self._act("map.toggle", "short press")
            elif ev == "long":
                h.count("long_presses")
                self.feedback.on_event("long", t)
                self._act("map.save" if self.cfg.long_action == "save" else "map.discard", "long press")
        if self.classifier.bounces:
            h = self.ctx.health
            h.set_counters({"bounces": self.classifier.bounces})

    def level(self, pressed: bool, t: float) -> None:
        """A raw level (edge or sample) at time ``t``."""
        self.handle(self.classifier.update(pressed, t), t)
        self._wake.set()

    def _act(self, cmd: str, why: str) -> None:
        log.info("button %s: %s -> %s", self.ctx.name, why, cmd)
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self.pending_actions.append(cmd)
            return
        fut = loop.create_task(self._call(cmd, why))
        self._actions.append(fut)
        fut.add_done_callback(lambda f: self._actions.remove(f) if f in self._actions else None)

    async def _call(self, cmd: str, why: str) -> None:
        try:
            res = await self.ctx.app.control.call(cmd, {})
        except CommandError as e:
            self.ctx.health.count("actions_failed")
            self.last_detail = f"{why} -> {cmd}: {e}"
            log.warning("button %s: %s", self.ctx.name, self.last_detail)
            self.feedback.on_event("error", self.clock())
            self._refresh_detail()
            return
        except Exception as e:  # noqa: BLE001 - a button must keep working
            self.ctx.health.count("actions_failed")
            self.last_detail = f"{why} -> {cmd}: {type(e).__name__}: {e}"
            log.error("button %s: %s", self.ctx.name, self.last_detail)
            self.feedback.on_event("error", self.clock())
            self._refresh_detail()
            return
        self.ctx.health.count("actions_ok")
        state = res.get("state", "") if isinstance(res, dict) else ""
        note = res.get("note", "") if isinstance(res, dict) else ""
        self.last_detail = f"{why} -> {cmd}: ok" + (f", {state}" if state else "") + (f" ({note})" if note else "")
        log.info("button %s: %s", self.ctx.name, self.last_detail)
        self._refresh_detail()

    def _refresh_detail(self) -> None:
        h = self.ctx.health
        if h.state in ("connected", "stale"):
            h.detail = self.last_detail

    # -- feedback ---------------------------------------------------------------------------------
    def on_mapping_event(self, ev: MappingEvent) -> None:
        self.feedback.set_state(ev.state)
        self.feedback.on_event(ev.event, self.clock())
        self._wake.set()

    def open_outputs(self) -> None:
        c = self.cfg
        for attr, num in (("led", c.led_gpio), ("buzzer", c.buzzer_gpio)):
            if num >= 0 and getattr(self, attr) is None:
                g = SysfsGpio(c.gpio_root, num, "out")
                try:
                    g.open()
                    setattr(self, attr, g)
                except OSError as e:
                    if self._out_problem.get(attr) != str(e):
                        self._out_problem[attr] = str(e)
                        log.warning("button %s: %s gpio%d unavailable: %s", self.ctx.name, attr, num, e.strerror or e)

    def write_outputs(self, t: float, force: bool = False) -> None:
        led = self.feedback.led(t)
        buzz = self.feedback.buzzer(t)
        if not force and (led, buzz) == self._out_state:
            return
        self._out_state = (led, buzz)
        c = self.cfg
        try:
            if self.led is not None:
                self.led.write(led != c.led_active_low)
            if self.buzzer is not None:
                self.buzzer.write(buzz != c.buzzer_active_low)
        except OSError as e:
            log.warning("button %s: feedback output failed: %s", self.ctx.name, e.strerror or e)
        if self.expander is not None:
            self.expander_outputs(led, buzz)

    def expander_outputs(self, led: bool, buzz: bool) -> None:
        """Overridden by the PCF8574 source (the outputs share the chip)."""

    def outputs_off(self) -> None:
        self.feedback = Feedback()
        self.write_outputs(self.clock(), force=True)
        for g in (self.led, self.buzzer):
            if g is not None:
                g.close()
        self.led = self.buzzer = None

    # -- the loop ---------------------------------------------------------------------------------
    def next_wakeup(self, now: float, poll: Optional[float]) -> float:
        times = [now + 0.5]
        d = self.classifier.deadline()
        if d is not None:
            times.append(d)
        if poll is not None:
            times.append(now + poll)
        if self.feedback.busy(now):
            times.append(now + 0.02)
        return max(0.0, min(times) - now)

    async def tick_until_stopped(self, poll_fn: Optional[Callable[[], None]], stop: "asyncio.Event") -> None:
        """Poll levels (sampled sources), classifier deadlines and feedback until ``stop`` is set."""
        poll = self.cfg.poll_interval if poll_fn is not None else None
        while not stop.is_set():
            now = self.clock()
            await wait_event(self._wake, self.next_wakeup(now, poll))
            self._wake.clear()
            now = self.clock()
            if poll_fn is not None:
                poll_fn()
            else:
                self.ctx.health.seen(now)  # an evdev fd that is open is a present device
            self.handle(self.classifier.poll(now), now)
            self.write_outputs(now)


async def _mapping_events(button: Button) -> None:
    app = button.ctx.app
    sub = app.bus.subscribe("mapping", f"button:{button.ctx.name}", depth=app.cfg.bus.event_depth, policy="all")
    try:
        async for ev in sub:
            if isinstance(ev, MappingEvent):
                button.on_mapping_event(ev)
    finally:
        sub.close()


async def _initial_state(button: Button) -> None:
    try:
        st = await button.ctx.app.control.call("map.status", {})
        if isinstance(st, dict):
            button.feedback.set_state(str(st.get("state", "idle")))
    except Exception:  # noqa: BLE001 - no mapping task: the LED stays off
        pass


async def _supervise(button: Button, source: Callable[["asyncio.Event"], Any]) -> None:
    """Open the source, run it until it fails, retry with backoff; feedback keeps running."""
    ctx = button.ctx
    cfg = button.cfg
    await _initial_state(button)
    events = asyncio.ensure_future(_mapping_events(button))
    delay = cfg.backoff_initial
    try:
        while True:
            button.open_outputs()
            lost = asyncio.Event()
            try:
                await source(lost)
                delay = cfg.backoff_initial
            except OSError as e:
                ctx.health.lost(f"{e.strerror or e}")
            # While the input is away the LED still shows the mapping state.
            waited = 0.0
            while waited < delay:
                now = button.clock()
                button.handle(button.classifier.poll(now), now)
                button.write_outputs(now)
                await asyncio.sleep(0.05)
                waited += 0.05
            delay = min(delay * 2, cfg.backoff_max)
    finally:
        events.cancel()
        button.outputs_off()


# -- evdev ---------------------------------------------------------------------------------------


def feeder(ctx: DeviceContext) -> Feed:
    """The record/replay entry point (docs/architecture.md): bytes of the button's input -> presses.

    evdev: input_event records; sysfs: the value file's content; expander: the one byte read.
    Presses call the mapping commands when a loop runs (else they are listed in
    ``pending_actions``).
    """
    button = _button_of(ctx)
    cfg = ctx.config
    if isinstance(cfg, EvdevButtonConfig):
        dec = InputEventDecoder(cfg.event_size)

        def feed(data: bytes, recv: float, source: str = "") -> None:
            ctx.raw(data, recv, source)
            for _t, pressed in key_levels(dec.feed(data, recv), cfg.key_code):
                button.level(pressed, recv)

        feed.decoder = dec  # type: ignore[attr-defined]
        return feed
    if isinstance(cfg, SysfsButtonConfig):

        def feed(data: bytes, recv: float, source: str = "") -> None:
            ctx.raw(data, recv, source)
            v = parse_sysfs_value(data)
            if v is None:
                ctx.health.count("bad_reads")
                return
            button.level(v != cfg.active_low, recv)

        return feed
    assert isinstance(cfg, Pcf8574ButtonConfig)

    def feed(data: bytes, recv: float, source: str = "") -> None:
        ctx.raw(data, recv, source)
        if len(data) != 1:
            ctx.health.count("bad_reads")
            return
        high = bool(data[0] >> cfg.bit & 1)
        button.level(high != cfg.active_low, recv)

    return feed


def _button_of(ctx: DeviceContext) -> Button:
    b = getattr(ctx, "button", None)
    if b is None:
        b = Button(ctx)
        ctx.button = b  # type: ignore[attr-defined]
    return b
