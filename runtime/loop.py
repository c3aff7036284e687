"""Event-loop selection and the loop-stall probe.

uvloop is used when importable (and not forced off by ``[runtime] loop``); the stdlib loop otherwise,
with the same behaviour: nothing in Scout depends on either's extras.

The stall probe is a timer that asks to run every ``interval`` seconds; the lag between when it was
due and when it ran is the loop's stall (time a ready event had to wait because something else held the
loop). It is the number BRIEF §4 budgets (p99 <= 10 ms on this machine). Its clock starts when the probe
starts running: set-up before that (imports, building devices and tasks) is not a stall of a running
loop, and the App does it first.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any, Callable, Coroutine, Literal, Optional

from runtime.stats import Window

log = logging.getLogger("scout.loop")


def loop_factory(kind: Literal["auto", "uvloop", "asyncio"] = "auto") -> Callable[[], asyncio.AbstractEventLoop]:
    """A callable that makes the chosen event loop; ``uvloop`` raises if it is not installed."""
    if kind in ("auto", "uvloop"):
        try:
            import uvloop  # type: ignore[import-not-found]

            return uvloop.new_event_loop
        except ImportError:
            if kind == "uvloop":
                raise RuntimeError("[runtime] loop = \"uvloop\" but uvloop is not installed") from None
    return asyncio.new_event_loop


def run(main: Coroutine[Any, Any, Any], kind: Literal["auto", "uvloop", "asyncio"] = "auto") -> Any:
    """Run ``main`` to completion on a new loop of the chosen kind (Python 3.10-compatible)."""
    loop = loop_factory(kind)()
    asyncio.set_event_loop(loop)
    try:
        return loop.run_until_complete(main)
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def loop_name(loop: Optional[asyncio.AbstractEventLoop] = None) -> str:
    loop = loop or asyncio.get_running_loop()
    mod = type(loop).__module__
    return "uvloop" if mod.startswith("uvloop") else "asyncio"


class StallProbe:
    """Measures how late a periodic timer fires. ``current`` is the lag of the last tick (s)."""

    def __init__(self, interval: float = 0.05, window: int = 2048) -> None:
        self.interval = interval
        self.lags = Window(window)
        self.current = 0.0
        #: When the probe last ran; None until :meth:`run` starts (the loop's clock has not started).
        self.last_tick: Optional[float] = None

    async def run(self) -> None:
        self.last_tick = time.monotonic()
        due = self.last_tick + self.interval
        while True:
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            lag = max(0.0, now - due)
            self.current = lag
            self.lags.add(lag)
            self.last_tick = now
            due += self.interval
            if due < now:  # we fell more than a period behind: do not try to catch up
                due = now + self.interval

    def stalled_for(self) -> float:
        """Seconds since the probe last ran beyond its period: > 0 while the loop is blocked (0 before
        the probe has started)."""
        if self.last_tick is None:
            return 0.0
        return max(0.0, time.monotonic() - self.last_tick - self.interval)
