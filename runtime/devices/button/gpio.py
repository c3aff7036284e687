"""Outputs and level sources: sysfs GPIO lines and the PCF8574 expander's output byte.
"""

from __future__ import annotations

import errno
import os
from typing import Any, Optional

from .config import Pcf8574ButtonConfig

# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


class SysfsGpio:
    """A sysfs GPIO line (``gpio_root/gpioN``): export, direction, value as an open fd."""

    def __init__(self, root: str, number: int, direction: str) -> None:
        self.root = root
        self.number = number
        self.direction = direction
        self.fd: Optional[int] = None

    @property
    def path(self) -> str:
        return os.path.join(self.root, f"gpio{self.number}")

    def open(self) -> None:
        """Export (if needed) and open the value file; raises OSError with the reason."""
        value = os.path.join(self.path, "value")
        if not os.path.exists(value):
            try:
                with open(os.path.join(self.root, "export"), "w") as f:
                    f.write(str(self.number))
            except OSError as e:
                if e.errno != errno.EBUSY:  # EBUSY: already exported
                    raise
            if not os.path.exists(value):
                # udev creates (and chowns) the line's files shortly after the export; the caller
                # retries with backoff instead of blocking the loop here.
                raise FileNotFoundError(errno.ENOENT, f"exported gpio{self.number}, {value} not there yet")
        try:
            with open(os.path.join(self.path, "direction"), "w") as f:
                f.write(self.direction)
        except FileNotFoundError:
            pass
        except OSError as e:
            if e.errno not in (errno.EACCES, errno.EPERM, errno.EBUSY, errno.EINVAL):
                raise
        self.fd = os.open(value, (os.O_RDWR if self.direction == "out" else os.O_RDONLY) | os.O_CLOEXEC)

    def read(self) -> bytes:
        assert self.fd is not None
        return os.pread(self.fd, 8, 0)

    def write(self, level: bool) -> None:
        if self.fd is None:
            return
        os.pwrite(self.fd, b"1" if level else b"0", 0)

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None


def open_smbus(bus: int) -> Any:
    """The I²C bus (smbus2). A module-level indirection so tests can pass a fake bus."""
    from smbus2 import SMBus  # third-party, needed only where an expander button is configured

    return SMBus(bus)


# -- PCF8574 -------------------------------------------------------------------------------------


class _Expander:
    """The expander's output byte: inputs and unused pins stay 1 (quasi-bidirectional inputs)."""

    def __init__(self, bus: Any, cfg: Pcf8574ButtonConfig) -> None:
        self.bus = bus
        self.cfg = cfg
        self.value = 0xFF
        self.written: Optional[int] = None

    def set_outputs(self, led: bool, buzz: bool) -> None:
        v = 0xFF
        c = self.cfg
        for bit, on in ((c.led_bit, led), (c.buzzer_bit, buzz)):
            if bit >= 0 and on == c.outputs_active_low:
                v &= ~(1 << bit)
        self.value = v
        if v != self.written:
            self.bus.write_byte(c.address, v)
            self.written = v
