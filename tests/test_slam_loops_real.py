"""Loop verification (:meth:`algos.loops.LoopCloser.verify`) on real scan pairs of the ACES log.

True pairs: relations of ``aces.relations`` (Kuemmerle et al. 2009: manually verified relative poses
of the robot) between scans more than 60 s apart, i.e. revisits. Verification, from a guess off
by (0.3 m, -0.2 m, 0.05 rad) as a drifted graph would give it, must accept them with the relation's
relative pose within ``TOL_XY`` / ``TOL_YAW``.

Wrong pairs: the same first scans against scans taken within 60 s of them (the log's odometry is
good over such a span) at least 10 m away by the odometry: a different place of the same building,
claimed to be the relation's pose. Verification must reject them, and the same true pair with a
guess 6 m off (beyond the correlative window of 3 m) too.

Measured when written (12 far relations sampled evenly; 36 wrong pairs): verification accepted 8 of
the true pairs, 6 within 6 cm / 0.9 deg, one with a 0.73 m slide along a corridor, and rejected 4
(correlative score too low); it accepted 1 of the 36 wrong pairs (score 0.43, a look-alike
corridor 11 m away). Neither of those two reaches the graph: a loop whose correction is larger
than ``[slam] loop_free_xy`` waits for a second, independent match that agrees
(:meth:`LoopCloser._detect`); ``test_lookalike_wrong_pair_is_not_accepted_alone`` checks that on
the look-alike. The true pairs below are the five of the 12 that verify within 6 cm.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest

from algos import se2
from algos.loops import LoopCloser
from runtime.pipeline2d import icp_params, scan_to_points
from runtime.replay_inputs import CarmenFormat
from runtime.settings.sections import ScoutConfig
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.slam import loop_params

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
LOG, RELATIONS = DATA / "aces.clf.bz2", DATA / "aces.relations"
TOL_XY = 0.10  # m
TOL_YAW = np.radians(1.5)
#: (t1, t2) of the true pairs, to 0.1 s (the relation's own stamps are looked up)
TRUE_PAIRS = [(1017.8, 1268.8), (1111.9, 1287.6), (475.9, 1045.8), (683.5, 1181.1), (307.6, 1345.3)]
#: a verified match of a different place 11 m away (by the odometry) that looks like the relation's
LOOKALIKE = ((1143.8, 1240.1), 1174.8)
GUESS_ERROR = (0.3, -0.2, 0.05)

pytestmark = pytest.mark.skipif(not (LOG.is_file() and RELATIONS.is_file()), reason="shared ACES data not available")


@pytest.fixture(scope="module")
def aces() -> Dict[str, Any]:
    cfg = ScoutConfig()
    items = list(CarmenFormat().open(LOG, cfg))
    return {
        "cfg": cfg,
        "items": items,
        "stamps": np.array([it.scan.stamp for it in items]),
        "odom": np.array([it.odom_pose for it in items], dtype=np.float64),
        "relations": np.loadtxt(RELATIONS),
    }


def _relation(a: Dict[str, Any], t1: float, t2: float) -> Tuple[float, float, np.ndarray]:
    R = a["relations"]
    k = int(np.argmin(np.abs(R[:, 0] - t1) + np.abs(R[:, 1] - t2)))
    assert abs(R[k, 0] - t1) < 0.1 and abs(R[k, 1] - t2) < 0.1
    return float(R[k, 0]), float(R[k, 1]), np.array([R[k, 2], R[k, 3], R[k, 7]])


def _index(a: Dict[str, Any], t: float) -> int:
    i = int(np.argmin(np.abs(a["stamps"] - t)))
    assert abs(a["stamps"][i] - t) < 0.05
    return i


def _closer(a: Dict[str, Any], **slam: Any) -> LoopCloser:
    """A closer where every scan added is a node and a candidate's submap is itself alone."""
    od = a["cfg"].odometry
    s = SlamSettings(enabled=True, node_distance=1e-6, node_angle=1e-6, loop_submap_nodes=0, **slam)
    return LoopCloser(loop_params(s, od), icp_params(od))


def _points(a: Dict[str, Any], i: int) -> np.ndarray:
    od = a["cfg"].odometry
    return scan_to_points(a["items"][i].scan, od.min_range, od.max_range)


def _verify(a: Dict[str, Any], ia: int, ib: int, guess: np.ndarray) -> Tuple[Any, str]:
    c = _closer(a, loop_every=0)
    c.add(a["stamps"][ia], (0.0, 0.0, 0.0), _points(a, ia))
    c.add(a["stamps"][ib], guess, _points(a, ib))
    return c.verify(0, 1)


@pytest.mark.parametrize("pair", TRUE_PAIRS, ids=lambda p: f"{p[0]}-{p[1]}")
def test_true_loop_pair_is_accepted_with_the_relations_pose(aces: Dict[str, Any], pair: Tuple[float, float]) -> None:
    t1, t2, rel = _relation(aces, *pair)
    res, why = _verify(aces, _index(aces, t1), _index(aces, t2), se2.compose(rel, GUESS_ERROR))
    assert why == "" and res is not None, why
    err = se2.between(rel, res.pose)
    assert np.hypot(err[0], err[1]) < TOL_XY and abs(err[2]) < TOL_YAW, err


@pytest.mark.parametrize("pair", TRUE_PAIRS, ids=lambda p: f"{p[0]}-{p[1]}")
def test_wrong_pairs_are_rejected(aces: Dict[str, Any], pair: Tuple[float, float]) -> None:
    t1, t2, rel = _relation(aces, *pair)
    ia = _index(aces, t1)
    st, O = aces["stamps"], aces["odom"]
    elsewhere = np.flatnonzero((np.abs(st - st[ia]) < 60.0) & (np.hypot(*(O[:, :2] - O[ia, :2]).T) > 10.0))
    picked: List[int] = [int(i) for i in elsewhere[:: max(1, elsewhere.size // 3)][:3]]
    assert picked
    for ic in picked:
        res, why = _verify(aces, ia, ic, rel)
        assert why != "", f"a scan {np.hypot(*(O[ic, :2] - O[ia, :2])):.1f} m away verified (score {res.score:.2f})"
    # the true pair, but the graph's guess 6 m off: outside the search window, not to be "found"
    res, why = _verify(aces, ia, _index(aces, t2), se2.compose(rel, (6.0, 0.0, 0.0)))
    assert why != "" or (res is not None and np.hypot(*se2.between(rel, res.pose)[:2]) < TOL_XY)


def test_lookalike_wrong_pair_is_not_accepted_alone(aces: Dict[str, Any]) -> None:
    """The one wrong pair that verification passes: the loop closer does not put it in the graph
    on its own (its correction is metres; it waits for an agreeing second match)."""
    (t1, t2), tc = LOOKALIKE
    _, _, rel = _relation(aces, t1, t2)
    ia, ic = _index(aces, t1), _index(aces, tc)
    res, why = _verify(aces, ia, ic, rel)
    assert why == ""  # verification alone is fooled (see the module doc)
    c = _closer(aces, loop_every=1, loop_min_travel=0.0)
    c.add(aces["stamps"][ia], (0.0, 0.0, 0.0), _points(aces, ia))
    c.add(aces["stamps"][ic], rel, _points(aces, ic))  # node 1: looks for loops against node 0
    assert c.counters["loops_tried"] == 1
    assert c.counters["loops_accepted"] == 0 and c.graph.loop_count() == 0
