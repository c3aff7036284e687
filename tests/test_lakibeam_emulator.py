"""The Lakibeam1 twin over real loopback UDP into the real transport and codec: round trips against
the ray-cast world, pacing, faults, REST control, two sensors side by side."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest

from drivers import lakibeam as lk
from drivers.lakibeam_http import LakibeamHttp
from drivers.udp_link import UdpLink
from runtime.emulators.lakibeam import Faults, LakibeamEmulator, LakibeamHttpFake, StaticPose
from runtime.messages import LaserScan
from runtime.sim.world import RoutePose, World
from tests.conftest import eventually, quiet, run_async

WORLD = World.default()


class Rx:
    """A UdpLink + ScanAssembler pair, like the device wires them."""

    def __init__(self, source_ip: str, **params: Any) -> None:
        self.asm = lk.ScanAssembler(lk.AssemblerParams(**params))
        self.scans: List[LaserScan] = []
        self.link = UdpLink("127.0.0.1", 0, self._cb, source_ip=source_ip, try_force_rcvbuf=False)

    def _cb(self, d: bytes, addr: Any, recv: float) -> None:
        self.scans += self.asm.feed(d, recv)

    async def open(self) -> "Rx":
        await self.link.open()
        return self

    @property
    def port(self) -> int:
        return int(self.link.local_address[1])


async def _drained(rx: Rx) -> None:
    """After the senders stopped: wait until the receiver has read everything the kernel holds."""
    await quiet(lambda: rx.link.datagrams + rx.link.foreign)


async def _run(rx: Rx, emu: LakibeamEmulator, seconds: float) -> Dict[str, int]:
    await emu.start()
    await asyncio.sleep(seconds)
    await emu.stop()
    await _drained(rx)
    st = rx.link.stats()
    rx.link.close()
    return st


@pytest.mark.parametrize("freq,res", [(30, 0.1), (10, 0.25)])
def test_round_trip_matches_the_ray_cast_world(freq: int, res: float) -> None:
    """Static pose: every decoded beam equals the world's range at its base_link angle, within noise."""
    pose = (8.25, 9.3, 0.4)
    mount = lk.Mounting(x=0.1, y=-0.05, yaw=0.2)
    noise = 0.01

    async def main() -> None:
        rx = await Rx("127.0.0.31", resolution=res, frequency=freq, mounting=mount).open()
        emu = LakibeamEmulator(
            WORLD, StaticPose(*pose), ("127.0.0.1", rx.port), bind=("127.0.0.31", 0), frequency=freq,
            resolution=res, mounting=mount, noise=noise, timestamp_start=2**32 - 200_000,
        )
        await _run(rx, emu, 0.75 if freq == 30 else 0.85)
        st = rx.asm.counters()
        assert len(rx.scans) >= 4 and st["rejected_missing"] == st["rejected_reordered"] == 0
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        origin = (pose[0] + c * mount.x - s_ * mount.y, pose[1] + s_ * mount.x + c * mount.y)
        for scan in rx.scans:
            assert scan.ranges.shape == (int(round(360 / res)),) and scan.origin == (mount.x, mount.y)
            truth = WORLD.raycast(origin, scan.angles() + pose[2], 40.0, z=0.3)
            seen = np.isfinite(scan.ranges)
            # the 270° window: device azimuth 45..315 = sensor angles -135..135 deg around the front
            assert 0.74 < seen.mean() <= 0.752
            # the blind window is sent as distance 0: unmeasured (NaN), never a no-return (+inf)
            assert np.isnan(scan.ranges[~seen]).all()
            err = scan.ranges[seen] - truth[seen]
            assert np.abs(err).max() < 5 * noise + 0.001
            assert abs(err.std() - noise) < 0.2 * noise and abs(err.mean()) < 0.002

    run_async(main())


def test_round_trip_while_moving_matches_the_turn_it_was_cast_in() -> None:
    """Moving pose: each decoded scan equals the twin's own ground truth of one turn (incl. rotation
    during the turn), and beam times span one revolution."""
    route = RoutePose.for_world(WORLD, speed=1.0, yaw_rate=2.0)

    async def main() -> None:
        rx = await Rx("127.0.0.32", resolution=0.25, frequency=20).open()
        emu = LakibeamEmulator(
            WORLD, route, ("127.0.0.1", rx.port), bind=("127.0.0.32", 0), frequency=20, resolution=0.25,
            noise=0.002, keep_truth=64,
        )
        await _run(rx, emu, 0.8)
        assert len(rx.scans) >= 10
        truths = list(emu.truth.values())
        for scan in rx.scans:
            # output beam j is device bin perm[j]: compare in device order
            dev = np.full(scan.ranges.shape, np.inf, dtype=np.float64)
            dev[rx.asm.perm] = scan.ranges
            errs = []
            for t in truths:
                both = np.isfinite(dev) & np.isfinite(t)
                if both.sum() > 0.7 * np.isfinite(t).sum() and np.isfinite(t).sum() > 0:
                    errs.append(np.abs(dev[both] - t[both]).max())
            assert errs and min(errs) < 0.015
            assert 0 <= scan.time_offsets.min() and scan.time_offsets.max() == pytest.approx(1 / 20, rel=0.01)

    run_async(main())


def test_pacing_is_the_real_packet_rate() -> None:
    async def main() -> None:
        rx = await Rx("127.0.0.33", resolution=0.1, frequency=30).open()
        emu = LakibeamEmulator(WORLD, StaticPose(8.25, 9.3), ("127.0.0.1", rx.port), bind=("127.0.0.33", 0), frequency=30, resolution=0.1)
        t0 = time.monotonic()
        await emu.start()
        await asyncio.sleep(1.0)
        await emu.stop()
        elapsed = time.monotonic() - t0
        st = emu.stats()
        sent = st["sent"]
        assert emu.packet_rate == pytest.approx(562.5)
        # never faster than the device
        assert sent <= 562.5 * elapsed + 2
        # the timeline the twin followed covers the time it ran, and every packet due on it was sent
        # unless the twin fell more than max_backlog behind (a very busy machine) and said so
        due = (emu._next_point - emu._stream_p0) // lk.POINTS_PER_PACKET
        assert due >= 562.5 * 1.0 - 2
        assert sent == due or st.get("skipped_behind", 0) > 0, st
        await _drained(rx)
        assert rx.asm.counters()["packets"] == sent
        rx.link.close()

    run_async(main())


def test_timestamps_follow_the_device_model() -> None:
    emu = LakibeamEmulator(WORLD, StaticPose(8.25, 9.3), ("127.0.0.1", 9), frequency=25, resolution=0.25, timestamp_start=2**32 - 10_000)
    emu.reset_timeline(3.0)
    pk = [lk.decode_packet(emu.packet(p * 192)) for p in range(6)]
    ts = np.array([p.timestamp for p in pk], dtype=np.int64)
    assert ts[0] == 2**32 - 10_000
    d = (np.diff(ts) % 2**32) * 1.0
    np.testing.assert_allclose(d, 192 / (25 * 1440) * 1e6, atol=1.0)  # u32 wrap in between
    assert [p.ref_azimuth for p in pk] == [(192 * 25 * i) % 36000 for i in range(6)]


def test_faults_are_injected_and_each_one_is_counted() -> None:
    async def main() -> None:
        rx = await Rx("127.0.0.34", resolution=0.25, frequency=30).open()
        faults = Faults(loss=0.04, reorder=0.04, duplicate=0.04, truncate=0.04, foreign=0.04, corrupt=0.04)
        emu = LakibeamEmulator(
            WORLD, StaticPose(8.25, 9.3), ("127.0.0.1", rx.port), bind=("127.0.0.34", 0), frequency=30,
            resolution=0.25, faults=faults, foreign_ip="127.0.0.99", seed=5,
        )
        link = await _run(rx, emu, 1.5)
        e = emu.stats()
        a = rx.asm.counters()
        for k in ("lost", "reordered", "duplicated", "truncated", "foreign", "corrupted"):
            assert e.get(k, 0) > 0, k
        assert link["foreign"] == e["foreign"]  # every packet from 127.0.0.99 was ignored
        assert link["datagrams"] == e["sent"] and link["kernel_drops"] == 0
        assert a["packets"] == e["sent"]
        assert a["bad_length"] >= e["truncated"] - 1  # a cut packet of a duplicate pair counts once per copy
        assert a["duplicates"] >= 1 and a["reordered"] + a["late"] >= 1
        assert a["missing_points"] > 0
        assert a["scans"] >= 1
        from tests.test_lakibeam_codec import _accounted

        assert _accounted(a) == a["packets"]

    run_async(main())


def test_two_sensors_on_different_ports_at_once() -> None:
    async def main() -> None:
        rx1 = await Rx("127.0.0.41", resolution=0.25, frequency=25).open()
        rx2 = await Rx("127.0.0.42", resolution=0.1, frequency=20, mounting=lk.Mounting(yaw=math.pi)).open()
        e1 = LakibeamEmulator(WORLD, StaticPose(3.0, 5.0), ("127.0.0.1", rx1.port), bind=("127.0.0.41", 0), frequency=25, resolution=0.25)
        e2 = LakibeamEmulator(
            WORLD, StaticPose(25.0, 15.0), ("127.0.0.1", rx2.port), bind=("127.0.0.42", 0), frequency=20,
            resolution=0.1, mounting=lk.Mounting(yaw=math.pi),
        )
        # a third sensor mis-set to the first one's port: its packets are foreign there
        e3 = LakibeamEmulator(WORLD, StaticPose(15.0, 9.0), ("127.0.0.1", rx1.port), bind=("127.0.0.43", 0))
        for e in (e1, e2, e3):
            await e.start()
        # 10 and 8 turns: 0.8 s on an idle machine
        await eventually(lambda: len(rx1.scans) >= 10 and len(rx2.scans) >= 8, timeout=20.0)
        for e in (e1, e2, e3):
            await e.stop()
        await _drained(rx1)
        await _drained(rx2)
        assert len(rx1.scans) >= 10 and len(rx2.scans) >= 8
        assert rx1.scans[0].ranges.shape == (1440,) and rx2.scans[0].ranges.shape == (3600,)
        assert rx1.link.foreign == e3.stats()["sent"] > 0 and rx2.link.foreign == 0
        assert rx1.asm.counters()["packets"] == e1.stats()["sent"] and rx2.asm.counters()["packets"] == e2.stats()["sent"]
        # each sees its own room: sensor 1 in room A (closed), sensor 2 in room E
        assert np.nanmax(np.where(np.isfinite(rx1.scans[-1].ranges), rx1.scans[-1].ranges, np.nan)) < 12
        for rx in (rx1, rx2):
            rx.link.close()

    run_async(main())


def test_rest_fake_drives_the_running_twin() -> None:
    async def main() -> None:
        rx = await Rx("127.0.0.35", resolution=0.25, frequency=25).open()
        emu = LakibeamEmulator(WORLD, StaticPose(8.25, 9.3), ("127.0.0.1", rx.port), bind=("127.0.0.35", 0), frequency=25, resolution=0.25)
        fake = LakibeamHttpFake("127.0.0.35", 0, emulator=emu, loop=asyncio.get_running_loop()).start()
        client = LakibeamHttp(*fake.address, timeout=2.0)
        loop = asyncio.get_running_loop()
        await emu.start()

        def hz_near(f: float, rel: float) -> bool:
            hz = rx.asm.measured_hz
            return hz is not None and abs(hz - f) <= rel * f

        def half_window() -> bool:  # 180° of 360° in the newest scan
            return bool(rx.scans) and abs(np.isfinite(rx.scans[-1].ranges).mean() - 0.5) < 0.01

        assert await eventually(lambda: hz_near(25.0, 1e-3)), rx.asm.measured_hz
        await loop.run_in_executor(None, client.set_scanfreq, 10)
        assert await eventually(lambda: emu.frequency == 10 and hz_near(10.0, 1e-2)), rx.asm.measured_hz
        await loop.run_in_executor(None, client.set_laser, False)
        n = await quiet(lambda: emu.stats()["sent"])
        await asyncio.sleep(0.3)
        assert emu.stats()["sent"] == n  # laser off: the stream stops
        await loop.run_in_executor(None, client.set_laser, True)
        assert await eventually(lambda: emu.stats()["sent"] > n)
        await loop.run_in_executor(None, client.set_scan_range, 90, 270)
        assert await eventually(half_window), np.isfinite(rx.scans[-1].ranges).mean()
        await emu.stop()
        fake.close()
        rx.link.close()
        ov = fake.state
        assert ov["scanfreq"] == 10 and ov["scan_range"] == {"start": 90, "stop": 270}

    run_async(main())
