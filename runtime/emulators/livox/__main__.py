"""``python -m runtime.emulators.livox``: the Mid-360 twin alone (another process, e.g. to measure the
driver's CPU share)::

    python -m runtime.emulators.livox --device-ip 127.0.0.2 --host-ip 127.0.0.1 --duration 60
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
from typing import Any, Dict, Optional, Sequence

from drivers import livox_control as lc
from runtime import loop as loopmod
from runtime.settings.sim import SimSettings
from runtime.sim.scenario import build_scenario

from .emulator import LivoxEmulator
from .state import EmulatorOptions, Faults

log = logging.getLogger("scout.emulator.livox")

# -- standalone ---------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m runtime.emulators.livox", description=__doc__.split("\n")[0])
    p.add_argument("--device-ip", default="127.0.0.2", help="address the twin binds (its ports: 56100/56300/56400)")
    p.add_argument("--host-ip", default="127.0.0.1", help="where data goes until a host writes 0x0005-0x0007")
    p.add_argument("--point-port", type=int, default=56301, help="initial host point port")
    p.add_argument("--imu-port", type=int, default=56401, help="initial host IMU port")
    p.add_argument("--discovery-port", type=int, default=56000, help="0 disables the discovery socket")
    p.add_argument("--data-type", type=int, choices=(1, 2, 3), default=1)
    p.add_argument("--standby", action="store_true", help="power on in standby (wait for work mode normal)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until interrupted)")
    p.add_argument("--motion", choices=("handheld", "rover"), default="rover")
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--reorder", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    return p


async def _standalone(args: argparse.Namespace) -> Dict[str, Any]:
    sc = build_scenario(SimSettings(motion=args.motion, seed=args.seed))
    opt = EmulatorOptions(
        device_ip=args.device_ip,
        host_ip=args.host_ip,
        host_point_port=args.point_port,
        host_imu_port=args.imu_port,
        discovery_port=args.discovery_port,
        data_type=args.data_type,
        work_mode=lc.WORK_MODE_STANDBY if args.standby else lc.WORK_MODE_NORMAL,
        seed=args.seed,
        faults=Faults(loss=args.loss, reorder=args.reorder),
    )
    emu = LivoxEmulator(opt, sc, world=sc.world, clock=sc.now)
    await emu.start()
    log.info("Mid-360 twin on %s (cmd %d), sending to %s", args.device_ip, opt.cmd_port, args.host_ip)
    try:
        if args.duration > 0:
            await asyncio.sleep(args.duration)
        else:
            await asyncio.Event().wait()
    finally:
        await emu.stop()
    return emu.stats()


def main(argv: Optional[Sequence[str]] = None) -> int:

    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        stats = loopmod.run(_standalone(args))
    except KeyboardInterrupt:
        return 0
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
