"""Button devices inside a running App with the real mapping task: evdev records through a FIFO
standing in for /dev/input/eventN, sysfs GPIO files in a temp folder, a fake I²C bus for the PCF8574."""

from __future__ import annotations

import asyncio
import errno
import os
import struct
import time
from pathlib import Path
from typing import Any, Dict, List

import pytest

from runtime import config
from drivers import button as btn_codec
from runtime.devices.button import button as btn
from runtime.devices.button import gpio as btn_gpio
from tests.conftest import run_async
from tests.test_mapping_session import with_app

REC = struct.Struct("=qqHHi")


def cfg_with(tmp_path: Path, device: Dict[str, Any]) -> Any:
    dev = {"debounce": 0.02, "long_press": 0.4, "poll_interval": 0.005, "backoff_initial": 0.05}
    dev.update(device)
    return config.parse({
        "control": {"socket": str(tmp_path / "ctl.sock")},
        "logging": {"level": "warning"},
        "mapping": {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0},
        "devices": {"button": dev},
    })


async def wait_for(pred, timeout=3.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def health(app) -> Any:
    return app.devices["button"].health


# -- evdev -------------------------------------------------------------------------------------------


def test_evdev_short_and_long_press(tmp_path):
    fifo = tmp_path / "event0"
    os.mkfifo(fifo)
    wfd = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)  # keeps a writer open, never blocks

    def key(value: int, code: int = 256) -> None:
        now = time.time()
        os.write(wfd, REC.pack(int(now), int(now % 1 * 1e6), btn_codec.EV_KEY, code, value)
                 + REC.pack(int(now), 0, btn_codec.EV_SYN, 0, 0))

    async def script(app):
        await wait_for(lambda: health(app).state == "connected", what="button connected")
        key(1)
        await asyncio.sleep(0.1)
        key(0)  # short press: toggle -> start mapping
        await wait_for(lambda: app.mapping.state == "mapping", what="mapping started")
        key(1, code=30)  # another key: ignored
        key(0, code=30)
        key(1)
        await asyncio.sleep(0.6)  # held past long_press: snapshot
        await wait_for(lambda: app.mapping.counters.get("saves", 0) == 1, what="snapshot")
        key(0)
        await asyncio.sleep(0.1)
        assert app.mapping.state == "mapping"  # a long press does not also toggle
        key(1)
        await asyncio.sleep(0.05)
        key(0)
        await wait_for(lambda: app.mapping.state == "idle", what="mapping stopped")
        h = health(app)
        return dict(h.counters), h.detail, app.mapping.counters.get("saves", 0)

    try:
        (counters, detail, saves), rc = run_async(with_app(cfg_with(tmp_path, {"type": "button-evdev", "path": str(fifo)}), script))
    finally:
        os.close(wfd)
    assert counters["presses"] == 3 and counters["short_presses"] == 2 and counters["long_presses"] == 1
    assert counters["actions_ok"] == 3
    assert "short press -> map.toggle: ok" in detail
    assert saves == 2  # the snapshot and the stop


def test_evdev_device_missing_then_appearing(tmp_path):
    path = tmp_path / "event7"

    async def script(app):
        await wait_for(lambda: health(app).state == "absent", what="absent")
        reason = health(app).detail
        os.mkfifo(path)
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
        try:
            await wait_for(lambda: health(app).state == "connected", what="reconnect")
        finally:
            os.close(fd)
        return reason

    reason, _ = run_async(with_app(cfg_with(tmp_path, {"type": "button-evdev", "path": str(path)}), script))
    assert "No such file" in reason


# -- sysfs -------------------------------------------------------------------------------------------


def gpio_tree(root: Path, *numbers: int, value: bytes = b"1\n") -> None:
    root.mkdir(exist_ok=True)
    (root / "export").write_text("")
    for n in numbers:
        d = root / f"gpio{n}"
        d.mkdir()
        (d / "value").write_bytes(value)
        (d / "direction").write_text("in\n")


def test_sysfs_polling_with_led_and_buzzer(tmp_path):
    root = tmp_path / "gpio"
    gpio_tree(root, 17, 5, 6, value=b"1\n")
    (root / "gpio5" / "value").write_bytes(b"0\n")
    (root / "gpio6" / "value").write_bytes(b"0\n")
    value = root / "gpio17" / "value"
    led = root / "gpio5" / "value"
    buzzer = root / "gpio6" / "value"
    seen_buzz: List[bytes] = []

    async def script(app):
        await wait_for(lambda: health(app).state == "connected", what="connected")
        assert (root / "gpio5" / "direction").read_text() == "out"
        assert (root / "gpio17" / "direction").read_text() == "in"
        value.write_bytes(b"0\n")  # pressed (active low)
        await asyncio.sleep(0.08)
        value.write_bytes(b"1\n")
        await wait_for(lambda: app.mapping.state == "mapping", what="mapping")
        for _ in range(20):  # the start beep
            seen_buzz.append(buzzer.read_bytes()[:1])  # sysfs would read back "1\n"
            await asyncio.sleep(0.005)
        await wait_for(lambda: led.read_bytes()[:1] == b"1", what="LED on while mapping")
        value.write_bytes(b"0\n")
        await asyncio.sleep(0.08)
        value.write_bytes(b"1\n")
        await wait_for(lambda: app.mapping.state == "idle", what="stopped")
        await wait_for(lambda: led.read_bytes()[:1] == b"0", timeout=3.0, what="LED off when idle")
        return dict(health(app).counters)

    c, _ = run_async(with_app(cfg_with(tmp_path, {"type": "button-sysfs", "gpio": 17, "gpio_root": str(root),
                                                   "led_gpio": 5, "buzzer_gpio": 6}), script))
    assert c["short_presses"] == 2 and c["actions_ok"] == 2
    assert b"1" in seen_buzz
    assert led.read_bytes()[:1] == b"0"  # and off after shutdown


def test_sysfs_exports_the_line_and_waits_for_udev(tmp_path):
    root = tmp_path / "gpio"
    gpio_tree(root)

    async def script(app):
        await wait_for(lambda: (root / "export").read_text() == "23", what="export written")
        assert health(app).state == "absent" and "not there yet" in health(app).detail
        d = root / "gpio23"
        d.mkdir()
        (d / "direction").write_text("")
        (d / "value").write_bytes(b"1\n")  # what udev would do after the export
        await wait_for(lambda: health(app).state == "connected", what="connected")
        return (d / "direction").read_text()

    direction, _ = run_async(with_app(cfg_with(tmp_path, {"type": "button-sysfs", "gpio": 23, "gpio_root": str(root)}), script))
    assert direction == "in"


def test_sysfs_explicit_value_path_active_high(tmp_path):
    value = tmp_path / "val"
    value.write_bytes(b"0\n")

    async def script(app):
        await wait_for(lambda: health(app).state == "connected", what="connected")
        value.write_bytes(b"1\n")
        await asyncio.sleep(0.6)  # long press
        value.write_bytes(b"0\n")
        await wait_for(lambda: health(app).counters.get("actions_failed", 0) == 1, what="failed action")
        value.write_bytes(b"garbage")
        await wait_for(lambda: health(app).counters.get("bad_reads", 0) >= 1, what="bad read counted")
        return dict(health(app).counters), health(app).detail

    c, detail = run_async(with_app(cfg_with(tmp_path, {"type": "button-sysfs", "value_path": str(value), "active_low": False}), script))[0]
    # Long press = map.save, and nothing was ever mapped: a clean failure, shown in status.
    assert c["long_presses"] == 1 and "no mapping session to save" in detail


# -- PCF8574 -----------------------------------------------------------------------------------------


class FakeBus:
    """smbus2.SMBus stand-in: a PCF8574 whose pins read back what was written, ANDed with what the
    outside world pulls low."""

    def __init__(self) -> None:
        self.latch = 0xFF
        self.pulled_low = 0
        self.writes: List[int] = []
        self.reads = 0
        self.fail_reads = 0
        self.closed = False

    def read_byte(self, addr: int) -> int:
        assert addr == 0x21
        if self.fail_reads:
            self.fail_reads -= 1
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        self.reads += 1
        return self.latch & ~self.pulled_low & 0xFF

    def write_byte(self, addr: int, value: int) -> None:
        assert addr == 0x21
        self.latch = value
        self.writes.append(value)

    def close(self) -> None:
        self.closed = True


def test_pcf8574_button_led_and_bus_errors(tmp_path, monkeypatch):
    buses: List[FakeBus] = []

    def open_bus(n: int) -> FakeBus:
        assert n == 3
        b = FakeBus()
        buses.append(b)
        return b

    monkeypatch.setattr(btn_gpio, "open_smbus", open_bus)

    async def script(app):
        await wait_for(lambda: health(app).state == "connected", what="connected")
        bus = buses[-1]
        assert bus.writes[0] == 0xFF  # every pin high: pin 2 becomes an input
        bus.pulled_low = 1 << 2  # press
        await asyncio.sleep(0.08)
        bus.pulled_low = 0
        await wait_for(lambda: app.mapping.state == "mapping", what="mapping")
        # LED on pin 5, active low: the latch has bit 5 cleared and the button's bit 2 still set.
        await wait_for(lambda: bus.latch == 0xFF & ~(1 << 5), what="LED on")
        bus.fail_reads = 3  # the expander stops answering
        await wait_for(lambda: health(app).state == "absent", what="lost")
        reason = health(app).detail
        await wait_for(lambda: len(buses) >= 2 and health(app).state == "connected", what="reconnected")
        return reason, bus.closed

    (reason, closed), _ = run_async(with_app(cfg_with(tmp_path, {"type": "button-pcf8574", "bus": 3, "address": 0x21,
                                                                "bit": 2, "led_bit": 5}), script))
    assert "Remote I/O error" in reason and closed
    assert buses[-1].latch == 0xFF  # LED off at shutdown


def test_feeder_without_a_loop_lists_actions(tmp_path):
    """The record/replay entry point decodes bytes the same way, with no loop running."""
    cfg = cfg_with(tmp_path, {"type": "button-evdev", "path": "/nonexistent"})

    class Ctx:
        name = "button"
        config = cfg.devices["button"]
        app = None

        class health:  # noqa: N801 - a minimal DeviceHealth stand-in
            counters: Dict[str, int] = {}
            state = "connected"
            detail = ""

            @classmethod
            def count(cls, k, n=1):
                cls.counters[k] = cls.counters.get(k, 0) + n

            @classmethod
            def set_counters(cls, d):
                cls.counters.update(d)

        raws: List[bytes] = []

        def raw(self, data, recv, source=""):
            self.raws.append(data)

    ctx = Ctx()
    feed = btn.feeder(ctx)
    rec = REC.pack(1, 0, btn_codec.EV_KEY, 256, 1) + REC.pack(1, 0, btn_codec.EV_SYN, 0, 0)
    feed(rec, 10.0, "")
    rel = REC.pack(1, 0, btn_codec.EV_KEY, 256, 0)
    feed(rel[:10], 10.2, "")
    feed(rel[10:], 10.2, "")
    ctx.button.handle(ctx.button.classifier.poll(10.5), 10.5)
    assert ctx.button.pending_actions == ["map.toggle"]
    assert len(ctx.raws) == 3
