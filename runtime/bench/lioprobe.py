"""``scout bench lio-offline``: the 3D odometry's memory over a long walk, offline, with the size of
every structure that grows with the map, per window of simulated time.

Why it exists (issue 17, "no growth in a 30 min run"): ``scout bench memory --profile lio`` runs at
speed 1 with the Mid-360 twin in its own process, so on a machine shared with other work the twin
and the odometry are starved, frames are cut and skipped, the odometry loses and resets its map, and
the 30 minutes' RSS curve says as much about the load as about Scout. The question "does anything grow
once the course is covered?" is a question about data structures, and it can be asked without a
clock: the same twin (:func:`runtime.sim.lio_walk.twin_stream`: the handheld-3d walk looped over its
course, the Mid-360's packets through the real decoder, IMU interleaved by time), every frame through
the live task's runner (:class:`runtime.tasks.lio.LioRunner`: deskew, registration, keyframes, the
saved-cloud accumulator, the height-band grid, the heap trim), no loop, no sockets. What is left out
is what a host adds under load (partial frames, skips), which the live bench shows.

Per window: ``map_points`` / ``map_mb`` (the local voxel map: capped by ``[lio] map_max_points`` and
the distance ball), ``cloud_points`` / ``cloud_mb`` (the saved cloud, voxel-filtered, capped by
``cloud_max_points``), ``tiles`` / ``grid_mb`` (the height band's occupancy grid), ``poses`` (the
trajectory the session writes: 28 B a frame, the one thing that must grow), resets and recoveries,
the largest position error against the simulator's truth in the window, RSS and glibc's heap
(``heap_*_mb``: ``mallinfo2``), where the resident memory is (:func:`runtime.heap.mappings`:
``heap_rss`` the main heap, ``arena_rss`` threads' arenas, ``pymalloc_rss``, ``anon_rss`` mapped
blocks, among them the map's and the cloud's buffers, ``file_rss``), the process's minor page faults
so far (``page_faults``: what a lower mmap threshold costs) and, with ``--tracemalloc``, Python's and
numpy's traced allocations (``traced_mb``, ``numpy_traced_mb``; slower). ``map_voxels``: the voxels
the map's points occupy (new places, as against more points in the voxels it has).

Verdict: ``bounded`` when the map, cloud and tile counts of the last window are no larger than at the
middle of the run (deterministic: no tolerance), and RSS at the end is within ``max(8 MB, 3 x MAD)``
of RSS at the middle (the soak's tolerance rule on the allocator's noise); else ``GROWS``.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
import resource
import statistics
import time
import tracemalloc
from typing import Any, Dict, List

from runtime.bench._common import check, machine, proc_memory, slope
from runtime.commands.common import nonneg_int, positive_float

NAME = "lio-offline"
BUDGET = "no growth of the 3D map structures (local map, saved cloud, grid tiles) nor of RSS once the course is covered; offline"
EXPLICIT_ONLY = True  # minutes

#: RSS tolerance floor (MB), as the soak's: the allocator keeps freed arenas, one Mid-360 frame's
#: arrays are about 1.6 MB a copy
RSS_FLOOR_MB = 8.0

#: numpy's tracemalloc domain (``np.lib.tracemalloc_domain``): its data buffers are traced there
NUMPY_DOMAIN = 389047

#: the figures whose growth after mid-run is a failure (the trajectory's poses grow by design)
BOUNDED = ("map_points", "cloud_points", "tiles")


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=1800.0, help="simulated seconds (default 1800)")
    p.add_argument("--window", type=positive_float, default=60.0, help="report window in simulated seconds (default 60)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="the twin's noise seed")
    p.add_argument("--tracemalloc", action="store_true",
                   help="trace Python's and numpy's allocations too (traced_mb, numpy_traced_mb; slower)")


def _row(t: float, runner: Any) -> Dict[str, Any]:
    """The sizes of what grows with the map, RSS and the heap, at simulated ``t``."""
    from runtime import heap

    pipe = runner.pipe
    run = pipe.run if pipe is not None else None
    heap_now = heap.heap_info() or {}
    row: Dict[str, Any] = {"t_s": round(t, 1)}
    if run is not None:
        row.update(
            map_points=len(run.odometry.map), map_voxels=run.odometry.map.voxels(), map_mb=round(run.odometry.map.nbytes() / 2**20, 2),
            cloud_points=len(run.cloud), cloud_mb=round(run.cloud.nbytes() / 2**20, 2),
            tiles=len(run.grid.tiles), grid_mb=round(run.grid.memory_bytes() / 2**20, 2),
            map_resets=int(run.counters.get("map_resets", 0)), recovered=int(run.counters.get("recovered", 0)),
        )
    row.update(frames=int(runner.counters.get("frames", 0)),
               rss_mb=round(proc_memory().get("rss_mb", 0.0), 1), heap_in_use_mb=heap_now.get("in_use_mb"),
               heap_free_mb=heap_now.get("free_mb"), heap_mmap_mb=heap_now.get("mmap_mb"),
               heap_arena_mb=heap_now.get("arena_mb"),
               page_faults=resource.getrusage(resource.RUSAGE_SELF).ru_minflt)
    row.update(heap.mappings() or {})
    if tracemalloc.is_tracing():
        row["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 1)
        row["numpy_traced_mb"] = round(sum(
            s.size for s in tracemalloc.take_snapshot().filter_traces(
                [tracemalloc.DomainFilter(True, NUMPY_DOMAIN)]).statistics("filename")) / 2**20, 1)
    return row


def _walk(cfg: Any, seconds: float, window: float) -> Dict[str, Any]:
    """Every message of the twin through the runner; a row per ``window`` of simulated time, whose
    ``err_max_m`` is the largest position error in it against the truth, anchored at the first frame
    as the demo's ground_truth.tum is (:func:`runtime.sim.lio_walk.anchored_truth`)."""
    import numpy as np

    from runtime.messages import ImuSample
    from runtime.sim.lio_walk import anchored_truth, scenario, twin_stream
    from runtime.tasks.lio import LioRunner

    runner = LioRunner(cfg.lio, cfg.mapping)
    sc = scenario(cfg)
    rows: List[Dict[str, Any]] = []
    next_t = window
    cuts: List[int] = []  # per row, the frames registered before it
    stamps: List[float] = []
    poses: List[List[float]] = []
    for m in twin_stream(cfg, seconds):
        if isinstance(m, ImuSample):
            runner.add_imu(m)
            continue
        f = runner.process(m)
        if f is not None:
            stamps.append(f.stamp)
            poses.append([float(f.pose[0, 3]), float(f.pose[1, 3]), math.atan2(f.pose[1, 0], f.pose[0, 0])])
        t = float(m.stamp)
        if t >= next_t:
            rows.append(_row(t, runner))
            cuts.append(len(stamps))
            next_t += window
    if not rows or rows[-1]["t_s"] < seconds - window / 2:
        rows.append(_row(seconds, runner))
        cuts.append(len(stamps))
    st, P = np.asarray(stamps), np.asarray(poses).reshape(-1, 3)
    err = np.hypot(*(P[:, :2] - anchored_truth(sc, st, P)[:, :2]).T) if st.size else np.zeros(0)
    for r, a, b in zip(rows, [0] + cuts[:-1], cuts):  # the frames registered in the row's window
        r["err_max_m"] = round(float(err[a:b].max()), 3) if b > a else 0.0
    return {"rows": rows, "runner": runner}


def run(args: argparse.Namespace) -> Dict[str, Any]:
    """The looped handheld-3d walk for ``--seconds`` (:func:`_walk`), judged by the module's rule."""
    from runtime.sim.lio_walk import demo_profile_config

    seconds = float(getattr(args, "seconds", 1800.0))
    window = float(getattr(args, "window", 60.0))
    cfg = demo_profile_config(seed=int(getattr(args, "seed", 0)), loop_motion=True)
    trace = bool(getattr(args, "tracemalloc", False))
    if trace:
        tracemalloc.start()
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        out = _walk(cfg, seconds, window)
    finally:
        if trace:
            tracemalloc.stop()
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    rows = out["rows"]
    mid, last = rows[(len(rows) - 1) // 2], rows[-1]
    grown = {k: [mid[k], last[k]] for k in BOUNDED if k in last and last[k] > mid[k]}
    rss = [r["rss_mb"] for r in rows]
    med = statistics.median(rss)
    tol = max(RSS_FLOOR_MB, 3.0 * statistics.median([abs(v - med) for v in rss]))
    rss_ok = last["rss_mb"] <= mid["rss_mb"] + tol
    runner = out["runner"]
    half = rows[(len(rows) - 1) // 2:]
    slopes = {}
    ts = [r["t_s"] for r in half]  # least-squares slopes over the second half (the figures a reader compares)
    for key, unit, per in (("rss_mb", "rss_mb_per_10min", 600.0), ("map_points", "map_points_per_min", 60.0),
                           ("cloud_points", "cloud_points_per_min", 60.0)):
        s = slope(ts, [r[key] for r in half]) if key in half[-1] else math.nan
        if math.isfinite(s):
            slopes[unit] = round(s * per, 1)
    return {
        "verdict": "bounded" if not grown and rss_ok else "GROWS",
        "grown_since_mid_run": grown,
        "second_half_slopes": slopes,
        "rss_mb": {"mid": mid["rss_mb"], "last": last["rss_mb"], "max": max(rss), "tolerance": round(tol, 1),
                   "verdict": "pass" if rss_ok else "FAIL"},
        "simulated_s": seconds,
        "window_s": window,
        "per_window": rows,
        "lio_counters": dict(runner.counters),
        "pipeline_counters": dict(runner.pipe.run.counters) if runner.pipe is not None else {},
        "processing_cpu_s": round(cpu, 1),
        "processing_wall_s": round(wall, 1),
        "machine": machine(),
    }


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    grown = fig.get("grown_since_mid_run") or {}
    last = (fig.get("per_window") or [{}])[-1]
    rows = [check(f"{k}: mid-run -> end", f"{grown[k][0]} -> {grown[k][1]}" if k in grown else last.get(k),
                  budget="no growth after mid-run", ok=k not in grown) for k in BOUNDED]
    r = fig.get("rss_mb") or {}
    rows.append(check("RSS: mid-run -> end (MB)", f"{r.get('mid')} -> {r.get('last')}",
                      budget=f"<= mid + {r.get('tolerance')}", ok=r.get("verdict") == "pass"))
    return rows
