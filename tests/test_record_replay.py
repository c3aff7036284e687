"""Recording -> replay exactness, end to end.

A short live run against the emulators (WT61C twin on a pty, Lakibeam1 twin on loopback UDP, both read
by the real drivers) records every driver's raw input; ``scout replay``'s engine then feeds the file
through the same feeders and tasks. The odometry must match bit for bit: every live pose, stamp and
covariance equals the replay's. The replay may have a pose or two more at the end: the session stops
on a host-time event (here the end of the run), and the recording goes on until the recorder's own
shutdown, a moment later, so it holds the bytes of a scan or two that live matched after the session
had stopped (or had not matched yet). The raw odometry streams are compared over their common length:
live odometry also runs on for a moment after the recorder has closed the file. A recording cut at an arbitrary byte replays up to its last
complete chunk, and that prefix again matches live exactly.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, List

import numpy as np

from runtime import config as config_mod
from runtime import replay_live as rl
from runtime.commands.demo import tap_topic
from runtime.messages import RegisteredScan
from drivers.formats.recording import open_recording
from tests.conftest import run_async

LIVE_S = 4.0


def _config(run_dir: Path) -> Path:
    text = f"""
profile = "record-test"
[control]
socket = "{run_dir}/rec.sock"
[logging]
level = "warning"
[sim]
motion = "handheld"
loop_motion = false
[devices.imu]
type = "wt61c-emulator"
motion = "scenario"
[devices.lidar]
type = "lakibeam-emulator"
host = "127.0.0.1"
port = 0
device_ip = "127.0.0.2"
frequency = 10
resolution = 0.25
[devices.lidar.emulator]
pose = "scenario"
[mapping]
maps_dir = "{run_dir}/maps"
autostart = true
[recording]
enabled = true
path = "{run_dir}/live.scoutrec"
flush_interval = 0.5
"""
    p = run_dir / "rec.toml"
    p.write_text(text)
    return p


def _collect(app: Any, out: List[RegisteredScan]) -> None:
    """Collect every registered scan (the demo's tap: a supervised task)."""
    tap_topic(app, "scan.registered", out, name="test-collector")


def _live(cfg: Any, odom: List[RegisteredScan]) -> Any:
    from runtime.app import App

    async def main() -> Any:
        app = App(cfg)
        _collect(app, odom)
        asyncio.get_running_loop().call_later(LIVE_S, app.request_stop, "test duration")
        rc = await app.run()
        return rc, app

    return run_async(main())


def _replay(rec_path: Path, run_dir: Path, out: Path, odom: List[RegisteredScan]) -> Any:
    records, rec = rl.recording_records(rec_path)
    cfg = rl.prepare_config(rl.config_from_recording(rec.header), out, run_dir)
    summary = run_async(rl.replay_through_app(cfg, records, on_app=lambda app: _collect(app, odom)))
    return summary, rec


def _same(a: RegisteredScan, b: RegisteredScan) -> bool:
    return (
        a.stamp == b.stamp
        and np.array_equal(np.asarray(a.pose), np.asarray(b.pose))
        and np.array_equal(np.asarray(a.twist), np.asarray(b.twist))
        and np.array_equal(np.asarray(a.covariance), np.asarray(b.covariance))
        and a.scan.ranges.tobytes() == b.scan.ranges.tobytes()
    )


def _tum_rows(folder: Path) -> List[str]:
    return [ln for ln in (folder / "trajectory.tum").read_text().splitlines() if ln and not ln.startswith("#")]


def test_live_recording_replays_bit_identically(run_dir: Path) -> None:
    cfg = config_mod.load(_config(run_dir))
    live: List[RegisteredScan] = []
    rc, app = _live(cfg, live)
    assert rc == 0
    assert len(live) >= 10, f"only {len(live)} odometry messages in {LIVE_S} s live"
    live_folder = Path(app.mapping.last_save["path"])

    replayed: List[RegisteredScan] = []
    summary, rec = _replay(run_dir / "live.scoutrec", run_dir, run_dir / "replay", replayed)
    assert summary["problems"] == [] and summary["exit_code"] == 0
    assert rec.report.complete and summary["skipped"] == {}
    # Either stream may be a little longer at its end: live odometry runs on after the recorder has
    # closed the file (shutdown order), the replay matches scans live had not finished at the stop.
    assert min(len(live), len(replayed)) >= 10 and abs(len(replayed) - len(live)) <= 10, (len(live), len(replayed))
    mismatch = [i for i, (a, b) in enumerate(zip(live, replayed)) if not _same(a, b)]
    drops = {f"{t}->{n}": v["dropped"] for t, d in app.bus.stats().items()
             for n, v in d.get("subscribers", {}).items() if v.get("dropped")}
    assert mismatch == [], f"first differing pose {mismatch[0]} of {len(live)}; live bus drops {drops}"

    # The session files agree too: the replay's trajectory.tum starts with the live one's rows.
    rows_live = _tum_rows(live_folder)
    rows_replay = _tum_rows(Path(summary["map"]["path"]))
    assert len(rows_live) >= 10 and rows_replay[: len(rows_live)] == rows_live
    # The session stops first, the recorder after it: the replay's extra rows are exactly the scans
    # recorded after the live session's last pose (how many depends on shutdown timing under load,
    # so count them rather than bound them).
    t_last = float(rows_live[-1].split()[0])
    later = [r.stamp for r in replayed if r.stamp > t_last + 1e-6]
    extra = [float(ln.split()[0]) for ln in rows_replay[len(rows_live):]]
    assert len(extra) == len(later) and np.allclose(extra, later, atol=1e-6), (extra, later)
    assert (Path(summary["map"]["path"]) / "map.pgm").is_file()

    # Cut at an arbitrary byte (inside a later chunk): readable up to the last complete chunk, and
    # that prefix replays to a prefix of the live odometry.
    data = (run_dir / "live.scoutrec").read_bytes()
    cut = run_dir / "cut.scoutrec"
    cut.write_bytes(data[: int(len(data) * 0.6) + 7])
    part: List[RegisteredScan] = []
    summary2, rec2 = _replay(cut, run_dir, run_dir / "replay-cut", part)
    assert not rec2.report.complete and rec2.report.chunks >= 1
    assert rec2.report.records < len(list(open_recording(run_dir / "live.scoutrec").records()))
    assert 5 <= len(part) < len(live)
    assert all(_same(a, b) for a, b in zip(live, part[:-2])), "a cut recording must replay a prefix of live"
