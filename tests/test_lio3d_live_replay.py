"""issue 17: ``scout replay`` of a Mid-360 pcap (points + IMU) and of a Scout recording through the live
App's 3D task (runtime.tasks.lio): the session files at the end, identical trajectories from two
replays (the task waits for nothing but its input, and the replay waits for it), and the ``odom.lio``
pose, one message per processed frame.

The input is the Mid-360 twin's own packets (runtime.emulators.livox.packets.PacketSource): 1.2 s at
rest (the gyro bias and the level start), then a slow walk with a turn, in the simulated building.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest

from drivers.formats.pcap import PcapWriter
from drivers.formats.poses3d import read_tum3d
from drivers.formats.recording import RecordingWriter
from runtime import config as config_mod
from runtime import loop as loopmod
from runtime.commands.demo import tap_topic
from runtime.emulators.livox.geometry import PACKET_PERIOD_NS
from runtime.emulators.livox.packets import PacketSource
from runtime.emulators.livox.state import EmulatorOptions
from runtime.messages import Odometry, RawInput
from runtime.replay_live import prepare_config, recording_records, replay_file, replay_through_app
from runtime.sim.world import World
from runtime.tasks.lio import TOPIC

SENSOR, HOST = "192.168.1.12", "192.168.1.5"
POINT_PORTS, IMU_PORTS = (56300, 56301), (56400, 56401)
SECONDS = 3.2
STILL = 1.2

CONFIG_TEMPLATE = f"""
profile = "test-lio-replay"
[devices.mid360]
type = "livox"
host = "{HOST}"
device_ip = "{SENSOR}"
imu = true
[mapping]
enabled = false
[lio]
enabled = true
voxel_size = 0.5
max_range = 40.0
map_distance = 40.0
grid_z_min = -0.9
grid_z_max = 0.3
worker = "{{worker}}"
"""


CONFIG = CONFIG_TEMPLATE.format(worker="thread")


class Walk:
    """At rest for STILL s, then 0.4 m/s forward with a 0.5 rad/s turn (a pose per point: vectorised)."""

    start = (8.25, 9.3, 0.3)

    def poses_at(self, ts: np.ndarray) -> np.ndarray:
        m = np.maximum(np.asarray(ts, dtype=np.float64) - STILL, 0.0)
        yaw = self.start[2] + 0.5 * m
        # the path of a constant-speed turn: x, y from integrating the heading
        x = self.start[0] + 0.8 * (np.sin(yaw) - np.sin(self.start[2]))
        y = self.start[1] - 0.8 * (np.cos(yaw) - np.cos(self.start[2]))
        return np.column_stack([x, y, yaw])

    def pose_at(self, t: float) -> Tuple[float, float, float]:
        x, y, yaw = self.poses_at(np.array([t]))[0]
        return float(x), float(y), float(yaw)


def _datagrams() -> List[Tuple[float, int, int, bytes]]:
    """``(receive time, src port, dst port, payload)`` of the twin over SECONDS, in receive order."""
    src = PacketSource(EmulatorOptions(), World.default(), Walk())
    period = PACKET_PERIOD_NS * 1e-9
    per_frame = int(round(0.1 / period))
    out: List[Tuple[float, int, int, bytes]] = []
    t = 0.0
    while t < SECONDS:
        for i, p in enumerate(src.point_packets(t, per_frame, 1, 1)):
            out.append((t + (i + 1) * period, *POINT_PORTS, p))
        t += per_frame * period
    for k in range(int(SECONDS / 0.005)):
        out.append((k * 0.005 + 1e-4, *IMU_PORTS, src.imu_packet(k * 0.005)))
    out.sort(key=lambda r: r[0])
    return [(1000.0 + r[0], r[1], r[2], r[3]) for r in out]


@pytest.fixture(scope="module")
def datagrams() -> List[Tuple[float, int, int, bytes]]:
    return _datagrams()


def _cfg(worker: str = "thread") -> Any:
    return config_mod.parse(config_mod.tomllib.loads(CONFIG_TEMPLATE.format(worker=worker)), source="test")


def _session(summary: Dict[str, Any]) -> Path:
    assert summary["problems"] == [] and summary["exit_code"] == 0, summary
    lio = summary["lio"]
    assert lio["frames"] >= 15 and lio["skipped"] == 0 and lio["deskew_imu"] > 0, lio
    folder = Path(lio["session"])
    assert {"cloud.pcd", "trajectory.tum", "map.pgm", "map.yaml", "session.json"} <= {f.name for f in folder.iterdir()}
    return folder


def test_pcap_replays_to_a_3d_session_and_twice_the_same(tmp_path: Path, datagrams) -> None:
    pcap = tmp_path / "mid360.pcap"
    with PcapWriter(str(pcap)) as w:
        for recv, sport, dport, payload in datagrams:
            w.write_udp(recv, SENSOR, sport, HOST, dport, payload)
    trajs = []
    for k in range(2):
        s = replay_file(pcap, _cfg(), tmp_path / f"out{k}", log_setup=False)
        folder = _session(s)
        trajs.append((folder / "trajectory.tum").read_bytes())
    assert trajs[0] == trajs[1]
    st, P = read_tum3d(folder / "trajectory.tum")
    # The walk: 0.4 m/s for SECONDS - STILL s; the odometry's path length is about that (drift-free
    # enough over 2 s that a loose bound holds on the twin's noise).
    path = float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())
    assert 0.4 * (SECONDS - STILL) * 0.6 < path < 0.4 * (SECONDS - STILL) * 1.5, path


def test_recording_replays_and_publishes_the_pose(tmp_path: Path, datagrams) -> None:
    rec = tmp_path / "walk.scoutrec"
    with RecordingWriter(rec, {"config": CONFIG}, fsync=False) as w:
        for recv, sport, _dport, payload in datagrams:
            w.add(RawInput(recv=recv, device="mid360", data=payload, source=f"{SENSOR}:{sport}"))
    folder = _session(replay_file(rec, None, tmp_path / "out", log_setup=False))

    # The same input through replay_through_app, with a subscriber on the pose topic.
    got: List[Odometry] = []
    records, _ = recording_records(rec)
    run_cfg = prepare_config(_cfg(), tmp_path / "out2", tmp_path)
    s = loopmod.run(replay_through_app(run_cfg, records, on_app=lambda app: tap_topic(app, TOPIC, got, "test")),
                    "asyncio")
    assert s["lio"]["frames"] == len(got) > 0
    st, P = read_tum3d(folder / "trajectory.tum")
    assert len(got) == len(st)
    last = got[-1]
    assert last.frame_id == "odom" and last.child_frame_id == "base_link"
    assert last.stamp == pytest.approx(st[-1])
    assert np.allclose(last.position, P[-1, :3, 3], atol=1e-6)
    assert last.covariance.shape == (6, 6) and np.all(np.diag(last.covariance) > 0)
    assert np.all(np.isfinite(last.linear_velocity)) and abs(last.angular_velocity[2]) > 0.2
    q = np.asarray(last.orientation)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-9
    assert [m.stamp for m in got] == sorted(m.stamp for m in got)


def test_process_worker_gives_the_thread_workers_trajectory(tmp_path: Path, datagrams) -> None:
    """``[lio] worker = "process"`` (no interpreter lock shared with the loop): the same frames, the
    same arithmetic, so the same trajectory as the thread worker, and the session saved by the child."""
    pcap = tmp_path / "mid360.pcap"
    with PcapWriter(str(pcap)) as w:
        for recv, sport, dport, payload in datagrams:
            w.write_udp(recv, SENSOR, sport, HOST, dport, payload)
    out = {}
    for worker in ("thread", "process"):
        folder = _session(replay_file(pcap, _cfg(worker), tmp_path / worker, log_setup=False))
        out[worker] = (folder / "trajectory.tum").read_bytes()
    assert out["thread"] == out["process"]
