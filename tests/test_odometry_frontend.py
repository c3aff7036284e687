"""The laser-only front end (algos/frontend.py, issue 16 item 3): a fast turn the constant-velocity
prior misses is recovered by the correlative search, and the pipeline status counts it."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from algos import se2
from algos.frontend import prefer_correlative
from algos.icp import IcpResult
from algos.metrics import relation_metric, relations_within
from algos.odometry import LaserOdometry
from drivers.formats.carmen import open_text
from runtime.cli import main as cli
from runtime.commands.eval import load_relations, load_tum
from runtime.messages import LaserScan
from runtime.pipeline2d import Pipeline2D
from runtime.settings.odometry import OdometrySettings
from tests import product_params as pp
from tests.test_icp_matcher import raycast, room_world, scan_at

START = (2.0, 0.0, 1.5)  # facing the room's long wall: a 25 deg turn slides ICP onto the wrong wall
TURN = (0.05, 0.0, math.radians(25.0))  # in one 0.1 s scan interval: 4.4 rad/s


def _fast_turn(enabled: bool):
    base = pp.odometry()
    odo = LaserOdometry(replace(base, frontend=replace(base.frontend, enabled=enabled)), initial_pose=START)
    world = room_world()
    p = np.array(START)
    for k in range(5):  # standing still: the constant-velocity model predicts no motion
        odo.update(10.0 + 0.1 * k, scan_at(world, p, noise=0.005, seed=k))
    truth = se2.compose(p, TURN)
    est = odo.update(10.5, scan_at(world, truth, noise=0.005, seed=9))
    d = se2.between(truth, est.pose)
    return odo, est, math.hypot(d[0], d[1]), abs(d[2])


def test_plain_icp_from_the_constant_velocity_prior_misses_the_fast_turn() -> None:
    odo, est, et, er = _fast_turn(False)
    assert er > math.radians(15.0), (et, math.degrees(er))
    assert est.reason == "low_score"  # the wrong minimum explains few points; the prior is kept
    assert "frontend_doubts" not in odo.counters  # off: no front-end counters at all


def test_the_correlative_front_end_recovers_the_true_pose() -> None:
    odo, est, et, er = _fast_turn(True)
    assert est.matched and est.prior == "correlative"
    assert et < 0.02 and er < math.radians(0.5), (et, math.degrees(er))
    c = odo.counters
    assert c["frontend_doubts"] == 1 and c["frontend_searches"] == 1 and c["frontend_kept"] == 1
    assert [h[0] for h in odo.last_hypotheses] == ["constant_velocity", "correlative"]


def _scan(pose, stamp: float, n: int = 361) -> LaserScan:
    r, _ = raycast(room_world(), pose, n)
    return LaserScan(stamp=stamp, recv=stamp, device="l", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
                     range_min=0.05, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32), time_offsets=np.zeros(n, np.float32))


def test_pipeline_status_counts_doubts_and_kept_results() -> None:
    pipe = Pipeline2D(OdometrySettings(prior="constant_velocity", frontend_enabled=True))
    p = np.array(START)
    for k in range(5):
        pipe.process(_scan(p, 10.0 + 0.1 * k))
    c = pipe.status()["odometry"]
    assert c["frontend_doubts"] == 0 and c["frontend_kept"] == 0  # exact still scans: nothing doubtful
    pe = pipe.process(_scan(se2.compose(p, TURN), 10.5))
    assert pe is not None and pe.prior == "correlative"
    c = pipe.status()["odometry"]
    assert c["frontend_doubts"] == 1 and c["frontend_searches"] == 1 and c["frontend_kept"] == 1


def test_after_a_gap_the_wide_search_finds_a_large_turn() -> None:
    """aces has a 3 s gap across which the robot turned by ~80 deg: beyond the normal window."""
    world = room_world()
    base = pp.odometry()
    out = {}
    for gap in (0.0, 1.0):
        fe = replace(base.frontend, enabled=True, gap=gap)
        odo = LaserOdometry(replace(base, frontend=fe), initial_pose=(0.0, 0.0, 0.0))
        p = np.array([0.0, 0.0, 0.0])
        for k in range(5):
            odo.update(10.0 + 0.1 * k, scan_at(world, p, noise=0.005, seed=k))
        truth = se2.compose(p, (0.3, 0.1, math.radians(80.0)))
        est = odo.update(13.5, scan_at(world, truth, noise=0.005, seed=9))
        d = se2.between(truth, est.pose)
        out[gap] = (math.hypot(d[0], d[1]), abs(d[2]))
    assert out[0.0][1] > math.radians(20.0), out  # the normal window (± 25 deg) cannot reach it
    assert out[1.0][0] < 0.03 and out[1.0][1] < math.radians(0.5), out


#: FLASER records [950, 1150) of aces (t 222-254 s): the robot drives 5 m down a corridor whose two
#: walls are all the scanner sees (nothing ahead within range), so the laser says little about the
#: motion along it. Laser only (config/carmen-laser.toml), the 49 relations inside the slice were
#: 0.127 m (mean) with the profile before its laser-only ICP settings (trim floor, iterations: the
#: estimate ended 3.2 m short of the log-odometry run's); recorded after: 0.075 m (0.7 m short).
ACES_CORRIDOR = (950, 1150)
ACES_CORRIDOR_BOUND_M = 0.10
ACES_CORRIDOR_BOUND_DEG = 0.35  # recorded 0.25 deg before and after: the walls fix the heading


def carmen_slice(log: Path, out: Path, first: int, end: int, kind: str = "FLASER") -> Path:
    """The header (comments, PARAM) and the ``kind`` laser records ``first`` .. ``end - 1`` of ``log``."""
    keep, n = [], 0
    with open_text(log) as f:
        for line in f:
            if line.startswith(("#", "PARAM")):
                keep.append(line)
            elif line.startswith(kind):
                if first <= n < end:
                    keep.append(line)
                n += 1
                if n >= end:
                    break
    out.write_text("".join(keep))
    return out


def test_laser_only_aces_corridor_slice_stays_accurate(shared_data: Path, tmp_path: Path, capsys) -> None:
    log = carmen_slice(shared_data / "carmen" / "aces.clf.bz2", tmp_path / "aces-corridor.clf", *ACES_CORRIDOR)
    cfg = Path(__file__).resolve().parents[1] / "config" / "carmen-laser.toml"
    assert cli(["replay", str(log), "--config", str(cfg), "--out", str(tmp_path / "o"), "--progress", "never"]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    st, poses = load_tum(str(folder / "trajectory.tum"))
    assert st.shape[0] == ACES_CORRIDOR[1] - ACES_CORRIDOR[0]
    rel = relations_within(load_relations(str(shared_data / "carmen" / "aces.relations")), st[0], st[-1])
    m = relation_metric(st, poses, rel)
    assert m["matched"] == len(rel) == 49
    assert m["trans_abs_m"]["mean"] < ACES_CORRIDOR_BOUND_M, m["trans_abs_m"]
    assert m["rot_abs_deg"]["mean"] < ACES_CORRIDOR_BOUND_DEG, m["rot_abs_deg"]


def _icp(pose, score: float, ok: bool = True) -> IcpResult:
    return IcpResult(pose=np.array(pose, dtype=float), ok=ok, iterations=5, correspondences=100, inliers=90,
                     rms=0.01, covariance=np.eye(3), information=np.eye(3), score=score)


def test_a_correlative_result_far_along_a_corridor_must_pay_for_its_distance() -> None:
    """aces scan 5125: the search's best lay 0.28 m back along the corridor and won by 0.02."""
    fe = replace(pp.odometry().frontend, margin=0.01)
    prior = np.array([1.0, 2.0, 0.3])
    plain = _icp(prior, 0.74)
    slid = _icp(se2.compose(prior, (-0.28, 0.0, 0.0)), 0.76)
    assert prefer_correlative(plain, slid, prior, False, replace(fe, margin_per_m=0.0))
    assert not prefer_correlative(plain, slid, prior, False, replace(fe, margin_per_m=0.5))
    assert prefer_correlative(plain, slid, prior, True, replace(fe, margin_per_m=0.5))  # after a gap: no prior
    turn = _icp(se2.compose(prior, (0.05, 0.0, 0.4)), 0.85)  # a missed fast turn gains far more
    assert prefer_correlative(_icp(prior, 0.35), turn, prior, False, replace(fe, margin_per_m=0.5))
    assert prefer_correlative(_icp(prior, 0.9, ok=False), slid, prior, False, replace(fe, margin_per_m=0.5))
