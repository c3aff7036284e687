"""``scout bench safety``: obstacle -> STOP latency of a real ``scout run`` against the device twins.

A rover on the bench: this process runs the two twins, the Arduino firmware on a pty
(:mod:`runtime.emulators.arduino`) and the Lakibeam1 sending real 1206-byte packets over loopback UDP
(:mod:`runtime.emulators.lakibeam`), ray-cast from a scripted pose in a world with one wall ahead.
``scout run`` runs as a subprocess with the real ``arduino`` and ``lakibeam`` drivers against them.

Scripted obstacle: :class:`SwitchPose` places the rover far from the wall (CLEAR) or close to it
(CRITICAL); :meth:`Rig.schedule_pose` switches at the exact simulated time at which a revolution of the
twin begins, so one whole scan is the first to contain the obstacle, and the host time at which that
scan's last packet was sent is known (:class:`RecordingLakibeam` records every packet). The latency is
from that send to the moment the firmware twin read ``STOP``, i.e. UDP, the driver's assembly, the
classifier, the decision, the motor link and the pty, in a separate process. Issue 6's budget: one
scan period + 20 ms. The same rig drives tests/test_safety_process.py (SIGTERM, ``kill -9``).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import asyncio
import math
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import argparse
import statistics
import tempfile

from runtime.bench._common import check
from runtime.commands.common import positive_int
from runtime.emulators.arduino import ArduinoEmulator, Firmware
from runtime.emulators.lakibeam import LakibeamEmulator, RealTime
from runtime.sim.world import World

REPO = Path(__file__).resolve().parents[2]

#: Wall across the rover's path: its near face at x = WALL_X - 0.1 in the world.
WALL_X = 6.1
FAR_X = 0.0  # face 6.0 m ahead of the sensor: CLEAR
NEAR_X = 5.45  # face 0.55 m ahead of the sensor (at base_link): 0.25 m beyond the footprint -> CRITICAL


class SwitchPose:
    """Pose source with a scheduled switch: ``pose_at(t)`` is ``before`` until sim time ``t_switch``."""

    def __init__(self, x: float = FAR_X) -> None:
        self.before: Tuple[float, float, float] = (x, 0.0, 0.0)
        self.after: Tuple[float, float, float] = (x, 0.0, 0.0)
        self.t_switch = math.inf

    def pose_at(self, t: float) -> Tuple[float, float, float]:
        return self.after if t >= self.t_switch else self.before

    def settle(self) -> None:
        self.before = self.after
        self.t_switch = math.inf


class RecordingLakibeam(LakibeamEmulator):
    """Records ``(first stream point, host send time)`` of every packet it emits. The time is taken
    just before ``sendto``: taken after it, the receiving process (woken by the datagram) may run
    first on a busy machine and the recorded time would be late, making latencies look shorter."""

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        self.sent: List[Tuple[int, float]] = []
        self._p0 = -1

    def _emit(self, p0: int) -> None:
        self._p0 = p0
        super()._emit(p0)

    def _send(self, data: bytes) -> None:
        self.sent.append((self._p0, time.monotonic()))
        super()._send(data)


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rig_config(
    tmp: Path, arduino_path: str, udp_port: int, frequency: int = 10, extra: str = "", loop: str = "auto"
) -> str:
    return f"""
profile = "bench-rover"
[control]
socket = "{tmp / 'ctl.sock'}"
[logging]
level = "info"
[runtime]
shutdown_timeout = 10.0
loop = "{loop}"
[mapping]
maps_dir = "{tmp / 'maps'}"
[devices.motor]
type = "arduino"
port = "{arduino_path}"
heartbeat_period = 0.25
boot_wait = 0.5
[devices.lidar]
type = "lakibeam"
host = "127.0.0.1"
port = {udp_port}
device_ip = "127.0.0.2"
frequency = {frequency}
resolution = 0.25
{extra}
"""


class Rig:
    """Emulators in this process; ``scout run`` in a subprocess (``start_runtime``)."""

    def __init__(self, tmp: Path, frequency: int = 10, boot_delay: float = 0.3, loop: str = "auto") -> None:
        self.tmp = tmp
        self.frequency = frequency
        self.loop = loop
        self.arduino = ArduinoEmulator(str(tmp / "arduino"), Firmware(boot_delay=boot_delay))
        self.pose = SwitchPose()
        self.port = free_udp_port()
        self.time = RealTime()
        world = World.from_dict({"box": [{"center": [WALL_X, 0.0], "size": [0.2, 8.0], "height": 1.0}]})
        self.lidar = RecordingLakibeam(
            world,
            self.pose,
            ("127.0.0.1", self.port),
            bind=("127.0.0.2", 0),
            frequency=frequency,
            resolution=0.25,
            noise=0.003,
            time_source=self.time,
        )
        self.proc: Optional[asyncio.subprocess.Process] = None
        self.log_path = tmp / "scout.log"

    async def start(self) -> None:
        self.arduino.start()
        await self.lidar.start()

    async def start_runtime(self, config_text: Optional[str] = None) -> asyncio.subprocess.Process:
        cfg = self.tmp / "scout.toml"
        cfg.write_text(config_text or rig_config(self.tmp, self.arduino.path, self.port, self.frequency, loop=self.loop))
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._log = open(self.log_path, "wb")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "runtime.cli", "run", "--config", str(cfg),
            stdout=self._log, stderr=self._log, env=env, cwd=str(REPO),
        )
        return self.proc

    async def stop(self) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()
        if getattr(self, "_log", None) is not None:
            self._log.close()
        await self.lidar.stop()
        self.arduino.stop()

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    # -- scripted obstacle ------------------------------------------------------------------------
    def revolution_start(self, k: int) -> float:
        """Simulated time at which stream revolution ``k`` begins."""
        lid = self.lidar
        return lid._stream_t0 + (k * lid.n - lid._stream_p0) * lid.point_period

    def schedule_pose(self, x: float, lead: float = 0.05) -> int:
        """Switch the rover to ``x`` at the start of the next revolution at least ``lead`` s ahead;
        returns that revolution's index."""
        lid = self.lidar
        now = self.time.now()
        k = int(math.ceil(((now + lead - lid._stream_t0) / lid.point_period + lid._stream_p0) / lid.n))
        self.pose.after = (x, 0.0, 0.0)
        self.pose.t_switch = self.revolution_start(k)
        return k

    def last_packet_time(self, k: int) -> Optional[float]:
        """Host send time of the packet holding the last point of revolution ``k`` (None: not yet)."""
        last_point = (k + 1) * self.lidar.n - 1
        for p0, t in reversed(self.lidar.sent):
            if p0 <= last_point < p0 + 192:
                return t
            if p0 + 192 <= last_point:
                return None
        return None


async def wait_for(pred: Any, timeout: float = 10.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(step)
    return bool(pred())


def firmware_summary(fw: Firmware) -> Dict[str, Any]:
    return {
        "motor": (fw.action, fw.speed),
        "changes": [(round(c.t, 3), c.action, c.speed, c.cause) for c in fw.changes[-6:]],
        "last_lines": [(round(t, 3), ln) for t, ln in fw.received[-6:]],
    }


# -- the benchmark ---------------------------------------------------------------------------------------

NAME = "safety"
BUDGET = "obstacle entering the critical zone -> STOP at the Arduino within one scan period + 20 ms (issue 6)"
EXPLICIT_ONLY = True  # runs a service process for a minute: only when asked for by name


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cycles", type=positive_int, default=40, help="obstacle appearances to time")
    p.add_argument("--frequency", type=int, default=10, choices=(10, 20, 25, 30), help="LiDAR scan rate (Hz)")
    p.add_argument("--loop", default="auto", choices=("auto", "uvloop", "asyncio"), help="event loop of the service")


def _pct(xs: List[float], q: float) -> float:
    s = sorted(xs)
    k = (len(s) - 1) * q / 100.0
    lo = int(math.floor(k))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


async def measure(tmp: Path, cycles: int, frequency: int, loop: str = "auto") -> Dict[str, Any]:
    from runtime.control import request

    rig = Rig(tmp, frequency=frequency, loop=loop)
    await rig.start()
    lat: List[float] = []
    try:
        await rig.start_runtime()
        fw = rig.arduino.firmware
        if not await wait_for(lambda: fw.action == "forward" and fw.speed == 150, 30.0):
            raise RuntimeError(f"the rover never drove: {firmware_summary(fw)}\n{rig.log()[-2000:]}")
        for _ in range(cycles):
            await asyncio.sleep(0.15)
            n0 = len(fw.changes)
            k = rig.schedule_pose(NEAR_X)
            if not await wait_for(lambda: len(fw.changes) > n0 and not fw.moving, 5.0):
                raise RuntimeError(f"no STOP: {firmware_summary(fw)}")
            stop = next(c for c in fw.changes[n0:] if c.action == "stop")
            if not await wait_for(lambda: rig.last_packet_time(k) is not None, 2.0):
                raise RuntimeError("the obstacle scan's last packet was never sent")
            last = rig.last_packet_time(k)
            assert last is not None
            lat.append(stop.t - last)
            rig.pose.settle()  # stay at the wall until the switch back
            rig.schedule_pose(FAR_X)
            if not await wait_for(lambda: fw.speed == 150, 10.0):
                raise RuntimeError(f"the rover did not drive on: {firmware_summary(fw)}")
            rig.pose.settle()
        loop = asyncio.get_running_loop()
        st = await loop.run_in_executor(None, request, str(tmp / "ctl.sock"), "status")
    finally:
        await rig.stop()
    budget = 1.0 / frequency + 0.020
    lidar = st.get("lakibeam:lidar", {})
    return {
        "cycles": len(lat),
        "frequency_hz": frequency,
        "budget_ms": round(budget * 1e3, 1),
        "last_packet_to_stop_ms": {
            "p50": round(_pct(lat, 50) * 1e3, 2),
            "p99": round(_pct(lat, 99) * 1e3, 2),
            "min": round(min(lat) * 1e3, 2),
            "max": round(max(lat) * 1e3, 2),
            "mean": round(statistics.mean(lat) * 1e3, 2),
        },
        "within_budget": f"{sum(1 for x in lat if x <= budget)}/{len(lat)}",
        "in_service": {
            "scan_assembly_ms (last packet received -> scan published)": lidar.get("latency_ms"),
            "decision_ms (scan received -> STOP published)": st.get("drive", {}).get("obstacle_stop_latency_ms"),
            "motor_link_ms (drive command -> line written)": st.get("motor.motor", {}).get("command_latency_ms"),
            "loop_stall_ms": st.get("loop_stall_ms"),
            "loop": st.get("loop"),
        },
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime.loop import run as run_loop

    with tempfile.TemporaryDirectory(prefix="scout-bench-safety-") as d:
        return run_loop(measure(Path(d), args.cycles, args.frequency, args.loop))


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    lat = fig.get("last_packet_to_stop_ms") or {}
    return [
        check("last packet -> STOP at the Arduino, p99", lat.get("p99"), "ms", limit=fig.get("budget_ms")),
        check("cycles within the budget", fig.get("within_budget")),
    ]
