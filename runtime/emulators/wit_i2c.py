"""A WitMotion I²C IMU twin: a fake smbus2 bus that answers the register block from simulated motion.

What the WT61C emulator does for the serial line this does for I²C: ``read_i2c_block_data(addr,
0x34, 24)`` returns AX..Yaw (:func:`drivers.wit_i2c.encode_block`) of the motion at the time of the
read, so the real :class:`drivers.wit_i2c.WitI2cTransport` (its thread, stamping, repeat detection,
error handling) runs unchanged against it. Writes are honoured where they change what the device
reports: KEY unlock, then CALSW = 4 zeroes the device yaw; CALSW = 1 / 0 starts and ends a
calibration (recorded only). A read at another address raises ``OSError`` (no ACK), as on a bus with
nothing there; :meth:`WitI2cBusEmulator.unplug` makes every transaction fail that way.

The device updates its registers at ``update_rate`` (as the real one does at its output rate): reads
between updates return the same block, which the transport counts as repeats. White noise on the
accelerometer and gyro (``noise``, as the MPU6050 behind it has) makes consecutive updates differ even at
rest, as on hardware; without it a device at rest would look frozen to the transport.
"""

from __future__ import annotations

import errno
import math
import random
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from drivers import wit_i2c
from runtime.emulators.wt61c import ScriptedMotion

Vec3 = Tuple[float, float, float]
Motion = Callable[[float], Tuple[Vec3, Vec3, Vec3]]


class WitI2cBusEmulator:
    """The device on the bus; :meth:`factory` is the ``bus_factory`` the transport takes."""

    def __init__(
        self,
        motion: Motion,
        address: int = wit_i2c.DEFAULT_ADDRESS,
        update_rate: float = 200.0,
        clock: Callable[[], float] = time.monotonic,
        gyro_bias: Vec3 = (0.0, 0.0, 0.0),
        noise: bool = True,
        seed: int = 0,
        accel_noise: float = 0.01,
        gyro_noise: float = math.radians(0.05),
    ) -> None:
        self.motion = motion
        self.address = address
        self.period = 1.0 / update_rate
        self.clock = clock
        self.gyro_bias = gyro_bias
        self.accel_noise = accel_noise if noise else 0.0
        self.gyro_noise = gyro_noise if noise else 0.0
        self._rng = random.Random(seed)
        self._cache: Tuple[float, bytes] = (math.nan, b"")
        self.yaw_offset = 0.0
        self.unlocked = False
        self.calibrating = False
        self.present = True
        self.writes: List[Tuple[int, int]] = []
        self.reads = 0
        self.opened = 0
        self._lock = threading.Lock()

    def factory(self, bus: int) -> "_FakeSmbus":
        if not self.present:
            raise FileNotFoundError(errno.ENOENT, f"/dev/i2c-{bus}: no such device (twin unplugged)")
        self.opened += 1
        return _FakeSmbus(self)

    def unplug(self) -> None:
        self.present = False

    def replug(self) -> None:
        self.present = True

    def block(self) -> bytes:
        """The register block as of now (quantised to the device's update grid)."""
        t = math.floor(self.clock() / self.period) * self.period
        if t == self._cache[0]:
            return self._cache[1]
        f, g, rpy = self.motion(t)
        gauss = self._rng.gauss
        an, gn, b = self.accel_noise, self.gyro_noise, self.gyro_bias
        accel = tuple(f[i] + gauss(0.0, an) for i in range(3)) if an > 0 else f
        gyro = tuple(g[i] + b[i] + (gauss(0.0, gn) if gn > 0 else 0.0) for i in range(3))
        block = wit_i2c.encode_block(accel, gyro, (rpy[0], rpy[1], rpy[2] - self.yaw_offset))
        self._cache = (t, block)
        return block

    def write(self, reg: int, value: int) -> None:
        with self._lock:
            self.writes.append((reg, value))
            if reg == wit_i2c.REG_KEY:
                self.unlocked = value == wit_i2c.KEY_UNLOCK
                return
            if not self.unlocked:
                return
            if reg == wit_i2c.REG_CALSW:
                if value == wit_i2c.CALSW_ZERO_YAW:
                    self.yaw_offset = self.motion(self.clock())[2][2]
                self.calibrating = value == wit_i2c.CALSW_GYRO_ACC

    def stats(self) -> Dict[str, Any]:
        return {"reads": self.reads, "writes": len(self.writes), "opened": self.opened, "present": self.present}


class _FakeSmbus:
    """The subset of ``smbus2.SMBus`` the transport uses."""

    def __init__(self, dev: WitI2cBusEmulator) -> None:
        self.dev = dev
        self.closed = False

    def _check(self, addr: int) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        if not self.dev.present or addr != self.dev.address:
            raise OSError(errno.EREMOTEIO, "Remote I/O error (no ACK)")

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> List[int]:
        self._check(addr)
        if reg != wit_i2c.REG_AX:
            return [0] * length
        self.dev.reads += 1
        return list(self.dev.block()[:length])

    def write_i2c_block_data(self, addr: int, reg: int, data: Sequence[int]) -> None:
        self._check(addr)
        self.dev.write(reg, int(data[0]) | (int(data[1]) << 8 if len(data) > 1 else 0))

    def close(self) -> None:
        self.closed = True


def scripted_motion(speed: float = 1.0, t0: Optional[float] = None) -> Motion:
    """The WT61C emulator's 30 s script (one source of truth for the built-in motion) as a function of host time (for runs without a scenario)."""
    script = ScriptedMotion()
    start = time.monotonic() if t0 is None else t0
    return lambda t: script.motion_at((t - start) * speed)
