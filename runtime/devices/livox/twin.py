"""``livox-emulator``: the Mid-360 twin (runtime.emulators.livox) driven by the real ``livox`` driver.
"""

from __future__ import annotations

import weakref
from typing import Any, Dict

from drivers import livox_control as lc
from runtime.devices.base import DeviceContext
from runtime.emulators.livox.emulator import LivoxEmulator
from runtime.emulators.livox.state import EmulatorOptions, Faults
from runtime.sim.scenario import scenario_for
from runtime.devices.contract import Twin

from .config import LivoxEmulatorConfig
from .device import Livox, _run_driver

# -- the emulator device ------------------------------------------------------------------------------


def emulator_options(cfg: LivoxEmulatorConfig) -> Any:
    return EmulatorOptions(
        device_ip=cfg.device_ip,
        cmd_port=cfg.lidar_cmd_port,
        point_port=cfg.lidar_point_port,
        imu_port=cfg.lidar_imu_port,
        state_port=cfg.lidar_push_port,
        discovery_port=cfg.lidar_discovery_port if cfg.discover else 0,
        host_ip=cfg.advertise_ip or cfg.host,
        # with ephemeral host ports the twin has no destination until the driver configures it
        # (port 0 = silent), instead of spraying the default ports of whatever else runs here
        host_point_port=cfg.port,
        host_imu_port=cfg.imu_port,
        host_state_port=cfg.push_port,
        data_type=cfg.boot_data_type,
        work_mode=lc.WORK_MODE_STANDBY if cfg.boot_standby else lc.WORK_MODE_NORMAL,
        mount_xyz=tuple(cfg.mount_xyz),  # type: ignore[arg-type]
        mount_rpy=tuple(cfg.mount_rpy),  # type: ignore[arg-type]
        base_height=cfg.base_height,
        ceiling=cfg.ceiling or None,
        range_noise=cfg.range_noise,
        ptp_after=cfg.ptp_after or None,
        faults=Faults(
            loss=cfg.loss,
            reorder=cfg.reorder,
            duplicate=cfg.duplicate,
            bad_crc=cfg.bad_crc,
            foreign=cfg.foreign,
            drop_requests=cfg.drop_requests,
        ),
        seed=cfg.seed,
    )


async def _run_emulator(ctx: DeviceContext) -> None:
    cfg: LivoxEmulatorConfig = ctx.config  # type: ignore[assignment]
    sc = scenario_for(ctx.app)
    twin = LivoxEmulator(emulator_options(cfg), sc, world=sc.world, clock=sc.now)

    async def start() -> None:
        # after the driver's sockets are routed: a sensor on a shared port streaming before its
        # route exists is counted as foreign by the port (CI saw 34 such packets at start)
        await twin.start()
        ctx.log.info("Mid-360 twin on %s", cfg.device_ip)
        _TWINS[ctx] = twin

    async def stop() -> None:
        _TWINS.pop(ctx, None)
        await twin.stop()

    def merge(stats: Dict[str, int]) -> None:
        for k, v in twin.counters.items():
            stats[f"emu_{k}"] = v

    try:
        await _run_driver(ctx, merge, on_open=start, before_close=stop)
    finally:
        await stop()


_TWINS: "weakref.WeakKeyDictionary[Any, Any]" = weakref.WeakKeyDictionary()


class LivoxTwin(Twin, Livox):
    """``type = "livox-emulator"``: the ``livox`` type (shutdown, feeder) with the twin started first."""

    name = "livox-emulator"
    config = LivoxEmulatorConfig
    twin_of = "livox"

    async def run(self, ctx: DeviceContext) -> None:
        await _run_emulator(ctx)
