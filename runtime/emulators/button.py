"""Button twins: the three button inputs as the real runners see them, pressed by a script.

* :class:`EvdevTwin` — a FIFO in a private folder; presses are ``struct input_event`` records
  (:func:`drivers.button.encode_event`: EV_KEY value 1/0 then EV_SYN) written to it, read by the
  real evdev runner with ``add_reader`` (``EVIOCGRAB`` fails on a FIFO and is only logged).
* :class:`SysfsTwin` — a value file (``1``/``0`` + newline) in a private folder, polled by the real
  sysfs runner.
* :class:`Pcf8574Twin` — a fake smbus2 bus whose ``read_byte`` returns the expander's pins (the
  button pin pulled low while pressed, when active low) and whose ``write_byte`` records the LED /
  buzzer outputs.

Each twin has ``press()`` / ``release()`` (tests, the control command) and :meth:`ButtonTwin.script`,
an asyncio loop that presses for ``duration`` every ``every`` seconds (``every = 0``: never, the
default, so a twin in a config does not toggle mapping by itself).
"""

from __future__ import annotations

import asyncio
import errno
import os
import shutil
import tempfile
import time
from typing import Any, Callable, Dict, List, Optional

from drivers.button import EV_KEY, EV_SYN, encode_event


class ButtonTwin:
    """The level of one emulated button and the script that moves it."""

    def __init__(self, active_low: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.active_low = active_low
        self.clock = clock
        self.pressed = False
        self.presses = 0

    def press(self) -> None:
        if not self.pressed:
            self.pressed = True
            self.presses += 1
            self._level(True)

    def release(self) -> None:
        if self.pressed:
            self.pressed = False
            self._level(False)

    def _level(self, pressed: bool) -> None:
        """Show the new level on the twin's wire (overridden)."""

    async def script(self, every: float, duration: float) -> None:
        """Press for ``duration`` s every ``every`` s (returns at once when ``every`` is 0)."""
        if every <= 0:
            return
        while True:
            await asyncio.sleep(every)
            self.press()
            await asyncio.sleep(duration)
            self.release()

    def close(self) -> None:
        """Release what the twin holds (files, fds)."""

    def stats(self) -> Dict[str, Any]:
        return {"pressed": self.pressed, "presses": self.presses}


class _TempDir:
    def __init__(self, prefix: str) -> None:
        self.dir = tempfile.mkdtemp(prefix=prefix)

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


class EvdevTwin(ButtonTwin):
    """input_event records through a FIFO (``path``), as ``/dev/input/eventN`` delivers them."""

    def __init__(self, key_code: int, event_size: int = 0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(False, clock)
        self.key_code = key_code
        self.event_size = event_size
        self._tmp = _TempDir("scout-evdev-")
        self.path = os.path.join(self._tmp.dir, "event0")
        os.mkfifo(self.path, 0o600)
        # O_RDWR on a FIFO opens at once on Linux and keeps a writer present, so the reader never
        # sees end-of-file between presses.
        self._fd: Optional[int] = os.open(self.path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def _level(self, pressed: bool) -> None:
        if self._fd is None:
            return
        t = self.clock()
        data = encode_event(t, EV_KEY, self.key_code, 1 if pressed else 0, self.event_size)
        data += encode_event(t, EV_SYN, 0, 0, self.event_size)
        try:
            os.write(self._fd, data)
        except BlockingIOError:  # nobody reads and the pipe is full: the press is lost, as on a dead reader
            pass

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._tmp.remove()


class SysfsTwin(ButtonTwin):
    """A sysfs-style value file (``path``) holding ``1`` or ``0``."""

    def __init__(self, active_low: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(active_low, clock)
        self._tmp = _TempDir("scout-gpio-")
        self.path = os.path.join(self._tmp.dir, "value")
        self._write(False)

    def _write(self, pressed: bool) -> None:
        high = pressed != self.active_low
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            os.pwrite(fd, b"1\n" if high else b"0\n", 0)  # 2 bytes in one write: never torn
        finally:
            os.close(fd)

    def _level(self, pressed: bool) -> None:
        self._write(pressed)

    def close(self) -> None:
        self._tmp.remove()


class Pcf8574Twin(ButtonTwin):
    """A PCF8574 on a fake bus: :meth:`factory` is the ``open_bus`` the runner takes."""

    def __init__(self, address: int, bit: int, active_low: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(active_low, clock)
        self.address = address
        self.bit = bit
        self.written: List[int] = []
        self.present = True

    def pins(self) -> int:
        """What the chip reads back: written levels, the button pin as the button holds it."""
        v = self.written[-1] if self.written else 0xFF
        low = self.pressed == self.active_low
        return v & ~(1 << self.bit) if low else v | (1 << self.bit)

    def factory(self, bus: int) -> "_FakeExpanderBus":
        if not self.present:
            raise FileNotFoundError(errno.ENOENT, f"/dev/i2c-{bus}: no such device (twin unplugged)")
        return _FakeExpanderBus(self)

    def stats(self) -> Dict[str, Any]:
        return {**super().stats(), "outputs": self.written[-1] if self.written else None}


class _FakeExpanderBus:
    """The subset of ``smbus2.SMBus`` the expander runner uses."""

    def __init__(self, chip: Pcf8574Twin) -> None:
        self.chip = chip
        self.closed = False

    def _check(self, addr: int) -> None:
        if self.closed or not self.chip.present or addr != self.chip.address:
            raise OSError(errno.EREMOTEIO, "Remote I/O error (no ACK)")

    def read_byte(self, addr: int) -> int:
        self._check(addr)
        return self.chip.pins()

    def write_byte(self, addr: int, value: int) -> None:
        self._check(addr)
        self.chip.written.append(value & 0xFF)

    def close(self) -> None:
        self.closed = True
