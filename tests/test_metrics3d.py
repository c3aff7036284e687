"""3D trajectory metrics (rigid SE(3) ATE, RPE per frame, end drift) and ``scout eval`` in 3D."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from algos import se3
from algos.metrics3d import align_rigid, ate3d, end_drift, evaluate, rpe_frames
from drivers.formats.poses3d import encode_kitti, encode_tum3d, read_kitti, read_tum3d
from runtime.cli import main as cli


def _line(n: int) -> np.ndarray:
    """Poses 1 m apart along x, identity rotation."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n)
    return T


def test_align_rigid_recovers_a_rotation_and_translation() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = se3.so3_exp(np.array([0.3, -0.2, 1.1]))
    t = np.array([1.0, -2.0, 0.5])
    Ra, ta = align_rigid(src, src @ R.T + t)
    assert np.allclose(Ra, R) and np.allclose(ta, t)
    assert np.linalg.det(Ra) == pytest.approx(1.0)


def test_ate_hand_computed() -> None:
    gt = _line(4)
    est = gt.copy()
    # Rotated and shifted wholesale: aligns away exactly.
    M = se3.from_parts(se3.so3_exp(np.array([0, 0, 0.7]))[None], np.array([[3.0, 1.0, -2.0]]))[0]
    moved = M @ est
    st = np.arange(4.0)
    assert ate3d(st, moved, st, gt)["rmse"] == pytest.approx(0.0, abs=1e-9)
    # Offsets +-0.1 m in z alternating (zero mean, not a rigid motion): ATE is 0.1 at every pose.
    est = gt.copy()
    est[:, 2, 3] = [0.1, -0.1, 0.1, -0.1]
    out = ate3d(st, est, st, gt)
    # The best rigid fit of points alternating about the line may tilt; the rmse cannot exceed 0.1
    assert out["matched"] == 4 and out["rmse"] <= 0.1 + 1e-12
    est2 = gt.copy()
    est2[:, 2, 3] = [0.0, 0.2, 0.0, 0.0]  # one outlier of 0.2 m
    e = ate3d(st, est2, st, gt)
    assert 0.0 < e["max"] <= 0.2 and e["rmse"] < 0.2


def test_rpe_per_frame_and_end_drift_hand_computed() -> None:
    gt = _line(5)
    est = gt.copy()
    est[:, 0, 3] = [0, 1.1, 2.2, 3.3, 4.4]  # every step 0.1 m too long
    st = np.arange(5.0)
    r = rpe_frames(st, est, st, gt)
    assert r["pairs"] == 4
    assert r["trans_m"]["mean"] == pytest.approx(0.1) and r["rot_deg"]["max"] == pytest.approx(0.0, abs=1e-9)
    d = end_drift(st, est, st, gt)
    assert d["drift_m"] == pytest.approx(0.4) and d["path_m"] == pytest.approx(4.0) and d["share"] == pytest.approx(0.1)
    # A 1 deg yaw error in one step: rotation RPE 1 deg on that pair only.
    est = gt.copy()
    for i in range(2, 5):
        est[i, :3, :3] = se3.so3_exp(np.array([0, 0, math.radians(1.0)]))
    r = rpe_frames(st, est, st, gt)
    assert r["rot_deg"]["max"] == pytest.approx(1.0) and r["rot_deg"]["median"] == pytest.approx(0.0, abs=1e-9)


def test_drift_is_in_the_first_pose_frame() -> None:
    gt = _line(3)
    est = se3.from_parts(se3.so3_exp(np.array([0, 0, 1.0]))[None], np.array([[5.0, 5.0, 0]]))[0] @ gt
    st = np.arange(3.0)
    assert end_drift(st, est, st, gt)["drift_m"] == pytest.approx(0.0, abs=1e-9)


def test_pose_files_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    R = np.stack([se3.so3_exp(v) for v in rng.normal(size=(6, 3))])
    T = se3.from_parts(R, rng.normal(size=(6, 3)))
    st = np.arange(6) * 0.1 + 100
    (tmp_path / "a.tum").write_bytes(encode_tum3d(st, T))
    s2, T2 = read_tum3d(tmp_path / "a.tum")
    assert np.allclose(s2, st) and np.allclose(T2, T, atol=1e-6)
    (tmp_path / "a.txt").write_bytes(encode_kitti(T))
    assert np.allclose(read_kitti(tmp_path / "a.txt"), T, atol=1e-8)


def test_scout_eval_3d_kitti_with_times_and_tum(tmp_path: Path, capsys) -> None:
    gt = _line(5)
    est = gt.copy()
    est[:, 0, 3] = [0, 1.1, 2.2, 3.3, 4.4]
    st = np.arange(5) * 0.5 + 10
    (tmp_path / "gt.txt").write_bytes(encode_kitti(gt))
    (tmp_path / "times.txt").write_text("".join(f"{t}\n" for t in st))
    (tmp_path / "est.tum").write_bytes(encode_tum3d(st, est))
    (tmp_path / "est.txt").write_bytes(encode_kitti(est))
    # KITTI reference, TUM estimate: the times come from the TUM file (same count).
    assert cli(["eval", str(tmp_path / "est.tum"), "--ground-truth", str(tmp_path / "gt.txt")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["end_drift"]["share"] == pytest.approx(0.1, abs=1e-5)
    assert out["rpe_frame"]["trans_m"]["mean"] == pytest.approx(0.1, abs=1e-5)
    # Both KITTI, with --times
    assert cli(["eval", str(tmp_path / "est.txt"), "--ground-truth", str(tmp_path / "gt.txt"),
                "--times", str(tmp_path / "times.txt")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ate_m"]["matched"] == 5
    # TUM vs TUM with --3d
    (tmp_path / "gt.tum").write_bytes(encode_tum3d(st, gt))
    assert cli(["eval", str(tmp_path / "est.tum"), "--ground-truth", str(tmp_path / "gt.tum"), "--3d"]) == 0
    assert "end_drift" in json.loads(capsys.readouterr().out)
    # A count mismatch is an error
    (tmp_path / "short.txt").write_text("1\n2\n")
    assert cli(["eval", str(tmp_path / "est.txt"), "--ground-truth", str(tmp_path / "gt.txt"),
                "--times", str(tmp_path / "short.txt")]) == 1
    assert "times" in capsys.readouterr().err


def test_evaluate_shared_fastlio_against_pgo(shared_data: Path) -> None:
    d = shared_data / "avia_hku_mb"
    if not d.is_dir():
        pytest.skip("avia_hku_mb absent")
    st = np.loadtxt(d / "times.txt")
    a, b = read_kitti(d / "fastlio2_poses.txt"), read_kitti(d / "sc_pgo_poses.txt")
    out = evaluate(st, a, st, b)
    assert out["ate_m"]["matched"] == 228
    assert out["ate_m"]["rmse"] < 0.05  # FAST-LIO2 vs its own loop-closed refinement
    assert 45 < out["end_drift"]["path_m"] < 53
