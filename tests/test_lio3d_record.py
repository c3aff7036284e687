"""issue 17: ``scout record`` of the Mid-360 twin (the handheld-3d demo profile: the twin on loopback UDP,
read by the real ``livox`` driver, with ``[lio]`` on) and ``scout replay`` of that file through the 3D
task: the recording's own config brings the task back, every recorded cloud is registered (replay
queues them: none skipped), the IMU deskews them, and the session folder holds the 3D files.

The other replay tests (tests/test_lio3d_live_replay.py) write their recordings with RecordingWriter
from the twin's packets; this one takes what the command itself writes, live, sockets and all.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from drivers.formats.poses3d import read_tum3d
from runtime import config as config_mod
from runtime.bench._common import to_toml
from runtime.commands.demo import PROFILE_DIR
from runtime.replay_live import replay_file
from tests.conftest import REPO

#: Recorded seconds: the walk's 3 s at rest (gyro bias, level start, the first frames) and its start.
SECONDS = 6.0


def _record(tmp: Path) -> Path:
    data = config_mod.tomllib.loads((PROFILE_DIR / "handheld-3d.toml").read_text())
    data["control"] = {"socket": str(tmp / "rec.sock")}
    data["logging"] = {"level": "warning"}
    data["mapping"]["maps_dir"] = str(tmp / "live-maps")
    data["sim"]["loop_motion"] = False
    cfg = tmp / "rec.toml"
    cfg.write_text(to_toml(data))
    out = tmp / "mid360.scoutrec"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "record", "--config", str(cfg), "--out", str(out),
                        "--duration", str(SECONDS)], cwd=str(REPO), env=env, capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr.decode(errors="replace")[-2000:]
    return out


def test_scout_record_of_the_mid360_twin_replays_through_lio(tmp_path: Path) -> None:
    rec = _record(tmp_path)
    s = replay_file(rec, None, tmp_path / "replay", log_setup=False)
    assert s["problems"] == [] and s["exit_code"] == 0, s
    assert s["recording"]["complete"], s["recording"]
    lio = s["lio"]
    # 6 s at 10 Hz, less the twin's start-up, the first second (the still start) and the frames still
    # open at the end (27 of a 5 s recording seen). Every frame is deskewed by the IMU: on a loaded
    # host the live loop can read a frame's closing point packet before the IMU packets of its last
    # 10 ms (two sockets), and the recording keeps that order (15 of 50 frames in CI beside two CPU
    # hogs), but the task waits up to [lio] max_imu_wait past the frame's receive time for them. Only
    # the last frame, flushed at the end of the recording, may end past the IMU recorded.
    assert lio["frames"] >= 20 and lio["skipped"] == 0, lio
    assert lio["deskew_imu"] + lio["deskew_cv"] == lio["frames"] and lio["deskew_cv"] <= 1, lio
    assert lio["imu_timeouts"] <= 2, lio  # the last frames, past the recorded IMU
    folder = Path(lio["session"])
    assert {"cloud.pcd", "trajectory.tum", "map.pgm", "map.yaml", "session.json"} <= {f.name for f in folder.iterdir()}
    st, P = read_tum3d(folder / "trajectory.tum")
    assert len(st) == lio["frames"] and np.all(np.diff(st) > 0)
    # At rest for the first 3 s, then the walk sets off straight ahead along its first leg (0.8 m/s^2
    # up to 1.2 m/s; how far it got by the end depends on how long the start-up took: 0.19 m to 1 m
    # seen on the loaded machine): the odometry moves forward (its x), not sideways, and stays level.
    fwd, side = (P[-1, :2, 3] - P[0, :2, 3]) @ P[0, :2, :2]
    assert 0.05 < fwd < 3.0 and abs(side) < 0.1 + 0.1 * fwd, (fwd, side)
    assert float(np.abs(P[:, 2, 3]).max()) < 0.1
