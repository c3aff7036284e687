"""``scout bench imu``: WT61C codec throughput and end-to-end sample age through the real driver.

The emulator runs in its own process (a device keeps sending while Scout is busy) and writes into a
pty; Scout's serial transport, codec and bus deliver the samples to a consumer on the loop. Each
reading's device yaw encodes the host time it was written (``YawClockMotion``), so two ages are
measured at the consumer: from the sample's ``stamp`` (what downstream code sees; its receive time is
taken when the read happens, so a loop held before the read does not show here) and from the time the
reading was taken (its slot on the emulator's 100 Hz grid: the true end-to-end delay, including the
emulator process's own scheduling on a shared machine). Scenarios: an idle loop, and a loop loaded by a
task that holds it for ``--block-ms`` every ``--period-ms`` (a scan-matching step, say).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import math
import os
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List

from runtime.bench._common import check
from runtime.commands.common import nonneg_float, positive_float

NAME = "imu"
BUDGET = "WT61C codec >= 10x its 100 Hz line rate; sample age p99 below two frame periods (20 ms) on an idle loop"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=5.0, help="duration of each scenario (default 5 s)")
    p.add_argument("--block-ms", type=nonneg_float, default=8.0, help="loaded scenario: loop held this long ...")
    p.add_argument("--period-ms", type=positive_float, default=25.0, help="... every this often")


def _pct(xs: List[float], q: float) -> float:
    if not xs:
        return math.nan
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


async def _scenario(path: str, t0: float, seconds: float, block: float, period: float) -> Dict[str, Any]:
    from runtime.bus import Bus
    from drivers.serial_link import SerialLink
    from drivers.wt61c import Wt61cDecoder

    bus = Bus()
    dec = Wt61cDecoder("bench", "imu_link", 115200)

    def on_data(data: bytes, recv: float) -> None:
        for s in dec.feed(data, recv):
            bus.publish("imu", s)

    link = SerialLink(path, 115200, on_data, silence_timeout=1.0)
    sub = bus.subscribe("imu", "consumer", depth=4, policy="latest")
    task = asyncio.ensure_future(link.run())
    ages: List[float] = []
    dropped0 = 0
    true_ages: List[float] = []

    async def load() -> None:
        while True:
            await asyncio.sleep(period)
            end = time.perf_counter() + block
            while time.perf_counter() < end:
                pass

    loader = asyncio.ensure_future(load()) if block > 0 else None
    try:
        deadline = time.monotonic() + 3.0
        while not link.connected and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        sub.drain()
        dropped0 = sub.dropped
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = await sub.get()
            now = time.monotonic()
            ages.append(now - msg.stamp)
            yaw = msg.device_rpy[2] % (2 * math.pi)
            k = round(((now - t0) - yaw) / (2 * math.pi))
            true_ages.append(now - (t0 + yaw + 2 * math.pi * k))
    finally:
        if loader is not None:
            loader.cancel()
        link.close()
        await asyncio.gather(task, *( [loader] if loader else [] ), return_exceptions=True)
    return {
        "samples": len(ages),
        "rate_hz": round(len(ages) / seconds, 1),
        "dropped_by_consumer_mailbox": sub.dropped - dropped0,
        "age_vs_stamp_ms": {"p50": round(_pct(ages, 50) * 1e3, 2), "p99": round(_pct(ages, 99) * 1e3, 2),
                            "max": round(max(ages) * 1e3, 2) if ages else None},
        "age_vs_sample_time_ms": {"p50": round(_pct(true_ages, 50) * 1e3, 2), "p99": round(_pct(true_ages, 99) * 1e3, 2),
                            "max": round(max(true_ages) * 1e3, 2) if true_ages else None},
        "checksum_failures": dec.parser.checksum_failures,
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime.devices.wt61c.decode import bench_decode
    from runtime.loop import run as run_loop

    seconds = getattr(args, "seconds", 5.0)
    block = getattr(args, "block_ms", 8.0) / 1e3
    period = getattr(args, "period_ms", 25.0) / 1e3
    out: Dict[str, Any] = {"codec": bench_decode()}
    tmp = tempfile.mkdtemp(prefix="scout-bench-imu-")
    path = os.path.join(tmp, "tty")
    t0 = time.monotonic()
    emu = subprocess.Popen(
        [sys.executable, "-m", "runtime.emulators.wt61c", "--port", path, "--motion", "yawclock",
         "--t0", repr(t0), "--quiet-sensor"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert emu.stdout is not None
        emu.stdout.readline()  # the emulator prints its port once it is open
        out["idle"] = run_loop(_scenario(path, t0, seconds, 0.0, period), "auto")
        out[f"loaded_{getattr(args, 'block_ms', 8.0):g}ms_every_{getattr(args, 'period_ms', 25.0):g}ms"] = run_loop(
            _scenario(path, t0, seconds, block, period), "auto"
        )
    finally:
        emu.terminate()
        emu.wait(5)
        try:
            os.rmdir(tmp)
        except OSError:
            pass
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    rows = [check("WT61C codec, multiple of its line rate", (fig.get("codec") or {}).get("x_line_rate"), "x",
                  limit=10.0, higher_is_better=True)]
    idle = fig.get("idle") or {}
    rows.append(check("idle loop: sample age p99 (from the reading's time)",
                      (idle.get("age_vs_sample_time_ms") or {}).get("p99"), "ms", limit=20.0))
    rows.append(check("idle loop: sample age p99 (from its stamp)", (idle.get("age_vs_stamp_ms") or {}).get("p99"), "ms"))
    for k, r in fig.items():
        if k.startswith("loaded_") and isinstance(r, dict):
            rows.append(check(f"{k.replace('_', ' ')}: sample age p99", (r.get("age_vs_sample_time_ms") or {}).get("p99"), "ms"))
    return rows
