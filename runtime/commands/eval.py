"""``scout eval TRAJECTORY (--relations FILE | --ground-truth FILE)``: trajectory accuracy as JSON.

* ``--relations FILE``: the relation metric of Kümmerle et al. 2009 (``t1 t2 x y z roll pitch yaw``
  per line, the motion from the pose at t1 to the pose at t2 in the frame of the first): mean ± std
  of the absolute and squared translational (m) and rotational (deg) errors over all relations whose
  two stamps are found in the trajectory (nearest pose within ``--tolerance``), and the counts.
* ``--ground-truth FILE`` (TUM): ATE after SE(2) alignment, and RPE over ``--delta`` seconds.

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
from typing import Any, Tuple

import numpy as np

from algos.metrics import Relations, ate, relation_metric, rpe
from runtime.commands.common import positive_float

NAME = "eval"
HELP = "accuracy of a trajectory: Kümmerle relation metric (--relations) or ATE/RPE (--ground-truth); JSON"
DESCRIPTION = __doc__.split("\n\n", 1)[1].strip() if __doc__ else HELP


def load_relations(path: str) -> Relations:
    """Read a relations file (``t1 t2 x y z roll pitch yaw``; ``#`` comments, blank lines allowed)."""
    rows = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{n}: a relation has 8 fields (t1 t2 x y z roll pitch yaw), got {len(parts)}")
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise ValueError(f"{path}:{n}: not a number in {s[:60]!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{n}: non-finite value")
            rows.append(vals)
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return Relations(a[:, 0], a[:, 1], a[:, [2, 3, 7]])


def load_tum(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory as stamps ``(N,)`` and planar poses ``(N, 3)`` (yaw from the quaternion)."""
    rows = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{n}: a TUM line has 8 fields (t x y z qx qy qz qw), got {len(parts)}")
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise ValueError(f"{path}:{n}: not a number in {s[:60]!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{n}: non-finite value")
            rows.append(vals)
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return a[:, 0], np.stack([a[:, 1], a[:, 2], yaw], axis=1)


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
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        stamps, poses = load_tum(args.trajectory)
    except (OSError, ValueError) as e:
        print(f"scout eval: {e}", file=sys.stderr)
        return 1
    out: Any
    try:
        if args.relations:
            rel = load_relations(args.relations)
            tol = args.tolerance if args.tolerance is not None else 1e-3
            out = relation_metric(stamps, poses, rel, tol)
            out = {"metric": "relations (Kuemmerle et al. 2009)", "trajectory": args.trajectory,
                   "reference": args.relations, "tolerance_s": tol, **out}
            ok = out["matched"] > 0
        else:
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
