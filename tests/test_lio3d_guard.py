"""The registration guard and the refinement stage (issue 17, the Avia goal): a frame whose registration
locks on the wrong side of a structure is registered again from the last pose and the better fit kept."""

from __future__ import annotations

from pathlib import Path
from typing import Tuple

import numpy as np
import pytest

from algos import se3
from algos.metrics3d import evaluate
from algos.odometry3d import Odometry3D
from algos.register3d import RegisterParams, fit_score, register
from algos.voxelmap import VoxelMap
from drivers.formats.pcd import load_xyz
from drivers.formats.poses3d import read_kitti
from runtime.pipeline3d import odometry_params, scan_folder
from runtime.settings.lio import LioSettings


def _corridor(rng: np.random.Generator) -> np.ndarray:
    """A 30 m corridor (x), 3 m wide, with pillars every 2 m on one wall and an end wall: the pillars
    alias at 2 m, the end wall and the door recess at x = 4 m do not."""
    k = 4000
    def plane(c, u, v, n):
        a = rng.uniform(-1, 1, (n, 2))
        return np.asarray(c, float) + a[:, :1] * np.asarray(u, float) + a[:, 1:] * np.asarray(v, float)
    parts = [plane([0, 0, 0], [15, 0, 0], [0, 1.5, 0], 2 * k), plane([0, 1.5, 1.5], [15, 0, 0], [0, 0, 1.5], k),
             plane([0, -1.5, 1.5], [15, 0, 0], [0, 0, 1.5], k), plane([15, 0, 1.5], [0, 1.5, 0], [0, 0, 1.5], k // 2),
             plane([4, -1.8, 1.5], [0.5, 0, 0], [0, 0, 1.5], k // 4)]
    for x in np.arange(-14.0, 15.0, 2.0):
        parts.append(plane([x, 1.3, 1.5], [0.1, 0, 0], [0, 0, 1.5], 200))
    return np.concatenate(parts)


def _map_and_scan(seed: int) -> Tuple[VoxelMap, np.ndarray]:
    """The corridor in a voxel map, and 2000 of its points with 1 cm noise as the scan."""
    rng = np.random.default_rng(seed)
    world = _corridor(rng)
    m = VoxelMap(0.5, 20, 100.0)
    m.update(world, np.zeros(3))
    return m, world[rng.choice(len(world), 2000, replace=False)] + rng.normal(0, 0.01, (2000, 3))


def test_fit_score_ranks_the_true_pose_first() -> None:
    m, src = _map_and_scan(3)
    true = np.eye(4)
    shifted = np.eye(4)
    shifted[0, 3] = 2.0  # one pillar on: the pillars line up, the end wall and the recess do not
    assert fit_score(src, m.tree(), true, 0.3) < 0.5 * fit_score(src, m.tree(), shifted, 0.3)
    assert fit_score(src[:0], m.tree(), true, 0.3) == float("inf")


def test_refinement_stage_counts_its_iterations_and_converges() -> None:
    rng = np.random.default_rng(5)
    world = _corridor(rng)
    m = VoxelMap(0.5, 20, 100.0)
    m.update(world, np.zeros(3))
    truth = np.eye(4)
    truth[:3, 3] = [0.15, -0.05, 0.02]
    src = se3.transform(se3.inv(truth), world[rng.choice(len(world), 3000, replace=False)])
    one = register(src, m.tree(), m.points, np.eye(4), 1.0, 2.0, RegisterParams(60, 1e-5, 0.0))
    two = register(src, m.tree(), m.points, np.eye(4), 1.0, 2.0, RegisterParams(60, 1e-5, 0.0, refine_kernel=0.05))
    assert one.converged and two.converged and two.iterations > one.iterations
    assert np.linalg.norm((se3.inv(truth) @ two.pose)[:3, 3]) < 0.02
    capped = register(src, m.tree(), m.points, np.eye(4), 1.0, 2.0, RegisterParams(1, 1e-9, 0.0))
    assert not capped.converged and capped.iterations == 1


def _scans(shared_data: Path):
    d = shared_data / "avia_hku_mb"
    if not d.is_dir():
        pytest.skip("avia_hku_mb absent")
    paths, times = scan_folder(d)
    return [load_xyz(p)[0] for p in paths], times, read_kitti(d / "sc_pgo_poses.txt")


def _ate(scans, times, gt, **overrides) -> tuple:
    odo = Odometry3D(odometry_params(LioSettings(), **overrides))
    for xyz, t in zip(scans, times):
        odo.process(xyz, float(t))
    st, P = odo.trajectory()
    return float(evaluate(st, P, times, gt)["ate_m"]["rmse"]), odo


def test_guard_holds_the_avia_walk_where_the_unguarded_solver_jumps(shared_data: Path) -> None:
    # The whole shared walk (228 keyframes, ~10 s of CPU): without the guard frames 182 and 204 lock
    # on 1.7-2 m off the true motion and the velocity carries the jump on (ATE 0.41 m measured); with
    # it the walk stays within the goal (0.039 m measured; 0.079 m is issue 17's goal).
    scans, times, gt = _scans(shared_data)
    ate, odo = _ate(scans, times, gt)
    assert ate <= 0.079 and odo.guarded > 0 and 0 < odo.guard_wins <= odo.guarded
    unguarded, _ = _ate(scans, times, gt, guard_deviation=0.0)
    assert unguarded > 2 * ate


def test_kernel_weight_is_one_at_a_perfect_match() -> None:
    # Geman-McClure weights k^2 / (k + r^2)^2 were scaled by k^2 twice (k^2 at r = 0): the reported rms
    # grew with the kernel scale and the translation prior's "inlier-point equivalents" were off by k^2.
    m, src = _map_and_scan(8)
    rms = [register(src, m.tree(), m.points, np.eye(4), 0.5, k, RegisterParams(20, 1e-6, 0.0)).rms for k in (0.5, 5.0)]
    assert 0.8 < rms[1] / rms[0] < 1.25, rms
