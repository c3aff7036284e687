"""The whole chain in one process over a real pty: synthetic scans on the bus -> obstacles -> decision
-> motor link -> serial -> the firmware twin. Heartbeat period, stale-perception STOP, CRITICAL STOP,
reconnect STOP-first, RC mode, stall, failed chain task, exception and atexit last resorts, shutdown."""

from __future__ import annotations

import asyncio
import os
import statistics
import time
from pathlib import Path
from typing import Any, Awaitable, Callable

import pytest

from runtime import config
from runtime.app import App
from runtime.devices.arduino import link as dev
from runtime.devices.arduino import twin as dev_twin
from runtime.emulators.arduino import ArduinoEmulator, Firmware
from runtime.supervisor import TaskSpec
from tests.conftest import run_async
from tests.safety_helpers import FakeLidar, app_config, wait_for


def with_rover(tmp_path: Path, body: Callable[..., Awaitable[None]], **cfg_overrides: Any) -> None:
    """Run ``body(app, emu, lidar)`` with an emulator on a pty and an App driving it."""

    async def main() -> None:
        emu = ArduinoEmulator(str(tmp_path / "arduino"), Firmware(boot_delay=0.05, watchdog=1.0))
        emu.start()
        app = App(app_config(tmp_path, emu.path, **cfg_overrides))
        run = asyncio.ensure_future(app.run())
        lidar = FakeLidar(app)
        try:
            assert await wait_for(lambda: "motor" in app.devices and dev.link_for(app.devices["motor"]) is not None)
            link = dev.link_for(app.devices["motor"])
            assert await wait_for(lambda: link.policy.ready, 5.0), "link never became ready"
            lidar.start()
            await body(app, emu, lidar)
        finally:
            lidar.stop()
            app.request_stop("test end")
            await asyncio.wait_for(run, 10)
            emu.stop()

    run_async(main())


async def drive_clear(emu: ArduinoEmulator, lidar: FakeLidar, speed: int = 150) -> None:
    lidar.distance = None
    lidar.running = True
    assert await wait_for(lambda: emu.firmware.action == "forward" and emu.firmware.speed == speed, 5.0), (
        emu.firmware.action,
        emu.firmware.speed,
    )


def lines_between(emu: ArduinoEmulator, t0: float, t1: float = float("inf")) -> list:
    return [(t, ln) for t, ln in emu.firmware.received if t0 < t <= t1]


def test_heartbeats_at_the_configured_period(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        t0 = time.monotonic()
        await asyncio.sleep(1.7)
        got = lines_between(emu, t0)
        hb = [t for t, ln in got if ln == b"HEARTBEAT"]
        assert [ln for _, ln in got if ln != b"HEARTBEAT"] == [], "steady state: nothing but heartbeats"
        gaps = [b - a for a, b in zip(hb, hb[1:])]
        print(f"heartbeat gaps: median {statistics.median(gaps) * 1e3:.1f} ms, max {max(gaps) * 1e3:.1f} ms")
        assert statistics.median(gaps) == pytest.approx(0.2, abs=0.02)
        assert max(gaps) < 0.5, "always well inside the 1 s firmware watchdog"
        assert emu.firmware.watchdog_stops == 0 and emu.firmware.malformed == []

    with_rover(tmp_path, body)


def test_stop_within_300_ms_when_perception_goes_stale(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        await asyncio.sleep(0.3)
        lidar.running = False
        await asyncio.sleep(0.01)
        last = lidar.published[-1]
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        stop = emu.firmware.changes[-1]
        assert stop.cause == "command" and stop.action == "stop"
        dt = stop.t - last
        print(f"STOP {dt * 1e3:.1f} ms after the last scan arrived (stale_after 300 ms)")
        assert 0.29 <= dt <= 0.3 + 0.08, dt
        # Then the link withholds heartbeats: the firmware's own watchdog trips ~1 s later.
        assert await wait_for(lambda: emu.firmware.watchdog_stops == 1, 2.0)
        link = dev.link_for(app.devices["motor"])
        assert await wait_for(lambda: link.policy.faults == 1, 1.0), "the reply reaches the link"
        assert "withheld" in link.policy.last_fault
        st = app.status()
        assert st["motor.motor"]["faults"] == 1 and st["motor.motor"]["alive"] is False
        assert "fault: watchdog timeout" in st["devices"]["motor"]["detail"]
        assert "perception stale" in st["drive"]["reason"]
        # Perception back: the rover drives again.
        await drive_clear(emu, lidar)

    with_rover(tmp_path, body)


def test_critical_obstacle_stops_before_the_next_scan(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        n = len(lidar.published)
        lidar.distance = 0.8  # 0.5 m beyond the footprint's front edge: CRITICAL
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        stop = emu.firmware.changes[-1]
        first_critical = lidar.published[n]
        print(f"CRITICAL scan -> STOP at the firmware: {(stop.t - first_critical) * 1e3:.2f} ms")
        assert stop.cause == "command" and stop.t - first_critical < lidar.period
        assert app.status()["obstacles"]["level"] == "CRITICAL"
        # Moderate: slower; clear again (after the hysteresis) -> full speed.
        lidar.distance = 1.5
        assert await wait_for(lambda: emu.firmware.speed == 80, 3.0)
        lidar.distance = None
        assert await wait_for(lambda: emu.firmware.speed == 150, 3.0)
        assert emu.firmware.malformed == []

    with_rover(tmp_path, body)


def test_reconnect_sends_stop_first(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        ctx = app.devices["motor"]
        emu.unplug()  # USB pulled: the board loses power, the port disappears
        assert await wait_for(lambda: ctx.health.state == "absent", 2.0)
        assert app.status()["devices"]["motor"]["detail"]
        await asyncio.sleep(0.3)
        t_plug = time.monotonic()
        emu.replug()  # boots again after boot_delay
        assert await wait_for(lambda: emu.firmware.action == "forward", 5.0)
        after = lines_between(emu, t_plug)
        assert after[0][1] == b"STOP", after[:3]
        link = dev.link_for(ctx)
        assert link.serial.counters["connects"] == 2 and ctx.health.connects == 2
        # Port closed and reopened without a power cycle (the firmware keeps running): STOP first too.
        t1 = time.monotonic()
        link.serial.reopen(reason="test")
        assert await wait_for(lambda: link.serial.counters["connects"] == 3, 3.0)
        assert await wait_for(lambda: len(lines_between(emu, t1)) > 0, 2.0)
        assert lines_between(emu, t1)[0][1] == b"STOP"

    with_rover(tmp_path, body)


def test_rc_mode_is_reported(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        emu.set_mode("rc")
        link = dev.link_for(app.devices["motor"])
        assert await wait_for(lambda: link.policy.mode == "rc", 2.0)
        assert not emu.firmware.moving
        assert app.status()["motor.motor"]["mode"] == "rc"
        emu.set_mode("computer")
        assert await wait_for(lambda: link.policy.mode == "computer", 2.0)

    with_rover(tmp_path, body)


def test_loop_stall_stops_the_rover(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        n_changes = len(emu.firmware.changes)
        time.sleep(0.22)  # the whole loop is blocked: nothing at all is written meanwhile
        t_resume = time.monotonic()
        await asyncio.sleep(0.05)
        changes = emu.firmware.changes[n_changes:]
        assert changes and changes[0].action == "stop" and changes[0].t >= t_resume - 0.01, changes
        assert await wait_for(lambda: emu.firmware.speed == 150, 3.0), "resumes once the loop is healthy"
        assert "loop stall" in app.status()["drive"]["stop_reasons"]

    with_rover(
        tmp_path,
        body,
        runtime={"shutdown_timeout": 5.0, "stall_interval": 0.02},
        decision={"stall_limit": 0.15, "stale_after": 0.6},
        motor={"stall_limit": 0.15},
    )


def test_failed_chain_task_stops_the_rover(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)

        async def broken(state: Any) -> None:
            raise RuntimeError("simulated chain failure")

        app.supervisor.add(TaskSpec("lidar-parser", broken, chain=True, restart=False))
        app.supervisor.start()
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        n = len(emu.firmware.received)
        link = dev.link_for(app.devices["motor"])
        # The link's own alive gate and the decision task each notice the failure on their next tick,
        # whichever comes first stops the motor; under CPU load a loop stall can be the reason shown for
        # a while too. So wait for both to name the failed task rather than read them at the stop.
        assert await wait_for(lambda: "chain task failed: lidar-parser" in app.status()["drive"]["reason"], 5.0), app.status()["drive"]
        assert await wait_for(lambda: "chain task failed" in link.not_alive_reason, 5.0), link.not_alive_reason
        await asyncio.sleep(0.6)
        moves = [ln for _, ln in emu.firmware.received[n:] if ln[:1] in (b"F", b"B")]
        assert not emu.firmware.moving and not moves, f"stays stopped while the chain is broken: {moves}"

    with_rover(tmp_path, body)


def test_exception_in_the_link_writes_stop_synchronously(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        link = dev.link_for(app.devices["motor"])

        def boom(*a: Any, **k: Any) -> Any:
            raise RuntimeError("simulated bug in the link")

        link.policy.want = boom  # type: ignore[method-assign]
        n = len(emu.firmware.received)
        lidar.distance = 1.5  # any new command reaches the broken code
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        assert emu.firmware.received[n:][-1][1] == b"STOP" or b"STOP" in [ln for _, ln in emu.firmware.received[n:]]
        assert link.counters["last_resort_stops"] >= 1
        # The supervisor restarts the device; a fresh link drives again.
        assert await wait_for(lambda: dev.link_for(app.devices["motor"]) is not link, 3.0)
        assert await wait_for(lambda: emu.firmware.action == "forward", 5.0)

    with_rover(tmp_path, body)


def test_atexit_hook_writes_stop(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        n = len(emu.firmware.received)
        dev._atexit_stop()
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        assert [ln for _, ln in emu.firmware.received[n:]][0] == b"STOP"
        await asyncio.sleep(0.5)
        assert not emu.firmware.moving and all(ln == b"STOP" for _, ln in emu.firmware.received[n:])

    with_rover(tmp_path, body)


def test_shutdown_sends_stop_and_waits_for_it(tmp_path: Path) -> None:
    async def main() -> None:
        emu = ArduinoEmulator(str(tmp_path / "arduino"), Firmware(boot_delay=0.05))
        emu.start()
        app = App(app_config(tmp_path, emu.path))
        run = asyncio.ensure_future(app.run())
        lidar = FakeLidar(app)
        try:
            assert await wait_for(lambda: "motor" in app.devices)
            lidar.start()
            await drive_clear(emu, lidar)
            t = time.monotonic()
            app.request_stop("test")
            assert await asyncio.wait_for(run, 10) == 0
            after = [ln for ts, ln in emu.firmware.received if ts > t]
            assert after and after[-1] == b"STOP" and set(after) <= {b"STOP", b"HEARTBEAT"}
            assert not emu.firmware.moving
            assert emu.firmware.changes[-1].cause == "command"
        finally:
            lidar.stop()
            emu.stop()

    run_async(main())


def test_motor_disabled_only_ever_sends_stop(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        lidar.distance = None
        await asyncio.sleep(1.0)
        assert not emu.firmware.moving
        assert {ln for _, ln in emu.firmware.received} <= {b"STOP", b"HEARTBEAT"}
        assert dev.link_for(app.devices["motor"]).not_alive_reason == "motor disabled in config"

    with_rover(tmp_path, body, motor={"enabled": False})


def test_missing_port_is_reported_and_retried(tmp_path: Path) -> None:
    async def main() -> None:
        app = App(app_config(tmp_path, str(tmp_path / "nope")))
        run = asyncio.ensure_future(app.run())
        try:
            assert await wait_for(lambda: "motor" in app.devices)
            ctx = app.devices["motor"]
            assert await wait_for(lambda: ctx.health.state == "absent", 3.0)
            assert "cannot open" in ctx.health.detail
            await asyncio.sleep(0.5)
            link = dev.link_for(ctx)
            assert link.serial.counters["open_failures"] >= 2
            assert app.supervisor.tasks["device:motor"].restarts == 0
        finally:
            app.request_stop("test")
            await asyncio.wait_for(run, 10)

    run_async(main())


def test_config_refuses_slow_heartbeat() -> None:
    with pytest.raises(config.ConfigError) as e:
        config.parse({"devices": {"m": {"type": "arduino", "heartbeat_period": 0.6}}})
    assert any(p.startswith("devices.m.heartbeat_period") for p in e.value.problems)
    with pytest.raises(config.ConfigError) as e:
        config.parse({"decision": {"critical": "F10"}})
    assert any(p.startswith("decision.critical") for p in e.value.problems)
    cfg = config.parse({"devices": {"m": {"type": "arduino", "heartbeat_period": 0.5}}})
    assert cfg.devices["m"].port == "/dev/scout-arduino" and cfg.devices["m"].baud == 115200


def test_arduino_emulator_device_type(tmp_path: Path) -> None:
    """``type = "arduino-emulator"``: the twin and the real link in one device, as sim configs use."""

    async def main() -> None:
        cfg = config.parse(
            {
                "control": {"socket": str(tmp_path / "ctl.sock")},
                "devices": {"motor": {"type": "arduino-emulator", "boot_delay": 0.05, "heartbeat_period": 0.2}},
            }
        )
        app = App(cfg)
        run = asyncio.ensure_future(app.run())
        lidar = FakeLidar(app)
        try:
            assert await wait_for(lambda: "motor" in app.devices and dev_twin.emulator_for(app.devices["motor"]) is not None)
            emu = dev_twin.emulator_for(app.devices["motor"])
            lidar.start()
            assert await wait_for(lambda: emu.firmware.speed == 150, 5.0)
            st = app.status()
            assert st["emulator.motor"]["motor"] == {"action": "forward", "speed": 150}
            assert st["motor.motor"]["ready"] and st["devices"]["motor"]["state"] == "connected"
            path = emu.path
            assert os.path.islink(path)
        finally:
            lidar.stop()
            app.request_stop("test")
            await asyncio.wait_for(run, 10)
        last = emu.firmware.changes[-1]
        assert (last.action, last.cause) == ("stop", "command"), "STOP written at shutdown, before power-off"
        assert not os.path.exists(path), "the private pty is gone"

    run_async(main())


def test_dead_decision_task_means_stop_and_no_heartbeats(tmp_path: Path) -> None:
    """If the decision task dies, the drive stream goes stale: the link itself stops the rover."""

    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        from runtime.tasks import decision as dec

        st = dec.state_for(app)

        def broken(now: float) -> Any:
            raise RuntimeError("simulated decision bug")

        st.decide = broken  # type: ignore[method-assign]
        t0 = time.monotonic()
        assert await wait_for(lambda: not emu.firmware.moving, 2.0)
        stop = emu.firmware.changes[-1]
        print(f"decision dead -> STOP by the motor link after {(stop.t - t0) * 1e3:.0f} ms")
        assert stop.cause == "command" and stop.t - t0 <= 0.5 + 0.1  # [motor] drive_timeout
        link = dev.link_for(app.devices["motor"])
        assert await wait_for(lambda: "drive commands stale" in link.not_alive_reason or "chain task failed" in link.not_alive_reason, 2.0)
        n = len(emu.firmware.received)
        await asyncio.sleep(1.2)
        assert [ln for _, ln in emu.firmware.received[n:]] == [], "no heartbeat keeps the firmware fed"
        assert emu.firmware.watchdog_stops == 1

    with_rover(tmp_path, body, runtime={"shutdown_timeout": 5.0, "restart_backoff_initial": 0.05, "restart_limit": 3})


def test_silent_firmware_makes_the_link_reopen(tmp_path: Path) -> None:
    async def body(app: App, emu: ArduinoEmulator, lidar: FakeLidar) -> None:
        await drive_clear(emu, lidar)
        link = dev.link_for(app.devices["motor"])
        real_feed = emu.firmware.feed
        emu.firmware.feed = lambda data, now: b""  # type: ignore[method-assign]  # hung firmware: reads, never answers
        assert await wait_for(lambda: link.counters["reply_timeouts"] >= 1, 3.0)
        assert await wait_for(lambda: link.serial.counters["connects"] >= 2, 3.0)
        emu.firmware.feed = real_feed  # type: ignore[method-assign]
        assert await wait_for(lambda: link.policy.ready and emu.firmware.speed == 150, 5.0)

    with_rover(tmp_path, body, device={"reply_timeout": 0.6})
