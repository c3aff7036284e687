"""Issue 10: a wild pose must not make the map (and so every save) huge, and a busy map worker must not
collect scans without bound.

Export (``classify`` -> map.pgm / map.png) is dense over the bounding box of every observed cell, so a
single scan placed 400 m away diagonally made each later save allocate about 400 MB (600 m: about
1 GB) — the Mid-360 memory benchmark's 1.39 GB peak. ``GridParams.max_cells`` /
``[mapping] max_map_cells`` bound that box; these tests fail without the bound.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import numpy as np

from algos.grid import GridParams, OccupancyGrid, window_side
from runtime.app import App
from tests.conftest import run_async
from tests.test_mapping_session import make_cfg, make_registered, settle, walk, with_app
from tests import product_params as pp

ANG = np.linspace(-0.75 * math.pi, 0.75 * math.pi, 541)


def ring(r: float = 8.0) -> np.ndarray:
    return np.full(ANG.shape, r)


def test_a_scan_at_a_wild_pose_is_refused_and_counted():
    g = OccupancyGrid(pp.grid(resolution=0.05, max_range=30.0))
    assert g.integrate((0.0, 0.0, 0.0), ring(), ANG)
    before = g.observed_bounds()
    assert not g.integrate((400.0, 400.0, 0.0), ring(), ANG)  # 8000 x 8000 cells: 64 M > 16 M
    assert g.stats.rejected_extent == 1 and g.stats.scans == 1
    assert g.observed_bounds() == before
    codes, _ = g.classify()
    assert codes.size <= g.max_cells
    # the map goes on growing normally next to what it has
    assert g.integrate((20.0, -15.0, 1.0), ring(), ANG)
    x0, y0, x1, y1 = g.observed_bounds()
    assert x1 * 0.05 > 27.0 and y0 * 0.05 < -22.0
    assert g.stats.rejected_extent == 1


def test_the_cap_admits_growth_up_to_it_and_never_refuses_one_scan():
    p = pp.grid(resolution=0.1, max_range=10.0, max_cells=1)
    g = OccupancyGrid(p)
    side = window_side(p.max_range, p.resolution, p.tile_size)
    assert g.max_cells == side * side  # raised to the active window: one scan always fits
    assert g.integrate((0.0, 0.0, 0.0), ring(), ANG)
    # a walk away: accepted while the box fits, refused once it would not
    results = [g.integrate((5.0 * k, 0.0, 0.0), ring(), ANG) for k in range(1, 60)]
    assert results[0] and not results[-1]
    assert results == sorted(results, reverse=True)  # once refused, further out stays refused
    x0, y0, x1, y1 = g.observed_bounds()
    assert (x1 - x0 + 1) * (y1 - y0 + 1) <= g.max_cells
    assert g.stats.rejected_extent == results.count(False)
    # 0 = unbounded
    assert OccupancyGrid(pp.grid(max_cells=0)).max_cells == 0
    assert pp.grid(max_cells=-1).check()


def test_the_session_does_not_map_a_wild_pose_and_counts_it(tmp_path):
    async def script(app: App):
        await app.control.call("map.start", {})
        await walk(app, 10)
        await settle(app)
        wild = (900.0, -700.0, 0.3)
        app.bus.publish("scan.registered", make_registered(app.clock(), wild))
        await asyncio.sleep(0.05)
        await settle(app)
        st = await app.control.call("map.status", {})
        return dict(app.mapping.counters), st

    (c, st), _ = run_async(with_app(make_cfg(tmp_path, min_travel=0.0), script))
    assert c["rejected_extent"] == 1
    assert c["scans_integrated"] >= 5
    w, h = st["map_size_m"]
    assert w < 50.0 and h < 50.0  # the room, not a 900 m x 700 m box


def test_a_busy_map_worker_holds_at_most_queue_depth_scans(tmp_path):
    depth = 6
    gate = threading.Event()

    async def script(app: App):
        await app.control.call("map.start", {})
        m = app.mapping
        m.worker.submit(gate.wait, 30.0)  # the worker is held, as by a long save or a starved process
        try:
            await walk(app, 40, dt=0.01)
            await asyncio.sleep(0.2)
            held = (len(m._jobs), len(m.backlog))
        finally:
            gate.set()
        await settle(app)
        return held, dict(m.counters)

    (held, c), _ = run_async(with_app(make_cfg(tmp_path, queue_depth=depth, min_travel=0.0), script))
    jobs, pending = held
    assert jobs <= depth and pending <= depth
    assert c["dropped_queue_full"] > 0 and c["worker_backlog"] > 0
    assert c["scans_integrated"] <= 2 * depth
