"""``scout bench lio3d``: 3D odometry on the shared Livox Avia keyframes, beside KISS-ICP (issue 17).

Data: ``avia_hku_mb`` of the shared data (228 keyframe scans, ~5,000 points each, ~49 m walk;
reference ``sc_pgo_poses.txt``, KITTI 3x4, loop-closed). Every scan is read first; then Scout's
odometry (``[lio]`` of ``--config``, default settings otherwise) runs over them and its CPU time per
frame (``time.process_time``, odometry only) is recorded. When the ``kiss_icp`` package is importable
(``pip install kiss-icp``; a comparison only, never a Scout dependency), KISS-ICP runs over the same
scans in the same process, one thread, deskew off, voxel ``--kiss-voxel`` (default 1.0 m), timed the
same way. Both trajectories are scored with ``algos.metrics3d`` against the reference: ATE after a
rigid SE(3) alignment, end drift as a share of the path, and the median CPU ms per frame.

Budgets (issue 17): bar ATE <= 0.224 m with CPU per frame <= 3x KISS-ICP's (voxel 1.0) in the same
run; goal ATE <= 0.079 m at <= 1x. Run it on one core: ``OPENBLAS_NUM_THREADS=1 scout bench lio3d``.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any, Dict, List, Optional

import numpy as np

from algos.metrics3d import evaluate
from drivers.formats.poses3d import read_kitti
from runtime.bench._common import check, machine, shared_data
from runtime.commands.common import nonneg_int, positive_float
from runtime.pipeline3d import Pipeline3D, load_scans, scan_folder

NAME = "lio3d"
BUDGET = "Avia scans: ATE <= 0.224 m with CPU/frame <= 3x KISS-ICP's (goal 0.079 m at 1x)"
EXPLICIT_ONLY = True  # a minute or two of CPU: only when asked for by name

BAR_ATE_M, GOAL_ATE_M = 0.224, 0.079
BAR_CPU_RATIO, GOAL_CPU_RATIO = 3.0, 1.0
DATA = "avia_hku_mb"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, metavar="PATH", help="take [lio] from this config (default: defaults)")
    p.add_argument("--data", default=None, metavar="DIR", help=f"scan folder (default: the shared {DATA})")
    p.add_argument("--frames", type=nonneg_int, default=0, help="only the first N scans (0 = all)")
    p.add_argument("--kiss-voxel", type=positive_float, default=1.0, dest="kiss_voxel",
                   help="KISS-ICP voxel size (m) when kiss_icp is importable")
    p.add_argument("--no-kiss", action="store_true", dest="no_kiss", help="skip KISS-ICP even when importable")


def _score(stamps: np.ndarray, poses: np.ndarray, gt_t: np.ndarray, gt: np.ndarray, cpu: List[float]) -> Dict[str, Any]:
    e = evaluate(stamps, poses, gt_t, gt)
    return {
        "ate_rmse_m": round(float(e["ate_m"]["rmse"]), 4),
        "ate_max_m": round(float(e["ate_m"]["max"]), 4),
        "end_drift_m": round(float(e["end_drift"]["drift_m"]), 4),
        "end_drift_pct": round(100.0 * float(e["end_drift"]["share"]), 3),
        "path_m": round(float(e["end_drift"]["path_m"]), 2),
        "rpe_frame_trans_median_m": round(float(e["rpe_frame"]["trans_m"]["median"]), 4),
        "cpu_ms_median": round(1000.0 * float(np.median(cpu)), 2),
        "cpu_ms_mean": round(1000.0 * float(np.mean(cpu)), 2),
        "frames": int(len(cpu)),
    }


def run_kiss(scans: List[Any], voxel: float) -> Optional[Dict[str, Any]]:
    """KISS-ICP's poses and CPU times over the scans, or None when it is not installed."""
    try:  # optional comparison package: imported here so Scout never depends on it
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        return None
    cfg = load_config(None)
    cfg.data.deskew = False
    cfg.mapping.voxel_size = voxel
    cfg.registration.max_num_threads = 1
    k = KissICP(cfg)
    poses, cpu = [], []
    for xyz, _ in scans:
        c0 = time.process_time()
        k.register_frame(xyz, np.zeros(xyz.shape[0]))
        cpu.append(time.process_time() - c0)
        poses.append(k.last_pose.copy())
    return {"poses": np.stack(poses), "cpu": cpu, "voxel": voxel}


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime import config as config_mod  # the config loader pulls in every device module

    cfg = config_mod.load(args.config) if getattr(args, "config", None) else config_mod.parse({})
    folder = getattr(args, "data", None) or shared_data(f"{DATA}/times.txt", "--data DIR").parent
    paths, times = scan_folder(folder)
    n = int(getattr(args, "frames", 0) or 0)
    if n:
        paths, times = paths[:n], times[:n]
    gt = read_kitti(folder / "sc_pgo_poses.txt")[: len(paths)]
    scans = load_scans(paths)
    pipe = Pipeline3D(cfg.lio, cfg.mapping)
    odo = pipe.run.odometry
    for (xyz, inten), t in zip(scans, times):
        c0 = time.process_time()
        odo.process(xyz, float(t))
        pipe.run.cpu_s.append(time.process_time() - c0)
    st, P = odo.trajectory()
    out: Dict[str, Any] = {"data": str(folder), "frames": len(paths), "lio": {k: getattr(cfg.lio, k) for k in (
        "voxel_size", "max_points_per_voxel", "neighbour_reach", "keyframe_distance")}}
    out["scout"] = _score(st, P, times, gt, pipe.run.cpu_s)
    out["scout"]["map_points"] = len(odo.map)
    kiss = None if getattr(args, "no_kiss", False) else run_kiss(scans, float(getattr(args, "kiss_voxel", 1.0)))
    if kiss is not None:
        out["kiss_icp"] = _score(times, kiss["poses"], times, gt, kiss["cpu"])
        out["kiss_icp"]["voxel_m"] = kiss["voxel"]
        ratio = out["scout"]["cpu_ms_median"] / out["kiss_icp"]["cpu_ms_median"]
        out["cpu_ratio"] = round(ratio, 3) if math.isfinite(ratio) else None
    out["machine"] = machine()
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    s = fig.get("scout", {})
    rows = [
        check("Scout ATE (bar)", s.get("ate_rmse_m"), "m", limit=BAR_ATE_M),
        check(f"Scout ATE vs the goal {GOAL_ATE_M} m", s.get("ate_rmse_m"), "m"),
        check("Scout end drift", s.get("end_drift_pct"), "%"),
        check("Scout CPU per frame (median)", s.get("cpu_ms_median"), "ms"),
    ]
    k = fig.get("kiss_icp")
    if k:
        rows += [
            check("KISS-ICP ATE", k.get("ate_rmse_m"), "m"),
            check("KISS-ICP end drift", k.get("end_drift_pct"), "%"),
            check("KISS-ICP CPU per frame (median)", k.get("cpu_ms_median"), "ms"),
            check("CPU Scout / KISS-ICP (bar)", fig.get("cpu_ratio"), limit=BAR_CPU_RATIO),
            check(f"CPU Scout / KISS-ICP vs the goal {GOAL_CPU_RATIO}", fig.get("cpu_ratio")),
        ]
    else:
        rows.append(check("CPU Scout / KISS-ICP (bar)", None, limit=BAR_CPU_RATIO))  # N/A without kiss_icp
    return rows
