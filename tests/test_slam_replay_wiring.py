"""How ``scout replay`` wires the SLAM back end to the mapper and the odometry, on a real loop.

The slice is the ACES loop of ``tests/test_slam_carmen_slice.py`` (log time 1015-1141 s, laser only,
a few loops accepted), replayed through ``runtime.commands.replay._replay_2d`` as the CLI runs it:

- Once the graph holds a loop, the replay stops growing the occupancy grid: ``_finish_slam`` rebuilds
  it from the corrected nodes at the end anyway. The saved map must be byte-identical to a replay that
  integrates every scan, and the scans after the first loop must really have been left out.
- ``[slam] feed_odometry`` hands the graph's map->odom to the odometry after each solve, as the live
  odometry task gets it (there through the loop); off, the odometry never hears of the graph.

About 3 s of replay on one core per run.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict, List

import msgspec
import numpy as np
import pytest

from algos.odometry import LaserOdometry
from runtime import config as config_mod
from runtime.commands import replay as replay_cmd
from runtime.replay_inputs import CarmenFormat
from runtime.settings.odometry import OdometrySettings
from runtime.tasks.mapping.builder import OfflineMapper
from tests.conftest import REPO

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
LOG = DATA / "aces.clf.bz2"
SLICE = (1015.0, 1141.0)

pytestmark = pytest.mark.skipif(not LOG.is_file(), reason="shared ACES data not available")


def _cfg(feed: bool) -> Any:
    cfg = config_mod.load(REPO / "config" / "carmen-laser.toml")
    slam = msgspec.structs.replace(cfg.slam, enabled=True, feed_odometry=feed)
    mapping = msgspec.structs.replace(cfg.mapping, enabled=True, mcap=False, save_png=False)
    return msgspec.structs.replace(cfg, slam=slam, mapping=mapping,
                                   odometry=msgspec.structs.replace(cfg.odometry, icp=OdometrySettings().icp))


@pytest.fixture(scope="module")
def items() -> List[Any]:
    return [it for it in CarmenFormat().open(LOG, _cfg(False)) if SLICE[0] <= it.scan.stamp <= SLICE[1]]


def _run(tmp: Path, items: List[Any], cfg: Any) -> Path:
    args = argparse.Namespace(out=str(tmp), realtime=False, progress="never", format=None)
    assert replay_cmd._replay_2d(args, Path("aces-slice.clf"), cfg, CarmenFormat(), list(items)) == 0
    (folder,) = [p for p in tmp.iterdir() if p.is_dir()]
    return folder


def test_grid_after_the_first_loop_is_not_grown_and_the_saved_map_is_the_same(
        tmp_path: Path, items: List[Any], monkeypatch: pytest.MonkeyPatch) -> None:
    calls: Dict[bool, int] = {True: 0, False: 0}
    real_add = OfflineMapper.add

    def counting(self: OfflineMapper, reg: Any, integrate_grid: bool = True) -> bool:
        calls[integrate_grid] += 1
        return real_add(self, reg, integrate_grid)

    monkeypatch.setattr(OfflineMapper, "add", counting)
    lean = _run(tmp_path / "lean", items, _cfg(False))
    assert calls[False] > 100 and calls[True] > 100, calls  # the loop came mid-slice: both kinds

    monkeypatch.setattr(OfflineMapper, "add", lambda self, reg, integrate_grid=True: real_add(self, reg, True))
    full = _run(tmp_path / "full", items, _cfg(False))
    for name in ("map.pgm", "map.yaml", "trajectory.tum", "odometry.tum"):
        assert (lean / name).read_bytes() == (full / name).read_bytes(), name


def test_feed_odometry_reaches_the_odometry_in_a_replay(
        tmp_path: Path, items: List[Any], monkeypatch: pytest.MonkeyPatch) -> None:
    seen: List[np.ndarray] = []
    real = LaserOdometry.set_map_odom

    def spy(self: LaserOdometry, correction: Any) -> None:
        seen.append(np.array(correction, dtype=np.float64))
        real(self, correction)

    monkeypatch.setattr(LaserOdometry, "set_map_odom", spy)
    _run(tmp_path / "off", items, _cfg(False))
    assert seen == []
    _run(tmp_path / "on", items, _cfg(True))
    assert len(seen) >= 1
    # a loop moved the graph away from the odometry: the corrections are not the identity
    assert max(float(np.hypot(c[0], c[1])) for c in seen) > 0.05, seen
