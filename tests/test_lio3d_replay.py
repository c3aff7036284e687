"""``scout replay DIR`` of a folder of PCD scans: the first 30 shared Avia scans, against a recorded bound."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from algos.metrics3d import evaluate
from drivers.formats.pcd import load_pcd
from drivers.formats.poses3d import read_kitti, read_tum3d
from runtime.cli import main as cli

N = 30
#: Recorded on this slice (default [lio]): ATE 0.032 m, 3.45 m of path (0.223 m before the refinement
#: stage and the guard, whose first 20-36 frames reached 0.5 m of error); over the whole sequence the
#: ATE is 0.039 m (was 0.15 m).
ATE_BOUND_M = 0.08


def test_replay_a_folder_of_pcd_scans(shared_data: Path, tmp_path: Path, capsys) -> None:
    d = shared_data / "avia_hku_mb"
    if not d.is_dir():
        pytest.skip("avia_hku_mb absent")
    src = tmp_path / "slice"
    src.mkdir()
    for i in range(N):
        shutil.copy(d / "scans" / f"{i:06d}.pcd", src / f"{i:06d}.pcd")
    times = np.loadtxt(d / "times.txt")[:N]
    (src / "times.txt").write_text("".join(f"{t:.9f}\n" for t in times))
    assert cli(["replay", str(src), "--out", str(tmp_path / "out"), "--progress", "never"]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["cloud.pcd", "map.pgm", "map.png", "map.yaml", "session.json", "session.mcap", "trajectory.tum"]
    st, P = read_tum3d(folder / "trajectory.tum")
    assert st.shape == (N,) and np.allclose(st, times, atol=1e-6)
    assert np.ptp(P[:, 2, 3]) > 0.1  # a 3D trajectory, not a planar one
    gt = read_kitti(d / "sc_pgo_poses.txt")[:N]
    e = evaluate(st, P, times, gt)
    assert e["ate_m"]["rmse"] <= ATE_BOUND_M
    cloud = load_pcd(folder / "cloud.pcd")
    assert set(cloud) == {"x", "y", "z", "intensity"} and 1000 < cloud["x"].size <= 2_000_000
    assert cloud["intensity"].max() > 0
    info = json.loads((folder / "session.json").read_text())
    assert info["lio"]["frames"] == N and info["map"]["cells"]["occupied"] > 100
    assert info["map"]["cells"]["free"] > info["map"]["cells"]["occupied"]
    pgm = (folder / "map.pgm").read_bytes()
    assert pgm.startswith(b"P5") and set(np.frombuffer(pgm[-1000:], np.uint8)) <= {0, 205, 254}


def test_replay_folder_errors(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    assert cli(["replay", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--progress", "never"]) == 1
    assert "no .pcd" in capsys.readouterr().err
    d = tmp_path / "notimes"
    d.mkdir()
    (d / "a.pcd").write_bytes(b"")
    assert cli(["replay", str(d), "--out", str(tmp_path / "o"), "--progress", "never"]) == 1
    assert "times.txt" in capsys.readouterr().err
