"""The Arduino firmware twin: replies, boot delay, 1000 ms watchdog, RC mode, records; and over a pty."""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path

import pytest

from drivers import arduino as codec
from runtime.emulators.arduino import BANNER, ArduinoEmulator, Firmware
from tests.conftest import run_async


def booted(t: float = 0.0, **kw: object) -> Firmware:
    fw = Firmware(boot_delay=0.5, **kw)  # type: ignore[arg-type]
    fw.power_on(t)
    assert fw.tick(t + 0.5) == BANNER.encode() + b"\r\n"
    return fw


def test_boot_delay_loses_bytes_then_prints_banner() -> None:
    fw = Firmware(boot_delay=2.0)
    fw.power_on(10.0)
    assert fw.feed(b"F150\n", 10.5) == b""
    assert fw.lost_during_boot == 5 and not fw.moving
    assert fw.tick(11.99) == b""
    assert fw.next_deadline() == 12.0
    assert fw.tick(12.0) == b"Arduino Motor Controller Ready\r\n"
    assert fw.boots == 1


def test_replies_are_the_firmware_texts() -> None:
    fw = booted()
    assert fw.feed(b"HEARTBEAT\n", 1.0) == b"Heartbeat OK\r\n"
    assert fw.feed(b"F150\n", 1.1) == b"Forward, Speed: 150\r\n"
    assert (fw.action, fw.speed) == ("forward", 150)
    assert fw.feed(b"B80\r\n", 1.2) == b"Backward, Speed: 80\r\n"
    assert fw.feed(b"STOP\n", 1.3) == b"Motor Stopped\r\n"
    assert fw.feed(b"SERVO145\n", 1.4) == b"Servo1: 45\r\n" and fw.servo[1] == 45
    assert fw.feed(b"F300\n", 1.5).startswith(b"Unknown command: F300")
    assert [ln for _, ln in fw.malformed] == [b"F300"]
    # Every reply parses into the right event on the host side.
    p = codec.ReplyParser()
    evs = p.feed(b"Heartbeat OK\r\nForward, Speed: 150\r\nMotor Stopped\r\nServo1: 45\r\n", 0.0)
    assert [type(e).__name__ for e in evs] == ["HeartbeatOk", "CommandAck", "CommandAck", "CommandAck"]


def test_split_lines_and_overlong_lines() -> None:
    fw = booted()
    assert fw.feed(b"F1", 1.0) == b""
    assert fw.feed(b"20\nHEART", 1.01) == b"Forward, Speed: 120\r\n"
    assert fw.feed(b"BEAT\n", 1.02) == b"Heartbeat OK\r\n"
    assert fw.feed(b"x" * 200 + b"\nSTOP\n", 1.03) == b"Motor Stopped\r\n"


def test_watchdog_stops_after_one_second_of_silence_once() -> None:
    fw = booted()
    fw.feed(b"F150\n", 1.0)
    fw.feed(b"HEARTBEAT\n", 1.8)
    assert fw.tick(2.79) == b"" and fw.moving
    assert fw.next_deadline() == pytest.approx(2.8)
    assert fw.tick(2.8) == b"Motor Stopped (watchdog timeout)\r\n"
    assert not fw.moving
    assert fw.changes[-1].cause == "watchdog" and fw.changes[-1].t == 2.8
    assert fw.tick(10.0) == b"", "reported once per silence"
    fw.feed(b"HEARTBEAT\n", 11.0)
    assert fw.tick(12.0) == b"Motor Stopped (watchdog timeout)\r\n"
    assert fw.watchdog_stops == 2


def test_rc_mode_ignores_serial_motion_and_has_no_watchdog() -> None:
    fw = booted()
    fw.feed(b"F150\n", 1.0)
    assert fw.set_mode("rc", 1.1) == b"Mode: RC\r\n"
    assert not fw.moving and fw.changes[-1].cause == "mode"
    assert fw.feed(b"F200\n", 1.2) == b"Ignored (RC mode)\r\n"
    assert fw.feed(b"HEARTBEAT\n", 1.3) == b"Heartbeat OK\r\n"
    fw.set_rc("forward", 90, 1.4)
    assert (fw.action, fw.speed) == ("forward", 90)
    assert fw.tick(5.0) == b"", "the RC stick drives; no serial watchdog"
    assert fw.set_mode("computer", 6.0) == b"Mode: Computer\r\n"
    assert not fw.moving
    p = codec.ReplyParser()
    evs = p.feed(b"Mode: RC\r\nIgnored (RC mode)\r\nMode: Computer\r\n", 0.0)
    assert [(e.mode, e.ignored) for e in evs] == [("rc", False), ("rc", True), ("computer", False)]


def test_changes_are_recorded_with_times_and_causes() -> None:
    fw = booted()
    fw.feed(b"F100\n", 1.0)
    fw.feed(b"F100\n", 1.1)  # no change, not recorded
    fw.feed(b"B50\n", 1.2)
    fw.tick(2.3)
    assert [(c.t, c.action, c.speed, c.cause) for c in fw.changes] == [
        (1.0, "forward", 100, "command"),
        (1.2, "backward", 50, "command"),
        (2.3, "stop", 0, "watchdog"),  # noticed at the tick; the real board checks every loop()
    ]
    assert [ln for _, ln in fw.received] == [b"F100", b"F100", b"B50"]


def test_emulator_over_a_pty(tmp_path: Path) -> None:
    """Real bytes through a real pty: a pyserial client sees the banner and the replies."""
    import serial

    async def main() -> None:
        emu = ArduinoEmulator(str(tmp_path / "arduino"), Firmware(boot_delay=0.1, watchdog=0.3))
        emu.start()
        try:
            ser = serial.Serial(emu.path, 115200, timeout=0)
            await asyncio.sleep(0.3)
            got = b""
            ser.write(b"HEARTBEAT\nF42\n")
            deadline = time.monotonic() + 2.0
            while b"Forward" not in got and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
                got += ser.read(4096)
            assert b"Heartbeat OK\r\n" in got and b"Forward, Speed: 42\r\n" in got
            await asyncio.sleep(0.5)
            got += ser.read(4096)
            assert b"Motor Stopped (watchdog timeout)" in got
            assert [c.cause for c in emu.firmware.changes][-2:] == ["command", "watchdog"]
            ser.close()
            emu.unplug()
            assert not os.path.exists(emu.path)
            emu.replug()
            assert os.path.exists(emu.path) and emu.firmware.boots == 1
            await asyncio.sleep(0.2)
            assert emu.firmware.boots == 2
        finally:
            emu.stop()

    run_async(main())
