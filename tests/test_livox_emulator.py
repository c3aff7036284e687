"""The Mid-360 twin: 3D ray casting against the 2D world, scan pattern and FOV, byte-exact packets,
round trip through the codec, and its control protocol over loopback UDP (ACK timeout and retry,
rejections with readable return codes, discovery, inquire)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from drivers import livox as wire
from drivers import livox_control as lc
from runtime.emulators.livox.emulator import LivoxEmulator
from runtime.emulators.livox.geometry import Caster3D, ScanPattern
from runtime.emulators.livox.packets import PacketSource
from runtime.emulators.livox.state import EmulatorOptions, Faults
from runtime.messages import PointCloud
from runtime.sim.world import World
from tests.conftest import run_async


class StaticPose:
    """Pose source: standing still at (x, y, yaw)."""

    def __init__(self, x: float, y: float, yaw: float) -> None:
        self.p = (x, y, yaw)

    def pose_at(self, t: float):
        return self.p


def box_world(height: float = 2.5) -> World:
    """A 10 m x 6 m room with a 0.5 m-high crate at x 6..7, y 2..3."""
    walls = [[0, 0, 10, 0], [10, 0, 10, 6], [10, 6, 0, 6], [0, 6, 0, 0]]
    crate = [[6, 2, 7, 2], [7, 2, 7, 3], [7, 3, 6, 3], [6, 3, 6, 2]]
    return World(np.array(walls + crate, float), np.array([height] * 4 + [0.5] * 4))


# -- ray casting --------------------------------------------------------------------------------------


def test_caster_matches_2d_raycast_for_level_rays():
    world = World.default()
    caster = Caster3D.from_world(world)
    origin = np.array([8.25, 9.3, 1.0])
    ang = np.linspace(0, 2 * np.pi, 36000, endpoint=False)
    dirs = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])
    r, surf = caster.cast(np.tile(origin, (len(ang), 1)), dirs)
    ref = world.raycast(origin[:2], ang, z=1.0)  # walls taller than the 1 m plane
    assert np.all(np.isfinite(ref))
    close = np.abs(r - ref) < 1e-6
    assert close.mean() > 0.995
    # every return is a real intersection: a miss can only be a farther wall, never a phantom nearer one
    assert np.all(r >= ref - 1e-9)
    assert np.all(surf >= 0)


def test_caster_floor_ceiling_and_low_furniture():
    caster = Caster3D.from_world(box_world(2.5))
    o = np.array([[2.0, 2.5, 1.0]] * 4)
    e = np.radians([-30.0, 40.0, 0.0, -5.0])
    d = np.column_stack([np.cos(e), np.zeros(4), np.sin(e)])
    r, surf = caster.cast(o, d)
    assert r[0] == pytest.approx(1.0 / math.sin(math.radians(30)))  # floor at 2 m
    assert surf[0] == -2
    # 40° up: horizontal run to the ceiling (1.5 m up) = 1.79 m < 8 m to the far wall
    assert r[1] == pytest.approx(1.5 / math.sin(math.radians(40)))
    assert surf[1] == -3
    # level: passes over the 0.5 m crate (at x = 6) and hits the wall at x = 10
    assert r[2] == pytest.approx(8.0) and surf[2] == 1
    # 5° down: at x = 6 the ray is at 1 - 4 tan 5° = 0.65 m, over the crate; floor at 11.4 m -> wall first
    assert r[3] == pytest.approx(8.0 / math.cos(math.radians(5)))
    # from 0.3 m high, level, the crate's face at x = 6 is hit
    r2, s2 = caster.cast(np.array([[2.0, 2.5, 0.3]]), np.array([[1.0, 0.0, 0.0]]))
    assert r2[0] == pytest.approx(4.0) and s2[0] == 7  # crate segment [6,3]-[6,2]


def test_pattern_fov_and_non_repetition():
    n = np.arange(20_000 * 2, dtype=np.int64)  # two revolutions
    theta, phi = ScanPattern(False).angles(n)
    elev = 90.0 - theta / 100.0
    assert elev.min() >= -7.0 - 1e-9 and elev.max() <= 52.0 + 1e-9
    assert elev.min() < -6.5 and elev.max() > 51.5
    az = phi / 100.0
    hist, _ = np.histogram(az[:20_000], bins=36, range=(0, 360))
    assert hist.min() > 0.8 * hist.mean()  # one frame covers the full 360°
    first, second = np.stack([theta[:20_000], phi[:20_000]]), np.stack([theta[20_000:], phi[20_000:]])
    assert np.mean(np.all(first == second, axis=0)) < 0.05  # non-repetitive
    t_r, p_r = ScanPattern(True).angles(n)
    assert np.array_equal(t_r[:20_000], t_r[20_000:]) and np.array_equal(p_r[:20_000], p_r[20_000:])


# -- packets ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("data_type,length", [(1, 1380), (2, 804), (3, 996)])
def test_packets_are_byte_exact(data_type, length):
    src = PacketSource(EmulatorOptions(), box_world(), StaticPose(3.0, 3.0, 0.2))
    pk = src.point_packets(1.0, 5, data_type, 0)
    hs = [wire.parse_header(p) for p in pk]
    assert [len(p) for p in pk] == [length] * 5
    assert [h.udp_cnt for h in hs] == [0, 1, 2, 3, 4]
    assert {h.dot_num for h in hs} == {96} and {h.time_interval for h in hs} == {4750}
    assert {h.crc32 for h in hs} == {0} and {h.version for h in hs} == {0}
    ts = [h.timestamp for h in hs]
    assert np.all(np.diff(ts) == 480_000)
    assert ts[0] == int(round((25.0 + 1.0) * 1e9))  # boot_time 25 s + simulated 1 s
    imu = src.imu_packet(1.0)
    h = wire.parse_header(imu)
    assert len(imu) == 60 and h.data_type == 0 and h.dot_num == 1 and h.crc32 == wire.data_crc32(imu)
    p = wire.decode_packet(imu)
    np.testing.assert_allclose(p.accel, (0, 0, wire.STANDARD_GRAVITY), atol=0.05)  # at rest: +1 g up


def test_round_trip_decoded_points_match_the_ray_cast():
    opt = EmulatorOptions(range_noise=0.0, base_height=0.5)
    src = PacketSource(opt, World.default(), StaticPose(8.25, 9.3, 0.7))
    ranges, dirs = src.expected_ranges(0.0, 209)
    pk = src.point_packets(0.0, 209, 1, 0)
    dec = wire.LivoxDecoder()
    msgs = []
    for i, p in enumerate(pk):
        msgs += dec.feed(p, 10.0 + i * 0.00048)
    (cloud,) = [m for m in msgs + dec.flush() if isinstance(m, PointCloud)]
    keep = ranges > 0
    assert cloud.xyz.shape[0] == int(keep.sum()) > 19_000
    # truth is the type-3 depth (mm, +-0.5 mm); the type-1 axes are mm too (norm +-0.87 mm)
    np.testing.assert_allclose(np.linalg.norm(cloud.xyz, axis=1), ranges[keep], atol=1.4e-3)
    np.testing.assert_allclose(cloud.xyz / np.linalg.norm(cloud.xyz, axis=1)[:, None], dirs[keep], atol=2e-3)
    # the floor is 0.5 m below the sensor
    assert cloud.xyz[:, 2].min() == pytest.approx(-0.5, abs=2e-3)


def test_noise_and_imu_follow_the_pose_source():
    class Turning:
        def pose_at(self, t):
            return (5.0, 3.0, 0.5 * t)  # 0.5 rad/s on the spot

    src = PacketSource(EmulatorOptions(gyro_noise=0.0, accel_noise=0.0), box_world(), Turning())
    p = wire.decode_packet(src.imu_packet(2.0))
    np.testing.assert_allclose(p.gyro, (0, 0, 0.5), atol=1e-6)


def test_a_backlog_goes_out_over_several_steps_when_bursts_are_capped():
    """After a 1 s stall the twin owes ~2083 packets; capped steps send at most max_packets each (the
    loop runs between them) and together exactly what one uncapped step sends."""

    def twin():
        t = LivoxEmulator(EmulatorOptions(), StaticPose(3.0, 3.0, 0.0), world=box_world())
        sent = []
        t._emit = lambda kind, pkt, dest, delay: sent.append(kind)  # no sockets: count what leaves
        t.state.points_enabled = lambda now: True
        t.step(10.0, 10.0)  # first call: the packet grid starts here
        return t, sent

    whole, sent_whole = twin()
    whole.step(11.0, 11.0)
    n = sent_whole.count("point")
    assert 2000 < n <= 2084
    capped, sent = twin()
    per_step = []
    for _ in range(40):
        before = sent.count("point")
        capped.step(11.0, 11.0, max_packets=128)
        per_step.append(sent.count("point") - before)
    assert max(per_step) == 128 and sum(per_step) == n and per_step[-1] == 0
    assert capped.counters["backlog_skipped"] == whole.counters["backlog_skipped"] == 0


# -- control over loopback --------------------------------------------------------------------------------


async def _with_twin(opt: EmulatorOptions, body):
    twin = LivoxEmulator(opt, StaticPose(3.0, 3.0, 0.0), world=box_world())
    await twin.start()
    loop = asyncio.get_running_loop()
    got: asyncio.Queue = asyncio.Queue()

    class P(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            got.put_nowait((data, addr))

    tr, _ = await loop.create_datagram_endpoint(P, local_addr=("127.0.0.1", 0))
    ch = lc.ControlChannel(tr.sendto, twin.cmd_address, timeout=0.2, retries=2)

    async def pump():
        while True:
            data, addr = await got.get()
            ch.feed(data, addr)

    pumper = asyncio.ensure_future(pump())
    try:
        return await body(twin, ch, tr, got)
    finally:
        pumper.cancel()
        ch.close()
        tr.close()
        await twin.stop()


def test_ack_timeout_and_retry_against_the_twin():
    async def body(twin, ch, tr, got):
        await ch.write([(lc.KEY_PCL_DATA_TYPE, lc.u8(3))])  # first attempt ignored by the twin, retry answered
        assert ch.client.counters()["retries"] == 1 and ch.client.counters()["acks"] == 1
        assert twin.state.value(lc.KEY_PCL_DATA_TYPE) == 3
        assert twin.state.counters["ignored"] == 1
        return True

    assert run_async(_with_twin(EmulatorOptions(device_ip="127.0.0.61", discovery_port=0, faults=Faults(drop_requests=1)), body))


def test_ack_timeout_gives_up_after_retries():
    async def body(twin, ch, tr, got):
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(lc.ControlTimeout, match="no ACK after 3 attempt"):
            await ch.write([(lc.KEY_WORK_MODE, lc.u8(1))])
        assert loop.time() - t0 >= 0.6 - 0.05  # 3 attempts of 0.2 s
        assert twin.state.counters["requests"] == 3  # the retries really went out
        return True

    assert run_async(_with_twin(EmulatorOptions(device_ip="127.0.0.62", discovery_port=0, faults=Faults(mute_control=True)), body))


def test_rejections_name_the_key_and_code():
    async def body(twin, ch, tr, got):
        with pytest.raises(lc.ControlRejected) as e:
            await ch.write([(lc.KEY_IMU_DATA_EN, lc.u8(1)), (lc.KEY_PCL_DATA_TYPE, lc.u8(7))])
        assert e.value.ret_code == 0x03 and e.value.error_key == lc.KEY_PCL_DATA_TYPE
        assert "pcl_data_type (0x0000)" in str(e.value) and "value out of range" in str(e.value)
        with pytest.raises(lc.ControlRejected, match="read-only"):
            await ch.write([(lc.KEY_SN, b"x" * 16)])
        with pytest.raises(lc.ControlRejected, match="invalid parameter length"):
            await ch.write([(lc.KEY_POINT_HOST, b"\x01\x02")])
        assert twin.state.counters["writes"] == 0  # refused writes change nothing (atomic)
        info = await ch.inquire([lc.KEY_SN, lc.KEY_CUR_WORK_STATE, lc.KEY_POINT_HOST])
        text = lc.entries_text(info.items())
        assert text["sn"] == "47MDLEMU0000001" and text["cur_work_state"] == "normal"
        assert text["point_data_host_ipcfg"]["lidar_port"] == 56300
        return True

    assert run_async(_with_twin(EmulatorOptions(device_ip="127.0.0.63", discovery_port=0), body))


def test_discovery_and_host_config_redirect_the_stream():
    async def body(twin, ch, tr, got):
        loop = asyncio.get_running_loop()
        replies: asyncio.Queue = asyncio.Queue()

        class D(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                replies.put_nowait((data, addr))

        dtr, _ = await loop.create_datagram_endpoint(D, local_addr=("127.0.0.1", 0))
        try:
            found = await lc.discover(dtr.sendto, replies, twin.discovery_address, timeout=0.5)
        finally:
            dtr.close()
        assert [(f.ip, f.cmd_port, f.type_name) for f in found] == [("127.0.0.64", 56100, "Mid-360")]
        # point the data at our own socket, then data arrives there from the sensor's point port
        data_q: asyncio.Queue = asyncio.Queue()

        class R(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                data_q.put_nowait((data, addr))

        rtr, _ = await loop.create_datagram_endpoint(R, local_addr=("127.0.0.1", 0))
        port = rtr.get_extra_info("sockname")[1]
        try:
            await ch.write(lc.configure_entries("127.0.0.1", state_port=port, point_port=port, imu_port=port))
            seen = set()
            while len(seen) < 2:
                data, addr = await asyncio.wait_for(data_q.get(), 2.0)
                assert addr[0] == "127.0.0.64"
                seen.add((wire.parse_header(data).data_type == 0, addr[1]))
            assert seen == {(False, 56300), (True, 56400)}
            await ch.write([(lc.KEY_WORK_MODE, lc.u8(lc.WORK_MODE_STANDBY))])
            await asyncio.sleep(0.05)
            while not data_q.empty():
                data_q.get_nowait()
            await asyncio.sleep(0.1)
            kinds = set()
            while not data_q.empty():
                kinds.add(wire.parse_header(data_q.get_nowait()[0]).data_type)
            assert kinds <= {0}  # standby: IMU only, no points
        finally:
            rtr.close()
        return True

    assert run_async(_with_twin(EmulatorOptions(device_ip="127.0.0.64", discovery_port=56000), body))
