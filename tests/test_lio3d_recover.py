"""issue 17: a live 3D odometry that loses the map under load, offline (runtime.sim.lio_walk: the Mid-360
twin's bytes, the real decoder, the lio task's runner; deterministic).

The loaded 30 min bench lost the map: partial frames (point packets lost by a twin behind its backlog
bound, frames cut short) were rejected one after the other, the runaway guard held the pose while the
carrier walked on, and the frames after were predicted metres off: in the replay below the first full
frame after 3 s of one-packet frames locked onto the corridor 3.0 m from the truth and stayed there
(ATE 1.35 m over 14 s, 2.9-3.0 m from 9 s on). Two fixes, each enough for this walk: a partial frame
is not registered (``[lio] min_frame_share``; the IMU propagates over the gap as over a latest-wins
skip), and a lost odometry searches the map around the held pose for a start
(:mod:`algos.relocalise3d`, ``[lio] recover_after``) or, lost for longer than ``reinit_after``, starts
a new local map at the held pose.
"""

from __future__ import annotations

from functools import lru_cache

import msgspec
import numpy as np
from scipy.spatial import cKDTree

from algos import se3
from algos.relocalise3d import level_offsets, search_translation
from runtime.pipeline3d import Pipeline3D
from runtime.settings.lio import LioSettings
from runtime.settings.mapping import MappingSettings
from runtime.sim.lio_walk import WalkResult, demo_profile_config, run_walk
from tests.test_lio3d_registration import _room


def _lost(t: float) -> bool:
    """From 6 to 9 s every frame keeps its first point packet only (96 of ~20,000 points)."""
    return 6.0 <= t < 9.0 and t % 0.1 > 0.002


@lru_cache(maxsize=None)
def _walk(min_frame_share: float, recover_after: int) -> WalkResult:
    cfg = demo_profile_config()
    lio = msgspec.structs.replace(cfg.lio, min_frame_share=min_frame_share, recover_after=recover_after,
                                  min_frame_coverage=cfg.lio.min_frame_coverage if min_frame_share else 0.0)
    return run_walk(cfg, 12.0, lambda i, t: i % 2 == 0 or i < 40, lio=lio, lost=_lost)


def _error_after(r: WalkResult, t0: float) -> float:
    """Largest planar position error of the frames after ``t0`` (the demo's anchored truth)."""
    later = r.stamps > t0
    return float(np.max(np.hypot(*(r.poses[later, :2] - r.truth[later, :2]).T)))


def test_partial_frames_wait_for_the_next_full_one() -> None:
    # Measured: ATE 0.016 m, 15 partial frames skipped, none rejected. Before (every frame registered):
    # ATE 1.35 m, 15 rejected, 3.0 m off from 9 s on.
    r = _walk(LioSettings().min_frame_share, LioSettings().recover_after)
    assert r.runner.counters["partial"] >= 10
    assert r.runner.pipe is not None and r.runner.pipe.run.odometry.rejected == 0
    assert r.score["ate_rmse_m"] <= 0.05, r.score
    assert _error_after(r, 9.0) <= 0.1


def test_a_lost_odometry_finds_the_map_again() -> None:
    # Partial frames registered (min_frame_share 0, as before): 15 rejected in a row, the pose held
    # 2.4 m behind; the first full frame's search scores the truth's offset 1.15x the held pose's and
    # the registration from there lands 0.08 m off. Measured: 0.17 m at most from 9.2 s on; without
    # the search (recover_after 0) 2.9-3.0 m.
    r = _walk(0.0, LioSettings().recover_after)
    pipe = r.runner.pipe
    assert pipe is not None and pipe.run.odometry.rejected >= 10
    assert pipe.run.counters["recovered"] == 1 and pipe.run.counters["map_resets"] == 0
    assert _error_after(r, 9.2) <= 0.3


def test_search_finds_a_known_offset_and_ties_go_to_the_held_pose() -> None:
    rng = np.random.default_rng(5)
    room = _room(rng, 30000)
    tree = cKDTree(room)
    truth = np.eye(4)
    truth[:3, :3] = se3.so3_exp(np.array([0.0, 0.0, 0.4]))
    truth[:3, 3] = [1.0, -0.5, 0.2]
    source = se3.transform(se3.inv(truth), room[::20])
    held = truth.copy()
    held[:3, 3] += [-2.1, 1.4, 0.0]  # the carrier walked on while the pose was held
    found = search_translation(source, tree, held, 3.0, 0.25, 0.25)
    assert np.linalg.norm(found.pose[:3, 3] - truth[:3, 3]) <= 0.2
    assert found.score > 2 * found.held_score and found.offsets == level_offsets(3.0, 0.25).shape[0]
    flat = search_translation(source, cKDTree(np.array([[1e3, 1e3, 1e3]])), held, 1.0, 0.5, 0.25)
    assert found.offsets > 1 and np.allclose(flat.pose, held)  # nothing matches: the held pose stands


def test_lost_too_long_starts_a_new_local_map() -> None:
    """Every frame rejected (a sliver, too few points) past ``reinit_after``: the local map restarts at
    the held pose, the next full frame seeds it and the ones after register again."""
    rng = np.random.default_rng(9)
    room = _room(rng, 40000)
    lio = LioSettings(voxel_size=0.5, recover_after=3, reinit_after=2.0)
    pipe = Pipeline3D(lio, MappingSettings())
    odo = pipe.run.odometry
    for k in range(3):
        pipe.feed(room, 0.1 * k, time_scaled=True)
    assert odo.rejected == 0
    k = 3
    while 0.1 * k <= 2.5:  # 2.2 s of slivers
        pipe.feed(room[:30], 0.1 * k, time_scaled=True)
        k += 1
    assert pipe.run.counters["map_resets"] == 0  # a sliver neither finds the map nor seeds a new one
    cloud = len(pipe.run.cloud)
    rejected = odo.rejected
    f = pipe.feed(room, 0.1 * k, time_scaled=True)  # the held pose is right: nothing scores better
    assert pipe.run.counters["map_resets"] == 1 and pipe.map_resets_at == [0.1 * k] and f.keyframe
    k += 1
    for j in range(3):
        f = pipe.feed(room, 0.1 * (k + j), time_scaled=True)
        assert f.keyframe
    assert odo.rejected == rejected and pipe.lost_run == 0
    assert len(pipe.run.cloud) == cloud  # the saved cloud took no frame of the new map
