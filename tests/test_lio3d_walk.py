"""issue 17: the handheld-3d demo's walk offline (runtime.sim.lio_walk: the Mid-360 twin's bytes, the real
decoder, the lio task's runner; no sockets, no clock), with the irregular frame gaps a loaded live run
leaves (latest-wins skips), and the time-scaled constant-velocity prior that keeps them harmless.

The 180 s live demo's ATE of 0.74-3.5 m came from those gaps: the prior repeated the last frame-to-frame
motion whatever the time since, so after a 1.4 s gap the next frame (0.3 s later) was predicted 1.4 m
ahead, beyond the correspondence reach, and in the first corridor it locked on there (a live run's
skip pattern replayed offline: 4.45 m over 60 s before the fix, 0.031 m after; its whole 180 s 0.019 m
with the time-scaled prior). Longer gaps over a corner, and partial frames, need the IMU's propagation
and the rejection of a frame that matches too little (the second test).
"""

from __future__ import annotations

import itertools
from typing import Sequence, Set

import msgspec
import numpy as np
import pytest

from algos import se3
from algos.deskew3d import imu_motion
from algos.odometry3d import Odometry3D
from runtime.pipeline3d import odometry_params
from runtime.settings.lio import LioSettings
from runtime.sim.lio_walk import demo_profile_config, run_walk
from tests.test_lio3d_registration import _room


def test_prediction_is_per_second_for_a_stream_and_per_frame_for_keyframes() -> None:
    odo = Odometry3D(odometry_params(LioSettings()))
    step = np.eye(4)
    step[:3, :3] = se3.so3_exp(np.array([0.0, 0.0, 0.1]))
    step[:3, 3] = [0.12, 0.0, 0.0]  # 1.2 m/s and 1 rad/s over 0.1 s
    odo.track.append(0.0, np.eye(4))
    odo.track.append(0.1, step)
    odo.pose, odo.delta = step, step
    odo.velocity = (np.array([1.2, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))  # per second, as process sets it
    per_frame = odo.prediction()
    assert np.allclose(per_frame, step @ step)
    d = se3.inv(step) @ odo.prediction(stamp=0.4)  # 0.3 s after the last frame: three times the motion
    assert np.allclose(d[:3, 3], [0.36, 0.0, 0.0], atol=1e-9)
    assert np.allclose(se3.so3_log(d[:3, :3]), [0.0, 0.0, 0.3], atol=1e-9)
    imu = se3.so3_exp(np.array([0.0, 0.0, -0.2]))
    assert np.allclose((se3.inv(step) @ odo.prediction(imu, stamp=0.4))[:3, :3], imu)  # the IMU's rotation wins


def _keep(cycle: Sequence[int], start: int, n: int = 1000) -> Set[int]:
    """Cloud indices a loaded live run registers: all of the first ``start`` (at rest), then gaps
    of ``cycle`` clouds, repeated."""
    out, i = set(range(start)), start
    for gap in itertools.cycle(cycle):
        if i >= n:
            return out
        out.add(i)
        i += gap
    return out


def test_irregular_skips_do_not_throw_the_walk_off() -> None:
    # Measured (shared 2-core machine, deterministic): ATE 0.0135 m (max 0.032 m) over 41 frames;
    # with the per-frame prior 2.0 m (max 6.9 m) - the first leg of the walk, a corridor, with gaps
    # of 1.4, 0.3, 1.5, 0.1 and 0.5 s as a live run on a loaded host had them.
    keep = _keep([14, 3, 15, 1, 5], start=40)
    r = run_walk(demo_profile_config(), 13.0, lambda i, t: i in keep)
    assert r.runner.counters["deskew_imu"] == len(r.stamps) >= 35
    assert r.score["ate_rmse_m"] <= 0.05, r.score


@pytest.mark.parametrize("min_frame_share", [0.0, LioSettings().min_frame_share])
def test_lost_packets_and_skips_through_a_corner(min_frame_share: float) -> None:
    # The same gaps over the first corner (the walker stops, turns 3 rad/s, walks on) with 0.7 s of
    # every 2 s of point packets lost (a twin behind its backlog bound, as on a loaded host): partial
    # frames, some of one packet. Every frame registered (min_frame_share 0): ATE 0.071 m (max
    # 0.30 m), 3 frames rejected; with the time-scaled constant velocity alone (no IMU propagation)
    # 2.62 m (max 8.5 m); with the IMU's vertical channel propagated too 1.89 m (the height ran away
    # once a registration after a partial frame set the velocity). With the default min_frame_share
    # the 3 partial frames are not registered: ATE 0.014 m (max 0.043 m).
    keep = _keep([14, 3, 15, 1, 5], start=40)
    cfg = demo_profile_config()
    lio = msgspec.structs.replace(cfg.lio, min_frame_share=min_frame_share,  # 0: every frame registered
                                  min_frame_coverage=cfg.lio.min_frame_coverage if min_frame_share else 0.0)
    r = run_walk(cfg, 16.0, lambda i, t: i in keep, lio=lio, lost=lambda t: t > 4.0 and t % 2.0 < 0.7)
    assert r.runner.pipe is not None
    if min_frame_share:
        assert r.runner.counters["partial"] >= 1 and r.runner.pipe.run.odometry.rejected == 0
        assert r.score["ate_rmse_m"] <= 0.05, r.score
    else:
        assert r.runner.pipe.run.odometry.rejected >= 1
        assert r.score["ate_rmse_m"] <= 0.15, r.score
    assert float(np.abs(r.runner.pipe.run.odometry.pose[2, 3])) < 0.3  # height held


def test_imu_motion_sees_a_stop_while_turning() -> None:
    """A walker decelerating along world x at 0.8 m/s^2 while yawing at 1 rad/s: the velocity change
    and the position change beyond v0 dt over 1.4 s, level (z left out)."""
    t = np.arange(0.0, 2.0001, 0.005)
    R = np.stack([se3.so3_exp(np.array([0.0, 0.0, ti])) for ti in t])
    f = np.einsum("nji,j->ni", R, np.array([-0.8, 0.0, 9.81]))  # specific force in the sensor frame
    gyro = np.tile([0.0, 0.0, 1.0], (t.size, 1))
    R_rel, A, D = imu_motion(t, gyro, f, np.zeros(3), se3.so3_exp(np.array([0.0, 0.0, 0.3])), 0.3, 1.7)
    assert np.allclose(se3.so3_log(R_rel), [0.0, 0.0, 1.4], atol=1e-9)
    assert np.allclose(A, [-0.8 * 1.4, 0.0, 0.0], atol=1e-6)
    assert np.allclose(D, [-0.4 * 1.4 ** 2, 0.0, 0.0], atol=1e-6)


def test_a_partial_frame_is_rejected_and_a_short_span_keeps_the_velocity() -> None:
    """A frame matching fewer than ``min_inliers`` points keeps the prediction and stays out of the
    map; a frame a few ms after the previous one (a partial frame) does not set the velocity."""
    rng = np.random.default_rng(3)
    room = _room(rng, 60000)
    odo = Odometry3D(odometry_params(LioSettings(voxel_size=0.5, min_inliers=50)))
    step = np.eye(4)
    step[:3, 3] = [0.1, 0.0, 0.0]
    T = np.eye(4)
    for k in range(3):  # walking at 1 m/s
        odo.process(se3.transform(se3.inv(T), room), 0.1 * k, time_scaled=True)
        T = T @ step
    v = odo.velocity[0].copy()
    assert np.allclose(v, [1.0, 0.0, 0.0], atol=0.05)
    n_map = len(odo.map)
    few = se3.transform(se3.inv(T), room[:40])  # a sliver of the room: too few points to match 50
    pred = odo.prediction(stamp=0.3)
    f = odo.process(few, 0.3, time_scaled=True)
    assert odo.rejected == 1 and not f.keyframe and f.frame_world.shape[0] == 0 and len(odo.map) == n_map
    assert np.allclose(f.pose, pred) and not np.isfinite(f.covariance).any()
    odo.process(se3.transform(se3.inv(T), room), 0.305, time_scaled=True)  # 5 ms later
    assert np.allclose(odo.velocity[0], v)


def test_a_lost_odometry_does_not_run_away_on_the_accelerometer() -> None:
    """Every frame rejected (too few points to register) while the IMU reports a small constant
    acceleration error (0.1 m/s^2): the last velocity is carried for MAX_CARRY s and MAX_CARRY_FRAMES
    frames, then taken as zero, so the prediction drifts by the acceleration over each gap only, not
    quadratically (before: 0.5 * 0.1 * 20^2 = 20 m over these 20 s; a loaded live run was 17 km off)."""
    rng = np.random.default_rng(8)
    odo = Odometry3D(odometry_params(LioSettings(voxel_size=0.5)))
    room = _room(rng, 20000)
    odo.process(room, 0.0, time_scaled=True)
    odo.process(room, 0.1, time_scaled=True)  # registered: the map, and a velocity of zero
    dt, a = 0.1, np.array([0.1, 0.0, 0.0])
    motion = (np.eye(3), a * dt, 0.5 * a * dt * dt)
    for k in range(200):
        f = odo.process(room[:3], 0.2 + k * dt, time_scaled=True, imu_motion=motion)
        assert not f.keyframe
    assert odo.rejected == 200
    assert np.allclose(odo.world_velocity, 0.0)
    assert float(np.linalg.norm(odo.pose[:3, 3])) < 0.2, odo.pose[:3, 3]
