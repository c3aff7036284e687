"""The place search closes a hospital revisit that the local and wide searches miss (issue 16).

fr-clinic, two stretches of the log: the first visit (log time 260-480 s after its first scan) and
the revisit 1,050 s later (1520-1720 s), which the laser-only replay reaches 3-9 m and 5-9 deg off
(after 423 m of travel; docs/benchmarks.md, issue 16, "positions are metres off"). Here each
stretch keeps the log's own odometry and the revisit is moved by a rigid error as large
(``ERROR``), so the test does not depend on the front end: by the graph the revisit is 8 m from
where it is, beyond the local search's radius, and the wide search (``config/carmen-laser-slam.toml``
before the place search: every 4th node, out to 50 m) accepts no loop between the stretches
(measured when written: 0 loops across them, the 62 relations across them 9.28 m off). With the
profile's place search (``[slam] loop_place_after``) the revisit's nodes are matched against every
older submap over the whole turn, a hit and its confirming hit agree, and the relations across the
stretches come within 0.5 m (measured: 6 place hits, 53 loop edges across, 0.099 m).

About 4 s of CPU.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Tuple

import msgspec
import numpy as np
import pytest

from algos import se2
from algos.loops import LoopCloser
from algos.metrics import Relations, relation_metric
from algos.posegraph import LOOP
from runtime import config as config_mod
from runtime.pipeline2d import icp_params, scan_to_points
from runtime.replay_inputs import CarmenFormat
from runtime.tasks.mapping.slam import loop_params
from tests.conftest import REPO

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
LOG, RELATIONS = DATA / "fr-clinic_robotlaser.clf.bz2", DATA / "fr-clinic.relations"
FIRST, REVISIT = (260.0, 480.0), (1520.0, 1720.0)  # s after the log's first scan
ERROR = (6.0, -5.0, np.radians(8.0))  # the revisit's estimate error (x, y, yaw), as the laser-only replay's

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (LOG.is_file() and RELATIONS.is_file()), reason="shared fr-clinic data not available")]


@pytest.fixture(scope="module")
def stretches() -> Dict[str, Any]:
    cfg = config_mod.load(REPO / "config" / "carmen-laser-slam.toml")
    st, odom, pts = [], [], []
    t0 = None
    for it in CarmenFormat().open(LOG, cfg):
        t0 = it.scan.stamp if t0 is None else t0
        t = it.scan.stamp - t0
        if t > REVISIT[1]:
            break
        if FIRST[0] <= t <= FIRST[1] or REVISIT[0] <= t <= REVISIT[1]:
            p = np.asarray(it.odom_pose, dtype=np.float64)
            st.append(it.scan.stamp)
            odom.append(se2.compose(ERROR, p) if t >= REVISIT[0] else p)
            pts.append(scan_to_points(it.scan, cfg.odometry.min_range, cfg.odometry.max_range))
    assert t0 is not None
    return {"cfg": cfg, "stamps": np.array(st), "odom": np.array(odom), "points": pts, "t0": t0}


def _run(s: Dict[str, Any], **slam: Any) -> Tuple[LoopCloser, np.ndarray]:
    cfg = s["cfg"]
    closer = LoopCloser(loop_params(msgspec.structs.replace(cfg.slam, **slam), cfg.odometry), icp_params(cfg.odometry))
    for t, o, p in zip(s["stamps"], s["odom"], s["points"]):
        closer.add(float(t), o, p)
    closer.finish()
    return closer, closer.trajectory()


def _across(s: Dict[str, Any], closer: LoopCloser, poses: np.ndarray) -> Tuple[float, int]:
    """Mean relation error (m) of the relations from the first visit to the revisit, and the loop
    edges joining the two stretches."""
    R = np.loadtxt(RELATIONS)
    t1, t2 = R[:, 0] - s["t0"], R[:, 1] - s["t0"]
    m = (t1 >= FIRST[0]) & (t1 <= FIRST[1]) & (t2 >= REVISIT[0]) & (t2 <= REVISIT[1])
    out = relation_metric(s["stamps"], poses, Relations(R[m, 0], R[m, 1], R[m][:, [2, 3, 7]]))
    assert out["matched"] == out["relations"] > 50
    split = float(s["t0"] + REVISIT[0])
    g = closer.graph
    joins = sum(1 for i, j, k in zip(g.ei, g.ej, g.ekind)
                if k == LOOP and min(closer.nodes[i].stamp, closer.nodes[j].stamp) < split <= max(closer.nodes[i].stamp, closer.nodes[j].stamp))
    return float(out["trans_abs_m"]["mean"]), joins  # type: ignore[index]


def test_without_the_place_search_the_revisit_stays_off(stretches: Dict[str, Any]) -> None:
    closer, poses = _run(stretches, loop_place_after=0.0, loop_global_every=4)  # the wide search, as the profile had it
    err, joins = _across(stretches, closer, poses)
    assert joins == 0 and err > 5.0, (err, joins, closer.status())


def test_the_place_search_closes_the_revisit(stretches: Dict[str, Any]) -> None:
    closer, poses = _run(stretches)  # the profile: the place search, no wide search
    err, joins = _across(stretches, closer, poses)
    st = closer.status()
    assert closer.place.counters["place_hits"] >= 2, st
    assert joins >= 2 and err < 0.5, (err, joins, st)
