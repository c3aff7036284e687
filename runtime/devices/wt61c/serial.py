"""The ``wt61c`` driver: SerialLink + Wt61cDecoder, autobaud, and the device commands."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Dict, Optional

from drivers import wt61c as codec
from drivers.serial_link import SerialLink
from runtime.control import CommandError
from runtime.devices.base import DeviceContext

from .publisher import _Publisher


class SerialImu(_Publisher):
    """The ``wt61c`` driver: SerialLink + Wt61cDecoder, autobaud, commands."""

    kind = "wt61c"

    def __init__(self, ctx: DeviceContext, cfg: Any, port: Optional[str] = None) -> None:
        super().__init__(ctx, cfg)
        self.cfg = cfg
        self.decoder = codec.Wt61cDecoder(ctx.name, cfg.frame, cfg.baud)
        self.link = SerialLink(
            port or cfg.port,
            cfg.baud,
            self._on_data,
            on_connect=self._on_connect,
            on_lost=self._on_lost,
            silence_timeout=cfg.silence_timeout,
            backoff_max=cfg.backoff_max,
            name=ctx.name,
        )
        self._last_frame = time.monotonic()
        self._frames_seen = 0
        self._last_switch = time.monotonic()
        self.baud_switches = 0

    def _on_data(self, data: bytes, recv: float) -> None:
        self.ctx.raw(data, recv)
        for s in self.decoder.feed(data, recv):
            self.publish(s)

    def _on_connect(self) -> None:
        self.decoder.reset()
        self.decoder.set_baud(self.link.baud)
        self.ctx.health.connected(f"{self.link.port} @ {self.link.baud} baud")

    def _on_lost(self, reason: str) -> None:
        self.decoder.reset()
        self.ctx.health.lost(reason)

    def counters(self) -> Dict[str, int]:
        c = self.decoder.counters()
        lc = self.link.counters
        for k in ("connects", "disconnects", "open_failures", "read_errors", "silence_timeouts",
                  "write_overflows", "bytes_out"):
            c[k] = lc[k]
        c["baud"] = self.link.baud
        c["baud_switches"] = self.baud_switches
        return c

    async def _supervise(self) -> None:
        """Copy counters into health and switch baud rate when only garbage (or nothing) arrives."""
        other = {115200: 9600, 9600: 115200}
        while True:
            await asyncio.sleep(0.25)
            now = time.monotonic()
            ok = self.decoder.parser.frames_ok
            if ok != self._frames_seen:
                self._frames_seen = ok
                self._last_frame = now
            self.ctx.health.set_counters(self.counters())
            if (
                self.cfg.autobaud
                and now - self._last_frame > self.cfg.autobaud_after
                and now - self._last_switch > self.cfg.autobaud_after
            ):
                nb = other[self.link.baud]
                self._last_switch = now
                self.baud_switches += 1
                self.ctx.log.warning(
                    "no valid frame for %.1f s at %d baud: trying %d", now - self._last_frame, self.link.baud, nb
                )
                self.decoder.set_baud(nb)
                self.link.reopen(baud=nb, reason=f"no valid frames at {self.link.baud} baud: trying {nb}")

    async def run(self) -> None:
        sup = asyncio.ensure_future(self._supervise())
        try:
            await self.link.run()
        finally:
            sup.cancel()
            try:
                await sup
            except asyncio.CancelledError:
                pass

    # -- commands --
    async def _send(self, cmd: bytes) -> None:
        if not self.link.connected:
            raise CommandError(f"{self.ctx.name}: not connected ({self.ctx.health.detail or 'no port'})")
        if not self.link.write(cmd):
            raise CommandError(f"{self.ctx.name}: the command could not be queued")
        if not await self.link.drain(1.0):
            raise CommandError(f"{self.ctx.name}: the command was not sent within 1 s")

    async def calibrate(self) -> Dict[str, Any]:
        await self._send(codec.CMD_ACC_CALIBRATION)
        return {"sent": codec.CMD_ACC_CALIBRATION.hex(" "), "note": "accelerometer calibration: keep the device level and still for a few seconds"}

    async def zero_yaw(self) -> Dict[str, Any]:
        t = time.monotonic()
        await self._send(codec.CMD_ZERO_YAW)
        s = await self.wait_sample(t, lambda s: s.device_rpy is not None and abs(s.device_rpy[2]) < math.radians(2.0))
        return {"sent": codec.CMD_ZERO_YAW.hex(" "), "verified": s is not None}

    async def mount(self, mounting: str) -> Dict[str, Any]:
        try:
            cmd = codec.mount_command(mounting)
        except ValueError as e:
            raise CommandError(str(e)) from None
        await self._send(cmd)
        return {"sent": cmd.hex(" "), "mounting": mounting}

    async def set_baud(self, baud: int) -> Dict[str, Any]:
        try:
            cmd = codec.baud_command(int(baud))
        except (ValueError, TypeError) as e:
            raise CommandError(str(e)) from None
        await self._send(cmd)
        t = time.monotonic()
        self._last_switch = t
        self._last_frame = t
        self.decoder.set_baud(int(baud))
        self.link.reopen(baud=int(baud), reason=f"baud change to {baud}")
        s = await self.wait_sample(t + 0.05, timeout=2.0)
        return {"sent": cmd.hex(" "), "baud": int(baud), "verified": s is not None}

