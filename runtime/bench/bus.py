"""``scout bench bus``: cost of the message bus per message (publish, fan-out, async delivery)."""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import statistics
import time
from typing import Any, Dict, List

import numpy as np

from runtime.bus import Bus
from runtime.bench._common import check
from runtime.commands.common import positive_int
from runtime.messages import ImuSample

NAME = "bus"
BUDGET = "no budget of its own; reported per message so the 2-D pipeline budget can be apportioned"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--messages", type=positive_int, default=100_000, help="messages per repetition")
    p.add_argument("--repeat", type=positive_int, default=5, help="repetitions (the median is reported)")


def _msg(i: int) -> ImuSample:
    return ImuSample(stamp=float(i), recv=time.monotonic(), device="imu", accel=(0.0, 0.0, 9.81), gyro=(0.0, 0.0, 0.0))


def _publish_only(n: int, subscribers: int) -> float:
    bus = Bus()
    subs = [bus.subscribe("imu", f"s{i}", depth=4) for i in range(subscribers)]
    msgs = [_msg(i) for i in range(1000)]
    t0 = time.perf_counter()
    pub = bus.topic("imu").publish
    for i in range(n):
        pub(msgs[i % 1000])
    dt = time.perf_counter() - t0
    assert all(s.dropped > 0 for s in subs)
    return dt / n


async def _end_to_end(n: int, batch: int) -> float:
    bus = Bus()
    sub = bus.subscribe("imu", "consumer", depth=64, policy="all")
    msgs = [_msg(i) for i in range(1000)]
    done = asyncio.Event()
    got = 0

    async def consumer() -> None:
        nonlocal got
        async for _ in sub:
            got += 1
            if got == n:
                done.set()
                return

    task = asyncio.ensure_future(consumer())
    await asyncio.sleep(0)
    t0 = time.perf_counter()
    pub = bus.topic("imu").publish
    for i in range(n):
        pub(msgs[i % 1000])
        if i % batch == batch - 1:
            await asyncio.sleep(0)  # let the consumer run, as a real producer's callback would
    await done.wait()
    dt = time.perf_counter() - t0
    await task
    return dt / n


def run(args: argparse.Namespace) -> Dict[str, Any]:
    n = getattr(args, "messages", 100_000)
    reps = getattr(args, "repeat", 5)
    from runtime.loop import loop_factory

    out: Dict[str, Any] = {}
    for subs in (1, 3):
        out[f"publish_us_{subs}_subscribers"] = round(
            statistics.median(_publish_only(n, subs) for _ in range(reps)) * 1e6, 3
        )
    for kind in ("asyncio", "uvloop"):
        try:
            factory = loop_factory(kind)  # type: ignore[arg-type]
        except RuntimeError:
            continue
        for batch in (1, 32):
            times = []
            for _ in range(reps):
                loop = factory()
                try:
                    times.append(loop.run_until_complete(_end_to_end(n, batch)))
                finally:
                    loop.close()
            key = f"publish_to_consumer_us_{kind}_wake_every_{batch}"
            out[key] = round(statistics.median(times) * 1e6, 3)
    out["messages"] = n
    out["repeat"] = reps
    out["numpy"] = np.__version__
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    """Figures only: the bus has no budget of its own."""
    return [check(k.replace("_us_", " ").replace("_", " "), v, "us/msg") for k, v in fig.items() if k.startswith("publish")]
