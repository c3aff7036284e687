"""Trajectory accuracy in 3D: ATE after a rigid SE(3) alignment, RPE per frame, end drift.

* **ATE** (absolute trajectory error; Sturm et al., "A benchmark for the evaluation of RGB-D SLAM
  systems", IROS 2012): the estimate's positions are moved by the rigid motion (rotation and
  translation, no scale) that best fits them onto the reference's in the least-squares sense
  (Umeyama 1991 / Horn 1987 without the scale factor: the SVD of the cross-covariance, with the
  reflection fix), then ``|p_est_aligned - p_ref|`` per pose. A rigid alignment and not a similarity:
  a LiDAR measures metric distances, and a scale error is an error.
* **RPE per frame**: for consecutive associated poses ``i, i+1`` the reference motion
  ``D* = ref_i^-1 ref_{i+1}`` and the estimate's ``D``; the error ``E = D*^-1 D``, reported as
  ``|trans(E)|`` (m) and ``|rot(E)|`` (deg). Independent of any alignment.
* **End drift**: both trajectories expressed in their own first pose's frame (``T_0^-1 T_i``, the
  odometry's own convention), the distance between their last positions, and that as a share of the
  reference's path length (sum of the distances between consecutive reference positions).

Poses are stacks of 4x4 matrices (:mod:`algos.se3`); stamps associate by nearest neighbour within a
tolerance (:func:`algos.metrics.associate`).
"""

from __future__ import annotations

import math
from typing import Dict, Tuple

import numpy as np

from algos import se3
from algos.metrics import associate


def align_rigid(src: np.ndarray, dst: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` minimising ``sum |R src_i + t - dst_i|^2`` over rotations (det +1) and translations
    (positions (N, 3)); identity for fewer than 3 points with no spread."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape[0] == 0:
        return np.eye(3), np.zeros(3)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    if np.linalg.det(Vt.T @ U.T) < 0:
        D[2, 2] = -1.0
    R = Vt.T @ D @ U.T
    return R, md - R @ ms


def _stats(v: np.ndarray) -> Dict[str, float]:
    if v.size == 0:
        return {"mean": math.nan, "median": math.nan, "max": math.nan, "rmse": math.nan}
    return {"mean": float(np.mean(v)), "median": float(np.median(v)), "max": float(np.max(v)),
            "rmse": float(np.sqrt(np.mean(v * v)))}


def _pairs(stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
           tolerance: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matched estimate poses, reference poses and their stamps, in the estimate's order."""
    idx = associate(gt_stamps, stamps, tolerance)
    m = idx >= 0
    est = np.asarray(poses, dtype=np.float64)[m]
    gt = np.asarray(gt_poses, dtype=np.float64)[idx[m]]
    return est, gt, np.asarray(stamps, dtype=np.float64)[m]


def ate3d(stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
          tolerance: float = 0.02) -> Dict[str, object]:
    """ATE (m) of positions after the rigid alignment, with the counts and the alignment used
    (``[[R | t]]`` as a 3x4 list)."""
    est, gt, _ = _pairs(stamps, poses, gt_stamps, gt_poses, tolerance)
    R, t = align_rigid(est[:, :3, 3], gt[:, :3, 3]) if est.shape[0] else (np.eye(3), np.zeros(3))
    e = np.linalg.norm(est[:, :3, 3] @ R.T + t - gt[:, :3, 3], axis=1) if est.shape[0] else np.empty(0)
    out: Dict[str, object] = {"matched": int(est.shape[0]), "poses": int(len(stamps))}
    out.update(_stats(e))
    out["alignment"] = np.hstack([R, t[:, None]]).round(9).tolist()
    return out


def rpe_frames(stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
               tolerance: float = 0.02) -> Dict[str, object]:
    """RPE between consecutive matched poses: translation (m) and rotation (deg) statistics."""
    est, gt, _ = _pairs(stamps, poses, gt_stamps, gt_poses, tolerance)
    if est.shape[0] < 2:
        return {"pairs": 0, "trans_m": _stats(np.empty(0)), "rot_deg": _stats(np.empty(0))}
    d_est = se3.inv(est[:-1]) @ est[1:]
    d_gt = se3.inv(gt[:-1]) @ gt[1:]
    E = se3.inv(d_gt) @ d_est
    et = np.linalg.norm(E[:, :3, 3], axis=1)
    er = np.degrees(np.linalg.norm(se3.so3_log(E[:, :3, :3]), axis=1))
    return {"pairs": int(E.shape[0]), "trans_m": _stats(et), "rot_deg": _stats(er)}


def end_drift(stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
              tolerance: float = 0.02) -> Dict[str, float]:
    """End position error with both trajectories anchored at their first matched pose, and the
    reference path length; ``share`` = drift / path."""
    est, gt, _ = _pairs(stamps, poses, gt_stamps, gt_poses, tolerance)
    if est.shape[0] < 2:
        return {"drift_m": math.nan, "path_m": 0.0, "share": math.nan}
    a = se3.inv(est[0]) @ est[-1]
    b = se3.inv(gt[0]) @ gt[-1]
    drift = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    path = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    return {"drift_m": drift, "path_m": path, "share": drift / path if path > 0 else math.nan}


def evaluate(stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
             tolerance: float = 0.02) -> Dict[str, object]:
    """ATE, RPE per frame and end drift together (the ``scout eval`` 3D report)."""
    return {
        "ate_m": ate3d(stamps, poses, gt_stamps, gt_poses, tolerance),
        "rpe_frame": rpe_frames(stamps, poses, gt_stamps, gt_poses, tolerance),
        "end_drift": end_drift(stamps, poses, gt_stamps, gt_poses, tolerance),
    }


__all__ = ["align_rigid", "ate3d", "end_drift", "evaluate", "rpe_frames"]
