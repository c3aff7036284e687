"""Point clouds from ROS bags: a PointCloud2 + Imu bag from the Mid-360 twin replays through the App
onto ``cloud`` / ``imu.livox`` (extrinsic from /tf_static); the numpy views agree with rosbags'
generic deserialiser for PointCloud2 and Livox CustomMsg (ROS 1 and CDR); the decode speed is printed."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, List, Tuple

import msgspec
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.typesys import get_types_from_msg  # noqa: E402

from drivers import livox as lx  # noqa: E402
from drivers.formats import rosbag as rb  # noqa: E402
from runtime import bagsource  # noqa: E402
from runtime import replay_live as rl  # noqa: E402
from runtime.cli import main as cli_main  # noqa: E402
from runtime.commands.demo import tap_topic  # noqa: E402
from runtime.emulators.livox.geometry import PACKET_PERIOD_NS  # noqa: E402
from runtime.emulators.livox.packets import PacketSource  # noqa: E402
from runtime.emulators.livox.state import EmulatorOptions  # noqa: E402
from runtime.messages import ImuSample, PointCloud  # noqa: E402
from runtime.settings.sections import ScoutConfig  # noqa: E402
from tests.conftest import run_async  # noqa: E402
from tests.test_rosbag_replay import _time, tf_static, typestore, write_bag  # noqa: E402

MOUNT = (0.1, 0.0, 0.2)
CUSTOM_POINT = "uint32 offset_time\nfloat32 x\nfloat32 y\nfloat32 z\nuint8 reflectivity\nuint8 tag\nuint8 line\n"
CUSTOM_MSG = ("std_msgs/Header header\nuint64 timebase\nuint32 point_num\nuint8 lidar_id\nuint8[3] rsvd\n"
              "livox_ros_driver2/CustomPoint[] points\n")


def twin_messages() -> Tuple[List[PointCloud], List[ImuSample]]:
    """About 0.5 s of the twin's packets through the real Livox codec."""
    from runtime.sim.world import World

    class Still:
        def pose_at(self, t: float) -> Tuple[float, float, float]:
            return (8.25, 9.3, 0.3)

    src = PacketSource(EmulatorOptions(range_noise=0.0), World.default(), Still())
    dec = lx.LivoxDecoder("mid360", clock_warmup=1)
    pts = src.point_packets(0.0, 1100, 1, 0)
    t = 1000.0
    out: List[Any] = []
    for i, p in enumerate(pts):
        t += PACKET_PERIOD_NS * 1e-9
        out += dec.feed(p, t)
        if i % 10 == 0:
            out += dec.feed(src.imu_packet(i * PACKET_PERIOD_NS * 1e-9), t)
    out += dec.flush(t)
    return [m for m in out if isinstance(m, PointCloud)], [m for m in out if isinstance(m, ImuSample)]


def to_ros(ts: Any, clouds: List[PointCloud], imus: List[ImuSample], ros1: bool) -> List[Tuple[str, str, int, Any]]:
    """livox_ros_driver2's PointCloud2 layout (x y z intensity tag line timestamp, 26 bytes) and Imu."""
    T = ts.types
    H = T["std_msgs/msg/Header"]

    def hdr(t: float, frame: str) -> Any:
        return H(seq=0, stamp=_time(ts, t, ros1), frame_id=frame) if ros1 else H(stamp=_time(ts, t, ros1), frame_id=frame)

    F = T["sensor_msgs/msg/PointField"]
    fields = [F(name="x", offset=0, datatype=7, count=1), F(name="y", offset=4, datatype=7, count=1),
              F(name="z", offset=8, datatype=7, count=1), F(name="intensity", offset=12, datatype=7, count=1),
              F(name="tag", offset=16, datatype=2, count=1), F(name="line", offset=17, datatype=2, count=1),
              F(name="timestamp", offset=18, datatype=8, count=1)]
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"],
                   "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 26})
    out = []
    for c in clouds:
        a = np.zeros(c.xyz.shape[0], dtype=dt)
        a["x"], a["y"], a["z"] = c.xyz[:, 0], c.xyz[:, 1], c.xyz[:, 2]
        a["intensity"], a["tag"] = c.reflectivity, c.tag
        a["timestamp"] = (c.stamp + c.time_offsets.astype(np.float64)) * 1e9
        m = T["sensor_msgs/msg/PointCloud2"](
            header=hdr(c.stamp, "livox_frame"), height=1, width=a.shape[0], fields=fields, is_bigendian=False,
            point_step=26, row_step=26 * a.shape[0], data=a.view(np.uint8), is_dense=True)
        out.append(("/livox/lidar", "sensor_msgs/msg/PointCloud2", int(c.recv * 1e9), m))
    V = T["geometry_msgs/msg/Vector3"]
    for s in imus:
        m = T["sensor_msgs/msg/Imu"](
            header=hdr(s.stamp, "livox_frame"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8),
            angular_velocity=V(x=s.gyro[0], y=s.gyro[1], z=s.gyro[2]), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(x=s.accel[0], y=s.accel[1], z=s.accel[2]), linear_acceleration_covariance=np.zeros(9))
        out.append(("/livox/imu", "sensor_msgs/msg/Imu", int(s.recv * 1e9), m))
    out.sort(key=lambda r: r[2])
    t0 = out[0][2]
    tf = tf_static(ts, "base_link", "livox_frame", MOUNT, 0.0, t0 * 1e-9, ros1)
    return [("/tf_static", "tf2_msgs/msg/TFMessage", t0, tf)] + out


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_pointcloud2_imu_bag_replays_to_cloud_topics(kind: str, tmp_path: Path, capsys: Any) -> None:
    clouds, imus = twin_messages()
    assert len(clouds) >= 3 and len(imus) >= 50
    ros1 = kind == "ros1"
    ts = typestore(ros1)
    bag_path = write_bag(tmp_path / ("m.bag" if ros1 else "m"), kind, to_ros(ts, clouds, imus, ros1), ts)
    bag = bagsource.BagInput(bag_path, ScoutConfig().rosbag)
    assert bag.mode == "3d"
    got_c: List[PointCloud] = []
    got_i: List[ImuSample] = []

    def tap(app: Any) -> None:
        tap_topic(app, "cloud", got_c, name="t-cloud")
        tap_topic(app, "imu.livox", got_i, name="t-imu")

    cfg = rl.prepare_config(ScoutConfig(), tmp_path / "out", tmp_path)
    summary = run_async(rl.replay_through_app(cfg, bag.records(), on_app=tap,
                                              extra_feeders={bagsource.DEVICE: lambda app: bag.feeder(app.bus.publish)}))
    assert not summary["problems"]
    assert len(got_c) == len(clouds) and len(got_i) == len(imus)
    for a, b in zip(clouds, got_c):
        keep = np.any(a.xyz != 0, axis=1)
        assert b.frame_id == "base_link" and abs(a.stamp - b.stamp) < 1e-6
        np.testing.assert_allclose(b.xyz, a.xyz[keep] + np.array(MOUNT, dtype=np.float32), atol=1e-5)
        np.testing.assert_array_equal(b.reflectivity, a.reflectivity[keep])
        np.testing.assert_allclose(b.time_offsets, a.time_offsets[keep], atol=2e-6)
    np.testing.assert_allclose([s.gyro for s in got_i], [s.gyro for s in imus], atol=1e-12)
    # the CLI runs the same path and reports the counts
    assert cli_main(["replay", str(bag_path), "--out", str(tmp_path / "cli")]) == 0
    err = capsys.readouterr().err
    assert f"{len(clouds)} clouds" in err and f"{len(imus)} IMU samples" in err


def _custom_types(ts: Any, pkg: str) -> None:
    ts.register(get_types_from_msg(CUSTOM_POINT, f"{pkg}/msg/CustomPoint"))
    ts.register(get_types_from_msg(CUSTOM_MSG.replace("livox_ros_driver2", pkg), f"{pkg}/msg/CustomMsg"))


@pytest.mark.parametrize("ros1", [True, False])
@pytest.mark.parametrize("pkg", ["livox_ros_driver2", "livox_ros_driver"])
def test_custommsg_view_matches_rosbags(ros1: bool, pkg: str) -> None:
    ts = typestore(ros1)
    _custom_types(ts, pkg)
    T = ts.types
    n = 20000
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    P = T[f"{pkg}/msg/CustomPoint"]
    points = [P(offset_time=int(i * 5000), x=float(xyz[i, 0]), y=float(xyz[i, 1]), z=float(xyz[i, 2]),
                reflectivity=i % 256, tag=(i * 7) % 256, line=i % 4) for i in range(n)]
    H = T["std_msgs/msg/Header"]
    stamp = _time(ts, 1765000000.25, ros1)
    hdr = H(seq=3, stamp=stamp, frame_id="livox_frame") if ros1 else H(stamp=stamp, frame_id="livox_frame")
    msg = T[f"{pkg}/msg/CustomMsg"](header=hdr, timebase=1765000000250000000, point_num=n, lidar_id=0,
                                    rsvd=np.zeros(3, dtype=np.uint8), points=points)
    typ = f"{pkg}/msg/CustomMsg"
    raw = (ts.serialize_ros1 if ros1 else ts.serialize_cdr)(msg, typ)
    t0 = time.perf_counter()
    ref = (ts.deserialize_ros1 if ros1 else ts.deserialize_cdr)(raw, typ)
    t_generic = time.perf_counter() - t0
    t0 = time.perf_counter()
    reps = 20
    for _ in range(reps):
        v = rb.custommsg_view(raw, ros1)
    t_view = (time.perf_counter() - t0) / reps
    np.testing.assert_array_equal(v.xyz, xyz)
    assert v.frame_id == "livox_frame" and abs(v.stamp - 1765000000.25) < 1e-6
    assert [p.reflectivity for p in ref.points[:50]] == v.reflectivity[:50].tolist()
    np.testing.assert_allclose(v.time_offsets, np.arange(n) * 5e-6, atol=1e-6)
    print(f"\nCustomMsg {n} points ({'ROS 1' if ros1 else 'CDR'}): rosbags generic {t_generic * 1e3:.1f} ms, "
          f"view {t_view * 1e3:.3f} ms")


def test_decode_speed(tmp_path: Path) -> None:
    """Messages/s and points/s of the bag path on one core (read + decode + to PointCloud): printed."""
    clouds, imus = twin_messages()
    ts = typestore(False)
    msgs = to_ros(ts, clouds * 10, imus * 10, False)
    msgs = [(t, ty, i, m) for i, (t, ty, _ns, m) in enumerate(msgs)]  # unique, increasing record times
    bag = bagsource.BagInput(write_bag(tmp_path / "speed", "mcap", msgs, ts), ScoutConfig().rosbag)
    out: List[Any] = []
    feed = bag.feeder(lambda topic, m: out.append(m))
    t0 = time.process_time()
    for _dev, raw, recv, topic in bag.records():
        feed(raw, recv, topic)
    dt = time.process_time() - t0
    c = bag.counters
    assert c["clouds"] == 10 * len(clouds) and c["decode_errors"] == 0
    print(f"\nbag decode (mcap, PointCloud2 + Imu): {c['messages'] / dt:.0f} messages/s, "
          f"{c['points'] / dt / 1e6:.2f} M points/s ({c['messages']} messages, {c['points']} points, {dt:.3f} s CPU)")


def test_pointcloud2_imu_bag_replays_through_the_3d_odometry(tmp_path: Path) -> None:
    """Issue 18: a Mid-360 bag (PointCloud2 + Imu) replayed with ``[lio]`` on goes through the 3D
    odometry and leaves its session (cloud.pcd, a 3D trajectory.tum, the height-band map)."""
    clouds, imus = twin_messages()
    ts = typestore(False)
    bag_path = write_bag(tmp_path / "m", "mcap", to_ros(ts, clouds, imus, False), ts)
    bag = bagsource.BagInput(bag_path, ScoutConfig().rosbag)
    # the twin clip is 0.5 s: 50 still IMU samples (0.25 s at 200 Hz) for the bias and the level start
    cfg = msgspec.convert({"lio": {"enabled": True, "still_samples": 50}}, ScoutConfig)
    run_cfg = rl.prepare_config(cfg, tmp_path / "out", tmp_path)
    summary = run_async(rl.replay_through_app(run_cfg, bag.records(),
                                              extra_feeders={bagsource.DEVICE: lambda app: bag.feeder(app.bus.publish)}))
    assert not summary["problems"], summary["problems"]
    lio = summary.get("lio") or {}
    folder = Path(lio.get("session") or "")
    assert lio.get("session") and folder.is_dir(), lio
    for name in ("cloud.pcd", "trajectory.tum", "map.pgm", "map.yaml"):
        assert (folder / name).is_file(), name
    rows = np.loadtxt(folder / "trajectory.tum", ndmin=2)
    # one 3D pose per registered frame; the first frames go by while the still IMU samples gather
    assert rows.shape[1] == 8 and rows.shape[0] == lio["frames"] >= 3, (rows.shape, lio)
