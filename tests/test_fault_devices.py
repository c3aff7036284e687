"""Device faults not covered elsewhere (the audit table is in docs/benchmarks.md):

* a WT61C that goes silent: the status turns ``stale`` within ``stale_after`` and back to ``connected``
  when it talks again, without a reopen;
* a Lakibeam1 whose sender stops and restarts with its clock restarted (a power cycle): ``stale``,
  then scans again, stamps on the host clock and never backwards, the gap counted; its clock stepping
  forward or back mid-turn while it keeps sending;
* a loop stall (a long algorithm step) while the Lakibeam1 and a Mid-360 at full rate keep sending from
  another process: the burst is taken from the socket buffers, no turn or frame is lost, and the
  stamps stay on the sensors' clocks (regular), not on the bunched arrival times;
* a Lakibeam1 going silent on a rover while mapping: ``stale``, the session paused, STOP at the Arduino,
  and all three recover when it talks again;
* a Mid-360 that loses power and comes back with a fresh clock: ``stale``, re-configured by itself,
  data again, stamps without a jump; its sensor clock stepping (forward or back) mid-frame;
* an evdev button unplugged while running and plugged back: ``absent``, then presses work again.
"""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any, Callable, Dict, List

import numpy as np
import pytest

from runtime import config
from runtime.app import App
from runtime.bench._common import private_loopback, real_device_tables
from runtime.bench._twins import Twins
from runtime.devices.wt61c.serial import SerialImu
from runtime.devices.base import DeviceContext
from runtime.emulators.lakibeam import LakibeamEmulator, StaticPose
from runtime.emulators.pty import PtyPort
from runtime.emulators.wt61c import ScriptedMotion, Wt61cEmulator
from runtime.messages import LaserScan, PointCloud
from runtime.sim.world import World
from tests.conftest import eventually, run_async


async def until(cond: Callable[[], bool], timeout: float = 5.0, step: float = 0.005) -> bool:
    """This file's default deadline for :func:`tests.conftest.eventually`."""
    return await eventually(cond, timeout, step)


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return int(p)


def make_cfg(run_dir: Path, devices: Dict[str, Any], **extra: Any) -> Any:
    return config.parse({"control": {"socket": str(run_dir / "ctl.sock")}, "logging": {"level": "warning"},
                         "devices": devices, **extra})


# -- WT61C: silence ------------------------------------------------------------------------------------


def test_wt61c_silence_turns_stale_within_stale_after_then_connected(run_dir: Path) -> None:
    async def main() -> Dict[str, Any]:
        port = PtyPort(str(run_dir / "tty"))
        emu = Wt61cEmulator(port, ScriptedMotion(), noise=False)
        port.open()
        cfg = make_cfg(run_dir, {"imu": {"type": "wt61c", "port": port.path, "stale_after": 0.2, "silence_timeout": 3.0,
                                              "autobaud_after": 5.0}})
        app = App(cfg)
        ctx = DeviceContext(app, "imu", cfg.devices["imu"])
        imu = SerialImu(ctx, ctx.config)
        tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(imu.run())]
        out: Dict[str, Any] = {}
        try:
            assert await until(lambda: ctx.health.state == "connected" and imu.published > 20)
            emu.pause(1.0)
            assert await until(lambda: ctx.health.state == "stale", 2.0)
            out["stale_after_last_sample_s"] = time.monotonic() - (ctx.health.last_seen or 0.0)
            out["snapshot"] = ctx.health.snapshot().state
            n = imu.published
            assert await until(lambda: ctx.health.state == "connected" and imu.published > n + 10, 3.0)
            out["silence_timeouts"] = imu.link.counters["silence_timeouts"]
            out["connects"] = imu.link.counters["connects"]
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return out

    r = run_async(main())
    print("wt61c stale after", r["stale_after_last_sample_s"])
    assert r["snapshot"] == "stale"  # what `scout status` and the DeviceStatus messages show
    assert 0.2 <= r["stale_after_last_sample_s"] < 0.2 + 0.15
    assert r["silence_timeouts"] == 0 and r["connects"] == 1  # it came back by itself, no reopen needed


# -- Lakibeam1: sender stopped and restarted, clock restarted ---------------------------------------------


def test_lakibeam_sender_restart_with_a_clock_jump(run_dir: Path) -> None:
    port = free_port()
    ip = "127.0.0.63"
    cfg = make_cfg(run_dir, {"lidar": {"type": "lakibeam", "host": "127.0.0.1", "port": port, "device_ip": ip,
                                       "frequency": 25, "stale_after": 0.3}})

    def twin(ts0: int) -> LakibeamEmulator:
        return LakibeamEmulator(World.default(), StaticPose(8.25, 9.3, 0.3), ("127.0.0.1", port), bind=(ip, 0),
                                frequency=25, resolution=0.25, timestamp_start=ts0, keep_truth=0)

    async def main() -> Dict[str, Any]:
        app = App(cfg)
        sub = app.bus.subscribe("scan", "test", depth=100_000, policy="all")
        task = asyncio.ensure_future(app.run())
        first, second = twin(4_000_000_000), twin(1_000)  # the second is a power cycle: its clock restarts
        out: Dict[str, Any] = {}
        try:
            assert await until(lambda: "lidar" in app.devices and app.devices["lidar"].health.connects > 0)
            h = app.devices["lidar"].health
            await first.start()
            assert await until(lambda: h.state == "connected" and sub.topic.published >= 10)
            await first.stop()
            out["t_stop"] = time.monotonic()
            assert await until(lambda: h.state == "stale", 2.0)
            out["t_stale"] = time.monotonic()
            await asyncio.sleep(0.6)  # off for longer than the assembler's max_gap
            out["t_restart"] = time.monotonic()
            await second.start()
            assert await until(lambda: h.state == "connected" and sub.topic.published >= 30, 5.0)
            await asyncio.sleep(0.6)
            out["status"] = app.status()["devices"]["lidar"]
        finally:
            await first.stop()
            await second.stop()
            app.request_stop("test")
            assert await task == 0
        out["scans"] = [m for m in sub.drain() if isinstance(m, LaserScan)]
        return out

    r = run_async(main())
    scans: List[LaserScan] = r["scans"]
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0)  # never backwards, although the sensor clock went back ~4000 s
    after = [s for s in scans if s.recv > r["t_restart"]]
    assert len(after) >= 10
    lag = np.array([s.recv - s.stamp for s in after])
    # mapped onto the host clock again, not 4000 s off: never later than received, and the least lagged
    # scan bounds the mapping's error (a loaded machine delays single scans, which is not the mapping's)
    assert np.all(lag > 0) and lag.min() < 0.1, lag
    assert r["t_stale"] - r["t_stop"] < 0.3 + 0.2
    c = r["status"]["counters"]
    assert r["status"]["state"] == "connected"
    # the gap is counted; at most the turn cut short by the stop is rejected (judged, not glued to the next)
    assert c["gaps"] >= 1 and c["rejected_missing"] <= 1 and c["udp_foreign"] == 0


# -- Lakibeam1 silent on a rover: stale, mapping paused, rover stopped, all in one service ------------------


def test_lidar_silence_makes_it_stale_pauses_mapping_and_stops_the_rover(run_dir: Path) -> None:
    """BRIEF §5 "a sensor goes silent" end to end, with the real Lakibeam1 driver against its twin and the
    Arduino firmware twin on a pty: the rover drives in open space while mapping; the LiDAR goes silent;
    its status turns stale, the mapping session reports itself paused, and the decision task's STOP
    reaches the firmware (missing perception is CRITICAL). When the LiDAR talks again, all three recover."""
    from runtime.emulators.arduino import ArduinoEmulator, Firmware
    from tests.safety_helpers import wait_for

    port = free_port()
    ip = "127.0.0.64"
    emu = ArduinoEmulator(str(run_dir / "arduino"), Firmware(boot_delay=0.05, watchdog=1.0))
    cfg = make_cfg(
        run_dir,
        {
            "lidar": {"type": "lakibeam", "host": "127.0.0.1", "port": port, "device_ip": ip, "frequency": 10,
                      "resolution": 0.25, "stale_after": 0.3, "http": {"enabled": False}},
            "motor": {"type": "arduino", "port": emu.path, "heartbeat_period": 0.2, "boot_wait": 0.3,
                      "backoff_initial": 0.05, "backoff_max": 0.2},
        },
        mapping={"maps_dir": str(run_dir / "maps"), "autosave_interval": 0.0},
        runtime={"shutdown_timeout": 5.0},
    )

    def twin() -> LakibeamEmulator:  # 5 m of open floor in front of the rover
        return LakibeamEmulator(World.default(), StaticPose(20.0, 8.0, 4.71), ("127.0.0.1", port), bind=(ip, 0),
                                frequency=10, resolution=0.25, keep_truth=0)

    async def main() -> Dict[str, Any]:
        emu.start()
        app = App(cfg)
        task = asyncio.ensure_future(app.run())
        lidar = twin()
        fw = emu.firmware
        out: Dict[str, Any] = {}
        try:
            assert await until(lambda: "lidar" in app.devices and "motor" in app.devices, 5.0)
            h = app.devices["lidar"].health
            await lidar.start()
            await app.control.call("map.start", {})
            assert await wait_for(lambda: fw.action == "forward", 8.0), (fw.action, app.status().get("drive"))
            assert await wait_for(lambda: app.mapping.counters.get("scans_integrated", 0) >= 3, 5.0)
            await lidar.stop()
            out["t_silent"] = time.monotonic()
            assert await wait_for(lambda: h.state == "stale" and not fw.moving, 3.0)
            out["t_stale_and_stopped"] = time.monotonic()
            await asyncio.sleep(1.2)  # the session's pause shows after a second without scans
            out["silent"] = app.status()
            out["stop_causes"] = [(c.cause, c.action) for c in fw.changes if c.t > out["t_silent"]]
            n = app.mapping.counters.get("scans_integrated", 0)
            lidar = twin()
            await lidar.start()
            assert await wait_for(lambda: h.state == "connected" and fw.action == "forward", 8.0)
            assert await wait_for(lambda: app.mapping.counters.get("scans_integrated", 0) > n, 5.0)
            out["back"] = app.status()
        finally:
            await lidar.stop()
            app.request_stop("test")
            assert await asyncio.wait_for(task, 15) == 0
            emu.stop()
        return out

    r = run_async(main())
    # stale and stopped within stale_after (0.3 s) plus the decision's tick and the link: about half a second
    assert r["t_stale_and_stopped"] - r["t_silent"] < 0.3 + 0.5
    st = r["silent"]
    assert st["devices"]["lidar"]["state"] == "stale"
    assert st["mapping"]["state"] == "mapping" and st["mapping"]["paused_s"] >= 1.0 and "no scans for" in st["summary"]
    assert "perception stale" in st["drive"]["reason"]
    assert ("command", "stop") in r["stop_causes"]  # the service said STOP; not left to the firmware watchdog
    back = r["back"]
    assert back["devices"]["lidar"]["state"] == "connected" and back["mapping"]["paused_s"] == 0.0


@pytest.mark.parametrize("step_us", [10_000_000, 30_000, -2_000_000])
def test_lakibeam_sensor_clock_step_keeps_scans_on_the_host_clock(step_us: int) -> None:
    """The Lakibeam1's µs clock steps (forward 10 s, forward 30 ms, back 2 s) in the middle of a turn
    while its packets go on at the usual rate: the scans keep arriving, stamped on the host clock
    (never backwards, never later than received, never more than a turn plus a little before), and
    the step is counted (as a gap or a clock reset), not silently glued into a turn."""
    import struct as st

    from tests.lakibeam_stream import stream
    from tests.test_lakibeam_codec import _asm, _feed

    pk = []
    for i, (d, r) in enumerate(stream(packets=1200, ts0=5_000_000)):
        if i >= 600:
            ts = st.unpack_from("<I", d, 1200)[0]
            d = d[:1200] + st.pack("<I", (ts + step_us) & 0xFFFFFFFF) + d[1204:]
        pk.append((d, r))
    a = _asm()
    scans = _feed(a, pk)
    stamps = np.array([s.stamp for s in scans])
    lag = np.array([s.recv - s.stamp for s in scans])
    c = a.counters()
    assert len(scans) >= 1200 * 192 // 1440 - 3  # at most the turns around the step are judged and rejected
    assert np.all(np.diff(stamps) > 0), np.diff(stamps)
    assert np.all(lag >= 0) and np.all(lag < 0.04 + 0.01), lag
    assert c["gaps"] + c["clock_resets"] + c["clock_resyncs"] + c["azimuth_jumps"] >= 1


# -- bursts: a loop stall while the sensors keep sending from another process -----------------------------


def _mid360_offset(app: App) -> float:
    """The Mid-360 driver's current host-clock offset estimate (host = sensor + offset) for the point
    stream's time base: what frame stamps are made of, read to tell its own settling from bunching."""
    from runtime.devices.livox import device as livox_dev

    dec = livox_dev._LIVE[app.devices["mid360"]].pipe.decoder
    return dec._clocks[dec.time_type].offset


def test_bursts_after_a_loop_stall_lose_nothing_and_keep_sensor_time(run_dir: Path) -> None:
    stall = 0.4

    async def main() -> Dict[str, Any]:
        # one process per twin: the Mid-360 twin ray-casts 200 000 points/s and, on CI's shared cores,
        # held a LiDAR twin in the same process back past its 0.5 s backlog (a gap in the sensor's
        # own stream, which is not what this test is about)
        (run_dir / "lidar").mkdir()
        (run_dir / "mid").mkdir()
        lidar = await Twins.spawn(str(run_dir / "lidar"), motion="rover", lakibeam=f"{private_loopback(1)}:{free_port()}")
        mid = await Twins.spawn(str(run_dir / "mid"), motion="rover", livox=private_loopback(2))
        out: Dict[str, Any] = {}
        try:
            cfg = make_cfg(run_dir, real_device_tables({**lidar.endpoints, **mid.endpoints}))
            app = App(cfg)
            scans = app.bus.subscribe("scan", "test", depth=100_000, policy="all")
            clouds = app.bus.subscribe("cloud", "test", depth=100_000, policy="all")
            task = asyncio.ensure_future(app.run())
            try:
                assert await until(lambda: len(app.devices) == 2 and all(
                    c.health.state == "connected" for c in app.devices.values()), 15.0)
                await asyncio.sleep(0.7)
                out["offset_before"] = _mid360_offset(app)  # before any frame the spacing check looks at
                await asyncio.sleep(0.3)
                out["t_stall"] = time.monotonic()
                time.sleep(stall)  # the loop is held: a long scan match, say
                out["t_resume"] = time.monotonic()
                await asyncio.sleep(1.5)
                out["offset_after"] = _mid360_offset(app)
                out["status"] = app.status()["devices"]
            finally:
                app.request_stop("test")
                assert await task == 0
            out["scans"] = [m for m in scans.drain() if isinstance(m, LaserScan)]
            out["clouds"] = [m for m in clouds.drain() if isinstance(m, PointCloud)]
        finally:
            out["twins"] = {**await lidar.stop(), **await mid.stop()}
        return out

    r = run_async(main())
    t0, t1 = r["t_stall"], r["t_resume"]
    # Lakibeam1 (10 Hz): every turn arrives, the held ones in a burst right after the stall
    scans = [s for s in r["scans"] if s.stamp > t0 - 1.0]
    held = [s for s in scans if s.stamp + s.scan_time < t1 - 0.05 and s.recv >= t1]
    assert len(held) >= 2, "the stall did not hold any scan back"
    d = np.diff([s.stamp for s in scans])
    assert np.all(np.abs(d - 0.1) < 0.01), (d, r["twins"].get("lakibeam"))  # one turn every 0.1 s on the sensor clock, none missing
    lc = r["status"]["lidar"]["counters"]
    assert lc["rejected_missing"] == 0 and lc["turns_skipped"] == 0 and lc["udp_kernel_drops"] == 0
    # Mid-360 (200 000 points/s): ~0.6 MB arrived during the stall; frames stay 0.1 s apart
    clouds = [c for c in r["clouds"] if c.stamp > t0 - 1.0]
    held_c = [c for c in clouds if c.recv >= t1 and c.stamp + 0.1 < t1 - 0.05]
    assert len(held_c) >= 2, "the stall did not hold any frame back"
    mc = r["status"]["mid360"]["counters"]
    if mc["kernel_drops"] == 0:  # the socket buffer held the burst (SO_RCVBUF granted; see systemd/)
        # the held frames and the one after them: 0.1 s apart on the sensor clock, not bunched like
        # their arrival (ms apart). Shorter only by as much as the host-clock estimate itself fell
        # meanwhile (it follows the least delayed packet; on a loaded machine a fresher one can come
        # seconds in, and a frame is stamped with the estimate as of its own packets); never longer: a
        # burst queued behind the stall must not drag the stamps late
        fall = max(0.0, r["offset_before"] - r["offset_after"])
        k0 = clouds.index(held_c[0])
        dh = np.diff([c.stamp for c in clouds[max(0, k0 - 1):k0 + len(held_c) + 1]])
        assert np.all(dh > 0.099 - fall) and np.all(dh < 0.101), (dh, fall)
        # elsewhere too, give or take the host-clock estimate settling on a loaded machine (the first
        # seconds' packets may all have waited tens of ms for a busy CPU, and the estimate follows the
        # least delayed one)
        dc = np.diff([c.stamp for c in clouds])
        assert np.all(dc > 0.07) and np.all(dc < 0.13), dc
        assert mc["lost"] == 0
    else:  # a small net.core.rmem_max: the overflow is counted, never silent
        assert mc["lost"] > 0
    assert all(c.stamp <= c.recv for c in clouds)


# -- Mid-360: power cut and restart with a fresh clock ----------------------------------------------------


def test_livox_power_cycle_reconfigures_and_stamps_do_not_jump(run_dir: Path) -> None:
    ip = private_loopback(3)

    async def main() -> Dict[str, Any]:
        twins = await Twins.spawn(str(run_dir), motion="rover", livox=ip)
        out: Dict[str, Any] = {}
        try:
            dev = real_device_tables(twins.endpoints)["mid360"]
            dev.update({"reconfigure_after": 0.6, "stale_after": 0.3, "control_timeout": 0.3})
            app = App(make_cfg(run_dir, {"mid360": dev}))
            clouds = app.bus.subscribe("cloud", "test", depth=100_000, policy="all")
            task = asyncio.ensure_future(app.run())
            try:
                assert await until(lambda: "mid360" in app.devices and app.devices["mid360"].health.state == "connected", 15.0)
                h = app.devices["mid360"].health
                await asyncio.sleep(0.5)
                twins.proc.kill()  # power cut: no standby, no goodbye
                await twins.proc.wait()
                out["t_cut"] = time.monotonic()
                assert await until(lambda: h.state == "stale", 2.0)
                out["t_stale"] = time.monotonic()
                twins = await Twins.spawn(str(run_dir), motion="rover", livox=ip)  # boots with a new clock
                out["t_boot"] = time.monotonic()
                assert await until(lambda: h.state == "connected" and clouds.topic.last is not None
                                   and clouds.topic.last.recv > out["t_boot"] + 0.2, 10.0)
                await asyncio.sleep(0.5)
                out["status"] = app.status()["devices"]["mid360"]
            finally:
                app.request_stop("test")
                assert await task == 0
            out["clouds"] = [m for m in clouds.drain() if isinstance(m, PointCloud)]
        finally:
            await twins.stop()
        return out

    r = run_async(main())
    clouds: List[PointCloud] = r["clouds"]
    assert r["t_stale"] - r["t_cut"] < 0.3 + 0.3
    c = r["status"]["counters"]
    assert c["configures"] >= 2 and c["reconfigures"] >= 1  # configured again after the power cycle, by itself
    after = [m for m in clouds if m.stamp > r["t_boot"]]  # frames of the rebooted sensor
    assert len(after) >= 3
    # on the host clock: a frame is stamped at its start and published after its 0.1 s end, so its
    # lag recv - stamp is 0.1 s + how long it waited + any error of the mapping. Waiting varies per frame
    # (on a loaded CI machine the loop fell behind after the reboot: lags 0.06 .. 0.52 s), a mapping
    # error shifts every frame alike: never negative, and the least lagged frame bounds the error
    lag = np.array([m.recv - m.stamp for m in after])
    assert np.all(lag >= 0) and lag.min() < 0.1 + 0.05, lag
    # (that the stamps also stay in order across the restart is the codec test below)


def test_livox_cloud_stamps_stay_in_order_across_a_clock_restart() -> None:
    """A power cycle: 1 s without data, the counter restarts, the sensor clock is 80 ms behind where it
    was, and the first 50 packets after the boot arrive 40 ms late (the host was busy, the link was
    still coming up); then the usual 0.5 ms. Consumers select inputs by stamp (deskew, mapping drop
    what is older than the last), so the frames must stay in time order: the frame the settling mapping
    would stamp before the previous one is dropped and counted."""
    from drivers.livox import LivoxDecoder
    from tests.test_livox_codec import STEP, T0, full_type1

    dec = LivoxDecoder(frame_period=0.1)
    out: List[Any] = []
    n = 2000
    for i in range(n):
        t = T0 + i * STEP
        out += dec.feed(full_type1(i, t), 900 + (t - T0) * 1e-9 + 0.0005)
    t_end, recv_end = T0 + n * STEP, 900 + n * STEP * 1e-9
    t1 = t_end - 80_000_000
    for i in range(n):
        r = recv_end + 1.0 + i * STEP * 1e-9
        out += dec.poll(r)
        out += dec.feed(full_type1(i, t1 + i * STEP, udp_cnt=i), r + (0.040 if i < 50 else 0.0005))
    out += dec.flush()
    stamps = [m.stamp for m in out if isinstance(m, PointCloud)]
    assert dec.counters()["time_jumps"] == 1
    assert np.all(np.diff(stamps) > 0), np.diff(stamps)
    assert dec.counters()["nonmonotonic"] == 1 and dec.counters()["frames"] == len(stamps)


@pytest.mark.parametrize("imu_first", [False, True])
@pytest.mark.parametrize("step_s", [10.0, 0.05, -5.0])
def test_livox_frames_keep_their_clock_mapping_across_a_sensor_clock_step(step_s: float, imu_first: bool) -> None:
    """The sensor clock steps (a PTP correction, a bad sync) by ``step_s`` while the counter and the
    packets go on at the usual rate: the frame still being assembled when the step arrives keeps the
    host-clock mapping its packets arrived with, whichever stream (points or the IMU on its own socket)
    shows the step first. So every frame is published, in order, stamped no later than it arrived and
    no earlier than its own duration before that; nothing lands seconds in the past or future."""
    from drivers.livox import LivoxDecoder, encode_imu
    from tests.test_livox_codec import STEP, T0, full_type1

    dec = LivoxDecoder(frame_period=0.1)
    out: List[Any] = []
    n, k_step, imu_cnt = 4000, 2000, 0
    step_ns = int(step_s * 1e9)
    for i in range(n):
        t = T0 + i * STEP + (step_ns if i >= k_step else 0)
        r = 900 + i * STEP * 1e-9 + 0.0005
        if i % 10 == 0 or (imu_first and i == k_step):  # IMU at ~200 Hz on its own stream
            out += dec.feed(encode_imu((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), udp_cnt=imu_cnt, timestamp=t), r - 0.0001)
            imu_cnt += 1
        out += dec.poll(r)
        out += dec.feed(full_type1(i, t), r)
    out += dec.flush()
    clouds = [m for m in out if isinstance(m, PointCloud)]
    stamps = np.array([m.stamp for m in clouds])
    lag = np.array([m.recv - m.stamp for m in clouds])
    assert np.all(np.diff(stamps) > 0), np.diff(stamps)
    assert np.all(lag >= 0) and np.all(lag < 0.1 + 0.01), lag
    assert dec.counters()["nonmonotonic"] == 0
    # all points of the run arrive in frames: the step neither loses nor holds back any
    assert dec.counters()["points"] == n * 96 and dec.counters()["late"] == 0


# -- button: unplugged while running ------------------------------------------------------------------------


def test_evdev_button_unplugged_while_running_then_replugged(tmp_path: Path) -> None:
    from drivers import button as btn
    from tests.test_mapping_session import with_app

    rec = struct.Struct("=qqHHi")
    path = tmp_path / "event3"
    cfg = config.parse({
        "control": {"socket": str(tmp_path / "ctl.sock")},
        "logging": {"level": "warning"},
        "mapping": {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0},
        "devices": {"button": {"type": "button-evdev", "path": str(path), "debounce": 0.02, "long_press": 0.4,
                               "backoff_initial": 0.05}},
    })

    async def press(fd: int) -> None:
        for v in (1, 0):
            now = time.time()
            sec, usec = int(now), int(now % 1 * 1e6)
            os.write(fd, rec.pack(sec, usec, btn.EV_KEY, 256, v) + rec.pack(sec, usec, btn.EV_SYN, 0, 0))
            await asyncio.sleep(0.1)

    async def script(app: Any) -> Dict[str, Any]:
        h = app.devices["button"].health
        os.mkfifo(path)
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
        assert await until(lambda: h.state == "connected", 3.0)
        await press(fd)
        assert await until(lambda: app.mapping.state == "mapping", 3.0)
        os.close(fd)  # the device goes away: its node is removed
        os.unlink(path)
        assert await until(lambda: h.state == "absent", 3.0)
        reason = h.detail
        os.mkfifo(path)  # plugged back in
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
        try:
            assert await until(lambda: h.state == "connected", 3.0)
            await press(fd)
            assert await until(lambda: app.mapping.state == "idle", 3.0)  # the second press stopped mapping
        finally:
            os.close(fd)
        return {"reason": reason, "connects": h.connects, "counters": dict(h.counters)}

    r, rc = run_async(with_app(cfg, script))
    assert rc == 0
    assert r["reason"] and r["connects"] >= 2
    assert r["counters"]["short_presses"] == 2
