"""``scout bench grid``: occupancy-grid update cost vs map size, and the cost of saving a big map.

1. **Flatness.** The same walk through the same local geometry (a furnished 12 m x 9 m room, ranges
   computed around each pose) is integrated into a grid that holds only a 20 m x 20 m map, and into
   one that first grew to 200 m x 200 m. The update cost must not depend on the map's size: the
   median time per scan of the two must agree within ±20 %. Both 1440-beam (Lakibeam at 0.25°) and
   360-beam scans are measured.
2. **Saving** a 200 m x 200 m map at 0.05 m (16 M cells): ``mapsave.save_session`` into a temp folder
   (classification, map.pgm, map.yaml, map.png with a trajectory, trajectory.tum, session.json, every
   file fsynced), the median of ``--repeat`` runs; target < 1 s here. The save runs on a worker thread
   while the event loop runs a 5 ms timer, whose lateness is the loop stall a save causes (budget:
   p99 <= 10 ms).

Times are wall-clock medians on one core (set OPENBLAS_NUM_THREADS=1; ``scout bench`` does).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

from algos.grid import OccupancyGrid
from runtime.settings.mapping import MappingSettings
from runtime.tasks.mapping.builder import grid_params
from runtime import mapsave
from runtime.bench._common import check
from runtime.commands.common import positive_float, positive_int

NAME = "grid"
BUDGET = (
    "grid update per scan flat within ±20 percent between a 20 m and a 200 m map; save of a 200 m x 200 m map "
    "at 0.05 m < 1 s; loop stall during a save p99 <= 10 ms"
)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scans", type=positive_int, default=200, help="scans timed per case")
    p.add_argument("--repeat", type=positive_int, default=3, help="saves timed (median reported)")
    p.add_argument("--size", type=positive_float, default=200.0, help="side of the big map (m)")
    p.add_argument("--resolution", type=positive_float, default=0.05, help="cell size (m)")
    p.add_argument("--dir", default=None, help="folder for the save test (default: a temp folder)")


# -- a local world: a room with furniture, ranges computed around each pose --------------------------

_ROOM = (-6.0, 6.0, -4.5, 4.5)
_BOXES = [(-3.0, -2.0, 1.0, 2.5), (2.0, 3.2, -3.0, -2.2), (0.5, 1.0, 2.5, 4.5), (-5.0, -4.2, -3.5, -1.0)]


def _box_hits(ox: float, oy: float, c: np.ndarray, s: np.ndarray, box: Tuple[float, float, float, float]) -> np.ndarray:
    """Distance along each ray to an axis-aligned box (inf if missed), slab method."""
    x0, x1, y0, y1 = box
    with np.errstate(divide="ignore", invalid="ignore"):
        tx0, tx1 = (x0 - ox) / c, (x1 - ox) / c
        ty0, ty1 = (y0 - oy) / s, (y1 - oy) / s
    tmin = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    tmax = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def room_scan(x: float, y: float, yaw: float, angles: np.ndarray) -> np.ndarray:
    """Ranges from (x, y) inside the room (walls + boxes), 2 % of beams without a return."""
    a = angles + yaw
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (_ROOM[1] - x) / c, (_ROOM[0] - x) / c)
        ty = np.where(s > 0, (_ROOM[3] - y) / s, (_ROOM[2] - y) / s)
    r = np.minimum(np.abs(tx), np.abs(ty))
    for b in _BOXES:
        r = np.minimum(r, _box_hits(x, y, c, s, b))
    r[::50] = np.inf
    return r


def _walk(n: int) -> List[Tuple[float, float, float]]:
    """A loop inside the room (local coordinates)."""
    return [(3.5 * math.cos(2 * math.pi * k / n), 2.5 * math.sin(2 * math.pi * k / n), 2 * math.pi * k / n + 1.0) for k in range(n)]


def _grow(g: OccupancyGrid, size: float) -> None:
    """Fill a size x size area with scans (a lattice of poses 15 m apart, 5..10 m ranges)."""
    angles = np.radians(np.linspace(-180, 180, 720, endpoint=False))
    rng = np.random.default_rng(0)
    half = size / 2
    for x in np.arange(-half + 10, half - 9.9, 15.0):
        for y in np.arange(-half + 10, half - 9.9, 15.0):
            r = rng.uniform(5.0, 10.0, angles.shape[0])
            r[::90] = 10.0  # reach the edge of the area
            g.integrate((float(x), float(y), 0.0), r, angles)


def _flatness(args: argparse.Namespace) -> Dict[str, Any]:
    """Small-map and big-map scans interleaved one by one, so machine noise hits both alike."""
    res = args.resolution
    out: Dict[str, Any] = {}
    big_centre = (37.0, -41.0)
    for beams in (1440, 360):
        fov = 270.0 if beams == 1440 else 360.0
        angles = np.radians(np.linspace(-fov / 2, fov / 2, beams, endpoint=False))
        small = OccupancyGrid(grid_params(MappingSettings(resolution=res)))
        _grow(small, 20.0)
        big = OccupancyGrid(grid_params(MappingSettings(resolution=res)))
        _grow(big, args.size)
        walk = _walk(max(args.scans, 20))
        scans = [room_scan(lx, ly, yaw, angles) for lx, ly, yaw in walk]
        t_small: List[float] = []
        t_big: List[float] = []
        for rep in range(2):  # the first lap warms both grids up (window placement, caches)
            for k, ((lx, ly, yaw), r) in enumerate(zip(walk, scans)):
                for g, (cx, cy), acc in ((small, (0.0, 0.0), t_small), (big, big_centre, t_big)):
                    t0 = time.perf_counter()
                    g.integrate((cx + lx, cy + ly, yaw), r, angles, stamp=float(k))
                    if rep:
                        acc.append(time.perf_counter() - t0)
        ms, mb = statistics.median(t_small) * 1e3, statistics.median(t_big) * 1e3
        sb, b = small.observed_bounds(), big.observed_bounds()
        out[f"{beams}_beams"] = {
            "small_map_m": [round((sb[2] - sb[0] + 1) * res, 1), round((sb[3] - sb[1] + 1) * res, 1)],
            "big_map_m": [round((b[2] - b[0] + 1) * res, 1), round((b[3] - b[1] + 1) * res, 1)],
            "ms_per_scan_small": round(ms, 3),
            "ms_per_scan_big": round(mb, 3),
            "p90_ms_small": round(float(np.percentile(t_small, 90)) * 1e3, 3),
            "p90_ms_big": round(float(np.percentile(t_big, 90)) * 1e3, 3),
            "big_over_small": round(mb / ms, 3),
            "flat_within_20pct": abs(mb / ms - 1.0) <= 0.2,
            "cells_per_scan": small.stats.cells_updated // max(small.stats.scans, 1),
            "scans_timed": len(t_small),
            "big_map_memory_mb": round(big.memory_bytes() / 2**20, 1),
        }
    return out


async def _save_with_probe(folder: Path, grid: OccupancyGrid, traj: np.ndarray) -> Tuple[mapsave.SaveResult, List[float]]:
    loop = asyncio.get_running_loop()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    lags: List[float] = []
    period = 0.005
    fut = loop.run_in_executor(pool, lambda: mapsave.save_session(folder, grid, traj, {"bench": True}))
    due = time.monotonic() + period
    while not fut.done():
        await asyncio.sleep(max(0.0, due - time.monotonic()))
        now = time.monotonic()
        lags.append(max(0.0, now - due))
        due = max(due + period, now)
    res = await fut
    pool.shutdown()
    return res, lags


async def _idle_probe(seconds: float) -> List[float]:
    """The same 5 ms timer with nothing else running: the machine's own noise, for comparison."""
    lags: List[float] = []
    period = 0.005
    end = time.monotonic() + seconds
    due = time.monotonic() + period
    while time.monotonic() < end:
        await asyncio.sleep(max(0.0, due - time.monotonic()))
        now = time.monotonic()
        lags.append(max(0.0, now - due))
        due = max(due + period, now)
    return lags


def _save(args: argparse.Namespace) -> Dict[str, Any]:
    res = args.resolution
    g = OccupancyGrid(grid_params(MappingSettings(resolution=res)))
    _grow(g, args.size)
    b = g.observed_bounds()
    n = 3000  # a 300 s walk at 10 Hz
    k = np.arange(n)
    traj = np.column_stack([k * 0.1, 60 * np.cos(k / 300), 60 * np.sin(k / 200), k * 0.01])
    totals, lags_all, last = [], [], None
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        for i in range(max(1, args.repeat)):
            folder = Path(d) / f"s{i % 2}"  # alternate: a fresh save, then a replacing one
            t0 = time.perf_counter()
            last, lags = asyncio.run(_save_with_probe(folder, g, traj))
            totals.append(time.perf_counter() - t0)
            lags_all += lags
    assert last is not None
    idle = asyncio.run(_idle_probe(1.0))
    return {
        "map_cells": [last.width, last.height],
        "map_m": [round((b[2] - b[0] + 1) * res, 1), round((b[3] - b[1] + 1) * res, 1)],
        "save_s_median": round(statistics.median(totals), 3),
        "save_s_all": [round(t, 3) for t in totals],
        "under_1_s": statistics.median(totals) < 1.0,
        "split_s_last": {k: round(v, 4) for k, v in last.timings.items()},
        "file_bytes": last.files,
        "loop_stall_ms_during_save": {
            "p50": round(float(np.percentile(lags_all, 50)) * 1e3, 2),
            "p99": round(float(np.percentile(lags_all, 99)) * 1e3, 2),
            "max": round(max(lags_all) * 1e3, 2),
            "n": len(lags_all),
        },
        "loop_stall_ms_idle_baseline": {
            "p50": round(float(np.percentile(idle, 50)) * 1e3, 2),
            "p99": round(float(np.percentile(idle, 99)) * 1e3, 2),
            "max": round(max(idle) * 1e3, 2),
            "n": len(idle),
        },
        "grid_memory_mb": round(g.memory_bytes() / 2**20, 1),
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    for name, default in (("scans", 200), ("repeat", 3), ("size", 200.0), ("resolution", 0.05), ("dir", None)):
        if not hasattr(args, name):
            setattr(args, name, default)
    out = {"flatness": _flatness(args), "save": _save(args)}
    flat = all(v["flat_within_20pct"] for v in out["flatness"].values())
    out["verdict"] = {
        "update_flat": flat,
        "save_under_1_s": out["save"]["under_1_s"],
        "save_stall_p99_under_10_ms": out["save"]["loop_stall_ms_during_save"]["p99"] <= 10.0,
    }
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    rows = [check(f"update per scan, {case}: 200 m map / 20 m map", r.get("big_over_small"), budget="within 1 +- 0.2",
                  ok=bool(r.get("flat_within_20pct"))) for case, r in fig.get("flatness", {}).items()]
    save = fig.get("save", {})
    rows.append(check("save of the big map (median)", save.get("save_s_median"), "s", budget="< 1 s",
                      ok=bool(save.get("under_1_s"))))
    rows.append(check("loop stall during the save, p99", (save.get("loop_stall_ms_during_save") or {}).get("p99"), "ms",
                      limit=10.0))
    return rows
