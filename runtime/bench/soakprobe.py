"""``scout bench soak-offline``: the soak's service-side 2D work offline, many times faster than real
time, with the size of every structure that grows with the map, per window of simulated time.

Why it exists (issue 10): ``scout bench soak`` runs at speed 1, so a question about memory over an
hour takes an hour. The RSS growth it showed came from structures that follow the *estimated* map
(the odometry's keyframe archive, the occupancy grid's tiles), so the question "do they stop growing
once the course is covered?" can be asked offline: the same Lakibeam twin
(:class:`runtime.emulators.lakibeam.LakibeamEmulator`, 1440 beams at 10 Hz, range noise) on the
rover's looping drive through the simulated building, with the soak's pop-up panel in front of the
rover (:class:`runtime.bench._common.PopupWorld` on the simulated clock) or, with ``--halts``, the
soak's obstacles that the rover halts for, its packets through the
real ``lakibeam`` feeder (codec, scan assembly, clock mapping), the odometry task's pipeline
(:class:`runtime.pipeline2d.Pipeline2D`, rover profile settings, no IMU: the rover rig has none) and
the mapper (:class:`runtime.tasks.mapping.builder.OfflineMapper`, every pose). No loop, no sockets, no
Mid-360: what is left out is what the soak's RSS figure showed to be flat (latency, mailboxes).

Per window: ``archive`` (odometry keyframes kept for revisits; ``revisit_max_archive`` caps it),
``archive_mb``, ``tiles`` and ``grid_mb`` (tiles + active window), ``map_box_cells`` (the observed
bounding box a save exports), ``trajectory`` (poses the session would write), and the estimate's
error against the simulator's ground truth (the estimate aligned to the truth at the first scan):
``err_m`` now and ``err_max_m`` over the window (at simulated time ``err_max_at_s``).

Verdict: ``bounded`` when the archive, tile count and map box of the last window are no larger than
at the middle of the run (a deterministic computation: no noise tolerance needed), else ``GROWS``.
``--no-popup`` runs the same drive without the panel (the control: there the estimate stays within
centimetres of the truth and every structure stops growing after the first lap).

With ``[slam]`` on (the rover profile's, or ``--slam on``) the SLAM back end takes every registered
scan as the live mapping session's worker does (:class:`runtime.tasks.mapping.slam.SlamBackend`,
inline here) and the grid follows the graph as it does live (:meth:`SlamBackend.live_map` swapped
into the mapper, later scans at the corrected pose). Then per window also: ``slam_err_m`` /
``slam_err_max_m`` (the graph's estimate: the odometry pose composed with map->odom), the nodes
(``slam_nodes``) and those keeping a scan and loop points (``slam_kept``, ``slam_mb``), loops
accepted and live rebuilds; ``slam_kept`` joins the verdict's no-growth figures. With ``[slam]
feed_odometry`` the odometry gets the graph's map->odom after each solve, as the live odometry task
does (here at once, after the scan whose node was solved; live, before a later scan).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

from runtime.bench._common import PopupWorld, check, machine, rover_sim_settings
from runtime.commands.common import nonneg_float, nonneg_int, positive_float

NAME = "soak-offline"
BUDGET = "no growth of the map structures (odometry archive, grid tiles, map box) once the course is covered; offline, many times real time"
EXPLICIT_ONLY = True  # minutes

HOST0 = 1000.0  # host time of simulated time 0


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=1800.0, help="simulated seconds (default 1800; a lap of the drive is 91 s, 115.6 s with --halts 12)")
    p.add_argument("--window", type=nonneg_float, default=0.0, help="report window in simulated seconds (default 0: one lap of the drive)")
    p.add_argument("--period", type=positive_float, default=1.2, help="pop-up panel period (s), as scout bench soak")
    p.add_argument("--on", type=nonneg_float, default=0.6, help="pop-up panel present this long per period (s)")
    p.add_argument("--no-popup", action="store_true", help="without the pop-up panel (the control)")
    p.add_argument("--halts", type=nonneg_int, default=0, metavar="N",
                   help="instead of the panel, N world-fixed obstacles per lap that the rover halts for (as scout demo --profile rover)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="noise seed")
    p.add_argument("--slam", default="profile", choices=("profile", "on", "off"),
                   help="the SLAM back end: as the rover profile's [slam] says (default), or on / off over it")


@dataclass
class _Rig:
    """The soak's service-side 2D chain without the loop: twin -> feeder -> bus -> pipeline -> mapper."""

    lid: Any
    feed: Any
    sub: Any
    pipe: Any
    mapper: Any
    slam: Any = None  # the SLAM back end with [slam] on

    @classmethod
    def build(cls, cfg: Any, world: Any, sc: Any, seed: int) -> "_Rig":
        from runtime import registry
        from runtime.app import App
        from runtime.devices.base import DeviceContext
        from runtime.emulators.lakibeam import LakibeamEmulator
        from runtime.pipeline2d import Pipeline2D
        from runtime.tasks.mapping.builder import OfflineMapper

        app = App(cfg)
        name = "lidar"
        ctx = DeviceContext(app, name, cfg.enabled_devices()[name])
        feed = registry.device("lakibeam").feeder(ctx)
        sub = app.bus.subscribe("scan", "odometry", depth=8, policy="latest")
        pipe = Pipeline2D(cfg.odometry, cfg.deskew)
        mapper = OfflineMapper(cfg.mapping)
        pipe.on_registered.append(mapper.add)
        slam = None
        if cfg.slam.enabled:
            from runtime.tasks.mapping.slam import SlamBackend

            slam = SlamBackend(cfg.slam, cfg.odometry)

            def follow(reg: Any) -> None:
                # after the mapper: a rebuilt grid holds this node's scan already (as the live
                # session's re-inserts only scans after the rebuild's newest node)
                if slam.add(reg):
                    lm = slam.live_map(cfg.mapping)
                    if lm is not None:
                        mapper.grid, mapper.map_odom = lm.grid, lm.correction
                    slam.feed(pipe.odometry)  # live: through the loop to the odometry task, before its next scan

            pipe.on_registered.append(follow)
        lid = LakibeamEmulator(world, sc, ("127.0.0.1", 9), frequency=10, resolution=0.25, keep_truth=0, seed=seed,
                               timestamp_start=2**32 - 30_000_000)
        lid.reset_timeline(0.0)
        return cls(lid, feed, sub, pipe, mapper, slam)


@dataclass
class _Errors:
    """The estimate against the simulator's truth (aligned to it at the first scan), per window, and
    the failed matches."""

    sc: Any
    halts: int
    align: Any = None
    err_now: float = math.nan
    err_max: float = 0.0
    err_max_at: float = math.nan
    failed_at: List[float] = field(default_factory=list)
    obstacle_scans: int = 0
    slam_now: float = math.nan
    slam_max: float = 0.0

    def add(self, scan: Any, pose: Any, failed: bool, slam: Any = None) -> None:
        from algos import se2

        t = scan.stamp - HOST0
        if self.halts and self.sc.world.active(t):
            self.obstacle_scans += 1
        if failed and len(self.failed_at) < 100:
            self.failed_at.append(round(t, 2))
        gt = self.sc.pose_at(t)
        if self.align is None:
            self.align = se2.compose(np.asarray(gt), se2.inverse(pose))
        e = se2.compose(self.align, pose)
        self.err_now = math.hypot(e[0] - gt[0], e[1] - gt[1])
        if self.err_now > self.err_max:
            self.err_max, self.err_max_at = self.err_now, t
        if slam is not None:
            g = se2.compose(self.align, se2.compose(slam.correction(), pose))
            self.slam_now = math.hypot(g[0] - gt[0], g[1] - gt[1])
            self.slam_max = max(self.slam_max, self.slam_now)


def _row(t: float, rig: _Rig, errs: _Errors) -> Dict[str, Any]:
    """The sizes of everything that grows with the map, and the estimate's error, at simulated ``t``."""
    od = rig.pipe.odometry
    g = rig.mapper.grid
    b = g.observed_bounds()
    return {
        "t_s": round(t, 1),
        "archive": len(od.archive),
        "archive_mb": round(od.archive_bytes() / 2**20, 2),
        "tiles": len(g.tiles),
        "grid_mb": round(g.memory_bytes() / 2**20, 2),
        "map_box_cells": 0 if b is None else (b[2] - b[0] + 1) * (b[3] - b[1] + 1),
        "trajectory": len(rig.mapper.trajectory),
        "err_m": round(errs.err_now, 3),
        "err_max_m": round(errs.err_max, 3),
        "err_max_at_s": round(errs.err_max_at, 1),
        "failed_matches": int(od.counters.get("failed", 0)),
        "revisit_snaps": int(od.counters.get("revisit_snaps", 0)),
        **(_slam_row(rig.slam, errs) if rig.slam is not None else {}),
    }


def _slam_row(b: Any, errs: _Errors) -> Dict[str, Any]:
    mem = b.memory_bytes()
    c = b.closer.counters
    return {"slam_err_m": round(errs.slam_now, 3), "slam_err_max_m": round(errs.slam_max, 3),
            "slam_nodes": len(b.closer.nodes), "slam_kept": len(b.kept),
            "slam_mb": round((mem["node_scans"] + mem["loop_points"]) / 2**20, 2),
            "loops_accepted": c["loops_accepted"], "loops_tried": c["loops_tried"], "live_rebuilds": b.rebuilds,
            "live_rebuild_s_max": round(b.rebuild_s_max, 3)}


def _drive(rig: _Rig, errs: _Errors, clock: List[float], seconds: float, window: float) -> List[Dict[str, Any]]:
    """Feed the twin's packets up to simulated ``seconds``, every scan through the pipeline; a row
    per ``window`` of simulated time (and one at the end unless the last window nearly reached it)."""
    from drivers import lakibeam as lk

    npp = lk.POINTS_PER_PACKET
    p0 = 0
    rows: List[Dict[str, Any]] = []
    next_t = window
    pipe = rig.pipe
    while True:
        t_last = rig.lid._point_time(p0 + npp - 1)
        if t_last >= seconds:
            break
        clock[0] = t_last
        rig.feed(rig.lid.packet(p0), HOST0 + t_last + 0.0002, "")
        p0 += npp
        for scan in rig.sub.drain():
            nfail = pipe.odometry.counters.get("failed", 0)
            pe = pipe.process(scan)
            if pe is None:
                continue
            errs.add(scan, pe.pose, pipe.odometry.counters.get("failed", 0) != nfail, rig.slam)
        if t_last >= next_t:
            rows.append(_row(t_last, rig, errs))
            errs.err_max = errs.slam_max = 0.0
            next_t += window
    if not rows or rows[-1]["t_s"] < seconds - window / 2:
        rows.append(_row(seconds, rig, errs))
    return rows


def run(args: argparse.Namespace) -> Dict[str, Any]:
    """Build the scenario and the chain (:class:`_Rig`), drive it (:func:`_drive`), judge the rows."""
    from runtime.bench._common import rover_real_config
    from runtime.sim.scenario import build_scenario
    import tempfile

    seconds = float(getattr(args, "seconds", 1800.0))
    halts = int(getattr(args, "halts", 0))
    popup_on = not getattr(args, "no_popup", False) and not halts
    seed = int(getattr(args, "seed", 0))
    sc = build_scenario(rover_sim_settings(seed, halts), t0=0.0)
    window = float(getattr(args, "window", 0.0)) or sc.trajectory.duration
    clock = [0.0]
    # Everything that asks the scenario for "now" (the halting obstacles' presence) gets simulated
    # time: offline, the host clock has nothing to do with the drive.
    sc.now = lambda: clock[0]  # type: ignore[method-assign]
    world: Any = sc.world
    if popup_on:
        world = PopupWorld(sc.world, lambda: sc.pose_at(sc.now()), period=float(getattr(args, "period", 1.2)),
                           on=float(getattr(args, "on", 0.6)), t0=0.0, clock=sc.now)
    with tempfile.TemporaryDirectory(prefix="scout-soak-offline-") as d:
        cfg = rover_real_config(Path(d), {"lakibeam": {"dest_port": 9, "ip": "127.0.0.2"}})
        slam_arg = str(getattr(args, "slam", "profile"))
        if slam_arg != "profile":
            import msgspec

            cfg = msgspec.structs.replace(cfg, slam=msgspec.structs.replace(cfg.slam, enabled=slam_arg == "on"))
        rig = _Rig.build(cfg, world, sc, seed)
        errs = _Errors(sc, halts)
        w0 = time.perf_counter()
        c0 = time.process_time()
        rows = _drive(rig, errs, clock, seconds, window)
        rig.mapper.grid.classify()  # a save writes the active window back into tiles: count them as a save would see them
        final = _row(seconds, rig, errs)
        cpu = time.process_time() - c0
        wall = time.perf_counter() - w0
    mid = rows[(len(rows) - 1) // 2]
    keys = ("archive", "tiles", "map_box_cells") + (("slam_kept",) if rig.slam is not None else ())
    grown = {k: [mid[k], rows[-1][k]] for k in keys if rows[-1][k] > mid[k]}
    return {
        "verdict": "bounded" if not grown else "GROWS",
        "grown_since_mid_run": grown,
        "simulated_s": seconds,
        "window_s": window,
        "popup": [float(getattr(args, "period", 1.2)), float(getattr(args, "on", 0.6))] if popup_on else None,
        "halts_per_lap": halts,
        "scans_with_obstacle": errs.obstacle_scans,
        "lap_s": round(sc.trajectory.duration, 3),
        "per_window": rows,
        "after_save": {k: final[k] for k in ("tiles", "grid_mb")},
        "odometry_counters": dict(rig.pipe.odometry.counters),
        **({"slam": rig.slam.status()} if rig.slam is not None else {}),
        "failed_match_reasons": dict(rig.pipe.odometry.fail_reasons),
        "failed_match_times_s": errs.failed_at,
        "processing_cpu_s": round(cpu, 1),
        "processing_wall_s": round(wall, 1),
        "speed_vs_real_time_cpu": round(seconds / max(cpu, 1e-9), 1),
        "machine": machine(),
    }


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    grown = fig.get("grown_since_mid_run") or {}
    last = (fig.get("per_window") or [{}])[-1]
    return [check(f"{k}: mid-run -> end", f"{grown[k][0]} -> {grown[k][1]}" if k in grown else last.get(k),
                  budget="no growth after mid-run", ok=k not in grown)
            for k in ("archive", "tiles", "map_box_cells") + (("slam_kept",) if "slam_kept" in last else ())]
