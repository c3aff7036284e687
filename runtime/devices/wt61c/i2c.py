"""The ``wit-i2c`` driver: WitI2cTransport (polling thread) + the block codec, and its commands."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Dict, List

from drivers import wit_i2c
from runtime.control import CommandError
from runtime.devices.base import DeviceContext

from .config import WitI2cConfig
from .publisher import _Publisher


class I2cImu(_Publisher):
    """The ``wit-i2c`` driver."""

    kind = "wit-i2c"

    def __init__(self, ctx: DeviceContext, cfg: WitI2cConfig, bus_factory: Any = None) -> None:
        super().__init__(ctx, cfg)
        self.cfg = cfg
        self.decoder = wit_i2c.WitI2cDecoder(ctx.name, self.frame_id)
        self.transport = wit_i2c.WitI2cTransport(
            cfg.bus,
            cfg.address,
            cfg.rate,
            self._on_block,
            on_connect=lambda: ctx.health.connected(f"bus {cfg.bus} address {cfg.address:#04x}"),
            on_lost=ctx.health.lost,
            bus_factory=bus_factory,
            max_errors=cfg.max_errors,
            backoff_max=cfg.backoff_max,
            name=ctx.name,
        )

    def _on_block(self, block: bytes, stamp: float, recv: float) -> None:
        self.ctx.raw(block, recv, source=f"i2c-{self.cfg.bus}:{self.cfg.address:#04x}")
        for s in self.decoder.feed(block, recv, stamp):
            self.publish(s)

    async def run(self) -> None:
        async def counters() -> None:
            while True:
                await asyncio.sleep(0.25)
                self.ctx.health.set_counters(dict(self.transport.counters))

        sup = asyncio.ensure_future(counters())
        try:
            await self.transport.run()
        finally:
            sup.cancel()

    async def _writes(self, writes: List[tuple]) -> None:
        try:
            await self.transport.write_registers(writes)
        except (OSError, RuntimeError) as e:
            raise CommandError(f"{self.ctx.name}: register write failed: {e}") from None

    async def calibrate(self) -> Dict[str, Any]:
        await self._writes(wit_i2c.calibration_writes(True))
        await asyncio.sleep(self.cfg.calibration_time)
        await self._writes(wit_i2c.calibration_writes(False))
        return {"calibrated": True, "seconds": self.cfg.calibration_time}

    async def zero_yaw(self) -> Dict[str, Any]:
        t = time.monotonic()
        await self._writes(wit_i2c.zero_yaw_writes())
        s = await self.wait_sample(t, lambda s: s.device_rpy is not None and abs(s.device_rpy[2]) < math.radians(2.0))
        return {"written": "CALSW=4", "verified": s is not None}

    async def mount(self, mounting: str) -> Dict[str, Any]:
        try:
            writes = wit_i2c.mount_writes(mounting)
        except ValueError as e:
            raise CommandError(str(e)) from None
        await self._writes(writes)
        return {"mounting": mounting}

    async def set_baud(self, baud: int) -> Dict[str, Any]:
        raise CommandError(f"{self.ctx.name}: an I²C device has no baud rate")

