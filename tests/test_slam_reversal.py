"""Issue 16 item: a log whose timestamps step back still gets one pose per scan, in file order,
labelled with its own stamp (before, such scans were dropped as ``out_of_order``)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import List

import numpy as np

from algos.metrics import relation_metric, relations_within
from drivers.formats.carmen import open_text
from runtime.cli import main as cli
from runtime.commands.eval import load_relations, load_tum
from runtime.messages import LaserScan
from runtime.pipeline2d import Pipeline2D
from runtime.settings.odometry import OdometrySettings
from tests.test_odometry_pipeline import raycast, room_world


def _scan(stamp: float, x: float, n: int = 181) -> LaserScan:
    r, _ = raycast(room_world(), (x, 0, 0), n)
    return LaserScan(stamp=stamp, recv=stamp, device="l", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
                     range_min=0.0, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32), time_offsets=np.zeros(n, np.float32))


def test_reversed_and_repeated_stamps_get_poses_in_arrival_order() -> None:
    pipe = Pipeline2D(OdometrySettings())
    stamps = [0.0, 0.1, 0.2, 0.2, -0.5, 0.3, 0.4, 0.45]  # a repeat, a 0.7 s step back, then on
    seen: List[float] = []
    pipe.on_registered.append(lambda reg: seen.append(reg.stamp))
    for k, t in enumerate(stamps):
        pe = pipe.process(_scan(t, 0.02 * k))
        assert pe is not None and pe.stamp == t
    assert seen == stamps
    assert pipe.counters["scans"] == len(stamps) and pipe.counters["out_of_order"] == 2
    assert abs(pipe.max_reversal_s - 0.7) < 1e-9 and pipe.status()["max_reversal_s"] == 0.7
    # the motion clock stayed monotonic: the odometry's own stamps only grew
    assert pipe.odometry.stamp is not None and pipe.odometry.stamp > 0.45


def _craft(shared: Path, tmp: Path) -> Path:
    """The first 1400 lines of fr079 with every 15th laser record stamped 0.9 s back, and one
    stretch of 5 records whose clock jumped back 0.5 s (each then 0.1 s on)."""
    with open_text(shared / "carmen" / "fr079.clf.bz2") as f:
        head = list(itertools.islice(f, 1400))
    out, k = [], 0
    for line in head:
        if line.startswith("FLASER"):
            p = line.split()
            t = float(p[-3])
            if k % 15 == 7:
                p[-3] = f"{t - 0.9:.6f}"
            elif 200 <= k < 205:
                p[-3] = f"{t - 0.5:.6f}"
            line = " ".join(p) + "\n"
            k += 1
        out.append(line)
    log = tmp / "reversed.clf"
    log.write_text("".join(out))
    return log


def test_crafted_log_every_scan_has_a_pose(shared_data: Path, tmp_path: Path, capsys) -> None:
    log = _craft(shared_data, tmp_path)
    assert cli(["replay", str(log), "--out", str(tmp_path / "o"), "--progress", "never"]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    want = [float(x.split()[-3]) for x in log.read_text().splitlines() if x.startswith("FLASER")]
    st, P = load_tum(str(folder / "trajectory.tum"))
    # one line per scan, in file order, each with its own stamp (so the file is not time-sorted)
    assert len(st) == len(want) == 427 and np.allclose(st, want, atol=1e-6)
    assert np.count_nonzero(np.diff(st) <= 0) > 20
    sess = json.loads((folder / "session.json").read_text())
    assert sess["pipeline"]["counters"]["out_of_order"] >= 28
    assert 0.6 < sess["pipeline"]["max_reversal_s"] <= 0.9  # behind the newest stamp seen
    # relations whose stamps were not touched are scored as well as on the clean log
    rel = load_relations(str(shared_data / "carmen" / "fr079.relations"))
    inside = relations_within(rel, st[0], st[-1])
    m = relation_metric(st, P, inside, tolerance=1e-3)
    assert m["matched"] >= 0.8 * len(inside)
    assert m["trans_abs_m"]["mean"] <= 0.05, m
