"""``scout eval TRAJECTORY (--relations FILE | --ground-truth FILE)``: trajectory accuracy as JSON.

* ``--relations FILE``: the relation metric of Kümmerle et al. 2009 (``t1 t2 x y z roll pitch yaw``
  per line, the motion from the pose at t1 to the pose at t2 in the frame of the first): mean ± std
  of the absolute and squared translational (m) and rotational (deg) errors over all relations whose
  two stamps are found in the trajectory (nearest pose within ``--tolerance``), and the counts.
* ``--ground-truth FILE`` (TUM): ATE after SE(2) alignment, and RPE over ``--delta`` seconds.
* ``--ground-truth FILE --3d`` (implied when either file is KITTI 3x4, ``r11 r12 r13 tx ... tz`` a
  line): ATE after a rigid SE(3) alignment (no scale), RPE between consecutive frames, and the end
  drift as a share of the reference's path (``algos.metrics3d``). A KITTI file's stamps come from
  ``--times FILE`` or, when the counts agree, from the TUM file beside it.

TRAJECTORY is a TUM file (``timestamp x y z qx qy qz qw``; only x, y and the yaw are used). Its
lines need not be time-sorted (``scout replay`` writes a log's scans in file order, reversed stamps
included); a stamp that occurs twice is associated with one of its poses. Exit
status 1 when a file cannot be read or no relation / pose could be associated.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Dict, Optional, Tuple

import numpy as np

from algos.metrics import Relations, ate, relation_metric, rpe
from algos.metrics3d import evaluate
from drivers.formats.poses3d import is_kitti, read_kitti, read_rows, read_times, read_tum3d
from runtime.commands.common import positive_float

NAME = "eval"
HELP = "accuracy of a trajectory: Kümmerle relation metric (--relations) or ATE/RPE (--ground-truth); JSON"
DESCRIPTION = __doc__.split("\n\n", 1)[1].strip() if __doc__ else HELP


def load_relations(path: str) -> Relations:
    """Read a relations file (``t1 t2 x y z roll pitch yaw``; ``#`` comments, blank lines allowed)."""
    a = read_rows(path, (8,), "relation (t1 t2 x y z roll pitch yaw)")
    return Relations(a[:, 0], a[:, 1], a[:, [2, 3, 7]])


def load_tum(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory as stamps ``(N,)`` and planar poses ``(N, 3)`` (yaw from the rotation)."""
    st, T = read_tum3d(path)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    return st, np.stack([T[:, 0, 3], T[:, 1, 3], yaw], axis=1)


def load_poses3d(path: str, times: Optional[str], count_stamps: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Stamps and 4x4 poses of a TUM or KITTI 3x4 file. A KITTI file takes its stamps from ``times``
    (one a line), else from ``count_stamps`` (another trajectory's, when the counts agree)."""
    if not is_kitti(path):
        return read_tum3d(path)
    T = read_kitti(path)
    if times:
        st = read_times(times)
    elif count_stamps is not None:
        st = np.asarray(count_stamps, dtype=np.float64)
    else:
        raise ValueError(f"{path}: a KITTI pose file has no stamps; give --times FILE")
    if st.shape[0] != T.shape[0]:
        raise ValueError(f"{path}: {T.shape[0]} poses but {st.shape[0]} times")
    return st, T


def _eval3d(args: argparse.Namespace, tol: float) -> Dict[str, Any]:
    """The 3D report: ATE after the rigid SE(3) alignment, RPE per frame, end drift."""
    kt, kg = is_kitti(args.trajectory), is_kitti(args.ground_truth)
    if kt and kg and not args.times:
        et = read_kitti(args.trajectory)
        gt = read_kitti(args.ground_truth)
        if et.shape[0] != gt.shape[0]:
            raise ValueError("two KITTI files without --times must have the same number of poses")
        es = gs = np.arange(et.shape[0], dtype=np.float64)
    elif kt:
        gs, gt = load_poses3d(args.ground_truth, args.times)
        es, et = load_poses3d(args.trajectory, args.times, gs)
    else:
        es, et = load_poses3d(args.trajectory, args.times)
        gs, gt = load_poses3d(args.ground_truth, args.times, es)
    return evaluate(es, et, gs, gt, tol)


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("trajectory", metavar="TRAJECTORY", help="estimated trajectory (TUM: t x y z qx qy qz qw)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--relations", metavar="FILE", help="reference relations (t1 t2 x y z roll pitch yaw)")
    g.add_argument("--ground-truth", metavar="FILE", dest="ground_truth", help="ground-truth trajectory (TUM)")
    p.add_argument(
        "--tolerance", type=positive_float, default=None, metavar="S",
        help="largest stamp difference for an association (default 0.001 s for relations, 0.02 s for TUM)",
    )
    p.add_argument("--delta", type=positive_float, default=1.0, metavar="S", help="RPE step with --ground-truth (default 1 s)")
    p.add_argument("--3d", action="store_true", dest="three_d",
                   help="3D report (SE(3) ATE, RPE per frame, end drift); implied when a file is KITTI 3x4")
    p.add_argument("--times", metavar="FILE", default=None,
                   help="times of the KITTI 3x4 file(s), one a line (default: the TUM file's stamps, same count)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    out: Any
    try:
        three_d = bool(args.ground_truth) and (
            args.three_d or is_kitti(args.trajectory) or is_kitti(args.ground_truth))
        if three_d:
            tol = args.tolerance if args.tolerance is not None else 0.02
            out = {"metric": "ATE (rigid SE(3) alignment) / RPE per frame / end drift", "trajectory": args.trajectory,
                   "reference": args.ground_truth, "tolerance_s": tol, **_eval3d(args, tol)}
            ok = out["ate_m"]["matched"] > 0
        elif args.relations:
            stamps, poses = load_tum(args.trajectory)
            rel = load_relations(args.relations)
            tol = args.tolerance if args.tolerance is not None else 1e-3
            out = relation_metric(stamps, poses, rel, tol)
            out = {"metric": "relations (Kuemmerle et al. 2009)", "trajectory": args.trajectory,
                   "reference": args.relations, "tolerance_s": tol, **out}
            ok = out["matched"] > 0
        else:
            stamps, poses = load_tum(args.trajectory)
            gs, gp = load_tum(args.ground_truth)
            tol = args.tolerance if args.tolerance is not None else 0.02
            out = {
                "metric": "ATE/RPE",
                "trajectory": args.trajectory,
                "reference": args.ground_truth,
                "tolerance_s": tol,
                "ate_m": ate(stamps, poses, gs, gp, tol),
                "rpe": rpe(stamps, poses, gs, gp, args.delta, tol),
            }
            ok = out["ate_m"]["matched"] > 0
    except (OSError, ValueError) as e:
        print(f"scout eval: {e}", file=sys.stderr)
        return 1
    json.dump(_finite(out), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")
    if not ok:
        print("scout eval: no pose of the trajectory matches the reference's stamps", file=sys.stderr)
        return 1
    return 0


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x
