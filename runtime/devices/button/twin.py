"""Button twins as device types: the real runners against :mod:`runtime.emulators.button`.

``button-evdev-emulator`` (input_event records through a FIFO), ``button-sysfs-emulator`` (a value
file) and ``button-pcf8574-emulator`` (a fake smbus2 expander). Each subclasses its real type (shutdown, feeder). The twin is reachable for tests and
diagnostics through :func:`twin_for`, and its state shows in status as ``emulator.<name>``.
"""

from __future__ import annotations

import asyncio
import weakref
from typing import Any, Awaitable, Optional

from runtime.devices.base import DeviceContext
from runtime.emulators.button import ButtonTwin, EvdevTwin, Pcf8574Twin, SysfsTwin
from runtime.devices.contract import Twin

from .config import EvdevButtonEmulatorConfig, Pcf8574ButtonEmulatorConfig, SysfsButtonEmulatorConfig
from .device import EvdevButton, Pcf8574Button, SysfsButton, _run_evdev, _run_pcf8574, _run_sysfs

_TWINS: "weakref.WeakKeyDictionary[Any, ButtonTwin]" = weakref.WeakKeyDictionary()


def twin_for(ctx: DeviceContext) -> Optional[ButtonTwin]:
    """The running twin of a button emulator device (None when it is not running)."""
    return _TWINS.get(ctx)


async def _run_twin(ctx: DeviceContext, twin: ButtonTwin, runner: Awaitable[None]) -> None:
    """Run ``runner`` (the real button runner) with ``twin`` published and its script going."""
    _TWINS[ctx] = twin
    ctx.app.status_providers[f"emulator.{ctx.name}"] = twin.stats
    script = ctx.config.script
    tasks = [asyncio.ensure_future(runner), asyncio.ensure_future(twin.script(script.every, script.duration))]
    try:
        await tasks[0]
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        ctx.app.status_providers.pop(f"emulator.{ctx.name}", None)
        _TWINS.pop(ctx, None)
        twin.close()


class EvdevButtonTwin(Twin, EvdevButton):
    """``type = "button-evdev-emulator"``."""

    name = "button-evdev-emulator"
    config = EvdevButtonEmulatorConfig
    twin_of = "button-evdev"

    async def run(self, ctx: DeviceContext) -> None:
        cfg: EvdevButtonEmulatorConfig = ctx.config  # type: ignore[assignment]
        twin = EvdevTwin(cfg.key_code, cfg.event_size)
        await _run_twin(ctx, twin, _run_evdev(ctx, path=twin.path))


class SysfsButtonTwin(Twin, SysfsButton):
    """``type = "button-sysfs-emulator"``."""

    name = "button-sysfs-emulator"
    config = SysfsButtonEmulatorConfig
    twin_of = "button-sysfs"

    async def run(self, ctx: DeviceContext) -> None:
        twin = SysfsTwin(ctx.config.active_low)
        await _run_twin(ctx, twin, _run_sysfs(ctx, value_path=twin.path))


class Pcf8574ButtonTwin(Twin, Pcf8574Button):
    """``type = "button-pcf8574-emulator"``."""

    name = "button-pcf8574-emulator"
    config = Pcf8574ButtonEmulatorConfig
    twin_of = "button-pcf8574"

    async def run(self, ctx: DeviceContext) -> None:
        cfg: Pcf8574ButtonEmulatorConfig = ctx.config  # type: ignore[assignment]
        twin = Pcf8574Twin(cfg.address, cfg.bit, cfg.active_low)
        await _run_twin(ctx, twin, _run_pcf8574(ctx, open_bus=twin.factory))
