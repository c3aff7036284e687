"""``[slam] feed_odometry`` live (issue 16): the mapping session hands the graph's map->odom from the
SLAM worker's thread to the odometry task through the event loop, and the odometry task applies the
newest one at the start of its next scan. Conditions are waited for, never times."""

from __future__ import annotations

import math
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Dict, List, Optional

import numpy as np

from runtime import config
from runtime.tasks.odometry import OdometryRunner
from tests.conftest import eventually, quiet, run_async
from tests.test_mapping_session import with_app
from tests.test_odometry_deskew import _laser_scan
from tests.test_slam_memory import laps


class _Door:
    """Stands in for the odometry task's ``app.odometry_correction``: records what it is handed, and
    on which thread."""

    def __init__(self) -> None:
        self.got: List[Optional[np.ndarray]] = []
        self.threads: List[str] = []

    def correct(self, map_odom: Any) -> None:
        self.got.append(None if map_odom is None else np.array(map_odom))
        self.threads.append(threading.current_thread().name)


def _feed_cfg(tmp_path: Path, feed: bool) -> Any:
    return config.parse({  # tests/test_slam_live_map.py's session, with the hand-over on or off
        "control": {"socket": str(tmp_path / "ctl.sock")},
        "mapping": {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0, "min_travel": 0.0,
                    "gate_rotation_rate": 0.0, "resolution": 0.05},
        "odometry": {"enabled": False},
        "slam": {"enabled": True, "loop_min_travel": 8.0, "optimize_every": 5,
                 "queue_depth": 2000, "rebuild_min_interval": 0.0, "rebuild_min_shift": 0.05,
                 "feed_odometry": feed},
        "logging": {"level": "warning"},
    })


def _session(tmp_path: Path, feed: bool) -> Dict[str, Any]:
    door = _Door()

    async def script(app: Any) -> Dict[str, Any]:
        app.odometry_correction = door
        m = app.mapping
        await m.start()
        for k, (reg, _) in enumerate(laps(2.6, drift_per_m=0.02)):
            app.bus.publish("scan.registered", reg)
            assert await eventually(lambda: m.counters["scans_received"] == k + 1, 20.0)
        assert await eventually(lambda: m.idle() and m.slam.idle(), 60.0)
        await quiet(lambda: (len(door.got), m.counters.get("map_rebuilds", 0)))
        b = m.slam.backend
        return {"solves": b.closer.counters["optimizations"], "loops": b.closer.counters["loops_accepted"],
                "correction": b.correction(), "counted": m.counters.get("odometry_corrections", 0)}

    out, rc = run_async(with_app(_feed_cfg(tmp_path, feed), script))
    assert rc == 0
    return dict(out, door=door)


def test_the_graphs_correction_reaches_the_odometry_through_the_loop(tmp_path: Path) -> None:
    out = _session(tmp_path, feed=True)
    door = out["door"]
    assert out["loops"] >= 1 and out["solves"] >= 1
    assert door.got[0] is None  # the session's new graph: map = odom
    got = [c for c in door.got if c is not None]
    assert got, "no correction handed over after the solves"
    assert len(got) <= out["solves"]  # at most one per solve
    np.testing.assert_allclose(got[-1], out["correction"])  # the newest is the graph's map->odom now
    assert math.hypot(got[-1][0], got[-1][1]) > 0.05  # the odometry drifted: a real correction
    assert set(door.threads) == {threading.main_thread().name}  # on the loop, not the SLAM worker
    assert out["counted"] == len(door.got) - 1  # the session's counters start after its new graph


def test_off_means_nothing_is_handed_over(tmp_path: Path) -> None:
    out = _session(tmp_path, feed=False)
    assert out["solves"] >= 1 and out["door"].got == []


def test_the_odometry_task_applies_the_newest_correction_before_its_next_scan() -> None:
    cfg = config.parse({"logging": {"level": "warning"}})
    runner = OdometryRunner(SimpleNamespace(cfg=cfg))  # type: ignore[arg-type]
    od = runner.pipeline.odometry
    ang = np.linspace(-math.pi / 2, math.pi / 2, 181)
    pts = np.column_stack([3.0 * np.cos(ang), 3.0 * np.sin(ang)])
    dt = np.zeros(181)
    runner.compute(_laser_scan(pts, dt, 100.0))
    assert od.map_odom is None
    runner.correct([1.0, 2.0, 0.1])
    runner.correct([0.5, -1.0, 0.2])  # only the newest counts
    assert od.map_odom is None  # nothing changes under the matching thread until its next scan
    runner.compute(_laser_scan(pts, dt, 100.1))
    np.testing.assert_allclose(od.map_odom, [0.5, -1.0, 0.2])
    assert runner.counters["corrections"] == 2 and runner.counters["corrections_applied"] == 1
    runner.compute(_laser_scan(pts, dt, 100.2))
    assert runner.counters["corrections_applied"] == 1
    runner.correct(None)  # a new graph
    runner.compute(_laser_scan(pts, dt, 100.3))
    assert od.map_odom is None and runner.counters["corrections_applied"] == 2
