"""The IMU twins: ``wt61c-emulator`` (a WT61C on a pty read by the real ``wt61c`` driver) and
``wit-i2c-emulator`` (a fake smbus2 bus answering the WitMotion register block, read by the real
``wit-i2c`` driver), both moved by the shared [sim] scenario or the built-in script."""

from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
from typing import Any

from runtime.devices.base import DeviceContext
from runtime.emulators.pty import PtyPort
from runtime.emulators.wit_i2c import WitI2cBusEmulator, scripted_motion
from runtime.emulators.wt61c import Corruption, ScriptedMotion, SensorModel, Wt61cEmulator
from runtime.sim.scenario import scenario_for
from runtime.devices.contract import Twin

from .commands import register, unregister
from .config import WitI2cEmulatorConfig, Wt61cEmulatorConfig
from .device import WitI2c, Wt61c, run_registered
from .i2c import I2cImu
from .publisher import _mount_matrix
from .serial import SerialImu


def make_emulator(ctx: DeviceContext, cfg: Wt61cEmulatorConfig, path: str) -> Any:
    motion: Any
    motion_time = None
    gyro_scale = 1.0
    if cfg.motion == "scenario":
        sc = scenario_for(ctx.app)
        motion = sc
        motion_time = lambda t: (t - sc.t0) * sc.speed  # noqa: E731
        gyro_scale = sc.speed  # rad per host second, so host-time integration matches the scenario
    else:
        motion = ScriptedMotion()
    r = _mount_matrix(cfg.mounting_rpy)
    return Wt61cEmulator(
        PtyPort(path),
        motion,
        baud=cfg.device_baud,
        sensor=SensorModel(gyro_bias=tuple(cfg.gyro_bias)),  # type: ignore[arg-type]
        corruption=Corruption(bit_flip=cfg.bit_flip, drop=cfg.drop, junk=cfg.junk, filler=cfg.filler),
        mounting=r,
        motion_time=motion_time,
        gyro_scale=gyro_scale,
        noise=cfg.noise,
        seed=cfg.seed,
    )


async def run_emulator(ctx: DeviceContext) -> None:
    cfg: Wt61cEmulatorConfig = ctx.config
    tmpdir = None
    if cfg.port:
        path = cfg.port
    else:
        tmpdir = tempfile.mkdtemp(prefix="scout-wt61c-")
        path = os.path.join(tmpdir, "tty")
    emu = make_emulator(ctx, cfg, path)
    emu.port.open()
    dev = SerialImu(ctx, cfg, port=emu.port.path)
    register(ctx, dev)

    async def faults() -> None:
        jobs = []
        if cfg.unplug_every > 0:
            jobs.append((cfg.unplug_every, cfg.unplug_duration, emu.unplug, emu.replug))
        if cfg.pause_every > 0:
            jobs.append((cfg.pause_every, cfg.pause_duration, lambda: emu.pause(cfg.pause_duration), None))

        async def cycle(every: float, dur: float, start: Any, end: Any) -> None:
            while True:
                await asyncio.sleep(every)
                start()
                await asyncio.sleep(dur)
                if end is not None:
                    end()

        await asyncio.gather(*(cycle(*j) for j in jobs))

    ctx.app.status_providers[f"emulator.{ctx.name}"] = emu.stats
    tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(dev.run()), asyncio.ensure_future(faults())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        for t in done:
            if t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        emu.port.close()
        unregister(ctx)
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)


class Wt61cTwin(Twin, Wt61c):
    """``type = "wt61c-emulator"``: the ``wt61c`` type (feeder) on the pty twin."""

    name = "wt61c-emulator"
    config = Wt61cEmulatorConfig
    twin_of = "wt61c"

    async def run(self, ctx: DeviceContext) -> None:
        await run_emulator(ctx)


def make_i2c_emulator(ctx: DeviceContext, cfg: WitI2cEmulatorConfig) -> WitI2cBusEmulator:
    """The fake bus, moved by the scenario (host time -> simulated time) or the built-in script."""
    if cfg.motion == "scenario":
        sc = scenario_for(ctx.app)

        def motion(t: float) -> Any:
            # rates per host second (x speed), so host-time integration matches the scenario, as the
            # WT61C twin's gyro_scale does
            f, g, rpy = sc.motion_at((t - sc.t0) * sc.speed)
            return f, tuple(v * sc.speed for v in g), rpy

    else:
        motion = scripted_motion()
    return WitI2cBusEmulator(motion, cfg.address, cfg.update_rate, noise=cfg.noise, seed=cfg.seed)


class WitI2cTwin(Twin, WitI2c):
    """``type = "wit-i2c-emulator"``: the real I²C driver (thread, stamping, commands) on a fake bus."""

    name = "wit-i2c-emulator"
    config = WitI2cEmulatorConfig
    twin_of = "wit-i2c"

    async def run(self, ctx: DeviceContext) -> None:
        emu = make_i2c_emulator(ctx, ctx.config)
        ctx.app.status_providers[f"emulator.{ctx.name}"] = emu.stats
        try:
            await run_registered(ctx, I2cImu(ctx, ctx.config, bus_factory=emu.factory))
        finally:
            ctx.app.status_providers.pop(f"emulator.{ctx.name}", None)
