"""session.mcap: written with every session save (here: ``scout replay`` of a CARMEN slice, of a few PCD
scans, a short rover demo) and by ``scout export SESSION --mcap``, read back with the ``mcap`` package's
reader (an independent implementation of the spec): schemas, channels, statistics, message contents
and the size bound."""

from __future__ import annotations

import argparse
import base64
import json
import math
import shutil
from pathlib import Path
from typing import Any, Dict, List

import msgspec
import numpy as np
import pytest

mcap_reader = pytest.importorskip("mcap.reader")

from drivers.formats.foxglove_schemas import SessionExtras, session_mcap  # noqa: E402
from drivers.formats.mcap_writer import McapWriter  # noqa: E402
from drivers.formats.pcd import load_pcd  # noqa: E402
from runtime.cli import main as cli_main  # noqa: E402
from runtime.commands import demo  # noqa: E402
from runtime.commands.export import read_tum  # noqa: E402
from runtime.messages import DriveCommand, LaserScan, ObstacleCluster, ObstacleState  # noqa: E402
from runtime.sim.mapcheck import read_pgm  # noqa: E402
from tests.conftest import run_async  # noqa: E402
from tests.test_rosbag_replay import carmen_slice  # noqa: E402

SCHEMAS = {"/map": "foxglove.Grid", "/trajectory": "foxglove.PosesInFrame", "/tf": "foxglove.FrameTransform",
           "/tf_static": "foxglove.FrameTransform"}
#: the channels a session has when it has their data
OPTIONAL = {"/scan": "foxglove.LaserScan", "/cloud": "foxglove.PointCloud", "/obstacles": "scout.ObstacleState",
            "/drive": "scout.DriveCommand"}


def read_all(path: Path, extra: Any = ()) -> Dict[str, List[Any]]:
    """Every message by topic; the channels must be the fixed ones plus ``extra``."""
    out: Dict[str, List[Any]] = {}
    with open(path, "rb") as f:
        r = mcap_reader.make_reader(f)
        summ = r.get_summary()
        assert summ is not None and summ.statistics is not None
        for schema, channel, message in r.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == {**SCHEMAS, **OPTIONAL}[channel.topic]
            json.loads(schema.data)
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        assert summ.statistics.message_count == sum(len(v) for v in out.values())
        assert {c.topic for c in summ.channels.values()} == set(SCHEMAS) | set(extra)
        times = [m.log_time for _, _, m in r.iter_messages(log_time_order=False)]
        assert times == sorted(times)  # written in log-time order
    return out


def check_session(folder: Path, msgs: Dict[str, List[Any]]) -> None:
    pgm = read_pgm(folder / "map.pgm")
    traj = read_tum(folder / "trajectory.tum")
    (_, g), = msgs["/map"]
    assert g["column_count"] == pgm.shape[1] and g["fields"][0]["type"] == 2
    cells = np.frombuffer(base64.b64decode(g["data"]), dtype=np.int8).reshape(pgm.shape)[::-1]
    assert np.array_equal(cells == 100, pgm == 0) and np.array_equal(cells == 0, pgm == 254)
    (_, path), = msgs["/trajectory"]
    assert len(path["poses"]) == traj.shape[0]
    p = path["poses"][-1]["position"]
    assert abs(p["x"] - traj[-1, 1]) < 1e-5 and abs(p["y"] - traj[-1, 2]) < 1e-5
    tfs = [m for _, m in msgs["/tf"]]
    assert tfs[0]["parent_frame_id"] == "map" and tfs[0]["child_frame_id"] == "odom"
    assert all(m["child_frame_id"] == "base_link" for m in tfs[1:])
    assert [t for t, _ in msgs["/tf"]] == sorted(t for t, _ in msgs["/tf"])


def check_scans(folder: Path, scans: List[Any]) -> None:
    """The integrated scans, in base_link at their own stamps, no-return beams as 0."""
    info = json.loads((folder / "session.json").read_text())
    g = info["map"]["grid"]
    assert 0 < len(scans) == g["scans"] + g["empty_scans"] + g["rejected_extent"]
    traj = read_tum(folder / "trajectory.tum")
    stamps = [t / 1e9 for t, _ in scans]
    assert stamps == sorted(stamps) and traj[0, 0] - 1e-6 <= stamps[0] and stamps[-1] <= traj[-1, 0] + 1e-6
    n = {len(m["ranges"]) for _, m in scans}
    assert len(n) == 1 and n.pop() > 100
    for t, m in scans:
        assert m["frame_id"] == "base_link" and abs(m["timestamp"]["sec"] + m["timestamp"]["nsec"] / 1e9 - t / 1e9) < 1e-6
        r = np.asarray(m["ranges"])
        assert np.all(np.isfinite(r)) and r.min() >= 0.0 and m["end_angle"] > m["start_angle"]


def test_replay_writes_session_mcap_and_export_rebuilds_it(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    log = carmen_slice(shared_data, tmp_path / "a.clf", 120)
    assert cli_main(["replay", str(log), "--out", str(tmp_path / "r")]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    msgs = read_all(folder / "session.mcap", {"/scan"})
    check_session(folder, msgs)
    assert len(msgs["/tf"]) == 1 + 120
    check_scans(folder, msgs["/scan"])
    # an older session without it: scout export rebuilds it from the map files
    (folder / "session.mcap").unlink()
    assert cli_main(["export", str(folder), "--mcap"]) == 0
    check_session(folder, read_all(folder / "session.mcap"))
    assert cli_main(["export", str(folder), "--mcap"]) == 1  # exists: needs --force
    # bounded: a small budget keeps the map and the path, and fewer transforms
    size = (folder / "session.mcap").stat().st_size
    assert cli_main(["export", str(folder), "--mcap", "--force", "--max-bytes", str(size - 15000)]) == 0
    small = read_all(folder / "session.mcap")
    assert (folder / "session.mcap").stat().st_size <= size - 15000
    assert 2 < len(small["/tf"]) < 1 + 120
    a, b = small["/tf"][-1][1]["translation"], msgs["/tf"][-1][1]["translation"]  # the last pose is kept
    assert abs(a["x"] - b["x"]) < 1e-5 and abs(a["y"] - b["y"]) < 1e-5


def test_mcap_off_writes_none(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    log = carmen_slice(shared_data, tmp_path / "a.clf", 20)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[mapping]\nmcap = false\n")
    assert cli_main(["replay", str(log), "--config", str(cfg), "--out", str(tmp_path / "r")]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert (folder / "map.pgm").exists() and not (folder / "session.mcap").exists()


def test_writer_empty_and_raw_channels(tmp_path: Path) -> None:
    """A file with a schema-less channel and no messages is still valid MCAP."""
    w = McapWriter()
    w.add_channel("/raw", 0, "json")
    p = tmp_path / "e.mcap"
    p.write_bytes(w.finish())
    with open(p, "rb") as f:
        r = mcap_reader.make_reader(f)
        assert list(r.iter_messages()) == []
        assert r.get_summary().statistics.channel_count == 1


def _scan(stamp: float, n: int = 360) -> LaserScan:
    r = np.full(n, 5.0, dtype=np.float32)
    r[::7] = np.inf  # no return
    return LaserScan(stamp=stamp, recv=stamp, device="lidar", angle_min=-math.pi, angle_increment=2 * math.pi / n,
                     range_min=0.1, range_max=20.0, ranges=r, intensities=np.ones(n, np.float32),
                     time_offsets=np.zeros(n, np.float32))


def test_size_bound_keeps_map_path_and_cloud_and_decimates_streams(tmp_path: Path) -> None:
    """Over the bound: the map and the whole path stay, the cloud is thinned, every stream keeps every
    k-th message and its last; no-return beams are 0 and a non-finite distance is null."""
    pgm = np.full((200, 300), 205, np.uint8)
    pgm[50:60, :] = 0
    n = 3000
    traj = np.column_stack([np.arange(n) * 0.1, np.arange(n) * 0.01, np.zeros(n), np.zeros(n)])
    cloud = (np.random.default_rng(1).normal(size=(200_000, 3)), np.arange(200_000, dtype=np.float64))
    ex = SessionExtras(
        scans=[_scan(i * 1.0) for i in range(300)], cloud=cloud,
        obstacles=[ObstacleState(stamp=i * 0.1, recv=i * 0.1, level="CLEAR" if i % 50 else "CRITICAL",
                                 clusters=(ObstacleCluster(1.0, 0.5, 10, 0.2, 0.1, 0.8),)) for i in range(2000)],
        drive=[DriveCommand(stamp=i * 0.1, recv=i * 0.1, action="forward", speed=100) for i in range(2000)])
    whole = session_mcap(pgm, (0.0, 0.0), 0.05, traj, 1 << 30, extras=ex)
    assert whole is not None
    (tmp_path / "a.mcap").write_bytes(whole)
    full = read_all(tmp_path / "a.mcap", OPTIONAL)
    assert len(full["/scan"]) == 300 and len(full["/obstacles"]) == 2000 and len(full["/drive"]) == 2000
    r = np.asarray(full["/scan"][0][1]["ranges"])
    assert np.all(r[::7] == 0.0) and np.all(np.delete(r, np.s_[::7]) == 5.0)
    (_, pc), = full["/cloud"]
    pts = np.frombuffer(base64.b64decode(pc["data"]), np.float32).reshape(-1, 4)
    assert pc["frame_id"] == "map" and pc["point_stride"] == 16 and pts.shape[0] == 200_000
    assert np.allclose(pts[:, :3], cloud[0].astype(np.float32)) and np.array_equal(pts[:, 3], cloud[1].astype(np.float32))
    ob = full["/obstacles"][0][1]
    assert ob["level"] == "CRITICAL" and ob["nearest"] is None and ob["clusters"][0]["distance"] == 0.8
    assert full["/drive"][-1][1] == {"timestamp": {"sec": 199, "nsec": 900000000}, "action": "forward", "speed": 100,
                                     "reason": ""}
    bound = len(whole) // 4
    small = session_mcap(pgm, (0.0, 0.0), 0.05, traj, bound, extras=ex)
    assert small is not None and len(small) <= bound
    (tmp_path / "b.mcap").write_bytes(small)
    got = read_all(tmp_path / "b.mcap", OPTIONAL)
    assert got["/map"] == full["/map"] and got["/trajectory"] == full["/trajectory"]
    assert 0 < len(got["/cloud"][0][1]["data"]) < len(pc["data"])
    for topic in ("/tf", "/scan", "/obstacles", "/drive"):
        assert 1 < len(got[topic]) < len(full[topic]) and got[topic][-1] == full[topic][-1]
    assert session_mcap(pgm, (0.0, 0.0), 0.05, traj, 10_000, extras=ex) is None  # the map alone is over


def test_3d_replay_writes_the_cloud(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    """``scout replay`` of a few PCD scans: /cloud holds the points of cloud.pcd, in map, at the first stamp."""
    d = shared_data / "avia_hku_mb"
    if not d.is_dir():
        pytest.skip("avia_hku_mb absent")
    src = tmp_path / "slice"
    src.mkdir()
    for i in range(4):
        shutil.copy(d / "scans" / f"{i:06d}.pcd", src / f"{i:06d}.pcd")
    times = np.loadtxt(d / "times.txt")[:4]
    (src / "times.txt").write_text("".join(f"{t:.9f}\n" for t in times))
    assert cli_main(["replay", str(src), "--out", str(tmp_path / "out"), "--progress", "never"]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    msgs = read_all(folder / "session.mcap", {"/cloud"})
    (t, pc), = msgs["/cloud"]
    assert pc["frame_id"] == "map" and t == int(round(times[0] * 1e9))
    assert [f["name"] for f in pc["fields"]] == ["x", "y", "z", "intensity"] and {f["type"] for f in pc["fields"]} == {7}
    pts = np.frombuffer(base64.b64decode(pc["data"]), np.float32).reshape(-1, 4)
    pcd = load_pcd(folder / "cloud.pcd")
    assert pts.shape[0] == pcd["x"].size > 1000
    for i, k in enumerate(("x", "y", "z", "intensity")):
        assert np.allclose(pts[:, i], pcd[k], atol=1e-4)
    assert len(msgs["/trajectory"][0][1]["poses"]) == 4


def test_rover_session_records_obstacles_and_drive(tmp_path: Path) -> None:
    """A short rover demo meeting an obstacle: session.mcap has /obstacles with the CRITICAL state and
    /drive with the STOP, at most 10 Hz between two kept messages of the same level / action."""
    run = tmp_path / "run"
    run.mkdir()
    cfg = demo.demo_config("rover", tmp_path / "maps", run, 1.0, 0)
    sim = msgspec.structs.replace(cfg.sim, obstacles=1, obstacle_first=2.0, obstacle_hold=1.5, obstacle_lead=1.0)
    lidar = cfg.devices["lidar"]  # the twin on any free source port (another demo may hold 2368)
    lidar = msgspec.structs.replace(lidar, emulator=msgspec.structs.replace(lidar.emulator, source_port=0))
    cfg = msgspec.structs.replace(cfg, sim=sim, devices={**cfg.devices, "lidar": lidar})
    s = run_async(demo._run(cfg, argparse.Namespace(profile="rover", duration=5.0, json=True)))
    assert s["drive"]["stop_commands"] > 0, demo.format_summary(s)
    msgs = read_all(Path(s["session_dir"]) / "session.mcap", {"/scan", "/obstacles", "/drive"})
    obs, drv = [m for _, m in msgs["/obstacles"]], [m for _, m in msgs["/drive"]]
    assert "CRITICAL" in {m["level"] for m in obs} and "stop" in {m["action"] for m in drv}
    assert any(c["distance"] is not None for m in obs for c in m["clusters"])
    for stream, key in ((msgs["/obstacles"], "level"), (msgs["/drive"], "action")):
        for (t0, a), (t1, b) in zip(stream, stream[1:]):
            assert t1 >= t0 and (a[key] != b[key] or t1 - t0 >= 0.1e9 - 1)
    assert msgs["/scan"]
