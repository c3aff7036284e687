"""`scout demo`, shortened, for both profiles: the summary is parsed and must report a saved map, zero
unexplained drops, ATE below a bound, and (rover) the decision task stopping for an obstacle.

ATE bounds: recorded from good runs of these short forms on the development machine (handheld 8 s:
ATE rmse 0.002 m; rover 7 s: under 0.01 m). The bounds are loose (handheld 0.25 m, rover 0.10 m)
while the odometry fix for the corridor slide is in progress (the full 90 s handheld demo is at about
2.3 m today, the short form never reaches the corridor); tighten them once it lands.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from tests.conftest import REPO, run_async

HANDHELD_ATE_BOUND_M = 0.25
ROVER_ATE_BOUND_M = 0.10


def _field(text: str, pattern: str) -> str:
    m = re.search(pattern, text, re.M)
    assert m, f"summary has no line matching {pattern!r}:\n{text}"
    return m.group(1)


def test_handheld_demo_summary(tmp_path: Path) -> None:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "demo", "--duration", "8", "--out", str(tmp_path / "maps")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
    )
    out = p.stdout
    assert p.returncode == 0, p.stdout + p.stderr
    assert "PROBLEM" not in out
    session = Path(_field(out, r"^\s+map: (\S+)$"))
    assert (session / "map.pgm").is_file() and (session / "map.yaml").is_file() and (session / "trajectory.tum").is_file()
    assert _field(out, r"^\s+drops: \d+ \((\d+) unexplained\)") == "0"
    ate = float(_field(out, r"accuracy: ATE rmse ([0-9.]+) m"))
    assert ate < HANDHELD_ATE_BOUND_M
    imu_hz = float(_field(out, r"^\s+imu\s+connected\s+([0-9.]+) Hz"))
    lidar_hz = float(_field(out, r"^\s+lidar\s+connected\s+([0-9.]+) Hz"))
    assert 80 <= imu_hz <= 120 and 8 <= lidar_hz <= 12
    assert re.search(r"cpu: [0-9.]+ s = [0-9.]+% of one core; rss [0-9.]+ MB", out)
    assert re.search(r"scan.registered->mapping\s+[0-9.]+ / [0-9.]+", out)
    # ground_truth.tum is in the trajectory's (map) frame: the two overlay without an alignment
    import numpy as np

    traj = np.loadtxt(session / "trajectory.tum")
    gt = np.loadtxt(session / "ground_truth.tum")
    world = np.loadtxt(session / "ground_truth_world.tum")
    near = [int(np.argmin(abs(gt[:, 0] - t))) for t in traj[:, 0]]
    assert np.max(np.hypot(*(gt[near, 1:3] - traj[:, 1:3]).T)) < HANDHELD_ATE_BOUND_M
    assert world.shape == gt.shape and np.hypot(*(world[near[0], 1:3] - traj[0, 1:3])) > 1.0


def test_rover_demo_stops_for_obstacles(tmp_path: Path) -> None:
    from runtime.commands import demo

    run = tmp_path / "run"
    run.mkdir()
    cfg = demo.demo_config("rover", tmp_path / "maps", run, 1.0, 0)
    # the first obstacle early (the packaged profile has it at 12 s), so the short form meets one
    sim = msgspec.structs.replace(cfg.sim, obstacles=1, obstacle_first=3.5, obstacle_hold=2.0, obstacle_lead=1.0)
    cfg = msgspec.structs.replace(cfg, sim=sim)
    args = argparse.Namespace(profile="rover", duration=7.0, json=True)
    s = run_async(demo._run(cfg, args))
    text = demo.format_summary(s)
    assert s["ok"], text
    assert Path(s["session_dir"], "map.pgm").is_file()
    assert s["unexplained_drops"] == {}
    assert s["accuracy"]["ate_rmse_m"] < ROVER_ATE_BOUND_M
    dr = s["drive"]
    assert dr["stop_commands"] > 0 and dr["motor_stop_lines"] > 0
    assert dr["motor_lines_received"] > 10 and dr["watchdog_stops"] == 0
    # decisions are published every tick; the link sends changes and heartbeats, and says so
    assert dr["motor_command_lines"] + dr["motor_heartbeat_lines"] == dr["motor_lines_received"]
    assert dr["motor_heartbeat_lines"] > 0 and dr["commands_published"] > dr["motor_command_lines"]
    assert re.search(r"drive: \d+ decisions published .*, \d+ lines sent to the Arduino: \d+ changed commands "
                     r"\(\d+ STOP\) \+ \d+ heartbeats", text), text
    (ob,) = dr["obstacles"]
    assert ob["stopped_after_ms"] is not None and ob["stopped_before_halt"], text
    assert re.search(r"obstacle at [0-9.]+ s: slowed after [0-9.]+ ms, STOP after [0-9.]+ ms \(before the halt\); "
                     r"critical -> STOP -?[0-9.]+ ms", text)
    assert ob["critical_to_stop_ms"] is not None
    assert dr["motor_stopped_s"] > 0.5


def test_demo_twins_take_a_loopback_address_nobody_holds() -> None:
    """Two demos on one machine must not fight over 127.0.0.2:2368 (the Lakibeam twin's source
    port): the demo config moves the twins to a free 127.x.y.z address."""
    import socket
    import tempfile
    from pathlib import Path

    from runtime.bench._common import TWIN_PORTS, private_loopback
    from runtime.commands.demo import demo_config

    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        held.bind(("127.0.0.2", 2368))  # as a running demo holds it
    except OSError:
        pass  # something else holds it already: the point stands
    try:
        with tempfile.TemporaryDirectory() as d:
            for profile in ("handheld", "rover"):
                cfg = demo_config(profile, Path(d), Path(d), 1.0, 0)
                ips = {getattr(dev, "device_ip", None) for dev in cfg.enabled_devices().values()} - {None}
                assert ips and "127.0.0.2" not in ips and all(ip.startswith("127.") for ip in ips)
        ip = private_loopback()
        for port in TWIN_PORTS:  # the address it gives is free on every twin port
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
                sk.bind((ip, port))
    finally:
        held.close()
