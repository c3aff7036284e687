"""Button inputs, sans-IO: Linux ``struct input_event`` records and sysfs GPIO values -> levels.

``struct input_event`` (linux/include/uapi/linux/input.h): ``struct timeval`` (two C ``long``) then
``__u16 type``, ``__u16 code``, ``__s32 value`` = 24 bytes on 64-bit userspace, 16 on 32-bit (where
the kernel keeps 32-bit seconds even with a 64-bit time_t libc). ``EV_KEY`` = 1 with value 1 press,
0 release, 2 autorepeat. The record size cannot be told from the bytes alone, so a reader states it
(0 = this process's native size, which is what the kernel writes to it).

:class:`InputEventDecoder` follows :class:`drivers.codec.Codec`: ``feed(data, recv)`` returns the
complete records in ``data`` (a record split across reads is kept for the next call) as
:class:`InputEvent`; :func:`key_levels` picks one key's presses and releases out of them.
"""

from __future__ import annotations

import struct
from typing import Dict, Iterable, List, NamedTuple, Optional, Tuple

EV_SYN = 0
EV_KEY = 1

#: ``EVIOCGRAB`` = ``_IOW('E', 0x90, int)`` (linux/include/uapi/linux/input.h).
EVIOCGRAB = (1 << 30) | (4 << 16) | (ord("E") << 8) | 0x90


def native_event_size() -> int:
    """``sizeof(struct input_event)`` for this process: two C longs plus 8 bytes."""
    return struct.calcsize("@ll") + 8


def _record_format(size: int) -> struct.Struct:
    if size == 24:
        return struct.Struct("=qqHHi")
    if size == 16:
        return struct.Struct("=iiHHi")
    raise ValueError(f"input_event records are 16 or 24 bytes, not {size}")


class InputEvent(NamedTuple):
    """One ``struct input_event``: its kernel time (s), type, code and value."""

    time: float
    type: int
    code: int
    value: int


class InputEventDecoder:
    """Bytes from an evdev device in, :class:`InputEvent` out (``event_size`` 24, 16 or 0 = native)."""

    def __init__(self, event_size: int = 0) -> None:
        self.size = event_size or native_event_size()
        self._fmt = _record_format(self.size)
        self._buf = b""
        self.events = 0

    def feed(self, data: bytes, recv: float = 0.0) -> List[InputEvent]:
        """The complete records now in the stream (``recv`` is not needed: records carry their time)."""
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        n = len(buf) // self.size
        out = [InputEvent(sec + usec * 1e-6, typ, code, value)
               for sec, usec, typ, code, value in self._fmt.iter_unpack(buf[: n * self.size])]
        self._buf = buf[n * self.size :]
        self.events += n
        return out

    @property
    def pending(self) -> int:
        """Bytes of a record whose rest has not arrived yet."""
        return len(self._buf)

    def counters(self) -> Dict[str, int]:
        return {"events": self.events, "pending_bytes": len(self._buf)}


def key_levels(events: Iterable[InputEvent], key_code: int) -> List[Tuple[float, bool]]:
    """``(event_time, pressed)`` for each press/release of ``key_code`` (autorepeat dropped)."""
    return [(e.time, e.value == 1) for e in events if e.type == EV_KEY and e.code == key_code and e.value in (0, 1)]


def encode_event(t: float, typ: int, code: int, value: int, event_size: int = 0) -> bytes:
    """One record (for twins and tests): the inverse of the decoder."""
    sec = int(t)
    return _record_format(event_size or native_event_size()).pack(sec, int(round((t - sec) * 1e6)), typ, code, value)


def parse_sysfs_value(data: bytes) -> Optional[bool]:
    """``b"1\\n"`` -> True, ``b"0\\n"`` -> False, anything else -> None (a torn or odd read)."""
    s = data.strip()
    if s == b"1":
        return True
    if s == b"0":
        return False
    return None
