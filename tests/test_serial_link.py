"""drivers/serial_link.py over real ptys: reads, writes, backpressure, unplug/replug, silence, baud."""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path
from typing import Callable, List, Tuple

import pytest

from drivers.serial_link import SerialLink
from runtime.emulators.pty import PtyPort
from tests.conftest import eventually, run_async


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> bool:
    """This file's default deadline for :func:`tests.conftest.eventually`."""
    return await eventually(cond, timeout, 0.005)


class Rig:
    """A PtyPort (the device) and a SerialLink (the host) with everything they see recorded."""

    def __init__(self, tmp: Path, read_device: bool = True, **kw) -> None:
        self.to_device: List[bytes] = []
        self.port = PtyPort(str(tmp / "ttyEMU0"), on_data=self.to_device.append)
        self.read_device = read_device
        self.chunks: List[Tuple[bytes, float]] = []
        self.events: List[str] = []
        kw.setdefault("backoff_initial", 0.02)
        kw.setdefault("backoff_max", 0.1)
        self.link = SerialLink(
            self.port.path,
            kw.pop("baud", 115200),
            lambda b, t: self.chunks.append((b, t)),
            on_connect=lambda: self.events.append("connect"),
            on_lost=lambda r: self.events.append("lost: " + r),
            **kw,
        )
        self.task: "asyncio.Task | None" = None

    async def start(self, plug: bool = True) -> None:
        if plug:
            self.port.open()
        if self.read_device:
            self.port.attach()
        self.task = asyncio.ensure_future(self.link.run())
        if plug:
            assert await until(lambda: self.link.connected)

    async def stop(self) -> None:
        self.link.close()
        assert self.task is not None
        await asyncio.wait_for(self.task, 2.0)
        self.port.close()

    @property
    def received(self) -> bytes:
        return b"".join(c for c, _ in self.chunks)


def test_bytes_both_ways_unaltered(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        every = bytes(range(256)) * 4  # includes CR, LF, XON/XOFF, ^C, ^D: raw mode must pass all
        rig.port.write(every)
        assert rig.link.write(every)
        assert await until(lambda: len(rig.received) == len(every) and len(b"".join(rig.to_device)) == len(every))
        assert rig.received == every
        assert b"".join(rig.to_device) == every
        assert rig.link.counters["bytes_in"] == len(every)
        assert rig.link.counters["bytes_out"] == len(every)
        assert rig.events == ["connect"]
        await rig.stop()
        assert not rig.link.connected

    run_async(main())


def test_backlog_after_stall_is_drained_in_one_wakeup(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        for i in range(200):  # 200 × 11 bytes queue up while the loop does not run
            rig.port.write(bytes([0x55, i & 0xFF]) + b"\x00" * 9)
        time.sleep(0.2)  # a stalled loop
        t_resume = time.monotonic()
        assert await until(lambda: len(rig.received) == 2200)
        # Everything that was queued arrived in the first readiness callback, with a recv time taken
        # after the stall: the consumer is handed the whole backlog at once, not one read per wakeup.
        assert len(rig.chunks) == 1
        assert rig.chunks[0][1] >= t_resume
        await rig.stop()

    run_async(main())


def test_unplug_reports_and_reconnects(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        assert rig.link.write(b"x")
        rig.port.unplug()
        assert await until(lambda: not rig.link.connected)
        assert await until(lambda: any("cannot open" in e for e in rig.events))
        assert rig.events[1].startswith("lost: end of file") or rig.events[1].startswith("lost: read error")
        assert not rig.link.write(b"lost command")  # refused, never queued for later
        assert rig.link.counters["writes_refused_disconnected"] == 1
        rig.port.open()  # replug: new pty, same path
        assert await until(lambda: rig.link.connected)
        rig.port.write(b"back")
        assert await until(lambda: rig.received.endswith(b"back"))
        assert rig.events[0] == "connect"
        assert rig.events[1].startswith("lost: ")
        assert rig.events[-1] == "connect"
        assert rig.link.counters["connects"] == 2
        assert rig.link.counters["disconnects"] == 1
        assert rig.link.counters["open_failures"] >= 1
        # nothing written while disconnected reached the new connection
        await asyncio.sleep(0.05)
        assert b"lost command" not in b"".join(rig.to_device)
        await rig.stop()

    run_async(main())


def test_missing_port_at_start_then_appears(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start(plug=False)
        assert await until(lambda: rig.link.counters["open_failures"] >= 2)
        assert len([e for e in rig.events if e.startswith("lost")]) == 1  # reported once, not per retry
        assert "No such file or directory" in rig.events[0]
        rig.port.open()
        rig.port.attach()
        assert await until(lambda: rig.link.connected)
        assert rig.events[-1] == "connect"
        await rig.stop()

    run_async(main())


def test_silence_timeout_closes_and_reopens(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path, silence_timeout=0.4)
        await rig.start()
        for _ in range(30):  # data keeps it alive for longer than the timeout
            rig.port.write(b"a")
            await asyncio.sleep(0.02)
        assert rig.link.counters["silence_timeouts"] == 0
        assert await until(lambda: rig.link.counters["silence_timeouts"] >= 1, 3.0)
        assert await until(lambda: any("no data for" in e for e in rig.events))
        assert await until(lambda: rig.link.connected)  # reopened
        assert rig.link.counters["connects"] >= 2
        await rig.stop()

    run_async(main())


def test_write_backpressure_is_bounded_and_counted(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path, read_device=False, max_write_buffer=1000)
        await rig.start()
        block = b"B" * 100
        accepted = 0
        refused = 0
        # The kernel moves pty data between its buffers asynchronously, so top the link up until
        # the line is really full (pending output no longer shrinks between two looks).
        last_pending = -1
        for _ in range(100):
            for _ in range(2000):
                if rig.link.write(block):
                    accepted += 1
                else:
                    refused += 1
                    break
            await asyncio.sleep(0.03)
            if rig.link.pending_output == last_pending:
                break
            last_pending = rig.link.pending_output
        assert refused > 0
        assert rig.link.counters["write_overflows"] == refused
        assert 0 < rig.link.pending_output <= 1000
        assert not await rig.link.drain(timeout=0.05)  # the device still does not read
        # Now the device reads: everything accepted arrives, in order, and drain() completes.
        rig.port.attach()
        assert await rig.link.drain(timeout=2.0)
        assert await until(lambda: len(b"".join(rig.to_device)) == accepted * 100)
        assert set(b"".join(rig.to_device)) == {ord("B")}
        await rig.stop()

    run_async(main())


def test_pending_output_is_discarded_on_loss(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path, read_device=False, max_write_buffer=1 << 20)
        await rig.start()
        while rig.link.pending_output == 0:
            assert rig.link.write(b"C" * 4096)
        rig.port.unplug()
        assert await until(lambda: not rig.link.connected)
        assert rig.link.pending_output == 0
        assert rig.link.counters["write_bytes_discarded"] > 0
        await rig.stop()

    run_async(main())


def test_reopen_at_new_baud(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        assert rig.port.slave_baud() == 115200
        rig.link.reopen(baud=9600)
        assert await until(lambda: rig.link.counters["connects"] == 2 and rig.link.connected)
        assert rig.port.slave_baud() == 9600
        assert rig.link.baud == 9600
        assert await until(lambda: any("9600" in e for e in rig.events))
        await rig.stop()

    run_async(main())


def test_exclusive_open(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        lost: List[str] = []
        other = SerialLink(rig.port.path, 115200, lambda b, t: None, on_lost=lost.append, backoff_initial=0.02)
        task = asyncio.ensure_future(other.run())
        assert await until(lambda: bool(lost))
        assert not other.connected
        assert "lock" in lost[0].lower()
        other.close()
        await asyncio.wait_for(task, 2.0)
        await rig.stop()

    run_async(main())


def test_write_sync_last_resort(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        assert rig.link.write_sync(b"STOP\n")
        assert await until(lambda: b"".join(rig.to_device) == b"STOP\n")
        await rig.stop()
        assert not rig.link.write_sync(b"STOP\n")  # closed: nothing to write to

    run_async(main())


def test_cancel_closes_port(tmp_path: Path) -> None:
    async def main() -> None:
        rig = Rig(tmp_path)
        await rig.start()
        fd = rig.link.fd
        assert fd is not None
        assert rig.task is not None
        rig.task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await rig.task
        assert not rig.link.connected
        with pytest.raises(OSError):
            os.fstat(fd)
        rig.port.close()

    run_async(main())


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        SerialLink("/dev/null", 0, lambda b, t: None)
    with pytest.raises(ValueError):
        SerialLink("/dev/null", 9600, lambda b, t: None, silence_timeout=0)
