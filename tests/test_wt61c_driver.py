"""The wt61c driver over a real pty with the WT61C emulator: rate, stamps, reconnect, backlog, corruption,
autobaud, control commands, and `scout run` / `scout decode` end to end."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import pytest

from drivers import wt61c as codec
from runtime import config as config_mod
from runtime.app import App
from runtime.control import CommandError
from runtime.devices.wt61c import serial as devmod
from runtime.devices.base import DeviceContext
from runtime.emulators.pty import PtyPort
from runtime.emulators.wt61c import Corruption, ScriptedMotion, SensorModel, Wt61cEmulator
from runtime.messages import ImuSample
from tests.conftest import REPO, eventually, run_async

G = 9.80665
SCOUT = [sys.executable, "-m", "runtime.cli"]


async def until(cond: Callable[[], bool], timeout: float = 4.0) -> bool:
    """This file's default deadline for :func:`tests.conftest.eventually`."""
    return await eventually(cond, timeout, 0.01)


def make_ctx(run_dir: Path, port: str, **dev: Any) -> Tuple[App, DeviceContext]:
    table = {"type": "wt61c", "port": port, **dev}
    cfg = config_mod.parse({"control": {"socket": str(run_dir / "s.sock")}, "devices": {"imu": table}})
    app = App(cfg)
    return app, DeviceContext(app, "imu", cfg.devices["imu"])


class YawClock:
    """Motion whose yaw is the host time since start (1 rad/s): a sample's device yaw says when it
    was put on the line, to 0.1 ms, so tests can tell which reading a consumer got."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0

    def motion_at(self, t: float):
        return (0.0, 0.0, G), (0.0, 0.0, 0.0), (0.0, 0.0, math.remainder(t, 2 * math.pi))


def quiet_sensor() -> SensorModel:
    return SensorModel(gyro_bias=(0.0, 0.0, 0.0), gyro_noise=0.0, accel_offset=(0.0, 0.0, 0.0),
                       accel_noise=0.0, yaw_drift=0.0)


def test_rate_stamps_and_values(run_dir: Path) -> None:
    async def main() -> None:
        port = PtyPort(str(run_dir / "tty"))
        emu = Wt61cEmulator(port, ScriptedMotion(), noise=False)
        port.open()
        app, ctx = make_ctx(run_dir, port.path)
        imu = devmod.SerialImu(ctx, ctx.config)
        sub = app.bus.subscribe("imu", "test", depth=1000, policy="all")
        tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(imu.run())]
        try:
            assert await until(lambda: ctx.health.state == "connected")
            await asyncio.sleep(1.2)
            got: List[ImuSample] = sub.drain()
            t_now = time.monotonic()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        # Samples decoded between the drain and the cancellation still count as triples: take them too.
        got += sub.drain()
        t_now = time.monotonic()
        # About 100 Hz (a loose band: this is a shared machine; speed is measured by `scout bench`).
        assert 60 <= len(got) <= 145
        stamps = [s.stamp for s in got]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        triple_time = 33 * 10 / 115200
        assert all(s.recv - s.stamp >= triple_time - 1e-9 for s in got)
        assert all(s.stamp < t_now for s in got)
        # The first 6 s of the script are rest: +g up plus the emulated sensor's offsets and bias.
        sm = emu.sensor
        for s in got:
            assert s.accel == pytest.approx(tuple(sm.accel_offset[k] + (G if k == 2 else 0) for k in range(3)), abs=0.01)
            assert s.gyro == pytest.approx(sm.gyro_bias, abs=codec.GYRO_SCALE)
            assert s.temperature == pytest.approx(37.5, abs=0.01)
        c = imu.counters()
        assert c["checksum_failures"] == 0 and c["junk_bytes"] == 0 and c["triples"] == len(got)

    run_async(main())


def test_reconnect_after_pty_closed_and_reopened(run_dir: Path) -> None:
    async def main() -> None:
        port = PtyPort(str(run_dir / "tty"))
        emu = Wt61cEmulator(port, ScriptedMotion(), noise=False)
        port.open()
        app, ctx = make_ctx(run_dir, port.path, silence_timeout=0.3, autobaud_after=5.0, backoff_max=0.2)
        imu = devmod.SerialImu(ctx, ctx.config)
        tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(imu.run())]
        try:
            assert await until(lambda: imu.published > 10)
            emu.unplug()
            assert await until(lambda: ctx.health.state == "absent")
            assert "cannot open" in ctx.health.detail or "end of file" in ctx.health.detail or "read error" in ctx.health.detail
            n = imu.published
            await asyncio.sleep(0.5)
            assert imu.published == n  # nothing while unplugged
            emu.replug()
            assert await until(lambda: ctx.health.state == "connected" and imu.published > n + 10)
            assert imu.link.counters["connects"] == 2
            assert ctx.health.connects == 2
            # A silent but present device (paused): silence_timeout reopens, data resumes by itself.
            emu.pause(0.8)
            assert await until(lambda: imu.link.counters["silence_timeouts"] >= 1)
            m = imu.published
            assert await until(lambda: imu.published > m + 10)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    run_async(main())


def test_no_backlog_after_a_stalled_loop(run_dir: Path) -> None:
    """The emulator runs in its own thread (a device does not stop when Scout stalls)."""
    port = PtyPort(str(run_dir / "tty"))
    port.open()
    emu_ready = threading.Event()
    holder: Dict[str, Any] = {}

    def emulator_thread() -> None:
        loop = asyncio.new_event_loop()
        emu = Wt61cEmulator(port, None, noise=False, sensor=quiet_sensor())
        emu.motion = YawClock(emu.t_start)
        holder["emu"], holder["loop"] = emu, loop
        task = loop.create_task(emu.run())
        holder["task"] = task
        emu_ready.set()
        try:
            loop.run_until_complete(task)
        except asyncio.CancelledError:
            pass
        finally:
            loop.close()

    th = threading.Thread(target=emulator_thread, daemon=True)
    th.start()
    emu_ready.wait(2)
    emu: Wt61cEmulator = holder["emu"]

    async def main() -> None:
        app, ctx = make_ctx(run_dir, port.path)
        imu = devmod.SerialImu(ctx, ctx.config)
        sub = app.bus.subscribe("imu", "consumer", depth=4, policy="latest")
        task = asyncio.ensure_future(imu.run())
        try:
            assert await until(lambda: imu.published > 20)
            sub.drain()
            before = imu.published
            time.sleep(0.5)  # the loop is stalled (a long algorithm step) ...
            # ... and the device falls quiet for the stall's last 0.15 s: a pty hands written bytes to
            # the reader through a kernel work queue, which a loaded machine runs late (one reading
            # still in flight when the loop read: 10 ms short of sent[-1]), so "the newest reading on the
            # line" is only well defined once the line has been quiet for a while
            emu.pause(0.4)
            time.sleep(0.15)
            last_written = emu.sent[-1]  # the newest reading on the line when the loop resumes
            first = await sub.get()
            rest = sub.drain()
            newest = (rest or [first])[-1]
            burst = imu.published - before
            # The whole backlog was parsed in the first wakeup (nothing lost, nothing left behind) ...
            assert burst >= 30
            assert sub.dropped >= burst - 4
            # ... and the consumer's newest sample is the newest reading written before the read.
            assert newest.device_rpy is not None
            written_at = emu.t_start + (newest.device_rpy[2] % (2 * math.pi))
            assert written_at >= last_written - 0.002
            # Older samples of the burst carry older stamps (back-computed), never the read time.
            assert newest.stamp > first.stamp or not rest
            assert len(sub) == 0
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    try:
        run_async(main())
    finally:
        holder["loop"].call_soon_threadsafe(holder["task"].cancel)
        th.join(2)


def test_corrupted_stream_is_counted_and_resyncs(run_dir: Path) -> None:
    async def main() -> None:
        port = PtyPort(str(run_dir / "tty"))
        corr = Corruption(bit_flip=0.002, drop=0.002, junk=0.1, filler=3)
        emu = Wt61cEmulator(port, ScriptedMotion(), noise=False, corruption=corr, seed=5)
        port.open()
        app, ctx = make_ctx(run_dir, port.path)
        imu = devmod.SerialImu(ctx, ctx.config)
        sub = app.bus.subscribe("imu", "test", depth=1000, policy="all")
        tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(imu.run())]
        try:
            assert await until(lambda: emu.counters["readings"] >= 150, 6.0)
            await asyncio.sleep(0.05)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        got = sub.drain()
        c = imu.counters()
        assert c["checksum_failures"] > 0
        assert c["zero_filler_bytes"] >= 3 * 3 * 100  # the filler alone
        assert c["incomplete_triples"] > 0
        assert len(got) >= 0.7 * emu.counters["readings"]
        # An 8-bit sum can pass a damaged frame now and then; it must stay rare.
        bad = [s for s in got if abs(math.sqrt(sum(a * a for a in s.accel)) - G) > 0.5]
        assert len(bad) <= 0.02 * len(got)
        assert ctx.health.state == "connected"

    run_async(main())


def test_autobaud_finds_a_device_left_at_9600(run_dir: Path) -> None:
    async def main() -> None:
        port = PtyPort(str(run_dir / "tty"))
        emu = Wt61cEmulator(port, ScriptedMotion(), baud=9600, noise=False)
        port.open()
        app, ctx = make_ctx(run_dir, port.path, baud=115200, silence_timeout=0.3, autobaud_after=0.6)
        imu = devmod.SerialImu(ctx, ctx.config)
        tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(imu.run())]
        try:
            assert await until(lambda: imu.published >= 5, 6.0)
            assert imu.link.baud == 9600
            assert imu.baud_switches >= 1
            assert emu.counters["baud_mismatch_bytes"] > 0  # garbage while the rates differed
            assert imu.decoder.baud == 9600
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    run_async(main())


def test_control_commands_refused_while_moving(run_dir: Path) -> None:
    from runtime.tasks import imu as imu_task

    async def main() -> None:
        cfg = config_mod.parse(
            {
                "control": {"socket": str(run_dir / "s.sock")},
                "devices": {"imu": {"type": "wt61c-emulator", "motion": "scripted", "port": str(run_dir / "tty")}},
            }
        )
        app = App(cfg)
        runner = asyncio.ensure_future(app.run())
        try:
            st = await _wait_state(app)
            assert await until(lambda: st.still("imu") is True, 5.0)
            res = await app.control.call("imu.zero-yaw", {})
            assert res["sent"] == "ff aa 52" and res["verified"] is True
            assert abs(st.attitude("imu")[2]) < 0.01  # the estimator's yaw was zeroed too
            res = await app.control.call("imu.calibrate", {})
            assert res["sent"] == "ff aa 67"
            emu = app.status_providers["emulator.imu"]
            assert await until(lambda: emu()["accel_calibrated"] and emu()["last_command"] == "ff aa 67")
            # the calibration changed the accelerometer and restarted the bias estimate: wait for rest
            assert await until(lambda: st.still("imu") is True, 5.0)
            res = await app.control.call("imu.mount", {"mounting": "vertical"})
            assert await until(lambda: emu()["mounting_mode"] == "vertical")
            assert await until(lambda: st.tracks["imu"].est.bias_valid, 5.0)
            status = await app.control.call("imu.status", {})
            assert status["devices"]["imu"]["samples"] > 50
            assert status["devices"]["imu"]["bias_valid"] is True
            # the estimator found the emulated bias (yaw axis 0.5 °/s)
            assert status["devices"]["imu"]["gyro_bias_deg_s"][2] == pytest.approx(0.5, abs=0.05)
            # Moving: refused (the task's stillness detector decides), unless forced.
            st.still = lambda device="": False  # type: ignore[method-assign]
            with pytest.raises(CommandError, match="moving"):
                await app.control.call("imu.calibrate", {})
            with pytest.raises(CommandError, match="moving"):
                await app.control.call("imu.zero-yaw", {})
            res = await app.control.call("imu.baud", {"baud": 9600, "force": True})
            assert res["verified"] is True and res["baud"] == 9600
            assert emu()["baud"] == 9600
            with pytest.raises(CommandError, match="9600 or 115200"):
                await app.control.call("imu.baud", {"baud": 1200, "force": True})
            with pytest.raises(CommandError, match="no IMU device"):
                await app.control.call("imu.calibrate", {"device": "nope", "force": True})
        finally:
            app.request_stop("test")
            await asyncio.wait_for(runner, 10)

    run_async(main())


async def _wait_state(app: App) -> Any:
    from runtime.tasks import imu as imu_task

    assert await until(lambda: imu_task.get(app) is not None)
    return imu_task.get(app)


def test_imu_task_publishes_corrected_base_link(run_dir: Path) -> None:
    from runtime.tasks import imu as imu_task

    async def main() -> None:
        # Mounted upside down about x (roll 180°): the task must rotate imu_link into base_link.
        cfg = config_mod.parse(
            {
                "control": {"socket": str(run_dir / "s.sock")},
                "devices": {"imu": {"type": "wt61c-emulator", "motion": "scripted", "noise": False,
                                    "mounting_rpy": [math.pi, 0.0, 0.0]}},
            }
        )
        app = App(cfg)
        sub = app.bus.subscribe("imu.corrected", "test", depth=2000, policy="all")
        raw = app.bus.subscribe("imu", "test-raw", depth=2000, policy="all")
        runner = asyncio.ensure_future(app.run())
        try:
            st = await _wait_state(app)
            assert await until(lambda: st.still("imu") is True and st.bias("imu") is not None and
                               st.tracks["imu"].est.bias_valid, 5.0)
            await asyncio.sleep(0.2)
            out = sub.drain()
            inp = raw.drain()
        finally:
            app.request_stop("test")
            await asyncio.wait_for(runner, 10)
        assert inp and out
        assert inp[-1].frame_id == "imu_link" and inp[-1].accel[2] < -9.0  # upside down in its own axes
        last = out[-1]
        assert last.frame_id == "base_link"
        assert last.accel[2] == pytest.approx(G, abs=0.2)  # +g up in base_link (REP-145)
        assert last.gyro == (0.0, 0.0, 0.0)  # at rest: zero-velocity update
        # the emulated bias is in sensor axes; in base_link, roll 180° flips y and z
        assert st.bias("imu") == pytest.approx((0.0052, 0.0035, -0.0087), abs=5e-4)
        hist = imu_task.rotation_history(app, "imu")
        assert hist is not None and len(hist) > 50
        t1 = hist.span()[1]
        assert abs(hist.yaw_between(t1 - 0.5, t1)) < 1e-6

    run_async(main())


# -- end to end through the CLI ---------------------------------------------------------------------


def test_scout_decode_real_capture(shared_data: Path) -> None:
    path = shared_data / "imu" / "jy61_record_part1.bin"
    if not path.exists():
        pytest.skip("JY61 capture not present")
    r = subprocess.run(SCOUT + ["decode", "wt61c", str(path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 3324
    first = json.loads(lines[0])
    assert set(first) >= {"stamp", "recv", "device", "frame_id", "accel", "gyro", "device_rpy", "temperature"}
    summary = json.loads(r.stderr.strip().splitlines()[-1])
    assert summary["samples"] == 3324 and summary["checksum_failures"] == 0
    assert summary["junk_bytes"] == 0 and summary["zero_filler_bytes"] == 8037
    r2 = subprocess.run(SCOUT + ["decode", "wt61c", str(path) + ".missing"], cwd=REPO, capture_output=True, text=True)
    assert r2.returncode == 1 and "cannot read" in r2.stderr


def test_scout_run_against_emulator_shows_rate_age_counters(run_dir: Path) -> None:
    cfg = REPO / "tests" / "imu_example.toml"
    env = dict(os.environ, SCOUT_RUN_DIR=str(run_dir))
    proc = subprocess.Popen(SCOUT + ["run", "--config", str(cfg)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        status = None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            time.sleep(0.5)
            r = subprocess.run(SCOUT + ["status", "--json", "--config", str(cfg)], cwd=REPO, env=env, capture_output=True, text=True)
            if r.returncode == 0:
                status = json.loads(r.stdout)
                dev = status["devices"].get("imu-sim", {})
                if dev.get("state") == "connected" and dev.get("rate_hz", 0) > 50 and status.get("imu", {}).get("devices"):
                    break
        assert status is not None, "service never answered"
        dev = status["devices"]["imu-sim"]
        assert dev["state"] == "connected" and dev["rate_hz"] > 50
        assert dev["last_seen_age"] < 0.5
        for key in ("frames_ok", "checksum_failures", "junk_bytes", "incomplete_triples", "connects"):
            assert key in dev["counters"]
        age = status["imu"]["devices"]["imu-sim"]["sample_age_ms"]
        assert age["n"] > 0 and age["p99"] is not None
        r = subprocess.run(SCOUT + ["imu", "status", "--config", str(cfg)], cwd=REPO, env=env, capture_output=True, text=True)
        assert r.returncode == 0 and "gyro_bias_rad_s" in r.stdout
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out


def test_emulator_device_scripted_unplug_cycles(run_dir: Path) -> None:
    """`wt61c-emulator` with unplug_every: the driver reconnects by itself each time and says so."""

    async def main() -> None:
        cfg = config_mod.parse(
            {
                "control": {"socket": str(run_dir / "s.sock")},
                "devices": {"imu": {"type": "wt61c-emulator", "motion": "scripted", "unplug_every": 0.6,
                                    "unplug_duration": 0.3, "backoff_max": 0.1}},
            }
        )
        app = App(cfg)
        runner = asyncio.ensure_future(app.run())
        try:
            h = await _wait_health(app)
            assert await until(lambda: h.connects >= 3 and h.state == "connected", 8.0)
            assert h.counters.get("disconnects", 0) >= 2
            emu = app.status_providers["emulator.imu"]()
            assert emu["unplugs"] >= 2 and emu["skipped_unplugged"] > 0
        finally:
            app.request_stop("test")
            await asyncio.wait_for(runner, 10)

    run_async(main())


async def _wait_health(app: App) -> Any:
    assert await until(lambda: "imu" in app.devices)
    return app.devices["imu"].health


def test_decode_names_zero_filler_apart_from_junk(tmp_path: Path) -> None:
    """issue 14: the 0x00 filler between frames (WitMotion's demo buffer) was reported as junk bytes."""
    from drivers import wt61c as codec

    t = codec.encode_triple((0.0, 0.0, 9.8), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 37.0)
    data = (t + bytes(5)) * 10 + b"\x01\x02\x03"
    path = tmp_path / "filler.bin"
    path.write_bytes(data)
    r = subprocess.run(SCOUT + ["decode", "wt61c", str(path), "--summary-only"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    line, js = r.stderr.strip().splitlines()[-2:]
    summary = json.loads(js)
    assert summary["junk_bytes"] == 3 and summary["zero_filler_bytes"] == 50
    assert "3 junk bytes" in line and "50 zero-filler bytes" in line
    dec = codec.Wt61cDecoder()
    dec.feed(data, 1.0)
    c = dec.counters()  # what the device's status shows
    assert c["junk_bytes"] == 3 and c["zero_filler_bytes"] == 50 and "zero_bytes" not in c
