"""The health task: status snapshot, systemd STATUS=/WATCHDOG=1, periodic DeviceStatus messages.

``WATCHDOG=1`` is a promise that the service works, so it is sent only while (a) the loop is not
stalled beyond ``health.stall_limit`` and (b) every critical task has reported progress within
``health.progress_timeout``. A hung loop therefore stops the pings and systemd restarts the service,
while the Arduino's own 1000 ms watchdog stops the motor.
"""

from __future__ import annotations

import asyncio
import logging
import os
import resource
import sys
import time
from typing import TYPE_CHECKING, Any, Dict, List, Optional

from runtime import __version__
from runtime.wire import to_builtins

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App

log = logging.getLogger("scout.health")


#: ``ru_maxrss`` unit: KiB on Linux and the BSDs, bytes on macOS (getrusage(2) of each).
_MAXRSS_UNIT = 1 if sys.platform == "darwin" else 1024


def _maxrss_bytes() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * _MAXRSS_UNIT


def rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; getrusage peak elsewhere)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return _maxrss_bytes()


def peak_rss_bytes(current: Optional[int] = None) -> int:
    """Peak resident set size, never below ``current`` (the RSS now; read here when not given).

    Why the max: the kernel's high-water mark (``ru_maxrss``) is updated at its own moments and
    counts pages differently from /proc's current RSS, so read a moment apart the "peak" could be
    below the current value (issue 14 saw status report rss_mb above peak_rss_mb)."""
    now = rss_bytes() if current is None else current
    return max(_maxrss_bytes(), now)


def unhealthy_reasons(app: "App") -> List[str]:
    """Why the service should not claim to be alive right now (empty list = healthy)."""
    reasons = []
    stall = max(app.stall.current, app.stall.stalled_for())
    if stall > app.cfg.health.stall_limit:
        reasons.append(f"loop stalled {stall * 1e3:.0f} ms")
    now = time.monotonic()
    for name, st in app.supervisor.tasks.items():
        if st.spec.critical:
            if st.state == "failed":
                reasons.append(f"critical task {name} failed")
            elif now - st.last_beat > app.cfg.health.progress_timeout:
                reasons.append(f"critical task {name} silent {now - st.last_beat:.1f} s")
    return reasons


def summary_line(app: "App") -> str:
    """One line for systemd's STATUS= and for ``scout status`` headers."""
    devs = [f"{n}:{c.health.state}" for n, c in app.devices.items()]
    failed = app.supervisor.failed()
    stall = app.stall.lags.percentile(99) * 1e3
    parts = [app.cfg.profile]
    if devs:
        parts.append(" ".join(devs))
    extra = [fn() for fn in app.summary_providers.values()]
    parts += [e for e in extra if e]
    if failed:
        parts.append("FAILED " + ",".join(failed))
    parts.append(f"stall p99 {stall:.1f} ms" if stall == stall else "stall n/a")
    return " | ".join(parts)


def snapshot(app: "App") -> Dict[str, Any]:
    """The full status document returned by ``scout status``."""
    now = time.monotonic()
    rss = rss_bytes()
    out: Dict[str, Any] = {
        "version": __version__,
        "profile": app.cfg.profile,
        "config": app.cfg.source,
        "pid": os.getpid(),
        "loop": app.loop_name,
        "uptime_s": round(now - app.started, 3),
        "state": "stopping" if app.stopping.is_set() else "running",
        "summary": summary_line(app),
        "healthy": not unhealthy_reasons(app),
        "unhealthy": unhealthy_reasons(app),
        "loop_stall_ms": app.stall.lags.summary(1e3),
        "rss_mb": round(rss / 2**20, 1),
        "peak_rss_mb": round(peak_rss_bytes(rss) / 2**20, 1),
        "devices": {n: to_builtins(c.health.snapshot(now)) for n, c in app.devices.items()},
        "tasks": app.supervisor.snapshot(),
        "bus": app.bus.stats(),
        "control": {"requests": app.control.requests, "errors": app.control.errors},
    }
    for name, fn in app.status_providers.items():
        try:
            out[name] = fn()
        except Exception as e:  # noqa: BLE001 - one broken provider must not break status
            out[name] = {"error": f"{type(e).__name__}: {e}"}
    return out


async def health_loop(app: "App", interval: float, watchdog_interval: float | None) -> None:
    """Refresh STATUS=, publish DeviceStatus, and ping the watchdog while healthy."""
    tick = min(interval, watchdog_interval) if watchdog_interval else interval
    next_status = 0.0
    last_reasons: List[str] = []
    while True:
        now = time.monotonic()
        reasons = unhealthy_reasons(app)
        if reasons != last_reasons:
            if reasons:
                log.warning("unhealthy: %s", "; ".join(reasons))
            elif last_reasons:
                log.info("healthy again")
            last_reasons = reasons
        if watchdog_interval and not reasons:
            app.notifier.watchdog()
        if now >= next_status:
            next_status = now + interval
            app.notifier.status(summary_line(app))
            for ctx in app.devices.values():
                app.bus.publish("status", ctx.health.snapshot(now))
        await asyncio.sleep(tick)
