"""The ``wt61c`` and ``wit-i2c`` device types and the serial replay feeder.

All IMU device types publish :class:`runtime.messages.ImuSample` on topic ``imu`` (in ``imu_link``
unless ``frame = "base_link"``, in which case ``mounting_rpy`` is applied here) and expose the
``imu.*`` control commands (:mod:`.commands`).
"""

from __future__ import annotations

from typing import Any, Optional

from drivers import wt61c as codec
from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType, Feed

from . import decode as decode_cmd
from .commands import register, unregister
from .config import WitI2cConfig, Wt61cConfig
from .i2c import I2cImu
from .publisher import _Publisher
from .serial import SerialImu


async def run_registered(ctx: DeviceContext, dev: Any) -> None:
    """Run a SerialImu/I2cImu with its ``imu.*`` commands registered for as long as it runs."""
    register(ctx, dev)
    try:
        await dev.run()
    finally:
        unregister(ctx)


def feeder(ctx: DeviceContext) -> Feed:
    """The record/replay entry point (docs/architecture.md): serial bytes -> ImuSample, exactly the
    steps :meth:`SerialImu._on_data` takes live (raw tap, codec at the configured baud, publish)."""
    cfg = ctx.config
    pub = _Publisher(ctx, cfg)
    dec = codec.Wt61cDecoder(ctx.name, cfg.frame, cfg.baud)

    def feed(data: bytes, recv: float, source: str = "") -> None:
        ctx.raw(data, recv, source)
        for s in dec.feed(data, recv):
            pub.publish(s)

    feed.decoder = dec  # type: ignore[attr-defined]
    return feed


class Wt61c(DeviceType):
    """``type = "wt61c"``: WitMotion WT61C / JY61 on a TTL serial port."""

    name = "wt61c"
    config = Wt61cConfig
    twin = "wt61c-emulator"
    decode_help = "WT61C/JY61 raw serial bytes -> ImuSample JSON lines"
    decoder = decode_cmd

    async def run(self, ctx: DeviceContext) -> None:
        await run_registered(ctx, SerialImu(ctx, ctx.config))

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        return feeder(ctx)


class WitI2c(DeviceType):
    """``type = "wit-i2c"``: a JY901/WT901/JY61P-class WitMotion IMU on an I²C bus."""

    name = "wit-i2c"
    config = WitI2cConfig
    twin = "wit-i2c-emulator"

    async def run(self, ctx: DeviceContext) -> None:
        await run_registered(ctx, I2cImu(ctx, ctx.config))
