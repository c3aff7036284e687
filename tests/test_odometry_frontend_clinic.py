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
were 0.82 m / 10.8 deg (mean). With ``config/carmen-laser-clinic.toml``: such a jump must explain
40 % of the scan (``frontend_jump_score``), so the scan coasts; the first scan that overlaps the
map again is searched wide enough (``frontend_recover_window_*``) to find the 20 deg turn the
coasting missed: 0.38 m / 5.0 deg (the turn's own scans keep their coasted poses: 20 deg in the
relations that end there). Measured when written: the jump test alone 0.40 m / 4.8 deg, the
recovery alone 0.94 m / 10.9 deg, both without the turn decay 0.245 m / 4.8 deg. About 1 s a run.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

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


def test_laser_only_clinic_turn_slice_recovers(shared_data: Path, tmp_path: Path) -> None:
    log = carmen_slice(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", tmp_path / "clinic-turn.clf",
                       *CLINIC_TURN, kind="ROBOTLASER1")
    cfg = config_mod.load(REPO / "config" / "carmen-laser-clinic.toml")
    pipe = Pipeline2D(cfg.odometry, cfg.deskew)
    stamps, poses = [], []
    for item in CarmenFormat().open(log, cfg):
        pe = pipe.process(item.scan, item.odom_pose)
        assert pe is not None
        stamps.append(item.scan.stamp)
        poses.append(pe.pose)
    st, P = np.array(stamps), np.array(poses)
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
