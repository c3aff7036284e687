"""``arduino-emulator``: the firmware twin on a pty with the real link on its path.
"""

from __future__ import annotations

import os
import tempfile
import weakref
from typing import Any

from runtime.devices.base import DeviceContext
from runtime.emulators.arduino import ArduinoEmulator, Firmware
from runtime.devices.contract import Twin

from .config import ArduinoEmulatorConfig
from .device import Arduino
from .link import MotorLink, _LINKS

async def _run_emulator(ctx: DeviceContext) -> None:
    """Start the firmware twin on a pty, then the real link on the pty's path."""
    cfg: ArduinoEmulatorConfig = ctx.config  # type: ignore[assignment]
    tmpdir = None
    path = cfg.port
    if not path:
        tmpdir = tempfile.mkdtemp(prefix="scout-arduino-")
        path = os.path.join(tmpdir, "tty")
    emu = ArduinoEmulator(path, Firmware(boot_delay=cfg.boot_delay, watchdog=cfg.watchdog, mode=cfg.rc_mode))
    emu.start()
    ctx.app.status_providers[f"emulator.{ctx.name}"] = lambda: {
        "path": emu.path,
        "motor": {"action": emu.firmware.action, "speed": emu.firmware.speed},
        "mode": emu.firmware.mode,
        "boots": emu.firmware.boots,
        "watchdog_stops": emu.firmware.watchdog_stops,
        "lines_received": len(emu.firmware.received),
        "malformed": len(emu.firmware.malformed),
    }
    _EMULATORS[ctx] = emu
    try:
        link = MotorLink(ctx, port=emu.path)
        _LINKS[ctx] = link
        await link.run()
    finally:
        emu.stop()
        if tmpdir is not None:
            try:
                os.rmdir(tmpdir)
            except OSError:
                pass


_EMULATORS: "weakref.WeakKeyDictionary[Any, Any]" = weakref.WeakKeyDictionary()


def emulator_for(ctx: DeviceContext) -> Any:
    """The running emulator of an ``arduino-emulator`` device (tests, demo)."""
    return _EMULATORS.get(ctx)


class ArduinoTwin(Twin, Arduino):
    """``type = "arduino-emulator"``: the ``arduino`` type (order, shutdown, feeder) on the firmware twin."""

    name = "arduino-emulator"
    config = ArduinoEmulatorConfig
    twin_of = "arduino"

    async def run(self, ctx: DeviceContext) -> None:
        await _run_emulator(ctx)
