"""issue 17: why the live 3D odometry lost the map under load while the offline replay of its skip pattern
tracked: the live frames were not full.

Measured beside two CPU hogs (``scout demo --profile handheld-3d`` and ``scout bench memory --profile
lio``, per-frame traces): the IMU stream was complete (no sample lost: gaps of 5.0-5.3 ms, no kernel
drop on its socket, ``imu_lost`` 0), but the starved twin sent at most its burst (128 point packets,
61 ms of the stream) per tick and skipped the rest of its backlog, so for minutes no frame was full
(median 48-57 % of its points, 10 % of them below 15 %). The partial-frame rule compared a frame with
the fullest of the last 10 s, itself partial then, so frames of 15 % were registered: rejected (the
prediction held) or, after the IMU's prediction had drifted over 1-3 s gaps (0.2-1 m, also offline),
locked on metres off (the demo: 2.6 m at 50 s; the bench: 3.9 m on its second frame). Offline the
same frames were full and registered back from the drift. Reproduced here with
:func:`runtime.sim.lio_walk.starved_twin` (the twin's packet runs) and :func:`latest_wins` (the
skips), and fixed by a time-coverage rule for partial frames (``[lio] min_frame_coverage``).
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from algos.framecheck import largest_gap, time_coverage
from runtime.settings.lio import LioSettings
from runtime.settings.mapping import MappingSettings
from runtime.sim.lio_walk import demo_profile_config, latest_wins, run_walk, starved_twin
from runtime.messages import PointCloud
from runtime.tasks.lio import LioRunner, LioTask


def test_time_coverage_sees_runs_of_lost_packets_not_a_thin_scene() -> None:
    t = np.arange(0.0, 0.1, 0.48e-3 / 96)  # a full 0.1 s frame at 200,000 points/s
    assert time_coverage(t, 0.1, 0.002) == 1.0
    assert time_coverage(t[::50], 0.1, 0.002) == 1.0  # 2 % of the points (open sky): the time is covered
    run = t[t < 0.061]  # a starved twin's burst
    assert time_coverage(run, 0.1, 0.002) == pytest.approx(0.61, abs=0.02)
    assert time_coverage(t[(t > 0.03) & (t < 0.045)], 0.1, 0.002) == pytest.approx(0.15, abs=0.02)
    assert time_coverage(np.zeros(0), 0.1, 0.002) == 0.0
    assert largest_gap(np.array([0.0, 0.005, 0.01, 0.04])) == pytest.approx(0.03)
    assert largest_gap(np.array([1.0])) == 0.0


def test_a_thin_frame_is_partial_when_no_frame_of_the_stream_is_full() -> None:
    runner = LioRunner(LioSettings(), MappingSettings())
    t = np.arange(0.0, 0.1, 0.48e-3 / 96)
    burst = t[t < 0.061]  # every frame of the stream: 61 % of its points
    for k in range(20):  # the bursts' phases differ, so some frame spans the whole period
        assert not runner._partial(0.1 * k, burst + (0.039 if k % 2 else 0.0))
    thin = t[(t > 0.03) & (t < 0.048)]  # 18 %: more than min_frame_share (0.25) of the 61 % frames
    assert len(thin) > 0.25 * len(burst)
    assert runner._partial(2.0, thin) == "thin"
    runner = LioRunner(LioSettings(min_frame_coverage=0.0), MappingSettings())
    for k in range(20):
        runner._partial(0.1 * k, burst + (0.039 if k % 2 else 0.0))
    assert not runner._partial(2.0, thin)  # the rule alone before: the 61 % frames were the fullest


def test_the_status_says_how_old_the_frames_were_when_received() -> None:
    """Starved, the loop read the point socket's backlog seconds late (11 s in a loaded demo) while the
    IMU came at once: the stamps stay right, but the data is old, and the status says by how much."""
    task = LioTask(LioSettings(), MappingSettings())
    try:
        def cloud(stamp: float, recv: float) -> PointCloud:
            return PointCloud(stamp=stamp, recv=recv, device="mid360", xyz=np.zeros((2, 3), np.float32),
                              reflectivity=np.zeros(2, np.uint8), tag=np.zeros(2, np.uint8),
                              time_offsets=np.array([0.0, 0.1], np.float32))
        task.note_age(cloud(10.0, 12.6))
        task.note_age(cloud(10.1, 10.25))
        st = task.status()
        assert st["frame_age_s_last"] == pytest.approx(0.05, abs=1e-3)
        assert st["frame_age_s_max"] == pytest.approx(2.5, abs=1e-3)
    finally:
        task.pool.shutdown(wait=False)


@pytest.mark.slow
def test_the_starved_twins_stream_keeps_the_map() -> None:
    """90 s of the looped walk as the loaded live runs saw it: frames skipped latest-wins (gaps of 0.1 to
    2 s) and every frame from 1.5 s on a run of 61 ms packet bursts (0-61 % of its points). Measured:
    before the fix ATE 0.49 m, 2.8 m at most (8 frames rejected; the map lost at the end of a lap); with
    it 0.026 m, 0.077 m at most (35 partial, 24 of them by the coverage rule, none rejected). Seeds 3,
    6, 9, 12 by min_frame_coverage: off 0.49, 0.022, 7.9 (lost), 0.034 m; 0.3: 0.026-0.035 m (max
    0.26); 0.4 (the default): 0.022-0.026 m (max 0.10); 0.5: 0.024-0.032 m, a quarter fewer frames."""
    cfg = demo_profile_config(loop_motion=True)
    r = run_walk(cfg, 90.0, keep=latest_wins(3), lost=starved_twin(3, start=1.5))
    assert r.score["ate_rmse_m"] <= 0.05 and r.score["ate_max_m"] <= 0.2, r.score
    assert r.runner.counters["thin"] >= 10


@pytest.mark.slow
def test_the_starved_stream_with_the_settings_before_loses_the_map() -> None:
    """The same input with the coverage rule off: the map is lost (the reproduction still reproduces)."""
    cfg = demo_profile_config(loop_motion=True)
    lio = msgspec.structs.replace(cfg.lio, min_frame_coverage=0.0)
    r = run_walk(cfg, 90.0, keep=latest_wins(3), lost=starved_twin(3, start=1.5), lio=lio)
    assert r.score["ate_max_m"] >= 1.0, r.score
