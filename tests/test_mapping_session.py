"""The mapping session task: state machine, autosave, failures, events, status, its clock — in-process
with synthetic registered scans (scan + pose in one message) on the bus."""

from __future__ import annotations

import asyncio
import errno
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import pytest

from drivers.formats import atomic
from runtime import config
from runtime.app import App
from runtime.control import CommandError
from runtime.messages import LaserScan, MappingEvent, RegisteredScan
from runtime.tasks.mapping.builder import Trajectory
from tests.conftest import run_async
from tests.test_mapfiles_format import nav2_load

ROOM = (-4.0, 4.0, -3.0, 3.0)  # x0, x1, y0, y1 of a rectangular room


def room_ranges(x: float, y: float, yaw: float, angles: np.ndarray) -> np.ndarray:
    """Distance from (x, y) along each beam to the walls of ROOM."""
    a = angles + yaw
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (ROOM[1] - x) / c, np.where(c < 0, (ROOM[0] - x) / c, np.inf))
        ty = np.where(s > 0, (ROOM[3] - y) / s, np.where(s < 0, (ROOM[2] - y) / s, np.inf))
    return np.minimum(tx, ty).astype(np.float32)


N_BEAMS = 360
ANGLES = -math.pi + 2 * math.pi / N_BEAMS * np.arange(N_BEAMS)


def make_scan(t: float, pose, device: str = "lidar") -> LaserScan:
    r = room_ranges(pose[0], pose[1], pose[2], ANGLES)
    z = np.zeros(N_BEAMS, np.float32)
    return LaserScan(stamp=t, recv=t, device=device, angle_min=-math.pi, angle_increment=2 * math.pi / N_BEAMS,
                     range_min=0.05, range_max=30.0, ranges=r, intensities=z, time_offsets=z, scan_time=0.1)


def make_registered(t: float, pose, wz: float = 0.0) -> RegisteredScan:
    """A scan of the room from ``pose`` with that pose, as the odometry task publishes it."""
    return RegisteredScan(stamp=t, recv=t, scan=make_scan(t, pose), pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                          twist=(0.0, 0.0, wz), covariance=np.eye(3) * 1e-4)


def make_cfg(tmp_path: Path, **mapping) -> Any:
    """The mapping session alone: these tests script the registered scans, so the odometry task (on
    by default) is off; it would match the raw ``scan`` topic and publish its own on the topic the
    session reads."""
    m = {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0}
    m.update(mapping)
    return config.parse({"control": {"socket": str(tmp_path / "ctl.sock")}, "mapping": m,
                         "odometry": {"enabled": False}, "logging": {"level": "warning"}})


async def with_app(cfg: Any, script) -> Any:
    """Run an App until ``script(app)`` returns; returns (script result, exit code)."""
    app = App(cfg)
    out: Dict[str, Any] = {}

    async def runner() -> None:
        try:
            out["result"] = await script(app)
        except BaseException as e:  # noqa: BLE001 - re-raised below
            out["error"] = e
        finally:
            app.request_stop("test done")

    started = asyncio.get_running_loop().create_future()

    def ready() -> None:
        asyncio.ensure_future(runner())
        started.set_result(None)

    rc = await app.run(ready=ready)
    if "error" in out:
        raise out["error"]
    return out.get("result"), rc


def walk_pose(k: float):
    return (-2.0 + 0.1 * k, 0.5 * math.sin(0.1 * k), 0.05 * k)


async def walk(app: App, n: int = 30, dt: float = 0.02, wz: float = 0.0, start: float = 0.0) -> None:
    """Publish n registered scans along a path inside the room."""
    for k in range(n):
        app.bus.publish("scan.registered", make_registered(app.clock(), walk_pose(k + start), wz))
        await asyncio.sleep(dt)


async def settle(app: App, timeout: float = 3.0) -> None:
    """Wait until the mapping task has consumed every published scan and its worker is done."""
    m = app.mapping
    assert m is not None
    sub = next(s for s in app.bus.topic("scan.registered").subscribers if s.name == "mapping")
    deadline = time.monotonic() + timeout
    while (len(sub) or not m.idle()) and time.monotonic() < deadline:
        await asyncio.sleep(0.01)


def collect_events(app: App) -> List[MappingEvent]:
    """Every MappingEvent published from now on, in a list that fills as they come."""
    sub = app.bus.subscribe("mapping", "test", depth=256, policy="all")
    events: List[MappingEvent] = []

    async def pump() -> None:
        async for ev in sub:
            events.append(ev)

    asyncio.ensure_future(pump())
    return events


# -- the state machine -------------------------------------------------------------------------------


def test_start_snapshot_stop_writes_a_full_session(tmp_path):
    async def script(app: App):
        events = collect_events(app)
        r = await app.control.call("map.start", {})
        assert r["state"] == "mapping"
        folder = Path(r["folder"])
        assert folder.parent == tmp_path / "maps" and folder.is_dir()
        assert os.readlink(tmp_path / "maps" / "latest") == folder.name
        await walk(app, 20)
        await settle(app)
        snap = await app.control.call("map.save", {})
        assert snap["state"] == "mapping" and snap["path"] == str(folder)
        assert (folder / "map.yaml").exists()
        await walk(app, 20, start=20)
        st = await app.control.call("map.status", {})
        assert st["state"] == "mapping" and st["scans_integrated"] >= 35
        r = await app.control.call("map.stop", {})
        assert r["state"] == "idle"
        status = app.status()
        return folder, r, st, status

    (folder, stop, st, status), rc = run_async(with_app(make_cfg(tmp_path), script))
    assert rc == 0
    assert sorted(p.name for p in folder.iterdir()) == ["map.pgm", "map.png", "map.yaml", "session.json", "session.mcap", "trajectory.tum"]
    assert stop["files"] == ["map.pgm", "map.png", "map.yaml", "session.json", "session.mcap", "trajectory.tum"]
    # The room's walls are in the map, at the right place.
    m = nav2_load(folder / "map.yaml")
    ox, oy = m["origin"][:2]
    assert ox == pytest.approx(-4.0, abs=0.06) and oy == pytest.approx(-3.0, abs=0.06)
    grid = m["data"].reshape(m["height"], m["width"])
    assert (grid == 100).sum() > 300 and (grid == 0).sum() > 5000
    assert grid[grid.shape[0] // 2, grid.shape[1] // 2] == 0  # room centre is free
    info = json.loads((folder / "session.json").read_text())
    assert info["saved_because"] == "stop" and info["counters"]["scans_integrated"] >= 38
    assert info["config"]["mapping"]["maps_dir"] == str(tmp_path / "maps")
    assert "numpy" in info["versions"] and info["duration_s"] > 0
    tum = (folder / "trajectory.tum").read_text().splitlines()
    assert len(tum) == 1 + 40
    assert st["map_size_m"][0] == pytest.approx(8.0, abs=0.2)
    assert status["mapping"]["state"] == "idle" and "map: idle" in status["summary"]
    assert status["tasks"]["mapping"]["step_ms"]["n"] >= 38


def test_events_and_toggle(tmp_path):
    async def script(app: App):
        events = collect_events(app)
        r = await app.control.call("map.toggle", {})
        assert r["state"] == "mapping"
        await walk(app, 8)
        await settle(app)
        r = await app.control.call("map.toggle", {})
        assert r["state"] == "idle" and r["path"]
        with pytest.raises(CommandError, match="not mapping"):
            await app.control.call("map.stop", {})
        again = await app.control.call("map.start", {})
        dup = await app.control.call("map.start", {})
        assert dup["note"] == "already mapping" and dup["session"] == again["session"]
        await asyncio.sleep(0.05)
        return [(e.event, e.state) for e in events]

    evs, rc = run_async(with_app(make_cfg(tmp_path), script))
    assert evs[:5] == [("started", "mapping"), ("saving", "saving"), ("saved", "idle"), ("stopped", "idle"),
                       ("started", "mapping")]


def test_autosave_while_mapping(tmp_path):
    async def script(app: App):
        await app.control.call("map.start", {})
        await walk(app, 40, dt=0.02)
        await asyncio.sleep(0.3)
        return await app.control.call("map.status", {})

    st, rc = run_async(with_app(make_cfg(tmp_path, autosave_interval=0.3), script))
    assert st["counters"]["saves"] >= 2
    assert st["last_save"]["ok"] and st["last_save"]["why"] == "autosave"
    assert st["autosave_in_s"] is not None and st["autosave_in_s"] <= 0.3
    folder = Path(st["folder"])
    # The service was stopped while mapping: the shutdown hook saved once more.
    info = json.loads((folder / "session.json").read_text())
    assert info["saved_because"] == "stop"


def test_reset_and_continue(tmp_path):
    async def script(app: App):
        a = await app.control.call("map.start", {})
        await walk(app, 10)
        await settle(app)
        s1 = await app.control.call("map.stop", {})
        b = await app.control.call("map.start", {})
        await walk(app, 5)
        await settle(app)
        s2 = await app.control.call("map.stop", {})
        return a, s1, b, s2

    (a, s1, b, s2), _ = run_async(with_app(make_cfg(tmp_path, on_start="reset"), script))
    assert a["folder"] != b["folder"] and s2["scans_integrated"] <= 6
    (a, s1, b, s2), _ = run_async(with_app(make_cfg(tmp_path / "c", on_start="continue"), script))
    assert a["folder"] == b["folder"] and s2["scans_integrated"] >= s1["scans_integrated"] + 4
    assert s2["trajectory_poses"] >= 14


def test_discard_deletes_the_session_and_repoints_latest(tmp_path):
    async def script(app: App):
        first = await app.control.call("map.start", {})
        await app.control.call("map.stop", {})
        second = await app.control.call("map.start", {})
        await walk(app, 5)
        r = await app.control.call("map.discard", {})
        with pytest.raises(CommandError):
            await app.control.call("map.discard", {})
        with pytest.raises(CommandError, match="no mapping session"):
            await app.control.call("map.save", {})
        return first, second, r

    (first, second, r), _ = run_async(with_app(make_cfg(tmp_path), script))
    assert r["folder_removed"] and r["state"] == "idle"
    assert not Path(second["folder"]).exists() and Path(first["folder"]).exists()
    assert os.readlink(tmp_path / "maps" / "latest") == Path(first["folder"]).name


def test_save_when_idle_resaves_the_last_session(tmp_path):
    async def script(app: App):
        with pytest.raises(CommandError, match="no mapping session"):
            await app.control.call("map.save", {})
        await app.control.call("map.start", {})
        await walk(app, 6)
        await app.control.call("map.stop", {})
        return await app.control.call("map.save", {})

    r, _ = run_async(with_app(make_cfg(tmp_path), script))
    assert r["state"] == "idle" and r["last_save"]["why"] == "snapshot"


# -- failures ----------------------------------------------------------------------------------------


def test_unwritable_maps_dir_is_reported_and_refuses_start(tmp_path):
    blocker = tmp_path / "maps"
    blocker.write_text("a file where the folder should be")

    async def script(app: App):
        events = collect_events(app)
        await asyncio.sleep(0.2)
        st = app.status()["mapping"]
        with pytest.raises(CommandError, match="cannot start mapping: maps_dir"):
            await app.control.call("map.start", {})
        return st, [(e.event, e.error) for e in events], app.status()["summary"]

    (st, evs, summary), rc = run_async(with_app(make_cfg(tmp_path), script))
    assert st["state"] == "idle" and st["maps_dir_problem"]
    assert "not a folder" in st["maps_dir_problem"] or "exists" in st["maps_dir_problem"]
    assert evs and evs[0][0] == "error"
    assert "maps_dir" in summary
    assert rc == 0


def test_save_failure_keeps_the_previous_files_and_is_reported(tmp_path, monkeypatch):
    async def script(app: App):
        events = collect_events(app)
        r = await app.control.call("map.start", {})
        await walk(app, 8)
        await settle(app)
        await app.control.call("map.save", {})
        folder = Path(r["folder"])
        before = {p.name: p.read_bytes() for p in folder.iterdir()}
        real = atomic._write

        def full(fd, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(atomic, "_write", full)
        await walk(app, 8, start=8)
        await settle(app)
        with pytest.raises(CommandError, match="no space left on device"):
            await app.control.call("map.save", {})
        st = await app.control.call("map.status", {})
        after = {p.name: p.read_bytes() for p in folder.iterdir()}
        monkeypatch.setattr(atomic, "_write", real)
        ok = await app.control.call("map.stop", {})
        return before, after, st, ok, [(e.event, e.error) for e in events]

    (before, after, st, ok, evs), _ = run_async(with_app(make_cfg(tmp_path), script))
    assert before == after
    assert st["state"] == "mapping" and st["last_error"] == "save failed: no space left on device"
    assert st["last_save"]["ok"] is False and st["counters"]["save_failures"] == 1
    assert ("save_failed", "no space left on device") in evs
    assert ok["last_save"]["ok"] and ok["last_error"] == ""


# -- inputs ------------------------------------------------------------------------------------------


def test_rotation_gate_skips_spinning_scans(tmp_path):
    async def script(app: App):
        await app.control.call("map.start", {})
        await walk(app, 4, wz=0.2)
        await walk(app, 4, wz=4.0, start=4)
        await settle(app)
        return dict(app.mapping.counters)

    c, _ = run_async(with_app(make_cfg(tmp_path, gate_rotation_rate=2.0), script))
    assert c["scans_integrated"] == 4 and c["gated"] == 4


def test_min_travel_throttles(tmp_path):
    async def script(app: App):
        await app.control.call("map.start", {})
        await walk(app, 10)  # 0.1 m steps
        await settle(app)
        return dict(app.mapping.counters)

    c, _ = run_async(with_app(make_cfg(tmp_path, min_travel=0.25), script))
    assert 3 <= c["scans_integrated"] <= 4 and c["throttled"] >= 6


def test_autostart(tmp_path):
    async def script(app: App):
        await asyncio.sleep(0.2)
        return app.mapping.state

    st, _ = run_async(with_app(make_cfg(tmp_path, autostart=True), script))
    assert st == "mapping"
    folders = atomic.session_folders(tmp_path / "maps")
    assert len(folders) == 1 and (folders[0] / "map.yaml").exists()  # saved at shutdown


def test_interrupted_save_is_recovered_at_start(tmp_path):
    folder = tmp_path / "maps" / "2026-01-01T00-00-00"
    folder.mkdir(parents=True)
    (folder / ".map.pgm.new").write_bytes(b"junk")

    async def script(app: App):
        await asyncio.sleep(0.2)
        return app.status()["mapping"]["recovered"]

    rec, _ = run_async(with_app(make_cfg(tmp_path), script))
    assert rec == {"2026-01-01T00-00-00": ["removed .map.pgm.new"]}
    assert not (folder / ".map.pgm.new").exists()


# -- pure helpers ------------------------------------------------------------------------------------


def test_trajectory_buffer_grows():
    t = Trajectory(capacity=2)
    for k in range(10):
        t.append(float(k), k, 2 * k, 0.1)
    a = t.array()
    assert a.shape == (10, 4) and a[9].tolist() == [9.0, 9.0, 18.0, 0.1] and t.last() == (9.0, 9.0, 18.0, 0.1)
    a[0, 0] = 99
    assert t.array()[0, 0] == 0.0  # a copy


def test_silent_sensor_shows_as_paused(tmp_path):
    async def script(app: App):
        await app.control.call("map.start", {})
        await walk(app, 3)
        await settle(app)
        fresh = app.status()["mapping"]["paused_s"]
        await asyncio.sleep(1.2)
        return fresh, app.status()

    (fresh, st), _ = run_async(with_app(make_cfg(tmp_path), script))
    assert fresh == 0.0
    assert st["mapping"]["paused_s"] >= 1.0 and "no scans for" in st["summary"]


def test_the_session_runs_on_the_app_clock(tmp_path):
    """Every time the session records comes from ``app.clock`` (what a replay sets), not the host's."""
    fake = [1000.0]

    async def script(app: App):
        events = collect_events(app)
        app.clock = lambda: fake[0]
        await app.control.call("map.start", {})
        for k in range(5):
            fake[0] = 1000.0 + 0.5 * k
            app.bus.publish("scan.registered", make_registered(fake[0], walk_pose(k)))
        await settle(app)
        fake[0] = 1012.5
        st = app.status()["mapping"]
        r = await app.control.call("map.stop", {})
        fake[0] = 2000.0  # after the stop: the saved duration must not move
        await asyncio.sleep(0.05)
        return st, r, [e.stamp for e in events], app.status()["mapping"]

    (st, r, stamps, after), _ = run_async(with_app(make_cfg(tmp_path), script))
    info = json.loads((Path(r["path"]) / "session.json").read_text())
    assert info["monotonic_at_start"] == 1000.0 and info["duration_s"] == 12.5
    assert st["last_scan_age_s"] == 10.5 and st["paused_s"] == 10.5 and st["duration_s"] == 12.5
    assert stamps[0] == 1000.0 and stamps[-1] == 1012.5  # started ... stopped
    assert after["duration_s"] == 12.5
    tum = [ln.split()[0] for ln in (Path(r["path"]) / "trajectory.tum").read_text().splitlines() if ln[:1].isdigit()]
    assert [float(t) for t in tum] == [1000.0, 1000.5, 1001.0, 1001.5, 1002.0]
