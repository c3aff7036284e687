"""Arduino motor controller link: sans-IO codec and link policy (no sockets, no clock).

Wire facts (../shared/protocols.md §4, BRIEF §3, issue 6): serial 115200 8N1, newline-terminated ASCII
commands ``F<0-255>`` (forward, PWM duty), ``B<0-255>`` (backward), ``STOP``, ``HEARTBEAT``,
``SERVO1<0-180>``, ``SERVO2<0-180>`` (degrees). The firmware answers with text lines; the ones the issue
quotes are ``Heartbeat OK``, ``Forward, Speed: 150`` and ``Motor Stopped (watchdog timeout)``. Its
watchdog stops the motor when no command arrives for 1000 ms, and it obeys serial commands only while
the RC transmitter's channel 5 selects computer mode. Opening the port may reset the board (~2 s boot).

Not in any source (so **inferred**, and tolerant on purpose): the exact texts of the other replies
(``Backward, Speed: N``, ``Motor Stopped``, ``Servo1: N``), the boot banner (we accept any line
containing "ready", "boot" or "start" that is not one of the known replies) and the mode reports
(``Mode: RC`` / ``Mode: Computer``, ``Ignored (RC mode)``). Unrecognised lines become
:class:`UnknownLine` events and are counted, never errors.

Three parts, all pure:

* :class:`MotorCommand` and :func:`encode` — one command to one line. Values are clamped and rounded,
  so no caller can produce a malformed line (``F300`` or ``F-3`` or ``Fnan`` cannot be written).
* :class:`ReplyParser` — bytes in (:meth:`ReplyParser.feed`, with the receive time), events out
  (:meth:`ReplyParser.events`). Line-buffered with a line-length cap, linear in the input in the worst
  case: each byte is looked at a bounded number of times and an overlong line is dropped, not kept.
* :class:`LinkPolicy` — *what* to write *when*, from connection events, replies, the wanted command,
  a liveness verdict and the time. The transport (``runtime/devices/arduino/link.py``) only moves bytes and
  calls it. Keeping the policy sans-IO lets tests drive every failsafe rule with a fake clock.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Sequence, Tuple, Union

Op = Literal["F", "B", "STOP", "HEARTBEAT", "SERVO1", "SERVO2"]
OPS: Tuple[str, ...] = ("F", "B", "STOP", "HEARTBEAT", "SERVO1", "SERVO2")
MAX_SPEED = 255
MAX_ANGLE = 180
#: The firmware's watchdog (issue 6): no command for this long stops the motor.
FIRMWARE_WATCHDOG_S = 1.0
#: Default reply line cap. The longest known reply is ~33 characters; 128 leaves room for banners.
DEFAULT_MAX_LINE = 128


def _clamp_int(value: Union[int, float], hi: int) -> int:
    """Round to an integer in 0..hi; NaN becomes 0 (the safe end for speed), ±inf the nearest bound."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return 0
    if math.isnan(v):
        return 0
    if v <= 0:
        return 0
    if v >= hi:
        return hi
    return int(round(v))


@dataclass(frozen=True)
class MotorCommand:
    """One host->Arduino command. Build with the helpers below so the value is already clamped."""

    op: Op
    value: int = 0

    def line(self) -> bytes:
        return encode(self)

    @property
    def moving(self) -> bool:
        """True for a command that makes the motor turn (F/B with a non-zero duty)."""
        return self.op in ("F", "B") and self.value > 0

    def __str__(self) -> str:
        return encode(self).decode("ascii").strip()


def forward(speed: Union[int, float]) -> MotorCommand:
    """``F<speed>``; a duty of 0 is sent as STOP (same effect, and STOP is the explicit safe word)."""
    s = _clamp_int(speed, MAX_SPEED)
    return MotorCommand("F", s) if s > 0 else STOP


def backward(speed: Union[int, float]) -> MotorCommand:
    s = _clamp_int(speed, MAX_SPEED)
    return MotorCommand("B", s) if s > 0 else STOP


def servo(channel: int, angle: Union[int, float]) -> MotorCommand:
    if channel not in (1, 2):
        raise ValueError(f"servo channel must be 1 or 2, got {channel!r}")
    return MotorCommand("SERVO1" if channel == 1 else "SERVO2", _clamp_int(angle, MAX_ANGLE))


STOP = MotorCommand("STOP")
HEARTBEAT = MotorCommand("HEARTBEAT")


def encode(cmd: MotorCommand) -> bytes:
    """The exact line for ``cmd`` (ASCII, ``\\n``-terminated). Re-clamps, so even a hand-built
    :class:`MotorCommand` with a bad value yields a well-formed line; an unknown op is a bug (raises)."""
    op = cmd.op
    if op == "STOP":
        return b"STOP\n"
    if op == "HEARTBEAT":
        return b"HEARTBEAT\n"
    if op in ("F", "B"):
        v = _clamp_int(cmd.value, MAX_SPEED)
        if v == 0:
            return b"STOP\n"
        return f"{op}{v}\n".encode("ascii")
    if op in ("SERVO1", "SERVO2"):
        return f"{op}{_clamp_int(cmd.value, MAX_ANGLE)}\n".encode("ascii")
    raise ValueError(f"unknown Arduino command {op!r}")


_LINE_RE = re.compile(rb"^(F|B|SERVO1|SERVO2)(\d{1,3})$|^(STOP|HEARTBEAT)$")


def parse_command_line(line: Union[bytes, str]) -> Optional[MotorCommand]:
    """The command a host line means, or None if the firmware would not accept it as well-formed.

    Used by the emulator (firmware side) and by ``scout decode arduino`` for host->device captures.
    Strict on purpose: a value out of range is malformed, not clamped, so tests catch a host bug.
    """
    if isinstance(line, str):
        line = line.encode("ascii", "replace")
    s = line.strip()
    m = _LINE_RE.match(s)
    if m is None:
        return None
    if m.group(3):
        return STOP if m.group(3) == b"STOP" else HEARTBEAT
    op = m.group(1).decode()
    v = int(m.group(2))
    hi = MAX_SPEED if op in ("F", "B") else MAX_ANGLE
    if v > hi:
        return None
    return MotorCommand(op, v)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------
# Replies (device -> host)
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reply:
    """Base of reply events: the line's text (stripped) and the receive time of its last byte."""

    text: str
    recv: float


@dataclass(frozen=True)
class CommandAck(Reply):
    """The firmware confirmed a motion/servo command: ``op`` (F, B, STOP, SERVO1, SERVO2), ``value``."""

    op: str = ""
    value: int = 0


@dataclass(frozen=True)
class HeartbeatOk(Reply):
    """``Heartbeat OK``: the firmware is alive and parsing our lines."""


@dataclass(frozen=True)
class WatchdogStop(Reply):
    """``Motor Stopped (watchdog timeout)``: the firmware stopped the motor because we were silent."""


@dataclass(frozen=True)
class BootBanner(Reply):
    """The firmware (re)started: the motor is stopped and it now listens."""


@dataclass(frozen=True)
class ModeReport(Reply):
    """Channel 5 mode: ``rc`` (serial commands ignored) or ``computer``. ``ignored`` is True when the
    line reports a command that was not obeyed because of RC mode. (Texts inferred, see module doc.)"""

    mode: str = ""
    ignored: bool = False


@dataclass(frozen=True)
class UnknownLine(Reply):
    """A line none of the rules recognise (debug prints, noise, a firmware we do not know)."""


Event = Union[CommandAck, HeartbeatOk, WatchdogStop, BootBanner, ModeReport, UnknownLine]

_ACK_RE = re.compile(r"^(forward|backward)\s*,?\s*speed\s*[:=]?\s*(\d{1,3})$", re.I)
_SERVO_RE = re.compile(r"^servo\s*([12])\s*(?:angle)?\s*[:=]?\s*(\d{1,3})$", re.I)
_WATCHDOG_RE = re.compile(r"watchdog", re.I)
_STOPPED_RE = re.compile(r"^motors?\s+stopped$", re.I)
_HEARTBEAT_RE = re.compile(r"^heartbeat\s*(ok|received|ack)$", re.I)
_MODE_RE = re.compile(r"^mode\s*[:=]\s*(rc|computer|serial|auto|manual)\b", re.I)
_IGNORED_RE = re.compile(r"ignored.*\brc\b|\brc\b.*ignored", re.I)
_BANNER_RE = re.compile(r"\b(ready|boot(ed|ing)?|start(ed|ing)?|init(ialized)?)\b", re.I)


def classify_line(text: str, recv: float) -> Event:
    """One stripped reply line -> its event. Pure; the rules are in the module docstring."""
    if _HEARTBEAT_RE.match(text):
        return HeartbeatOk(text, recv)
    if _WATCHDOG_RE.search(text) and "stop" in text.lower():
        return WatchdogStop(text, recv)
    m = _ACK_RE.match(text)
    if m:
        op = "F" if m.group(1).lower() == "forward" else "B"
        return CommandAck(text, recv, op=op, value=int(m.group(2)))
    if _STOPPED_RE.match(text):
        return CommandAck(text, recv, op="STOP", value=0)
    m = _SERVO_RE.match(text)
    if m:
        return CommandAck(text, recv, op=f"SERVO{m.group(1)}", value=int(m.group(2)))
    if _IGNORED_RE.search(text):
        return ModeReport(text, recv, mode="rc", ignored=True)
    m = _MODE_RE.match(text)
    if m:
        word = m.group(1).lower()
        return ModeReport(text, recv, mode="rc" if word in ("rc", "manual") else "computer")
    if _BANNER_RE.search(text):
        return BootBanner(text, recv)
    return UnknownLine(text, recv)


class ReplyParser:
    """Line-buffered reply decoder: ``feed(bytes, recv)`` returns the events of the lines it completed
    (the :class:`drivers.codec.Codec` shape); ``flush(recv)`` ends a final line without its newline.

    * Lines end at ``\\n``; a trailing ``\\r`` (Arduino ``Serial.println``) and surrounding blanks are
      stripped; empty lines are skipped.
    * A line longer than ``max_line`` bytes is dropped whole (counted as ``overlong``), up to and
      including its newline: the buffer never grows beyond ``max_line``, so a device spewing bytes
      without newlines costs O(n) time and O(max_line) memory.
    * Bytes that are not printable ASCII make the line an :class:`UnknownLine` (counted ``junk``);
      they never raise.
    """

    def __init__(self, max_line: int = DEFAULT_MAX_LINE) -> None:
        if max_line < 8:
            raise ValueError("max_line must be >= 8")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False
        self.bytes_in = 0
        self.lines = 0
        self.overlong = 0
        self.junk = 0
        self.unknown = 0

    def feed(self, data: Union[bytes, bytearray, memoryview], recv: float) -> List[Event]:
        """Take received bytes; ``recv`` is the host time they arrived (the events carry it)."""
        out: List[Event] = []
        data = bytes(data)
        n = len(data)
        self.bytes_in += n
        start = 0
        while start < n:
            nl = data.find(b"\n", start)
            if nl < 0:
                if not self._discarding:
                    if len(self._buf) + (n - start) > self.max_line:
                        self._buf.clear()
                        self._discarding = True
                        self.overlong += 1
                    else:
                        self._buf += data[start:]
                return out
            if self._discarding:
                self._discarding = False
            elif len(self._buf) + (nl - start) > self.max_line:
                self._buf.clear()
                self.overlong += 1
            else:
                self._buf += data[start:nl]
                self._line(bytes(self._buf), recv, out)
                self._buf.clear()
            start = nl + 1
        return out

    def _line(self, raw: bytes, recv: float, out: List[Event]) -> None:
        raw = raw.strip(b" \t\r\x00")
        if not raw:
            return
        self.lines += 1
        if any(b < 0x20 or b > 0x7E for b in raw):
            self.junk += 1
            self.unknown += 1
            out.append(UnknownLine(raw.decode("ascii", "backslashreplace"), recv))
            return
        ev = classify_line(raw.decode("ascii"), recv)
        if isinstance(ev, UnknownLine):
            self.unknown += 1
        out.append(ev)

    def flush(self, recv: float) -> List[Event]:
        """End a final line that has no newline (the end of a capture)."""
        return self.feed(b"\n", recv)

    def reset(self) -> None:
        """Forget a partial line (after a reconnect the old bytes belong to a dead connection)."""
        self._buf.clear()
        self._discarding = False

    def counters(self) -> Dict[str, int]:
        return {
            "rx_bytes": self.bytes_in,
            "rx_lines": self.lines,
            "rx_overlong": self.overlong,
            "rx_junk": self.junk,
            "rx_unknown": self.unknown,
        }


def decode_stream(data: bytes, recv: float = 0.0, max_line: int = DEFAULT_MAX_LINE) -> Tuple[List[Event], dict]:
    """Decode a whole reply capture at once (``scout decode arduino``)."""
    p = ReplyParser(max_line)
    events = p.feed(data, recv)
    events += p.flush(recv)
    return events, p.counters()


# ---------------------------------------------------------------------------------------------------
# Link policy
# ---------------------------------------------------------------------------------------------------

LinkPhase = Literal["down", "booting", "probing", "ready"]


@dataclass
class LinkPolicy:
    """Decides every line the host writes. Times are host monotonic seconds passed in by the caller.

    Rules (issue 6), each tested in tests/test_arduino_policy.py:

    1. On connect the first line is ``STOP``. The board may be resetting (opening the port pulses DTR);
       a STOP the bootloader eats does no harm, and one the running firmware gets stops a motor left
       turning by a previous connection.
    2. The link is *ready* only after a boot banner or a ``Heartbeat OK``. A banner also means the board
       restarted, so ``STOP`` is written again right after it (the first command the new firmware
       sees). Without a banner, after ``boot_wait`` (or as soon as the firmware answers our STOP) the
       policy probes with ``HEARTBEAT`` every period; probing is harmless because the only command
       written on this connection is STOP.
    3. Motion and servo commands are written only while ready, and only when they differ from the last
       one written; otherwise the period is filled with ``HEARTBEAT``.
    4. ``alive`` is the caller's verdict that the loop is live and perception is fresh. While it is
       False the wanted command is replaced by STOP (written once) and **nothing else is written**: no
       heartbeat, no servo line (any line would feed the firmware watchdog), so the firmware's own
       1000 ms watchdog stops the rover if that STOP is lost. A hung process writes nothing at all,
       which is the same case.
    5. After :meth:`shutdown` only STOP is ever written.
    6. ``Motor Stopped (watchdog timeout)`` is a fault (counted, kept for status); the motor is stopped
       then, so a still-wanted motion command is written again when it is next allowed.
    """

    heartbeat_period: float = 0.25
    boot_wait: float = 2.5
    phase: LinkPhase = "down"
    wanted: MotorCommand = STOP
    last_sent: Optional[MotorCommand] = None
    last_write: float = -math.inf
    connected_at: float = -math.inf
    banner: str = ""
    mode: str = "unknown"
    shut: bool = False
    faults: int = 0
    last_fault: str = ""
    last_fault_at: float = -math.inf
    withheld_since: Optional[float] = None
    last_reply_at: float = -math.inf
    servo_wanted: dict = field(default_factory=dict)
    servo_sent: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 < self.heartbeat_period <= 0.5:
            raise ValueError("heartbeat_period must be in (0, 0.5] s (the firmware watchdog is 1 s)")

    # -- inputs -----------------------------------------------------------------------------------
    def connect(self, now: float) -> List[bytes]:
        """The port just opened: returns the lines to write now (always exactly STOP)."""
        self.phase = "booting"
        self.connected_at = now
        self.last_sent = None
        self.servo_sent = {}
        self.banner = ""
        self.mode = "unknown"
        return [self._emit(STOP, now)]

    def disconnect(self) -> None:
        self.phase = "down"
        self.last_sent = None
        self.servo_sent = {}

    def shutdown(self, now: float) -> List[bytes]:
        """Latch: from now on only STOP. Returns STOP to write (also when the link is not ready)."""
        self.shut = True
        self.wanted = STOP
        if self.phase == "down":
            return []
        return [self._emit(STOP, now)]

    def want(
        self, cmd: MotorCommand, now: float, alive: bool, servos: Sequence[MotorCommand] = ()
    ) -> List[bytes]:
        """The decision's latest command (and servo angles); returns lines to write now: a change is
        written at once."""
        self.wanted = STOP if self.shut else cmd
        for s in servos:
            self.servo_wanted[s.op] = s
        return self._pending(now, alive)

    def on_event(self, ev: Event, now: float) -> List[bytes]:
        """A reply line was decoded; returns lines to write now."""
        self.last_reply_at = now
        name = type(ev).__name__
        self.counts[name] = self.counts.get(name, 0) + 1
        out: List[bytes] = []
        if isinstance(ev, BootBanner):
            self.banner = ev.text
            if self.phase != "down":
                # The board (re)started: its motor is stopped, its servos centred by its setup(),
                # and the first thing it hears from us is STOP.
                self.phase = "ready"
                self.servo_sent = {}
                out.append(self._emit(STOP, now))
        elif isinstance(ev, HeartbeatOk):
            if self.phase in ("booting", "probing"):
                self.phase = "ready"
        elif isinstance(ev, CommandAck):
            if self.phase == "booting":
                self.phase = "probing"  # the firmware runs and answered our STOP: prove it with a probe
        elif isinstance(ev, WatchdogStop):
            self.faults += 1
            why = "heartbeats withheld" if self.withheld_since is not None else "while heartbeating: link lagging"
            self.last_fault = f"watchdog timeout ({why})"
            self.last_fault_at = now
            if self.last_sent is not None and self.last_sent.moving:
                self.last_sent = STOP  # the firmware stopped the motor: our notion must follow
        elif isinstance(ev, ModeReport):
            self.mode = ev.mode
        return out

    def poll(self, now: float, alive: bool) -> List[bytes]:
        """Called on a timer (at least every ``heartbeat_period / 2``); returns lines to write now."""
        if self.phase == "down":
            return []
        out = self._pending(now, alive)
        if out:
            return out
        if now - self.last_write < self.heartbeat_period:
            return []
        if self.phase == "booting":
            if now - self.connected_at >= self.boot_wait:
                self.phase = "probing"
            else:
                return []
        if self.phase == "probing":
            # Only STOP has been written on this connection, so a probe keeps nothing moving.
            return [] if self.shut else [self._emit(HEARTBEAT, now)]
        if alive and not self.shut:
            self.withheld_since = None
            return [self._emit(HEARTBEAT, now)]
        if self.withheld_since is None:
            self.withheld_since = now
        return []

    def next_deadline(self) -> float:
        """When :meth:`poll` may next have something to write (the caller sleeps until then)."""
        if self.phase == "down":
            return math.inf
        t = self.last_write + self.heartbeat_period
        if self.phase == "booting":
            t = max(t, self.connected_at + self.boot_wait)
        return t

    # -- internals --------------------------------------------------------------------------------
    def _pending(self, now: float, alive: bool) -> List[bytes]:
        """Lines owed now: STOP whenever not alive (once), else changed motion/servo commands."""
        if self.phase == "down":
            return []
        live = alive and not self.shut
        target = self.wanted if live else STOP
        out: List[bytes] = []
        if target != self.last_sent and (not target.moving or self.phase == "ready"):
            out.append(self._emit(target, now))
        if live and self.phase == "ready":
            for op, s in sorted(self.servo_wanted.items()):
                if self.servo_sent.get(op) != s:
                    self.servo_sent[op] = s
                    out.append(self._emit(s, now))
        return out

    def _emit(self, cmd: MotorCommand, now: float) -> bytes:
        if cmd.op in ("F", "B", "STOP"):
            self.last_sent = cmd
        self.last_write = now
        key = f"tx_{cmd.op.lower()}"
        self.counts[key] = self.counts.get(key, 0) + 1
        return encode(cmd)

    @property
    def ready(self) -> bool:
        return self.phase == "ready"

    def snapshot(self, now: float) -> dict:
        return {
            "phase": self.phase,
            "ready": self.ready,
            "mode": self.mode,
            "wanted": str(self.wanted),
            "last_sent": str(self.last_sent) if self.last_sent is not None else None,
            "since_write_s": round(now - self.last_write, 3) if self.last_write > -math.inf else None,
            "heartbeats_withheld": self.withheld_since is not None,
            "faults": self.faults,
            "last_fault": self.last_fault,
            "last_fault_age_s": round(now - self.last_fault_at, 3) if self.faults else None,
            "banner": self.banner,
            "shutdown": self.shut,
            "counts": dict(self.counts),
        }


def command_for(action: str, speed: Union[int, float]) -> MotorCommand:
    """The motor command for a DriveCommand's ``action`` and ``speed`` (unknown action -> STOP)."""
    if action == "forward":
        return forward(speed)
    if action == "backward":
        return backward(speed)
    return STOP


def servo_commands(servo1: Optional[int], servo2: Optional[int]) -> Sequence[MotorCommand]:
    """SERVO lines a DriveCommand asks for (None = leave that servo alone)."""
    out = []
    if servo1 is not None:
        out.append(servo(1, servo1))
    if servo2 is not None:
        out.append(servo(2, servo2))
    return out
