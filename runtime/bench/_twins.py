"""The device twins in a process of their own, for benchmarks that measure the runtime alone.

On the robot the sensors are separate devices: their work is not on the board. The memory, latency and
soak benchmarks therefore run the twins here, in a child process with its own event loop, sharing one
simulated scenario, and Scout (``scout run`` or an App) with the *real* driver types (``wt61c``,
``lakibeam``, ``livox``, ``arduino``) against their ptys and loopback sockets.

    python -m runtime.bench._twins --dir DIR --motion rover --lakibeam 127.9.9.2:PORT \
        --livox 127.9.9.3 --arduino --popup 1.2,0.6

prints one JSON line with the endpoints once everything is open (``wt61c``/``arduino``: pty paths;
``lakibeam``: its address and the UDP port it sends to; ``livox``: its address), then runs until
SIGTERM/SIGINT and prints the twins' counters as a last JSON line.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import json
import os
import signal
import sys
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

from runtime.aio import wait_for


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m runtime.bench._twins", description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", required=True, help="folder for the pty links")
    p.add_argument("--motion", choices=("rover", "handheld"), default="rover")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wt61c", action="store_true", help="a WT61C twin on a pty (100 Hz)")
    p.add_argument("--arduino", action="store_true", help="the Arduino firmware twin on a pty")
    p.add_argument("--lakibeam", metavar="IP:PORT", default="", help="a Lakibeam1 twin on IP sending to 127.0.0.1:PORT")
    p.add_argument("--livox", metavar="IP", default="", help="a Mid-360 twin on IP (full rate)")
    p.add_argument("--popup", metavar="PERIOD,ON", default="", help="pop-up obstacle in front of the rover (s,s)")
    p.add_argument("--halts", type=int, default=0, metavar="N",
                   help="N world-fixed obstacles per lap that the scripted rover halts for (as scout demo --profile rover)")
    return p


@dataclass
class _Twins:
    """What the started twins leave behind: where they are, how to stop them, their counters."""

    endpoints: Dict[str, Any] = field(default_factory=lambda: {"pid": os.getpid()})
    stoppers: List[Any] = field(default_factory=list)
    tasks: List[asyncio.Task] = field(default_factory=list)
    stats: Dict[str, Any] = field(default_factory=dict)


def _scenario(args: argparse.Namespace) -> Tuple[Any, Optional[Any]]:
    """The one simulated scenario every twin shares, and the pop-up panel when ``--popup`` asks for it."""
    from runtime.bench._common import PopupWorld, rover_sim_settings
    from runtime.settings.sim import SimSettings
    from runtime.sim.scenario import build_scenario

    if args.halts and args.motion != "rover":
        raise SystemExit("--halts needs --motion rover")
    sc = build_scenario(rover_sim_settings(args.seed, args.halts) if args.motion == "rover"
                        else SimSettings(motion=args.motion, seed=args.seed, loop_motion=True))
    popup: Optional[PopupWorld] = None
    if args.popup and args.halts:
        raise SystemExit("--popup and --halts are two different obstacle scenarios: choose one")
    if args.popup:
        period, on = (float(x) for x in args.popup.split(","))
        popup = PopupWorld(sc.world, lambda: sc.pose_at(sc.now()), period=period, on=on, t0=sc.t0)
        sc.world = popup
    return sc, popup


def _start_serial(args: argparse.Namespace, sc: Any, tw: _Twins) -> None:
    """The pty twins: Arduino firmware, WT61C."""
    if args.arduino:
        from runtime.emulators.arduino import ArduinoEmulator, Firmware

        ard = ArduinoEmulator(os.path.join(args.dir, "arduino"), Firmware(boot_delay=0.5))
        ard.start()
        tw.endpoints["arduino"] = ard.path
        tw.stoppers.append(ard.stop)
        tw.stats["arduino"] = lambda: {"lines": len(ard.firmware.received), "watchdog_stops": ard.firmware.watchdog_stops,
                                       "motor": [ard.firmware.action, ard.firmware.speed]}
    if args.wt61c:
        from runtime.emulators.pty import PtyPort
        from runtime.emulators.wt61c import Wt61cEmulator

        imu = Wt61cEmulator(
            PtyPort(os.path.join(args.dir, "wt61c")), sc,
            motion_time=lambda t: (t - sc.t0) * sc.speed, gyro_scale=sc.speed, seed=args.seed,
        )
        imu.port.open()
        tw.endpoints["wt61c"] = imu.port.path
        tw.tasks.append(asyncio.ensure_future(imu.run()))
        tw.stats["wt61c"] = imu.stats


async def _start_udp(args: argparse.Namespace, sc: Any, tw: _Twins) -> None:
    """The loopback-socket twins: Lakibeam1, Mid-360."""
    if args.lakibeam:
        from runtime.emulators.lakibeam import LakibeamEmulator

        ip, port = args.lakibeam.rsplit(":", 1)
        lid = LakibeamEmulator(
            sc.world, sc, ("127.0.0.1", int(port)), bind=(ip, 0), frequency=10, resolution=0.25,
            time_source=sc, seed=args.seed, keep_truth=0, timestamp_start=2**32 - 30_000_000,
        )
        await lid.start()
        tw.endpoints["lakibeam"] = {"ip": ip, "dest_port": int(port)}
        tw.stats["lakibeam"] = lid.stats

        async def _stop_lidar() -> None:
            await lid.stop()

        tw.stoppers.append(_stop_lidar)
    if args.livox:
        from runtime.emulators.livox.emulator import LivoxEmulator
        from runtime.emulators.livox.state import EmulatorOptions

        # host ports 0: silent until the driver's control start-up says where to send (never onto the
        # default 56301/56401 of whatever else runs on this machine)
        opt = EmulatorOptions(
            device_ip=args.livox, host_ip="127.0.0.1", host_point_port=0, host_imu_port=0, host_state_port=0,
            discovery_port=0, mount_xyz=(0.0, 0.0, 0.25), base_height=0.1, seed=args.seed,
        )
        mid = LivoxEmulator(opt, sc, world=sc.world, clock=sc.now)
        await mid.start()
        tw.endpoints["livox"] = {"ip": args.livox}
        tw.stats["livox"] = mid.stats
        tw.stoppers.append(mid.stop)


async def _main(args: argparse.Namespace) -> Dict[str, Any]:
    """Start the twins asked for (:func:`_start_serial`, :func:`_start_udp`), print where they are,
    run until SIGTERM/SIGINT, stop them and return their counters."""
    sc, popup = _scenario(args)
    tw = _Twins()
    _start_serial(args, sc, tw)
    await _start_udp(args, sc, tw)
    print(json.dumps(tw.endpoints), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    out = {k: fn() for k, fn in tw.stats.items()}
    if popup is not None:
        out["popup_appearances"] = popup.appearances
    for t in tw.tasks:
        t.cancel()
    await asyncio.gather(*tw.tasks, return_exceptions=True)
    for s in reversed(tw.stoppers):
        r = s()
        if asyncio.iscoroutine(r):
            await r
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    from runtime import loop as loopmod

    args = _parser().parse_args(argv)
    out = loopmod.run(_main(args))
    print(json.dumps(out, default=str), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


class Twins:
    """Parent side: ``await Twins.spawn(folder, ...)`` starts the child and reads its endpoints;
    ``await twins.stop()`` ends it and returns its counters."""

    def __init__(self, proc: Any, endpoints: Dict[str, Any], log_path: str) -> None:
        self.proc = proc
        self.endpoints = endpoints
        self.log_path = log_path

    @classmethod
    async def spawn(
        cls,
        folder: str,
        motion: str = "rover",
        wt61c: bool = False,
        arduino: bool = False,
        lakibeam: str = "",
        livox: str = "",
        popup: str = "",
        seed: int = 0,
        timeout: float = 30.0,
        halts: int = 0,
    ) -> "Twins":
        from runtime.bench._common import REPO

        argv = [sys.executable, "-m", "runtime.bench._twins", "--dir", folder, "--motion", motion, "--seed", str(seed)]
        if wt61c:
            argv.append("--wt61c")
        if arduino:
            argv.append("--arduino")
        if lakibeam:
            argv += ["--lakibeam", lakibeam]
        if livox:
            argv += ["--livox", livox]
        if popup:
            argv += ["--popup", popup]
        if halts:
            argv += ["--halts", str(halts)]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        log_path = os.path.join(folder, "twins.log")
        log = open(log_path, "wb")
        try:
            proc = await asyncio.create_subprocess_exec(
                *argv, stdout=asyncio.subprocess.PIPE, stderr=log, env=env, cwd=str(REPO)
            )
        finally:
            log.close()
        assert proc.stdout is not None
        try:
            line = await wait_for(proc.stdout.readline(), timeout)
        except asyncio.TimeoutError:
            line = b""
        if not line:
            proc.kill()
            await proc.wait()
            with open(log_path, "rb") as f:
                raise RuntimeError(f"the twins did not start: {f.read()[-2000:].decode(errors='replace')}")
        return cls(proc, json.loads(line), log_path)

    async def stop(self, timeout: float = 10.0) -> Dict[str, Any]:
        proc = self.proc
        if proc.returncode is not None:
            return {"exit_code": proc.returncode}
        proc.send_signal(signal.SIGTERM)
        assert proc.stdout is not None
        try:
            rest = await wait_for(proc.stdout.read(), timeout)
            await wait_for(proc.wait(), timeout)
        except asyncio.TimeoutError:
            proc.kill()
            await proc.wait()
            return {"error": "the twins did not stop on SIGTERM (killed)"}
        lines = [ln for ln in rest.decode(errors="replace").splitlines() if ln.strip()]
        try:
            return json.loads(lines[-1]) if lines else {}
        except json.JSONDecodeError:
            return {"output": lines[-3:]}
