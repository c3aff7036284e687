"""The live 3D odometry task's per-frame work (runtime.tasks.lio.LioRunner) on synthetic Mid-360-like
frames with an IMU, and the short handheld-3d demo on the twin."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from algos import se3
from algos.metrics3d import end_drift
from runtime.messages import ImuSample, PointCloud
from runtime.settings.lio import LioSettings
from runtime.settings.mapping import MappingSettings
from runtime.tasks.lio import LioRunner
from tests.conftest import REPO
from tests.test_lio3d_registration import _room

RATE = 2.0  # rad/s yaw while walking


def _pose(t: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = se3.so3_exp(np.array([0.0, 0.0, RATE * t]))
    T[:3, 3] = [-5.0 + 0.8 * t, 0.3 * np.sin(t), 1.5]
    return T


def _frames(n: int, rng: np.random.Generator):
    world = _room(rng, 200000)
    for k in range(n):
        t0 = 1.0 + 0.1 * k
        off = np.sort(rng.uniform(0.0, 0.1, 6000)).astype(np.float32)
        sel = world[rng.choice(len(world), off.size, replace=False)]
        pts = np.stack([se3.transform(se3.inv(_pose(t0 + o)), p[None])[0] for o, p in zip(off, sel)])
        yield PointCloud(stamp=t0, recv=t0, device="mid360", xyz=pts.astype(np.float32),
                         reflectivity=np.full(off.size, 50, np.uint8), tag=np.zeros(off.size, np.uint8),
                         time_offsets=off), t0 + float(off.max())


def _imu(t: float) -> ImuSample:
    return ImuSample(stamp=t, recv=t, device="mid360", frame_id="base_link", accel=(0.0, 0.0, 9.81),
                     gyro=(0.001, -0.002, RATE + 0.003))


def _run(deskew: bool) -> tuple:
    rng = np.random.default_rng(5)
    r = LioRunner(LioSettings(voxel_size=0.5, deskew=deskew, still_samples=100), MappingSettings())
    for i in range(100):  # at rest before the walk: bias and gravity (the true bias is the offset above)
        r.add_imu(ImuSample(stamp=0.5 * i / 100, recv=0.0, device="mid360", accel=(0.0, 0.0, 9.81),
                            gyro=(0.001, -0.002, 0.003)))
    t_imu = 0.9
    stamps, truth = [], []
    for cloud, t_ref in _frames(12, rng):
        while t_imu <= t_ref + 0.02:
            r.add_imu(_imu(t_imu))
            t_imu += 0.005
        r.process(cloud)
        stamps.append(t_ref)
        truth.append(_pose(t_ref))
    st, P = r.pipe.run.odometry.trajectory()
    assert r.counters["frames"] == 12 and (r.counters["deskew_imu"] == 12) == deskew
    assert np.allclose(r.bias, [0.001, -0.002, 0.003])
    G = np.stack(truth)
    A, B = se3.inv(P[0]) @ P, se3.inv(G[0]) @ G  # both anchored at their first pose
    yaw_err = abs(float(se3.so3_log(A[-1, :3, :3].T @ B[-1, :3, :3])[2]))
    return float(end_drift(st, P, np.array(stamps), G)["drift_m"]), yaw_err


def test_runner_follows_a_turning_walk_and_deskew_halves_the_error() -> None:
    # Measured (development machine): with deskew end drift 0.047 m, yaw error < 0.001 rad after
    # 2.2 rad of turning; without it 0.16 m and 0.02 rad (a smeared frame registers at its middle, so
    # every frame lags). ATE after an alignment would hide most of that lag (it is nearly rigid).
    drift, yaw = _run(True)
    drift0, yaw0 = _run(False)
    assert drift < 0.1 and yaw < 0.005
    assert drift <= 0.5 * drift0, (drift, drift0)
    assert yaw <= 0.5 * yaw0, (yaw, yaw0)


@pytest.mark.slow
def test_handheld_3d_demo(tmp_path: Path) -> None:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "demo", "--profile", "handheld-3d", "--duration", "12", "--json",
         "--out", str(tmp_path / "maps")], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    s = json.loads(p.stdout[p.stdout.index("{"):])
    session = Path(s["session_dir"])
    assert {"cloud.pcd", "trajectory.tum", "map.pgm", "map.yaml"} <= {f.name for f in session.iterdir()}
    assert s["unexplained_drops"] == {}
    assert s["lio"]["frames"] > 80 and s["lio"]["deskew_imu"] > 0
    assert s["accuracy"]["ate_rmse_m"] < 0.05
