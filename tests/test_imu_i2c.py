"""drivers/wit_i2c.py and the ``wit-i2c`` device against a fake smbus2 bus object."""

from __future__ import annotations

import asyncio
import math
import struct
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import pytest

from drivers import wit_i2c as w
from runtime.messages import ImuSample
from tests.conftest import eventually, run_async

G = 9.80665


class FakeBus:
    """Enough of smbus2.SMBus: a JY901 register file, writes recorded, faults on demand."""

    def __init__(self, bus: int, regs: Dict[int, int], lock: threading.Lock) -> None:
        self.bus = bus
        self.regs = regs
        self.lock = lock
        self.fail = False
        self.reads = 0
        self.writes: List[Tuple[int, int, List[int]]] = []
        self.closed = False

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> List[int]:
        with self.lock:
            if self.fail or addr != 0x50:
                raise OSError(121, "Remote I/O error")
            self.reads += 1
            out = []
            for k in range(length // 2):
                v = self.regs.get(reg + k, 0) & 0xFFFF
                out += [v & 0xFF, v >> 8]
            return out

    def write_i2c_block_data(self, addr: int, reg: int, data: List[int]) -> None:
        with self.lock:
            if self.fail:
                raise OSError(121, "Remote I/O error")
            self.writes.append((addr, reg, list(data)))
            self.regs[reg] = data[0] | (data[1] << 8)

    def close(self) -> None:
        self.closed = True


class FakeDevice:
    """A fake device that updates its registers (like a real one at 200 Hz) from a thread-safe state."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.regs: Dict[int, int] = {}
        self.buses: List[FakeBus] = []
        self.absent = False
        self.counter = 0
        self.set(accel=(0.0, 0.0, G), gyro=(0.0, 0.0, 0.1), rpy=(0.0, 0.0, 0.5))

    def set(self, accel, gyro, rpy) -> None:
        block = w.encode_block(accel, gyro, rpy)
        vals = struct.unpack("<12h", block)
        with self.lock:
            for k, v in enumerate(vals):
                self.regs[0x34 + k] = v & 0xFFFF

    def tick(self) -> None:
        """A new reading: nudge the magnetometer so the block changes."""
        with self.lock:
            self.counter += 1
            self.regs[0x3A] = self.counter & 0x7FFF

    def factory(self, bus: int) -> FakeBus:
        if self.absent:
            raise OSError(2, "No such file or directory: /dev/i2c-%d" % bus)
        b = FakeBus(bus, self.regs, self.lock)
        self.buses.append(b)
        return b


def test_decode_block_scales_and_signs() -> None:
    regs = [2048, -2048, 32767, -32768, 16384, 1, 0, 0, 0, 16384, -16384, -32768]
    block = struct.pack("<12h", *regs)
    s = w.decode_block(block, 1.0, 1.1, "i2c", "imu_link")
    assert s.accel == pytest.approx((G, -G, 16 * G * 32767 / 32768))
    assert s.gyro == pytest.approx((-math.radians(2000), math.radians(1000), math.radians(2000) / 32768))
    assert s.device_rpy == pytest.approx((math.pi / 2, -math.pi / 2, -math.pi))
    assert s.stamp == 1.0 and s.recv == 1.1 and s.frame_id == "imu_link"
    with pytest.raises(ValueError):
        w.decode_block(block[:20], 0, 0)
    assert not w.plausible(bytes(24)) and not w.plausible(b"\xff" * 24) and w.plausible(block)


def test_command_register_writes() -> None:
    assert w.calibration_writes(True) == [(0x69, 0xB588), (0x01, 1)]
    assert w.calibration_writes(False) == [(0x69, 0xB588), (0x01, 0), (0x00, 0)]
    assert w.zero_yaw_writes() == [(0x69, 0xB588), (0x01, 4)]
    assert w.mount_writes("vertical") == [(0x69, 0xB588), (0x23, 1), (0x00, 0)]
    with pytest.raises(ValueError):
        w.mount_writes("upside-down")


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> bool:
    """This file's default deadline for :func:`tests.conftest.eventually`."""
    return await eventually(cond, timeout, 0.005)


def test_transport_polls_skips_repeats_and_reconnects() -> None:
    async def main() -> None:
        dev = FakeDevice()
        blocks: List[Tuple[bytes, float, float]] = []
        events: List[str] = []
        loop_thread = threading.get_ident()
        threads = set()

        def on_block(b: bytes, stamp: float, recv: float) -> None:
            threads.add(threading.get_ident())
            blocks.append((b, stamp, recv))

        tr = w.WitI2cTransport(
            1, 0x50, 200.0, on_block,
            on_connect=lambda: events.append("connect"), on_lost=lambda r: events.append("lost: " + r),
            bus_factory=dev.factory, max_errors=2, backoff_initial=0.01, backoff_max=0.05,
        )
        task = asyncio.ensure_future(tr.run())
        assert await until(lambda: events == ["connect"])
        # The device does not update: repeated blocks are not new readings.
        await asyncio.sleep(0.1)
        assert len(blocks) == 1
        assert tr.counters["repeated_reads"] > 5
        for _ in range(10):
            dev.tick()
            await asyncio.sleep(0.02)
        assert len(blocks) >= 8
        assert threads == {loop_thread}  # callbacks run on the loop, not the bus thread
        assert all(b[1] <= b[2] for b in blocks)  # stamp (midpoint) before recv (end)
        # Unplug: reads fail -> lost after max_errors, bus closed, reopened with backoff.
        dev.buses[-1].fail = True
        dev.absent = True
        assert await until(lambda: any(e.startswith("lost: 2 consecutive read errors") for e in events))
        assert await until(lambda: any("cannot open I²C bus 1" in e for e in events))
        assert dev.buses[0].closed
        n = len(blocks)
        dev.absent = False
        dev.tick()
        assert await until(lambda: events[-1] == "connect" and len(blocks) > n)
        assert tr.counters["connects"] == 2 and tr.counters["disconnects"] == 1
        # Register writes go through the bus thread, in order.
        await tr.write_registers(w.zero_yaw_writes())
        assert dev.buses[-1].writes == [(0x50, 0x69, [0x88, 0xB5]), (0x50, 0x01, [4, 0])]
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert tr._thread is None

    run_async(main())


def test_transport_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        w.WitI2cTransport(1, 0x50, 0, lambda *a: None)
    with pytest.raises(ValueError):
        w.WitI2cTransport(1, 0x90, 100, lambda *a: None)


def test_wit_i2c_device_publishes_and_goes_stale(run_dir) -> None:
    from runtime import config as config_mod
    from runtime.app import App
    from runtime.devices.wt61c import i2c as devmod
    from runtime.devices.base import DeviceContext

    async def main() -> None:
        cfg = config_mod.parse(
            {
                "control": {"socket": str(run_dir / "s.sock")},
                "devices": {"imu": {"type": "wit-i2c", "bus": 3, "rate": 100.0, "stale_after": 0.2,
                                    "frame": "base_link", "mounting_rpy": [0.0, 0.0, math.pi / 2]}},
            }
        )
        app = App(cfg)
        ctx = DeviceContext(app, "imu", cfg.devices["imu"])
        dev = FakeDevice()
        dev.set(accel=(1.0, 0.0, G), gyro=(0.1, 0.0, 0.0), rpy=(0.0, 0.0, 0.0))
        imu = devmod.I2cImu(ctx, cfg.devices["imu"], bus_factory=dev.factory)
        sub = app.bus.subscribe("imu", "test", depth=100, policy="all")

        async def ticker() -> None:
            while True:
                dev.tick()
                await asyncio.sleep(0.01)

        tk = asyncio.ensure_future(ticker())
        task = asyncio.ensure_future(imu.run())
        msg = await asyncio.wait_for(sub.get(), 3.0)
        assert isinstance(msg, ImuSample) and msg.device == "imu" and msg.frame_id == "base_link"
        # mounting yaw +90°: imu x -> base y
        assert msg.accel == pytest.approx((0.0, 1.0, G), abs=0.01)
        assert msg.gyro == pytest.approx((0.0, 0.1, 0.0), abs=0.001)
        assert ctx.health.state == "connected"
        await asyncio.sleep(0.3)
        assert ctx.health.counters["reads"] > 5
        # The device freezes (registers stop changing): nothing new is published -> stale.
        tk.cancel()
        await asyncio.sleep(0.4)
        assert ctx.health.state == "stale"
        # Commands through the device wrapper: calibration writes with the configured pause.
        imu.cfg = msgspec_replace(imu.cfg, calibration_time=0.01)
        res = await imu.calibrate()
        assert res["calibrated"]
        regs_written = [wr[1] for wr in dev.buses[-1].writes]
        assert regs_written == [0x69, 0x01, 0x69, 0x01, 0x00]
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    run_async(main())


def msgspec_replace(obj: Any, **kw: Any) -> Any:
    import msgspec

    return msgspec.structs.replace(obj, **kw)
