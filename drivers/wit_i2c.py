"""WitMotion IMUs over I²C (JY901 / WT901 / JY61P "standard protocol" register map) through smbus2.

Register facts (../shared/protocols.md §3.4, from WITMOTION/WitStandardProtocol_JY901: REG.h,
wit_c_sdk.c): 7-bit address 0x50 by default; each register is a 16-bit little-endian word;
AX AY AZ at 0x34-0x36 (×16/32768 g), GX GY GZ at 0x37-0x39 (×2000/32768 °/s), HX HY HZ at 0x3A-0x3C
(magnetometer), Roll Pitch Yaw at 0x3D-0x3F (×180/32768 °). Writes need the KEY register (0x69) set to
0xB588 first; CALSW (0x01) selects calibration; ORIENT (0x23) the mounting; SAVE (0x00) keeps settings.
(No register map is known for the JY61/WT61C themselves: protocols.md §6.3.)

Why it is built this way:

* **One block read per sample**, ``read_i2c_block_data(addr, 0x34, 24)``: AX..Yaw in a single bus
  transaction, because separate reads can return registers from different device updates (torn data).
* **A small dedicated thread** does the bus I/O at the configured rate on a fixed time grid: an I²C
  transaction blocks in the kernel for ~0.5 ms at 400 kHz, and a stuck bus can block much longer; none
  of that may happen on the event loop. Results go to the loop with ``call_soon_threadsafe``; register
  writes are queued to the same thread so the bus is never used from two threads.
* **Stamping**: the midpoint of the transaction on the host clock (the registers were latched
  somewhere inside it), ``recv`` its end.
* **Stale and reconnect**: a block identical to the previous one is not a new reading (a frozen
  device or a poll faster than its update rate) and is not published, so a device that stops updating
  turns ``stale`` in status. ``max_errors`` consecutive bus errors close the bus, report it lost and
  reopen it with exponential backoff until reads succeed again.

The conversion (:func:`decode_block`) is a pure function; the transport takes a ``bus_factory`` so
tests run it against a fake bus object.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import struct
import threading
import time
from concurrent.futures import Future
from typing import Any, Callable, Dict, List, Optional, Sequence

from runtime.messages import ImuSample

log = logging.getLogger("scout.i2c")

REG_AX = 0x34
BLOCK_REGISTERS = 12  # AX AY AZ GX GY GZ HX HY HZ Roll Pitch Yaw
BLOCK_LEN = 2 * BLOCK_REGISTERS
DEFAULT_ADDRESS = 0x50

REG_SAVE = 0x00
REG_CALSW = 0x01
REG_ORIENT = 0x23
REG_KEY = 0x69
KEY_UNLOCK = 0xB588
CALSW_NORMAL = 0
CALSW_GYRO_ACC = 1
CALSW_ZERO_YAW = 4

_G = 9.80665
ACC_SCALE = 16.0 * _G / 32768.0
GYRO_SCALE = math.radians(2000.0) / 32768.0
ANGLE_SCALE = math.pi / 32768.0
_unpack = struct.Struct("<12h").unpack


def decode_block(
    block: Sequence[int], stamp: float, recv: float, device: str = "wit-i2c", frame_id: str = "imu_link"
) -> ImuSample:
    """24 bytes read from register 0x34 -> :class:`ImuSample` in SI units (REP-145)."""
    if len(block) != BLOCK_LEN:
        raise ValueError(f"expected {BLOCK_LEN} bytes from register 0x34, got {len(block)}")
    v = _unpack(bytes(block))
    return ImuSample(
        stamp=stamp,
        recv=recv,
        device=device,
        frame_id=frame_id,
        accel=(v[0] * ACC_SCALE, v[1] * ACC_SCALE, v[2] * ACC_SCALE),
        gyro=(v[3] * GYRO_SCALE, v[4] * GYRO_SCALE, v[5] * GYRO_SCALE),
        device_rpy=(v[9] * ANGLE_SCALE, v[10] * ANGLE_SCALE, v[11] * ANGLE_SCALE),
    )


class WitI2cDecoder:
    """The :class:`drivers.codec.Codec` shape around :func:`decode_block`: one 24-byte block per feed.

    ``stamp`` defaults to ``recv``; the transport passes the transaction's midpoint. Stamps never go
    backwards (a late thread wake-up cannot reorder samples).
    """

    def __init__(self, device: str = "wit-i2c", frame_id: str = "imu_link") -> None:
        self.device = device
        self.frame_id = frame_id
        self._last_stamp = -math.inf
        self.blocks = 0
        self.bad_length = 0

    def feed(self, data: bytes, recv: float, stamp: Optional[float] = None) -> List[ImuSample]:
        if len(data) != BLOCK_LEN:
            self.bad_length += 1
            return []
        t = max(recv if stamp is None else stamp, self._last_stamp)
        self._last_stamp = t
        self.blocks += 1
        return [decode_block(data, t, recv, self.device, self.frame_id)]

    def counters(self) -> Dict[str, int]:
        return {"blocks": self.blocks, "bad_length": self.bad_length}


def encode_block(accel: Sequence[float], gyro: Sequence[float], rpy: Sequence[float],
                 mag: Sequence[int] = (0, 0, 0)) -> bytes:
    """The inverse of :func:`decode_block` (for fakes and tests); values saturate at full scale."""

    def q(x: float, scale: float) -> int:
        return max(-32768, min(32767, int(round(x / scale))))

    regs = [q(a, ACC_SCALE) for a in accel] + [q(g, GYRO_SCALE) for g in gyro] + list(mag)
    regs += [q(math.remainder(r, 2 * math.pi), ANGLE_SCALE) for r in rpy]
    return struct.pack("<12h", *regs)


def plausible(block: bytes) -> bool:
    """All 0x00 or all 0xFF is what a bus returns with nothing answering properly; not a reading."""
    return block.count(0) != len(block) and block.count(0xFF) != len(block)


BlockCallback = Callable[[bytes, float, float], None]


class WitI2cTransport:
    """Polls AX..Yaw at ``rate`` Hz in a dedicated thread and hands blocks to the loop.

    ``on_block(block, stamp, recv)``, ``on_connect()`` and ``on_lost(reason)`` run on the event loop.
    ``bus_factory(bus_number)`` returns an object with smbus2's ``read_i2c_block_data``,
    ``write_i2c_block_data`` and ``close``.
    """

    def __init__(
        self,
        bus: int,
        address: int,
        rate: float,
        on_block: BlockCallback,
        *,
        on_connect: Optional[Callable[[], None]] = None,
        on_lost: Optional[Callable[[str], None]] = None,
        bus_factory: Optional[Callable[[int], Any]] = None,
        max_errors: int = 3,
        backoff_initial: float = 0.1,
        backoff_max: float = 5.0,
        name: str = "",
    ) -> None:
        if rate <= 0:
            raise ValueError("rate must be > 0")
        if not 0x03 <= address <= 0x77:
            raise ValueError("7-bit I²C address must be in 0x03..0x77")
        self.bus = bus
        self.address = address
        self.rate = rate
        self.on_block = on_block
        self.on_connect = on_connect
        self.on_lost = on_lost
        self.bus_factory = bus_factory or _smbus2_factory
        self.max_errors = max(1, max_errors)
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self.name = name or f"i2c-{bus}@{address:#04x}"
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._writes: "queue.Queue[tuple]" = queue.Queue(maxsize=64)
        self._last_block: Optional[bytes] = None
        self.connected = False
        self.counters: Dict[str, int] = {
            "reads": 0,
            "read_errors": 0,
            "repeated_reads": 0,
            "implausible_reads": 0,
            "connects": 0,
            "disconnects": 0,
            "open_failures": 0,
            "writes": 0,
            "write_errors": 0,
            "late_polls": 0,
        }

    # -- loop side ------------------------------------------------------------------------------
    async def run(self) -> None:
        """Run the polling thread until cancelled."""
        self._loop = asyncio.get_running_loop()
        self._stop.clear()
        self._thread = threading.Thread(target=self._worker, name=f"scout-{self.name}", daemon=True)
        self._thread.start()
        try:
            await asyncio.Event().wait()  # until cancelled
        finally:
            self._stop.set()
            thread = self._thread
            if thread is not None:
                await asyncio.get_running_loop().run_in_executor(None, thread.join, 2.0)
            self._thread = None

    def write_register(self, reg: int, value: int) -> "asyncio.Future[None]":
        """Queue a 16-bit register write (done by the bus thread between reads); await the result."""
        if self._loop is None or self._thread is None:
            raise RuntimeError("the I²C transport is not running")
        fut: Future = Future()
        try:
            self._writes.put_nowait((reg & 0xFF, value & 0xFFFF, fut))
        except queue.Full:
            raise RuntimeError("too many register writes pending") from None
        return asyncio.wrap_future(fut, loop=self._loop)

    async def write_registers(self, writes: Sequence[tuple]) -> None:
        """Several writes in order, each awaited (e.g. unlock, write, save)."""
        for reg, value in writes:
            await self.write_register(reg, value)

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(_safe_call, fn, *args)
        except RuntimeError:  # the loop closed meanwhile
            pass

    # -- thread side ----------------------------------------------------------------------------
    def _worker(self) -> None:
        backoff = self.backoff_initial
        last_reason = ""
        while not self._stop.is_set():
            try:
                bus = self.bus_factory(self.bus)
            except (OSError, ValueError) as e:
                self.counters["open_failures"] += 1
                reason = f"cannot open I²C bus {self.bus}: {e}"
                if reason != last_reason and self.on_lost is not None:
                    self._post(self.on_lost, reason)
                last_reason = reason
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.backoff_max)
                continue
            reason = self._poll(bus)
            try:
                bus.close()
            except Exception:  # noqa: BLE001 - closing a broken bus may fail any way
                pass
            if self.connected:
                self.connected = False
                self.counters["disconnects"] += 1
                backoff = self.backoff_initial
            if self._stop.is_set():
                break
            if reason != last_reason and self.on_lost is not None:
                self._post(self.on_lost, reason)
            last_reason = reason
            self._stop.wait(backoff)
            backoff = min(backoff * 2, self.backoff_max)

    def _poll(self, bus: Any) -> str:
        """Read at the configured rate until too many consecutive errors; returns why it stopped."""
        period = 1.0 / self.rate
        nxt = time.monotonic()
        errors = 0
        last_error = ""
        while not self._stop.is_set():
            self._do_writes(bus)
            t0 = time.monotonic()
            try:
                data = bus.read_i2c_block_data(self.address, REG_AX, BLOCK_LEN)
            except OSError as e:
                self.counters["read_errors"] += 1
                errors += 1
                last_error = f"{e.strerror or e}" if isinstance(e, OSError) else str(e)
                if errors >= self.max_errors:
                    return f"{errors} consecutive read errors at {self.address:#04x} on bus {self.bus}: {last_error}"
            else:
                t1 = time.monotonic()
                errors = 0
                block = bytes(data)
                self.counters["reads"] += 1
                if not self.connected:
                    self.connected = True
                    self.counters["connects"] += 1
                    if self.on_connect is not None:
                        self._post(self.on_connect)
                if len(block) != BLOCK_LEN or not plausible(block):
                    self.counters["implausible_reads"] += 1
                elif block == self._last_block:
                    self.counters["repeated_reads"] += 1
                else:
                    self._last_block = block
                    self._post(self.on_block, block, 0.5 * (t0 + t1), t1)
            nxt += period
            now = time.monotonic()
            if nxt < now:  # behind (slow bus, stalled host): skip ahead rather than burst
                self.counters["late_polls"] += 1
                nxt = now
            self._stop.wait(max(0.0, nxt - now))
        return "stopped"

    def _do_writes(self, bus: Any) -> None:
        while True:
            try:
                reg, value, fut = self._writes.get_nowait()
            except queue.Empty:
                return
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                bus.write_i2c_block_data(self.address, reg, [value & 0xFF, value >> 8])
            except OSError as e:
                self.counters["write_errors"] += 1
                fut.set_exception(e)
            else:
                self.counters["writes"] += 1
                fut.set_result(None)

    def stats(self) -> Dict[str, Any]:
        out: Dict[str, Any] = dict(self.counters)
        out["connected"] = self.connected
        return out


def _safe_call(fn: Callable[..., None], *args: Any) -> None:
    try:
        fn(*args)
    except Exception:  # noqa: BLE001 - a callback bug must not kill the loop's handle
        log.exception("I²C callback failed")


def _smbus2_factory(bus: int) -> Any:
    from smbus2 import SMBus

    return SMBus(bus)


def calibration_writes(start: bool) -> List[tuple]:
    """Register writes that start (unlock, CALSW=1) or end (CALSW=0, save) the gyro+acc calibration."""
    if start:
        return [(REG_KEY, KEY_UNLOCK), (REG_CALSW, CALSW_GYRO_ACC)]
    return [(REG_KEY, KEY_UNLOCK), (REG_CALSW, CALSW_NORMAL), (REG_SAVE, 0)]


def zero_yaw_writes() -> List[tuple]:
    """Unlock, CALSW=4 (Z-angle zero). Not saved: a yaw reference is not a setting."""
    return [(REG_KEY, KEY_UNLOCK), (REG_CALSW, CALSW_ZERO_YAW)]


def mount_writes(mounting: str) -> List[tuple]:
    """Unlock, ORIENT = 0 horizontal / 1 vertical, save."""
    if mounting not in ("horizontal", "vertical"):
        raise ValueError(f"mounting must be 'horizontal' or 'vertical', not {mounting!r}")
    return [(REG_KEY, KEY_UNLOCK), (REG_ORIENT, 0 if mounting == "horizontal" else 1), (REG_SAVE, 0)]
