"""The live grid follows the graph (issue 16, slamlive): through the mapping session with ``[slam]``
on, drifting odometry around the same course; after an accepted loop and its solve the SLAM worker
rebuilds the grid from the corrected nodes on its thread, the session swaps it in, and the scans
after its newest node go in at corrected poses (map->odom). The test waits for conditions (every
scan consumed, the workers idle), never for a time."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

from algos import se2
from runtime import config
from runtime.tasks.mapping.builder import integrate
from runtime.tasks.mapping.rebuild import rebuild
from tests.conftest import eventually, quiet, run_async
from tests.test_mapping_session import with_app
from tests.test_slam_memory import laps


def _cfg(tmp_path: Path) -> Any:
    return config.parse({
        "control": {"socket": str(tmp_path / "ctl.sock")},
        "mapping": {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0, "min_travel": 0.0,
                    "gate_rotation_rate": 0.0, "resolution": 0.05},
        "odometry": {"enabled": False},
        "slam": {"enabled": True, "loop_min_travel": 8.0, "optimize_every": 5, "queue_depth": 2000,
                 "rebuild_min_interval": 0.0, "rebuild_min_shift": 0.05},
        "logging": {"level": "warning"},
    })


def test_live_grid_is_the_rebuild_from_corrected_poses(tmp_path: Path) -> None:
    fed: List[Tuple[float, Any, Tuple[float, float, float]]] = []

    async def script(app: Any) -> Dict[str, Any]:
        m = app.mapping
        await m.start()
        for k, (reg, _) in enumerate(laps(2.6, drift_per_m=0.02)):
            app.bus.publish("scan.registered", reg)
            fed.append((reg.stamp, reg.scan, reg.pose))
            assert await eventually(lambda: m.counters["scans_received"] == k + 1, 20.0)
        # drained: every scan through the session, the SLAM worker and the map worker (and a
        # rebuilt grid handed over by the worker has been swapped in: the counters stay put)
        assert await eventually(lambda: m.idle() and m.slam.idle(), 60.0)
        await quiet(lambda: (m.counters.get("map_rebuilds", 0), m.counters.get("scans_integrated", 0), m.idle()))
        assert m.idle()
        grid = m.grid
        lm = m.live_map
        status = m.status()
        return {"mapping": app.cfg.mapping, "grid": grid, "lm": lm, "status": status, "odometry": m.trajectory.array(),
                "kept_at_end": list(m.slam.backend.kept), "nodes": [n.stamp for n in m.slam.backend.closer.nodes]}

    out, rc = run_async(with_app(_cfg(tmp_path), script))
    assert rc == 0
    lm, st = out["lm"], out["status"]
    c = st["slam"]["counters"]
    assert c["loops_accepted"] >= 1 and c["optimizations"] >= 1, st["slam"]
    assert lm is not None and st["counters"]["map_rebuilds"] >= 1 and st["slam"]["live_rebuilds"] >= 1
    assert out["grid"] is lm.grid  # the live grid is the rebuilt one ...
    # ... which is exactly the kept node scans at their corrected poses, then every scan after its
    # newest node at its odometry pose composed with the correction
    by_stamp = {s: scan for s, scan, _ in fed}
    node_stamps = out["nodes"]
    expected = rebuild(out["mapping"], [by_stamp[node_stamps[k]] for k in lm.kept], lm.poses[lm.kept])
    tail = [(scan, pose) for s, scan, pose in fed if s > lm.stamp]
    assert tail, "the test wants scans after the rebuild's newest node"
    for scan, pose in tail:
        x, y, yaw = se2.compose(lm.correction, pose)
        integrate(expected, scan, (float(x), float(y), float(yaw)))
    a, oa = out["grid"].classify()
    b, ob = expected.classify()
    assert oa == ob and np.array_equal(a, b)
    assert out["grid"].stats.scans == expected.stats.scans == len(lm.kept) + len(tail)
    # the correction is real (the odometry drifted) and the graph's, at the newest node then
    assert float(np.hypot(*lm.correction[:2])) > 0.05
