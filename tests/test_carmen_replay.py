"""``scout replay`` on CARMEN logs: output files, errors, pacing, and accuracy on a slice of a real log.

The fast accuracy test replays the first 1400 lines of fr079 (427 laser records, 92 s) with the
built-in defaults and scores the 91 relations that fall inside the slice; its bound is the value
recorded when the defaults were tuned (0.020 m / 0.20°) with a margin. Whole-log runs are slow tests
(SCOUT_SLOW=1) and check the recorded full-log results.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from pathlib import Path
from typing import Dict

import numpy as np
import pytest

from algos.metrics import relation_metric, relations_within
from drivers.formats.carmen import open_text
from runtime.cli import main as cli
from runtime.commands.eval import load_relations, load_tum

SLICE_LINES = 1400
SLICE_BOUND_M = 0.035
SLICE_BOUND_DEG = 0.35


def _slice(shared: Path, tmp: Path, name: str, lines: int) -> Path:
    with open_text(shared / "carmen" / name) as f:
        head = list(itertools.islice(f, lines))
    out = tmp / (name.replace(".bz2", "").replace(".clf", "") + "-slice.clf")
    out.write_text("".join(head))
    return out


def _run(log: Path, out: Path, capsys, *extra: str) -> Path:
    assert cli(["replay", str(log), "--out", str(out), "--progress", "never", *extra]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert folder.is_dir() and folder.parent == out
    return folder


def test_replay_slice_accuracy_and_outputs(shared_data: Path, tmp_path: Path, capsys) -> None:
    log = _slice(shared_data, tmp_path, "fr079.clf.bz2", SLICE_LINES)
    folder = _run(log, tmp_path / "out", capsys)
    # trajectory.tum: one pose per laser record, stamped with its ipc_timestamp to 6 decimals
    lines = [x for x in (folder / "trajectory.tum").read_text().splitlines() if not x.startswith("#")]
    n_laser = sum(1 for x in log.read_text().splitlines() if x.startswith("FLASER"))
    assert len(lines) == n_laser == 427
    first = lines[0].split()
    assert len(first) == 8 and first[0] == "1211.520329"
    assert len(first[0].split(".")[1]) >= 6
    sess = json.loads((folder / "session.json").read_text())
    assert sess["format"] == "carmen" and sess["poses"] == 427
    assert sess["input_info"]["laser_offset"] == pytest.approx([-0.04, 0.0, 0.0])
    assert set(sess["timings"]["stages_ms"]) == {"prepare", "deskew", "match", "hooks"}
    assert sess["timings"]["parse_s"] > 0 and sess["elapsed_s"] > 0
    assert sess["config"]["odometry"]["carmen"]["flaser_step"] in ("n", "n-1")
    assert "numpy" in sess["versions"]
    # the relations inside the slice, through scout eval
    rel = load_relations(str(shared_data / "carmen" / "fr079.relations"))
    st, P = load_tum(str(folder / "trajectory.tum"))
    inside = relations_within(rel, st[0], st[-1])
    rel_file = tmp_path / "inside.relations"
    rel_file.write_text("".join(
        f"{a:.6f} {b:.6f} {d[0]:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}\n" for a, b, d in zip(inside.t1, inside.t2, inside.delta)
    ))
    assert cli(["eval", str(folder / "trajectory.tum"), "--relations", str(rel_file)]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["matched"] == len(inside) == 91
    assert ev["trans_abs_m"]["mean"] <= SLICE_BOUND_M, ev["trans_abs_m"]
    assert ev["rot_abs_deg"]["mean"] <= SLICE_BOUND_DEG, ev["rot_abs_deg"]


def test_replay_laser_frame_and_config(shared_data: Path, tmp_path: Path, capsys) -> None:
    log = _slice(shared_data, tmp_path, "fr079.clf.bz2", 300)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[odometry.carmen]\ntrajectory_frame = "laser"\nflaser_step = "n-1"\n')
    robot = _run(log, tmp_path / "a", capsys)
    laser = _run(log, tmp_path / "b", capsys, "--config", str(cfg))
    _, pr = load_tum(str(robot / "trajectory.tum"))
    _, pl = load_tum(str(laser / "trajectory.tum"))
    # at the start both are at the origin of odom; the laser pose sits 4 cm behind the robot's
    assert pl[0, 0] == pytest.approx(pr[0, 0] - 0.04, abs=1e-4)
    assert json.loads((laser / "session.json").read_text())["input_info"]["flaser_step"] == "n-1"


def test_replay_rejects_unknown_input_and_bad_config(tmp_path: Path, capsys) -> None:
    (tmp_path / "x.bin").write_bytes(b"\x00\x01not a log\n" * 10)
    assert cli(["replay", str(tmp_path / "x.bin"), "--out", str(tmp_path / "o")]) == 2
    assert "not a recording format" in capsys.readouterr().err
    assert cli(["replay", str(tmp_path / "missing.clf"), "--out", str(tmp_path / "o")]) == 1
    (tmp_path / "bad.toml").write_text("[odometry]\nsubmap_keyframs = 3\n")
    (tmp_path / "l.clf").write_text("FLASER 3 1.0 1.0 1.0 0 0 0 0 0 0 5.0 h 5.0\n")
    with pytest.raises(SystemExit):
        cli(["replay", str(tmp_path / "l.clf"), "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")])
    assert "odometry.submap_keyframs: unknown key" in capsys.readouterr().err
    (tmp_path / "empty.clf").write_text("# only a comment\nPARAM a b nohost 0\n")
    assert cli(["replay", str(tmp_path / "empty.clf"), "--out", str(tmp_path / "o")]) == 1
    assert "no laser records" in capsys.readouterr().err


def test_replay_survives_a_corrupted_log(shared_data: Path, tmp_path: Path, capsys) -> None:
    with open_text(shared_data / "carmen" / "aces.clf.bz2") as f:
        lines = list(itertools.islice(f, 80))
    flaser = [i for i, x in enumerate(lines) if x.startswith("FLASER")]
    good = len(flaser)
    lines[flaser[5]] = lines[flaser[5]][: len(lines[flaser[5]]) // 2] + "\n"  # a torn laser line
    lines.insert(40, "FLASER 180 garbage\n")
    lines.append(lines[flaser[10]][:20])  # a cut-off last line, no newline
    log = tmp_path / "torn.clf"
    log.write_text("".join(lines))
    folder = _run(log, tmp_path / "o", capsys)
    sess = json.loads((folder / "session.json").read_text())
    assert sess["input_info"]["parser"]["skipped_total"] == 3
    assert sess["poses"] == good - 1


def test_realtime_paces_by_the_log_clock(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    lines = []
    for k in range(4):  # 4 records 0.1 s apart: 0.3 s of log
        r = " ".join(f"{v:.2f}" for v in 2.0 + rng.normal(0, 0.01, 90))
        lines.append(f"FLASER 90 {r} 0 0 0 0 0 0 {100 + 0.1 * k:.6f} h {0.1 * k:.6f}\n")
    log = tmp_path / "rt.clf"
    log.write_text("".join(lines))
    t0 = time.monotonic()
    _run(log, tmp_path / "o", capsys, "--realtime")
    assert time.monotonic() - t0 >= 0.28  # behaviour (pacing), not speed


def _full(shared: Path, tmp: Path, capsys, log: str, rel: str) -> Dict[str, float]:
    folder = _run(shared / "carmen" / log, tmp / "o", capsys)
    assert cli(["eval", str(folder / "trajectory.tum"), "--relations", str(shared / "carmen" / rel)]) == 0
    ev = json.loads(capsys.readouterr().out)
    return {"t": ev["trans_abs_m"]["mean"], "r": ev["rot_abs_deg"]["mean"], "n": ev["matched"]}


#: Full-log results of the built-in defaults (log odometry as prior) when they were tuned, mean abs
#: translational m / rotational deg: aces 0.049 / 0.35, fr079 0.040 / 0.57, mit-csail 0.030 / 0.43,
#: fr-clinic 1.10 / 1.46. Bounds: the issue-7 targets (aces 0.087, fr079 0.129, mit-csail 0.053 m;
#: 1.0 deg) where they are met, a 25 % margin on the tuned figure for fr-clinic, which misses its
#: 0.217 m target (README "2D odometry"): a regression guard.
FULL_LOG_BOUNDS = {
    "aces": ("aces.clf.bz2", "aces.relations", 0.087, 1.0),
    "fr079": ("fr079.clf.bz2", "fr079.relations", 0.129, 1.0),
    "mit-csail": ("mit-csail.clf.bz2", "mit-csail.relations", 0.053, 1.0),
    "fr-clinic": ("fr-clinic_robotlaser.clf.bz2", "fr-clinic.relations", 1.4, 1.9),
}


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("SCOUT_SLOW"), reason="whole-log replays: set SCOUT_SLOW=1")
@pytest.mark.parametrize("name", sorted(FULL_LOG_BOUNDS))
def test_full_log_relation_error(shared_data: Path, tmp_path: Path, capsys, name: str) -> None:
    log, rel, bt, br = FULL_LOG_BOUNDS[name]
    res = _full(shared_data, tmp_path, capsys, log, rel)
    assert res["n"] > 1000
    assert res["t"] <= bt and res["r"] <= br, res
    assert math.isfinite(res["t"])
