"""``lakibeam-emulator``: the Lakibeam1 twin (UDP stream + REST fake) with the real ``lakibeam`` driver.
"""

from __future__ import annotations

import asyncio
import weakref
from typing import Any, Optional, Tuple

from drivers import lakibeam as lk
from runtime.devices.base import DeviceContext
from runtime.emulators.lakibeam import Faults, LakibeamEmulator, LakibeamHttpFake, StaticPose
from runtime.sim.scenario import scenario_for
from runtime.sim.world import World
from runtime.devices.contract import Twin

from .config import LakibeamEmulatorConfig
from .device import Lakibeam, _Driver

# -- the emulator device ---------------------------------------------------------------------------

#: running twins by device context, (emulator, REST fake or None): for tests and diagnostics
_TWINS: "weakref.WeakKeyDictionary[Any, Tuple[Any, Any]]" = weakref.WeakKeyDictionary()


async def run_emulator(ctx: DeviceContext) -> None:
    cfg: LakibeamEmulatorConfig = ctx.config  # type: ignore[assignment]
    e = cfg.emulator
    if e.pose == "static":
        pose: Any = StaticPose(*e.static_pose)
        world: Any = World.default()
        time_source: Any = None
    else:
        sc = scenario_for(ctx.app)
        pose, world, time_source = sc, sc.world, sc
    m = cfg.mounting
    dest_host = "127.0.0.1" if cfg.host in ("0.0.0.0", "") else cfg.host
    emu = LakibeamEmulator(
        world,
        pose,
        (dest_host, cfg.port),
        bind=(cfg.device_ip, e.source_port),
        frequency=cfg.frequency,
        resolution=cfg.resolution,
        window=cfg.window,
        mounting=lk.Mounting(m.x, m.y, m.yaw, m.upside_down),
        convention=lk.AzimuthConvention(cfg.azimuth.zero, 1 if cfg.azimuth.sense == "ccw" else -1),
        scan_height=e.scan_height,
        max_range=e.max_range,
        noise=e.noise,
        faults=Faults(e.loss, e.reorder, e.duplicate, e.truncate, e.foreign, e.corrupt),
        foreign_ip=e.foreign_ip,
        timestamp_start=e.timestamp_start,
        time_source=time_source,
        seed=e.seed,
        keep_truth=0,
    )
    fake: Optional[LakibeamHttpFake] = None
    http_port: Optional[int] = None
    if cfg.http.enabled:
        fake = LakibeamHttpFake(
            cfg.device_ip, cfg.http.port, emulator=emu, loop=asyncio.get_running_loop(), host_ip=dest_host, host_port=cfg.port
        ).start()
        http_port = fake.address[1]
    drv = _Driver(ctx, http_port=http_port)
    _TWINS[ctx] = (emu, fake)
    started = False
    try:
        # open the driver's socket first so the twin's first packets have somewhere to go
        while True:
            try:
                await drv.open()
                break
            except OSError as err:
                ctx.health.lost(f"cannot bind udp {cfg.host}:{cfg.port}: {err.strerror or err}")
                await asyncio.sleep(cfg.retry_initial)
        assert drv.link is not None and drv.link.local_address is not None
        emu.dest = (dest_host, drv.link.local_address[1])  # the real port when port = 0
        if fake is not None:
            fake.state["host"] = {"ip": dest_host, "port": emu.dest[1]}
        try:
            await emu.start()
        except OSError as err:
            raise RuntimeError(f"emulator cannot bind {cfg.device_ip}:{e.source_port}: {err.strerror or err}") from err
        started = True
        ctx.app.status_providers[f"lakibeam-emulator:{ctx.name}"] = emu.stats
        await drv.run()
    finally:
        if started:
            await emu.stop()
        if fake is not None:
            fake.close()
        _TWINS.pop(ctx, None)
        ctx.app.status_providers.pop(f"lakibeam-emulator:{ctx.name}", None)


class LakibeamTwin(Twin, Lakibeam):
    """``type = "lakibeam-emulator"``: the ``lakibeam`` type (feeder, chain) against the twin."""

    name = "lakibeam-emulator"
    config = LakibeamEmulatorConfig
    twin_of = "lakibeam"

    async def run(self, ctx: DeviceContext) -> None:
        await run_emulator(ctx)
