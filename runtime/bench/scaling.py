"""``scout bench scaling``: how the costs grow — grid update and map save against map size, scan
matching against beam count — stated as the growth exponent measured.

* **Grid update vs map size.** A grid is first grown to S m x S m (S in ``--sizes``: a lattice of
  720-beam scans covering the square), then the same 1440-beam scans (Lakibeam at 0.25°, 270° of
  returns, a furnished room around each pose: :func:`runtime.bench.grid.room_scan`) are integrated at
  the map's far corner. Median ms per scan per size, and the exponent ``b`` of ``t ∝ area^b`` fitted in
  log-log: 0 means the update does not depend on the map's size (the active-window design).
* **Save vs map size.** ``mapsave.save_session`` (classification, map.pgm, map.yaml, map.png with a
  trajectory, trajectory.tum, session.json, all fsynced and committed atomically) of each grown grid,
  the median of ``--repeat``; exponent of ``t ∝ cells^b`` (1 = linear in the map's cells).
* **Scan matching vs beams.** :class:`algos.icp.Matcher` with the ``[odometry]`` defaults on scans
  ray-cast in the simulator's building (``runtime.sim.world``) from poses along the handheld route,
  each matched against the scan 0.1 s earlier (about 0.12 m and a few degrees apart) from a first
  guess 6 cm / 1° off the truth (what a gyro prior leaves), for each beam count in ``--beams`` over
  the Lakibeam's 270°: median ms per match and per reference build (kd-tree + segment table, once per
  keyframe in the odometry), and the exponent of ``t ∝ beams^b``.

Timing: sizes and beam counts are interleaved call by call, and compute is timed as the thread's CPU
time, so that other work on a shared machine does not bend the curves; saves (which fsync) are timed
on the wall clock.

No budget of its own (BRIEF §4 asks for the growth to be stated); the verdict fields say whether the
measured growth is the design's: update flat (|b| < 0.1), save about linear in cells (b <= 1.15),
matching about linear in beams (b <= 1.2; a kd-tree search is N log N).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np

from runtime.settings.mapping import MappingSettings
from runtime.tasks.mapping.builder import grid_params
from runtime.bench._common import check, machine
from runtime.commands.common import positive_float, positive_int

NAME = "scaling"
BUDGET = "no budget: growth stated (grid update vs map area ~ flat, save ~ linear in cells, matching ~ linear in beams)"
EXPLICIT_ONLY = True  # grows and saves maps up to 200 m x 200 m: a minute or two


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="25,50,100,200", help="map sides (m), comma-separated")
    p.add_argument("--beams", default="180,360,720,1440,2880", help="beam counts, comma-separated")
    p.add_argument("--scans", type=positive_int, default=60, help="scans timed per map size / matches per beam count")
    p.add_argument("--repeat", type=positive_int, default=3, help="saves timed per size (median)")
    p.add_argument("--resolution", type=positive_float, default=0.05, help="grid cell (m)")
    p.add_argument("--dir", default=None, help="folder for the saves (default: a temp folder)")


def fit_exponent(xs: Sequence[float], ys: Sequence[float]) -> float:
    """The exponent b of y ∝ x^b (least squares in log-log)."""
    lx = np.log(np.asarray(xs, dtype=np.float64))
    ly = np.log(np.asarray(ys, dtype=np.float64))
    if lx.size < 2 or np.ptp(lx) == 0:
        return math.nan
    return float(np.polyfit(lx, ly, 1)[0])


def _grow(grid: Any, size: float) -> None:
    """Cover an S x S square (from the origin) with scans: a lattice of poses 15 m apart, 5-10 m rays."""
    angles = np.radians(np.linspace(-180, 180, 720, endpoint=False))
    rng = np.random.default_rng(0)
    for x in np.arange(7.5, size - 2.4, 15.0):
        for y in np.arange(7.5, size - 2.4, 15.0):
            r = rng.uniform(5.0, 10.0, angles.shape[0])
            r[::90] = 10.0
            grid.integrate((float(x), float(y), 0.0), r, angles)


def grid_scaling(sizes: List[float], scans: int, repeat: int, resolution: float, folder: Any) -> Dict[str, Any]:
    from algos.grid import GridParams, OccupancyGrid
    from runtime import mapsave
    from runtime.bench.grid import room_scan

    full = np.radians(np.linspace(-180.0, 180.0, 1440, endpoint=False))
    # a 1440-beam scan on the full circle with the 90° behind the sensor empty, as the Lakibeam sends it
    behind = np.abs(full) > math.radians(135.0)
    walk = [(3.5 * math.cos(2 * math.pi * k / scans), 2.5 * math.sin(2 * math.pi * k / scans), 2 * math.pi * k / scans)
            for k in range(scans)]
    ranges = []
    for lx, ly, yaw in walk:
        r = room_scan(lx, ly, yaw, full)
        r[behind] = np.inf
        ranges.append(r)
    grids = []
    for size in sizes:
        g = OccupancyGrid(grid_params(MappingSettings(resolution=resolution)))
        _grow(g, size)
        grids.append(g)
    # Scans interleaved across the sizes one by one, so that noise from other work on the machine hits
    # every size alike; the first lap warms each grid up (window placement) and is not timed.
    cpu: List[List[float]] = [[] for _ in sizes]
    wall: List[List[float]] = [[] for _ in sizes]
    for rep in range(2):
        for i, ((lx, ly, yaw), r) in enumerate(zip(walk, ranges)):
            for j, (size, g) in enumerate(zip(sizes, grids)):
                c0, w0 = time.thread_time(), time.perf_counter()
                g.integrate((size - 8.0 + lx, size - 8.0 + ly, yaw), r, full, stamp=float(i))
                if rep:
                    cpu[j].append(time.thread_time() - c0)
                    wall[j].append(time.perf_counter() - w0)
    rows: List[Dict[str, Any]] = []
    n = 3000
    k = np.arange(n)
    with tempfile.TemporaryDirectory(dir=folder) as d:
        saves: List[List[float]] = [[] for _ in sizes]
        save_cpu: List[List[float]] = [[] for _ in sizes]
        last: List[Any] = [None] * len(sizes)
        for i in range(max(1, repeat)):
            for j, (size, g) in enumerate(zip(sizes, grids)):
                traj = np.column_stack([k * 0.1, size / 2 + size / 3 * np.cos(k / 300), size / 2 + size / 3 * np.sin(k / 200), k * 0.01])
                c0, w0 = time.thread_time(), time.perf_counter()
                last[j] = mapsave.save_session(Path(d) / f"s{size:g}-{i % 2}", g, traj, {"bench": "scaling"})
                saves[j].append(time.perf_counter() - w0)
                save_cpu[j].append(time.thread_time() - c0)
        for j, g in enumerate(grids):
            b = g.observed_bounds()
            assert last[j] is not None and b is not None
            rows.append({
                "map_m": [round((b[2] - b[0] + 1) * resolution, 1), round((b[3] - b[1] + 1) * resolution, 1)],
                "cells": int(last[j].width) * int(last[j].height),
                "update_ms_median": round(statistics.median(cpu[j]) * 1e3, 3),
                "update_ms_p90": round(float(np.percentile(cpu[j], 90)) * 1e3, 3),
                "update_wall_ms_median": round(statistics.median(wall[j]) * 1e3, 3),
                "save_s_median": round(statistics.median(saves[j]), 4),
                "save_cpu_s_median": round(statistics.median(save_cpu[j]), 4),
                "grid_memory_mb": round(g.memory_bytes() / 2**20, 1),
            })
    del grids
    areas = [r["map_m"][0] * r["map_m"][1] for r in rows]
    b_update = fit_exponent(areas, [r["update_ms_median"] for r in rows])
    b_save = fit_exponent([r["cells"] for r in rows], [r["save_s_median"] for r in rows])
    return {
        "rows": rows,
        "update_exponent_vs_area": round(b_update, 3),
        "save_exponent_vs_cells": round(b_save, 3),
        "update_growth": _describe(b_update, "map area"),
        "save_growth": _describe(b_save, "map cells"),
        "timing": "update: thread CPU time (immune to other work on a shared machine), wall time beside it; "
                  "save: wall time (it includes fsync), CPU time beside it",
    }


def _describe(b: float, what: str) -> str:
    if math.isnan(b):
        return "n/a"
    if abs(b) < 0.1:
        return f"flat: independent of {what} (exponent {b:.2f})"
    if 0.85 <= b <= 1.15:
        return f"linear in {what} (exponent {b:.2f})"
    return f"grows as {what}^{b:.2f}"


def _scene(beams: int, poses: int, seed: int = 0) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Pairs (reference points, scan points, true relative pose) ray-cast along the handheld route."""
    from runtime.settings.sim import SimSettings
    from runtime.sim.scenario import build_scenario

    sc = build_scenario(SimSettings(motion="handheld", seed=seed, loop_motion=True))
    world = sc.world
    fov = math.radians(270.0)
    a = -fov / 2 + fov * np.arange(beams) / beams
    rng = np.random.default_rng(seed)
    out = []
    ts = np.linspace(5.0, sc.trajectory.duration - 5.0, poses)
    for t in ts:
        p0 = np.array(sc.pose_at(float(t)))
        p1 = np.array(sc.pose_at(float(t) + 0.1))
        clouds = []
        for p in (p0, p1):
            r = world.raycast((p[0], p[1]), a + p[2], 30.0, z=0.3)
            r = r + rng.normal(0.0, 0.005, r.shape)
            ok = np.isfinite(r)
            pts = np.full((beams, 2), np.nan)
            pts[ok, 0] = r[ok] * np.cos(a[ok])
            pts[ok, 1] = r[ok] * np.sin(a[ok])
            clouds.append(pts)
        c, s = math.cos(-p0[2]), math.sin(-p0[2])
        dx, dy = p1[0] - p0[0], p1[1] - p0[1]
        rel = np.array([c * dx - s * dy, s * dx + c * dy, (p1[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi])
        out.append((clouds[0], clouds[1], rel))
    return out


def matching_scaling(beam_counts: List[int], matches: int) -> Dict[str, Any]:
    from algos.icp import Matcher
    from algos.icp_reference import Reference
    from runtime.pipeline2d import icp_params
    from runtime.settings.odometry import OdometrySettings

    s = OdometrySettings()
    matcher = Matcher(icp_params(s))
    scenes = {beams: _scene(beams, matches) for beams in beam_counts}
    err0 = np.array([0.05, -0.03, 0.02])  # the first guess is off by 5.8 cm and 1.1°, as a gyro prior is
    t_match: Dict[int, List[float]] = {b: [] for b in beam_counts}
    t_ref: Dict[int, List[float]] = {b: [] for b in beam_counts}
    iters: Dict[int, List[int]] = {b: [] for b in beam_counts}
    errs: Dict[int, List[float]] = {b: [] for b in beam_counts}
    ok: Dict[int, int] = {b: 0 for b in beam_counts}
    for rep in range(2):
        for i in range(matches):
            for beams in beam_counts:  # interleaved: noise from other work hits every size alike
                ref_pts, pts, rel = scenes[beams][i]
                q = pts[np.isfinite(pts[:, 0])]
                c0 = time.thread_time()
                ref = Reference.from_scan(ref_pts, s.max_segment_length, s.normal_window, s.max_flatness, s.segment_range_factor)
                c1 = time.thread_time()
                res = matcher.match(ref, q, rel + err0)
                c2 = time.thread_time()
                if rep:
                    t_ref[beams].append(c1 - c0)
                    t_match[beams].append(c2 - c1)
                    iters[beams].append(res.iterations)
                    ok[beams] += int(res.ok)
                    errs[beams].append(float(np.hypot(*(res.pose[:2] - rel[:2]))))
    rows: List[Dict[str, Any]] = []
    for beams in beam_counts:
        rows.append({
            "beams": beams,
            "match_ms_median": round(statistics.median(t_match[beams]) * 1e3, 3),
            "match_ms_p90": round(float(np.percentile(t_match[beams], 90)) * 1e3, 3),
            "reference_ms_median": round(statistics.median(t_ref[beams]) * 1e3, 3),
            "iterations_median": statistics.median(iters[beams]),
            "ms_per_iteration_median": round(
                statistics.median([t / max(k, 1) for t, k in zip(t_match[beams], iters[beams])]) * 1e3, 4),
            "matched": f"{ok[beams]}/{len(t_match[beams])}",
            "median_translation_error_m": round(statistics.median(errs[beams]), 4),
        })
    b_match = fit_exponent([r["beams"] for r in rows], [r["match_ms_median"] for r in rows])
    b_ref = fit_exponent([r["beams"] for r in rows], [r["reference_ms_median"] for r in rows])
    b_it = fit_exponent([r["beams"] for r in rows], [r["ms_per_iteration_median"] for r in rows])
    return {
        "rows": rows,
        "match_exponent_vs_beams": round(b_match, 3),
        "per_iteration_exponent_vs_beams": round(b_it, 3),
        "per_iteration_growth": _describe(b_it, "beams"),
        "reference_exponent_vs_beams": round(b_ref, 3),
        "match_growth": _describe(b_match, "beams"),
        "reference_growth": _describe(b_ref, "beams"),
        "first_guess": "the true relative pose (0.1 s of the handheld walk) off by (0.05 m, -0.03 m, 0.02 rad)",
        "timing": "thread CPU time per call (immune to other work on a shared machine)",
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    sizes = [float(x) for x in str(getattr(args, "sizes", "25,50,100,200")).split(",") if x]
    beams = [int(x) for x in str(getattr(args, "beams", "180,360,720,1440,2880")).split(",") if x]
    scans = int(getattr(args, "scans", 60))
    out: Dict[str, Any] = {}
    out["grid"] = grid_scaling(sizes, scans, int(getattr(args, "repeat", 3)), float(getattr(args, "resolution", 0.05)),
                               getattr(args, "dir", None))
    out["matching"] = matching_scaling(beams, scans)
    g, m = out["grid"], out["matching"]
    out["verdict"] = {
        "update_flat": "pass" if abs(g["update_exponent_vs_area"]) < 0.1 else "FAIL",
        "save_linear_in_cells": "pass" if g["save_exponent_vs_cells"] <= 1.15 else "FAIL",
        "matching_linear_in_beams": "pass" if m["match_exponent_vs_beams"] <= 1.2 else "FAIL",
    }
    out["machine"] = machine()
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    g, m, v = fig.get("grid", {}), fig.get("matching", {}), fig.get("verdict", {})
    return [
        check("grid update vs map area, exponent", g.get("update_exponent_vs_area"), budget="|b| < 0.1",
              ok=v.get("update_flat") == "pass"),
        check("save vs cells, exponent", g.get("save_exponent_vs_cells"), budget="<= 1.15",
              ok=v.get("save_linear_in_cells") == "pass"),
        check("matching vs beams, exponent", m.get("match_exponent_vs_beams"), budget="<= 1.2",
              ok=v.get("matching_linear_in_beams") == "pass"),
    ]
