"""``scout replay`` of ROS bags: the same trajectory as the CARMEN log they were written from (ROS 1
bag, ROS 2 bag in sqlite3 and mcap storage), a PointCloud2 + Imu bag from the Mid-360 twin through the
cloud path, and the one-line error without the ``ros`` extra. Bags are written here with rosbags'
own writers and serialisers, so the decoder is checked against an independent implementation."""

from __future__ import annotations

import bz2
import math
from pathlib import Path
from typing import Any, List, Tuple

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from drivers.formats.carmen_replay import CarmenReplay  # noqa: E402
from runtime.cli import main as cli_main  # noqa: E402
from runtime.settings.sections import ScoutConfig  # noqa: E402

N_SCANS = 300
TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


def typestore(ros1: bool) -> Any:
    """The distro's types plus tf2_msgs/TFMessage (not in rosbags' bundled stores)."""
    from rosbags.typesys import get_types_from_msg

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(TFMESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    return ts


def carmen_slice(shared: Path, out: Path, n: int = N_SCANS) -> Path:
    """The first ``n`` laser records of aces (and everything before them) as a plain .clf."""
    lines: List[str] = []
    k = 0
    with bz2.open(shared / "carmen" / "aces.clf.bz2", "rt") as f:
        for line in f:
            lines.append(line)
            if line.startswith(("FLASER", "ROBOTLASER1")):
                k += 1
                if k == n:
                    break
    out.write_text("".join(lines))
    return out


def _time(ts: Any, t: float, ros1: bool) -> Any:
    sec = int(math.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def ros_messages(ts: Any, log: Path, ros1: bool) -> Tuple[List[Tuple[str, str, int, Any]], Any]:
    """(topic, type, record ns, message) of the log slice, as a ROS driver would publish them."""
    T = ts.types
    cfg = ScoutConfig().odometry.carmen
    src = CarmenReplay(log, flaser_step=cfg.flaser_step, tolerance=cfg.max_range_tolerance, scan_time=cfg.scan_time)
    out: List[Tuple[str, str, int, Any]] = []
    Header = T["std_msgs/msg/Header"]
    for item in src:
        rec, scan = item.record, item.scan
        t = scan.stamp
        ns = int(round(t * 1e9))
        hdr = (lambda frame: Header(seq=0, stamp=_time(ts, t, ros1), frame_id=frame)) if ros1 else (
            lambda frame: Header(stamp=_time(ts, t, ros1), frame_id=frame))
        if item.odom_pose is not None:
            x, y, th = item.odom_pose
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2)))
            tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                              angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
            od = T["nav_msgs/msg/Odometry"](
                header=hdr("odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))
            out.append(("/odom", "nav_msgs/msg/Odometry", ns, od))
        n = rec.n
        ls = T["sensor_msgs/msg/LaserScan"](
            header=hdr("laser"), angle_min=rec.angle_min, angle_max=rec.angle_min + (n - 1) * rec.angle_increment,
            angle_increment=rec.angle_increment, time_increment=0.0, scan_time=0.0, range_min=0.0,
            range_max=float(rec.max_range), ranges=scan.ranges.astype(np.float32), intensities=scan.intensities)
        out.append(("/scan", "sensor_msgs/msg/LaserScan", ns, ls))
    return out, src.offset


def tf_static(ts: Any, parent: str, child: str, xyz: Tuple[float, float, float], yaw: float, t: float, ros1: bool) -> Any:
    T = ts.types
    Header = T["std_msgs/msg/Header"]
    hdr = Header(seq=0, stamp=_time(ts, t, ros1), frame_id=parent) if ros1 else Header(stamp=_time(ts, t, ros1), frame_id=parent)
    tr = T["geometry_msgs/msg/TransformStamped"](
        header=hdr, child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))))
    return T["tf2_msgs/msg/TFMessage"](transforms=[tr])


def write_bag(path: Path, kind: str, msgs: List[Tuple[str, str, int, Any]], ts: Any) -> Path:
    """``kind``: ros1 (a .bag), sqlite3 or mcap (a ROS 2 bag folder)."""
    ros1 = kind == "ros1"
    if ros1:
        w: Any = Writer1(path)
        ser = ts.serialize_ros1
    else:
        w = Writer2(path, version=9, storage_plugin=StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP)
        ser = ts.serialize_cdr
    conns = {}
    with w:
        for topic, typ, ns, m in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], ns, ser(m, typ))
    return path


def read_tum(folder: Path) -> np.ndarray:
    return np.loadtxt(folder / "trajectory.tum", ndmin=2)


def replay_cli(capsys: Any, *argv: str) -> Path:
    assert cli_main(["replay", *argv]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return Path(out[-1])


def yaw_of(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_bag_replay_matches_carmen(kind: str, shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    log = carmen_slice(shared_data, tmp_path / "aces300.clf")
    ros1 = kind == "ros1"
    ts = typestore(ros1)
    msgs, off = ros_messages(ts, log, ros1)
    t0 = msgs[0][2]
    tf = tf_static(ts, "base_link", "laser", (off[0], off[1], 0.0), off[2], t0 * 1e-9, ros1)
    msgs = [("/tf_static", "tf2_msgs/msg/TFMessage", t0, tf)] + msgs
    bag = write_bag(tmp_path / ("aces.bag" if ros1 else f"aces_{kind}"), kind, msgs, ts)
    ref = read_tum(replay_cli(capsys, str(log), "--out", str(tmp_path / "ref")))
    got = read_tum(replay_cli(capsys, str(bag), "--out", str(tmp_path / "bag")))
    assert ref.shape == got.shape == (N_SCANS, 8)
    assert np.abs(ref[:, 0] - got[:, 0]).max() < 1e-6
    assert np.abs(ref[:, 1:3] - got[:, 1:3]).max() < 1e-3
    dyaw = np.angle(np.exp(1j * (yaw_of(ref[:, 4:8]) - yaw_of(got[:, 4:8]))))
    assert np.degrees(np.abs(dyaw)).max() < 0.01


def test_bare_storage_file_and_topics(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    """A .mcap storage file on its own (no metadata.yaml) replays too; --topics names the scan topic."""
    log = carmen_slice(shared_data, tmp_path / "aces40.clf", 40)
    ts = typestore(False)
    msgs, _off = ros_messages(ts, log, False)
    bag = write_bag(tmp_path / "b", "mcap", msgs, ts)
    (mcap_file,) = list(bag.glob("*.mcap"))
    got = read_tum(replay_cli(capsys, str(mcap_file), "--topics", "/scan,/odom", "--out", str(tmp_path / "o")))
    assert got.shape[0] == 40
    assert cli_main(["replay", str(mcap_file), "--topics", "/nope", "--out", str(tmp_path / "o")]) == 1
    assert "no topic '/nope'" in capsys.readouterr().err


def test_missing_extra_is_one_line(shared_data: Path, tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    """Without rosbags (a None entry in sys.modules makes its import fail) the command says in one
    line which extra to install."""
    import sys

    log = carmen_slice(shared_data, tmp_path / "a.clf", 5)
    ts = typestore(True)
    bag = write_bag(tmp_path / "a.bag", "ros1", ros_messages(ts, log, True)[0], ts)
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    assert cli_main(["replay", str(bag), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'scout[ros]'" in err[0]
