"""What a device's runtime wiring gets: :class:`DeviceContext` (bus, health, control hooks, raw tap).

A device type (:class:`runtime.devices.contract.DeviceType`) is the glue between a driver (codec +
transport in ``drivers/``) and the rest of Scout. Its ``run(ctx)`` coroutine is supervised like any task: if it
raises it is restarted with backoff. Inside, it should handle the expected failures itself (port
missing, device unplugged) by reporting them through ``ctx.health`` and retrying, so that a restart
by the supervisor means a bug, not a cable.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TYPE_CHECKING, Any, Awaitable, Callable, Dict, Optional, Protocol

from runtime.messages import DeviceState, DeviceStatus, RawInput
from runtime.services import ImuEstimate
from runtime.stats import RateMeter

if TYPE_CHECKING:  # pragma: no cover - annotations only; none of these imports runtime.app
    from runtime.bus import Bus
    from runtime.control import ControlServer
    from runtime.loop import StallProbe
    from runtime.settings.base import DeviceConfig
    from runtime.settings.sections import ScoutConfig
    from runtime.supervisor import Supervisor


class DeviceHost(Protocol):
    """The part of :class:`runtime.app.App` devices use. A Protocol, so this module (which the App
    imports) does not import the App back: the App satisfies it structurally."""

    cfg: "ScoutConfig"
    bus: "Bus"
    control: "ControlServer"
    imu_estimate: Optional[ImuEstimate]
    status_providers: Dict[str, Callable[[], Any]]
    stall: "StallProbe"
    supervisor: "Supervisor"
    stopping: asyncio.Event
    sim: Any
    clock: Callable[[], float]


class DeviceHealth:
    """Connection state, message rate, last-seen time and error counters of one device.

    Transports call :meth:`connected` / :meth:`lost`; every published message calls :meth:`seen`;
    codecs' rejection counters are copied in with :meth:`set_counters`. ``state`` turns ``stale`` by
    itself when nothing was seen for ``stale_after`` seconds.
    """

    def __init__(self, name: str, type_name: str, stale_after: float) -> None:
        self.name = name
        self.type_name = type_name
        self.stale_after = stale_after
        self._state: DeviceState = "starting"
        self.detail = ""
        self.last_seen: Optional[float] = None
        self.rate = RateMeter(2.0)
        self.counters: Dict[str, int] = {}
        self.connects = 0
        self._log = logging.getLogger(f"scout.device.{name}")

    def connected(self, detail: str = "") -> None:
        """The transport is open (a reconnect is logged as such)."""
        self.connects += 1
        if self._state != "connected":
            what = "reconnected" if self.connects > 1 else "connected"
            self._log.info("%s%s", what, f" ({detail})" if detail else "")
        self._state = "connected"
        self.detail = detail

    def lost(self, reason: str, state: DeviceState = "absent") -> None:
        """The transport closed or could not open; ``reason`` is shown in status and logged once."""
        if self._state != state or self.detail != reason:
            self._log.warning("%s: %s", "lost" if self._state == "connected" else state, reason)
        self._state = state
        self.detail = reason

    def seen(self, now: Optional[float] = None, n: int = 1) -> None:
        now = time.monotonic() if now is None else now
        self.last_seen = now
        self.rate.tick(now, n)

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def set_counters(self, counters: Dict[str, int]) -> None:
        self.counters.update(counters)

    def age(self, now: Optional[float] = None) -> float:
        if self.last_seen is None:
            return float("inf")
        return (time.monotonic() if now is None else now) - self.last_seen

    @property
    def state(self) -> DeviceState:
        if self._state == "connected" and self.age() > self.stale_after:
            return "stale"
        return self._state

    def fresh(self) -> bool:
        return self.state == "connected"

    def snapshot(self, now: Optional[float] = None) -> DeviceStatus:
        now = time.monotonic() if now is None else now
        return DeviceStatus(
            stamp=now,
            recv=now,
            device=self.name,
            device_type=self.type_name,
            state=self.state,
            rate_hz=round(self.rate.rate(now), 2),
            last_seen_age=round(self.age(now), 4),
            counters=dict(self.counters),
            detail=self.detail,
        )


class DeviceContext:
    """Everything a device's ``run(ctx)`` may use. Devices publish through :meth:`publish`."""

    def __init__(self, app: DeviceHost, name: str, config: "DeviceConfig") -> None:
        self.app = app
        self.name = name
        self.config = config
        self.bus = app.bus
        self.health = DeviceHealth(name, config.type_name, config.stale_after)
        self.log = logging.getLogger(f"scout.device.{name}")
        self._raw_topic = app.bus.topic("raw")

    def publish(self, topic: str, msg: Any) -> None:
        """Publish a message and mark the device as seen."""
        self.health.seen(getattr(msg, "recv", None))
        self.bus.publish(topic, msg)

    def raw(self, data: bytes, recv: float, source: str = "") -> None:
        """Offer received bytes to the recorder; costs nothing while nobody records."""
        if self._raw_topic.subscribers:
            self._raw_topic.publish(RawInput(recv=recv, device=self.name, data=bytes(data), source=source))

    def register_command(self, name: str, handler: Callable[[Dict[str, Any]], Awaitable[Any]]) -> None:
        """Expose a control-socket command (e.g. ``imu.calibrate``)."""
        self.app.control.register(name, handler)
