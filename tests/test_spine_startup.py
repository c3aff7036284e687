"""Start-up must not stall the loop (issue 14 item 10): every run used to begin with "unhealthy: loop
stalled 600-1600 ms", the first import of scipy & co. (through the task modules) counted as a stall.

Both checks are deterministic (no timing bound): the stall probe's clock starts when the probe runs,
and the heavy imports happen when the App is made, not while it runs.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from runtime.commands.demo import format_summary
from runtime.loop import StallProbe
from tests.conftest import run_async

REPO = Path(__file__).resolve().parents[1]


def test_set_up_before_the_probe_starts_is_not_a_stall():
    probe = StallProbe(0.05)
    time.sleep(0.3)  # set-up between making the probe and the loop running it (imports, building)
    assert probe.stalled_for() == 0.0

    async def main():
        before = time.monotonic()
        task = asyncio.ensure_future(probe.run())
        while probe.lags.count < 2:
            await asyncio.sleep(0.01)
        task.cancel()
        return before

    before = run_async(main())
    assert probe.last_tick is not None and probe.last_tick >= before


#: Modules whose first import is the slow part of start-up (scipy alone ~0.9 s here, more on a board).
HEAVY = ("scipy", "numpy", "algos", "runtime.tasks", "runtime.devices", "runtime.pipeline2d")

_AUDIT = textwrap.dedent(
    """
    import asyncio, os, sys, time
    from runtime import config, loop as loopmod
    from runtime.app import App

    cfg = config.load("config/sim.toml")
    seen = []

    async def main():
        app = App(cfg)
        armed = [True]
        sys.addaudithook(lambda event, args: seen.append(args[0]) if event == "import" and armed[0] else None)

        def ready():
            async def stop():
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline and not all(
                        d.health.state == "connected" for d in app.devices.values()):
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.5)  # a few scans through odometry and mapping
                armed[0] = False
                app.request_stop("test done")
            asyncio.ensure_future(stop())

        await app.run(ready=ready)
        print("CONNECTED" if all(d.health.state == "connected" for d in app.devices.values()) else "NOT CONNECTED")

    loopmod.run(main(), os.environ.get("SCOUT_LOOP", "auto"))
    print("IMPORTED", " ".join(sorted(set(seen))))
    """
)


def test_heavy_imports_happen_before_the_app_runs(tmp_path):
    """Every module imported while ``App.run`` runs a sim config (until both devices are connected and
    data flows), recorded with an audit hook in a fresh interpreter; none of the heavy ones may be
    among them. (The emulators and the simulated world, ~0.1 s, still load when their device starts.)"""
    env = dict(os.environ, SCOUT_RUN_DIR=str(tmp_path), OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", _AUDIT], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "CONNECTED" in lines, out.stdout + out.stderr
    imported = next(l for l in lines if l.startswith("IMPORTED")).split()[1:]
    late = [m for m in imported if m.split(".")[0] in HEAVY or m.startswith(HEAVY)]
    assert not late, f"imported while the loop runs: {late}"


def test_demo_summary_shows_the_maximum_stall():
    text = format_summary({"profile": "handheld", "loop_stall_ms": {"p50": 0.8, "p99": 11.7, "max": 31.2}})
    assert "loop stall: p50 0.8 ms, p99 11.7 ms, max 31.2 ms" in text
