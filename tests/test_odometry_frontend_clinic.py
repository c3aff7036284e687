"""The laser-only front end on the hospital log (fr-clinic, issue 16): a doubtful jump refused,
and the pose recovered after a run of rejected matches.

ROBOTLASER1 records [630, 700) of fr-clinic (log time 488-531 s after the start, scans 0.6 s apart):
the robot drives down a corridor at 0.35 m/s and turns by 20 deg into another (records 654-656),
where for a few scans the laser overlaps the map too little for any match. With the laser-only
front end as it was (``config/carmen-laser.toml`` of 2026-12-20), at record 654 the correlative
search's best, refined by ICP, explained 31 % of the scan at a pose 0.47 m and 8 deg off the
constant-velocity guess (the robot went straight on) and won over the plain match (15 %). It was
kept, the next guesses carried the jump on as a velocity (8 deg and 0.7 m a scan), every match
failed, and after five a keyframe was laid at the coasted pose: the 21 relations inside the slice
were 0.82 m / 10.8 deg (mean). With ``config/carmen-laser-slam.toml``: such a jump must explain
40 % of the scan (``frontend_jump_score``), so the scan coasts; the first scan that overlaps the
map again is searched wide enough (``frontend_recover_window_*``) to find the 20 deg turn the
coasting missed: 0.38 m / 5.0 deg (the turn's own scans keep their coasted poses: 20 deg in the
relations that end there). Measured when written: the jump test alone 0.40 m / 4.8 deg, the
recovery alone 0.94 m / 10.9 deg, both without the turn decay 0.245 m / 4.8 deg. About 1 s a run.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np

from algos.frontend import corroborated
from algos.icp import IcpResult
from algos.metrics import relation_metric, relations_within
from algos.odometry import LaserOdometry
from runtime import config as config_mod
from runtime.commands.eval import load_relations
from runtime.pipeline2d import Pipeline2D
from runtime.replay_inputs import CarmenFormat
from tests import product_params as pp
from tests.conftest import REPO
from tests.test_icp_matcher import room_world, scan_at
from tests.test_odometry_frontend import carmen_slice

CLINIC_TURN = (630, 700)
BOUND_M = 0.5
BOUND_DEG = 6.5


def _replay_clinic(log: Path, **odometry: object) -> tuple:
    """(stamps, poses, matched flags, pipeline) of ``carmen-laser-slam.toml`` (its ``[odometry]``
    keys overridden by ``odometry``) over the CARMEN slice ``log``."""
    cfg = config_mod.load(REPO / "config" / "carmen-laser-slam.toml")
    if odometry:
        cfg = msgspec.structs.replace(cfg, odometry=msgspec.structs.replace(cfg.odometry, **odometry))
    pipe = Pipeline2D(cfg.odometry, cfg.deskew)
    stamps, poses, matched = [], [], []
    for item in CarmenFormat().open(log, cfg):
        pe = pipe.process(item.scan, item.odom_pose)
        assert pe is not None
        stamps.append(item.scan.stamp)
        poses.append(pe.pose)
        matched.append(pe.matched)
    return np.array(stamps), np.array(poses), matched, pipe


def test_laser_only_clinic_turn_slice_recovers(shared_data: Path, tmp_path: Path) -> None:
    log = carmen_slice(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", tmp_path / "clinic-turn.clf",
                       *CLINIC_TURN, kind="ROBOTLASER1")
    st, P, _, pipe = _replay_clinic(log)
    assert st.shape[0] == CLINIC_TURN[1] - CLINIC_TURN[0]
    rel = relations_within(load_relations(str(shared_data / "carmen" / "fr-clinic.relations")), st[0], st[-1])
    m = relation_metric(st, P, rel)
    assert m["matched"] == len(rel) == 21
    assert m["trans_abs_m"]["mean"] < BOUND_M, m["trans_abs_m"]
    assert m["rot_abs_deg"]["mean"] < BOUND_DEG, m["rot_abs_deg"]
    assert pipe.odometry.counters.get("frontend_recoveries", 0) > 0


def _spin(decay: float) -> float:
    """Turn at 0.3 rad/s for 1 s in the room, then 30 scans that cannot match (nothing in range)
    while the robot stands still; the estimate's yaw after them (it should stay near 0.3 rad)."""
    base = pp.odometry()
    fe = replace(base.frontend, enabled=True, coast_turn_decay=decay)
    odo = LaserOdometry(replace(base, frontend=fe), initial_pose=(2.0, 0.0, 0.0))
    world = room_world()
    for k in range(11):
        odo.update(10.0 + 0.1 * k, scan_at(world, (2.0, 0.0, 0.03 * k), noise=0.002, seed=k))
    blind = np.full((361, 2), np.nan)
    for k in range(30):
        est = odo.update(11.1 + 0.1 * k, blind)
        assert not est.matched
    return float(est.pose[2])


def test_a_coasted_turn_fades_instead_of_spinning_the_estimate() -> None:
    """fr-clinic records 3062-3100: the scans of a turn failed, and the held turn rate (-12 deg a
    scan) spun the estimate through 360 deg while the robot had stopped turning."""
    held, faded = _spin(1.0), _spin(0.5)
    assert abs(held - 0.3) > 0.8, held  # 30 scans x 0.03 rad: the spin
    assert abs(faded - 0.3) < 0.08, faded  # a geometric series: two scans of turn at most


CLINIC_CORROBORATED = (1620, 1680)


def _clinic_slice_errors(log: Path, shared_data: Path, corroborated_score: float) -> tuple:
    """(mean m, mean deg, rejected matches) of ``carmen-laser-slam.toml`` on the slice ``log``,
    with ``frontend_corroborated_score`` set to the given value."""
    st, P, _, pipe = _replay_clinic(log, frontend_corroborated_score=corroborated_score)
    rel = relations_within(load_relations(str(shared_data / "carmen" / "fr-clinic.relations")), st[0], st[-1])
    m = relation_metric(st, P, rel)
    assert m["matched"] == len(rel) == 21
    return m["trans_abs_m"]["mean"], m["rot_abs_deg"]["mean"], pipe.odometry.counters["failed"]


def test_laser_only_clinic_corroborated_low_scores_keep_the_turn(shared_data: Path, tmp_path: Path) -> None:
    """ROBOTLASER1 records [1620, 1680) of fr-clinic (log time 1150-1190 s): a corridor with a 20 deg
    turn (records 1649-1652) where the laser's 180 beams explain 20-29 % of their points at the right
    pose. ``min_score`` (0.3) rejected 14 of those matches, the pose coasted and missed the turn, and
    after five a keyframe was laid at the coasted pose: 0.128 m / 4.86 deg on the slice's 21
    relations, when written, without corroboration. With ``frontend_corroborated_score`` (on in the
    profile), a low-scoring match that lands where the correlative search's best lies is kept:
    0.072 m / 0.47 deg, nothing rejected."""
    log = carmen_slice(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", tmp_path / "clinic-corr.clf",
                       *CLINIC_CORROBORATED, kind="ROBOTLASER1")
    assert config_mod.load(REPO / "config" / "carmen-laser-slam.toml").odometry.frontend_corroborated_score > 0
    off_m, off_deg, off_failed = _clinic_slice_errors(log, shared_data, 0.0)
    on_m, on_deg, on_failed = _clinic_slice_errors(log, shared_data, 0.15)
    assert off_deg > 3.0 and off_failed >= 10, (off_m, off_deg, off_failed)  # the failure it fixes
    assert on_deg < 1.5 and on_m < 0.1, (on_m, on_deg)
    assert on_failed < off_failed


def test_corroborated_needs_the_search_pose_near_and_a_score_floor() -> None:
    fe = replace(pp.odometry().frontend, enabled=True, corroborated_score=0.15,
                 corroborate_xy=0.1, corroborate_yaw=np.radians(2.0))
    res = IcpResult(pose=np.array([1.0, 2.0, 0.5]), ok=True, iterations=5, correspondences=50, inliers=40,
                    rms=0.02, covariance=np.eye(3), information=np.eye(3), score=0.2)
    assert corroborated(res, np.array([1.05, 2.05, 0.51]), fe)
    assert not corroborated(res, None, fe)  # no search ran
    assert not corroborated(res, np.array([1.2, 2.0, 0.5]), fe)  # the search found another place
    assert not corroborated(res, np.array([1.0, 2.0, 0.6]), fe)  # ... or another heading
    assert not corroborated(replace(res, score=0.1), np.array([1.0, 2.0, 0.5]), fe)  # below the floor
    assert not corroborated(res, np.array([1.0, 2.0, 0.5]), replace(fe, corroborated_score=0.0))  # off


CLINIC_PAUSE = (5935, 5960)


def _pause_slice(log: Path, gap_still: bool) -> tuple:
    """(jump at the log's 13 s pause in m, matched there, poses, stamps) with ``carmen-laser-slam.toml``."""
    st, P, matched, _ = _replay_clinic(log, frontend_gap_still=gap_still)
    g = int(np.argmax(np.diff(st))) + 1
    assert st[g] - st[g - 1] > 13.0
    return float(np.hypot(*(P[g, :2] - P[g - 1, :2]))), matched[g], P, st


def test_laser_only_clinic_rejected_match_after_a_pause_stays_put(shared_data: Path, tmp_path: Path) -> None:
    """ROBOTLASER1 records [5935, 5960) of fr-clinic: the log pauses for 13.2 s at record 5946 (the
    robot stood: it moved 0.2 m in the carmen-slam.toml trajectory) and the first match after it is
    rejected. Without ``frontend_gap_still`` its pose was the constant-velocity guess extrapolated
    over the 13 s: a 4.4 m jump, 2.60 m on the slice's 5 relations when written; with it (on in the
    profile) the pose stays (0.14 m). ``scout replay`` feeds the pipeline directly, without the live
    odometry task's twist reset after ``max_scan_gap``."""
    log = carmen_slice(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", tmp_path / "clinic-pause.clf",
                       *CLINIC_PAUSE, kind="ROBOTLASER1")
    assert config_mod.load(REPO / "config" / "carmen-laser-slam.toml").odometry.frontend_gap_still
    jump_off, matched_off, _, _ = _pause_slice(log, False)
    jump_on, matched_on, P, st = _pause_slice(log, True)
    assert not matched_off and jump_off > 3.0, jump_off  # the failure it fixes
    assert not matched_on and jump_on < 0.3, jump_on
    rel = relations_within(load_relations(str(shared_data / "carmen" / "fr-clinic.relations")), st[0], st[-1])
    m = relation_metric(st, P, rel)
    assert m["matched"] == len(rel) == 5
    assert m["trans_abs_m"]["mean"] < 0.3, m["trans_abs_m"]
