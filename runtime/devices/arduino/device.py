"""The ``arduino`` device type (the link itself is :mod:`.link`).
"""

from __future__ import annotations

from typing import Optional

from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType, Feed
from runtime.supervisor import ORDER_MOTOR

from . import decode as decode_cmd
from .config import ArduinoConfig
from .link import MotorLink, _LINKS, feeder

async def _run_arduino(ctx: DeviceContext) -> None:
    link = MotorLink(ctx)
    _LINKS[ctx] = link
    await link.run()


async def _shutdown(ctx: DeviceContext) -> None:
    link = _LINKS.get(ctx)
    if link is not None:
        await link.shutdown()


class Arduino(DeviceType):
    """``type = "arduino"``: the motor controller on a serial port (shutdown group 0: STOP first)."""

    name = "arduino"
    config = ArduinoConfig
    order = ORDER_MOTOR
    chain = True
    twin = "arduino-emulator"
    decode_help = "decode Arduino motor-controller replies (or, with --direction host, commands)"
    decoder = decode_cmd

    async def run(self, ctx: DeviceContext) -> None:
        await _run_arduino(ctx)

    async def shutdown(self, ctx: DeviceContext) -> None:
        await _shutdown(ctx)

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        return feeder(ctx)
