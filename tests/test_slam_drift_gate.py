"""A wrong loop the checks let through before the drift gate: fr079, log time 1205-1270 s.

The robot starts in a corridor, walks a loop of about 22 m and comes back along it. At 1262.9 s and
1265.1 s (nodes 46 and 48) both scans matched the submaps of nodes 1 and 0 about 3 m further along
the corridor than they are (score 0.41 and 0.48, covariance at the floor): each alone had too large
a correction to be accepted, but the two agreed with each other (they slide the same way: the same
corridor, overlapping submaps), so both went into the graph and bent it by 3 m. The log's odometry
was good to 0.08 m over that loop (``fr079.relations``). With ``[slam] loop_max_chi2`` (the profile
``config/carmen-slam.toml``) a correction is judged against the drift the odometry can have had
between the two nodes through the graph, and loops already satisfied make that distance short
(nodes 5-40 and 3-44 had closed the loop a few nodes earlier): 3 m against 0.15 m expected is
rejected as ``drift``.

Measured when written: with ``loop_max_chi2 = 0`` (the gate off, as before) the slice accepts 5
loop edges, one 3.07 m from the odometry's relative pose, and the optimised trajectory's relation
error in the slice is 0.066 m (odometry 0.0225; the slice ends soon after, so the bend has little
room to grow); with the profile 3 edges (all within 0.011 m of it), 3 rejected as ``drift``, error
0.0225 m. About 5 s of replay on one core per run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Tuple

import msgspec
import numpy as np
import pytest

from algos import se2
from algos.metrics import Relations, relation_metric
from algos.posegraph import LOOP
from runtime import config as config_mod
from runtime.commands.replay import replay
from runtime.replay_inputs import CarmenFormat
from runtime.tasks.mapping.slam import SlamBackend
from tests.conftest import REPO

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
LOG, RELATIONS = DATA / "fr079.clf.bz2", DATA / "fr079.relations"
SLICE = (1205.0, 1270.0)

pytestmark = pytest.mark.skipif(not (LOG.is_file() and RELATIONS.is_file()), reason="shared fr079 data not available")


def _run(**slam: Any) -> Tuple[Dict[str, Any], SlamBackend]:
    cfg = config_mod.load(REPO / "config" / "carmen-slam.toml")
    cfg = msgspec.structs.replace(cfg, slam=msgspec.structs.replace(cfg.slam, optimize_max_seconds=0.0, **slam))
    items = [it for it in CarmenFormat().open(LOG, cfg) if SLICE[0] <= it.scan.stamp <= SLICE[1]]
    backend = SlamBackend(cfg.slam, cfg.odometry)
    res = replay(items, cfg, hooks=[backend.add])
    backend.finish()
    return res, backend


def _worst_loop_vs_odometry(backend: SlamBackend) -> float:
    """The largest distance of an accepted loop edge from the odometry's relative pose of its nodes."""
    c = backend.closer
    g = c.graph
    worst = 0.0
    for i, j, z, k in zip(g.ei, g.ej, g.ez, g.ekind):
        if k == LOOP:
            e = se2.between(se2.between(c.nodes[i].odom, c.nodes[j].odom), z)
            worst = max(worst, float(np.hypot(e[0], e[1])))
    return worst


def _relation_error(res: Dict[str, Any], poses: np.ndarray) -> float:
    R = np.loadtxt(RELATIONS)
    m = (np.minimum(R[:, 0], R[:, 1]) >= SLICE[0]) & (np.maximum(R[:, 0], R[:, 1]) <= SLICE[1])
    rel = Relations(R[m, 0], R[m, 1], R[m][:, [2, 3, 7]])
    out = relation_metric(res["stamps"], poses, rel)
    assert out["matched"] == out["relations"] > 20
    return float(out["trans_abs_m"]["mean"])  # type: ignore[index]


def test_corridor_slide_is_rejected_by_the_drift_gate() -> None:
    res, backend = _run()
    st = backend.status()
    assert st["rejected"].get("drift", 0) >= 1, st
    assert st["loop_edges"] >= 1, st  # the true loops of the slice still close
    assert _worst_loop_vs_odometry(backend) < 0.3
    assert _relation_error(res, backend.trajectory()) <= _relation_error(res, res["poses"]) + 0.005


def test_without_the_gate_the_slide_gets_in() -> None:
    """The failure the gate fixes (the behaviour before it): keeps the slice a test of something."""
    res, backend = _run(loop_max_chi2=0.0)
    assert _worst_loop_vs_odometry(backend) > 2.0
    assert _relation_error(res, backend.trajectory()) > 2.0 * _relation_error(res, res["poses"])
