"""The drive decision: a table from obstacle level to command, a speed ramp, and manual overrides.

Pure Python (no I/O, no clock: the caller passes ``dt``). Why each part is the way it is:

* **Table-driven.** The policy is data (:class:`Policy`, default CRITICAL → STOP, MODERATE → F80,
  FRIENDLY/CLEAR → F150), so a config can change it and a test can enumerate it.
* **Failsafe first.** :meth:`DriveDecision.update` takes the list of failsafe reasons computed by the
  caller (perception stale, loop stall, a failed chain task, shutdown). Any reason means STOP, in every
  mode, before the table is even looked at.
* **STOP is never ramped.** The ramp (:class:`Ramp`) limits how fast the commanded duty *rises*
  (``accel_limit`` PWM/s) and, optionally, how fast it falls; a STOP drops it to 0 at once. A reversal
  (forward to backward) passes through 0.
* **Manual modes** (``scout drive ...``): ``hold`` keeps STOP until ``resume``; ``forward N`` /
  ``backward N`` drive at N but never faster than the table allows for the current level, and a level
  whose command is STOP still stops (manual mode does not disable obstacle safety). When backing up,
  the obstacle task looks at the rear sector (:meth:`DriveDecision.direction`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Dict, Literal, Optional, Sequence, Tuple

Mode = Literal["auto", "hold", "forward", "backward"]
LEVELS = ("CRITICAL", "MODERATE", "FRIENDLY", "CLEAR")
_ACTION_RE = re.compile(r"^(STOP|([FB])(\d{1,3}))$")


@dataclass(frozen=True)
class Action:
    """A drive command: ``action`` stop/forward/backward and ``speed`` 0..255 (0 for stop)."""

    action: str
    speed: int = 0

    @property
    def signed(self) -> int:
        """+speed forward, -speed backward, 0 stopped (the ramp works on this)."""
        if self.action == "forward":
            return self.speed
        if self.action == "backward":
            return -self.speed
        return 0

    @staticmethod
    def from_signed(v: float) -> "Action":
        s = int(round(abs(v)))
        if s == 0:
            return STOP
        return Action("forward" if v > 0 else "backward", min(s, 255))

    def __str__(self) -> str:
        if self.action == "stop" or self.speed == 0:
            return "STOP"
        return f"{'F' if self.action == 'forward' else 'B'}{self.speed}"


STOP = Action("stop", 0)


def parse_action(text: str) -> Action:
    """``STOP``, ``F<0-255>`` or ``B<0-255>`` (as in the Arduino protocol) to an :class:`Action`."""
    m = _ACTION_RE.match(text.strip().upper())
    if m is None:
        raise ValueError(f"not a drive command: {text!r} (STOP, F<0-255> or B<0-255>)")
    if m.group(1) == "STOP":
        return STOP
    v = int(m.group(3))
    if v > 255:
        raise ValueError(f"speed out of range in {text!r} (0..255)")
    if v == 0:
        return STOP
    return Action("forward" if m.group(2) == "F" else "backward", v)


@dataclass(frozen=True)
class Policy:
    """Level -> command. Every level must be present. (The product's table is the ``[decision]``
    settings' ``critical`` ... ``clear``, see :meth:`from_strings`.)"""

    table: Tuple[Tuple[str, Action], ...]

    def __post_init__(self) -> None:
        keys = [k for k, _ in self.table]
        if sorted(keys) != sorted(LEVELS):
            raise ValueError(f"policy must map exactly {LEVELS}, got {keys}")
        if dict(self.table)["CRITICAL"] != STOP:
            raise ValueError("policy: CRITICAL must be STOP")

    @staticmethod
    def from_strings(mapping: Dict[str, str]) -> "Policy":
        return Policy(tuple((lv, parse_action(mapping[lv])) for lv in LEVELS))

    def __getitem__(self, level: str) -> Action:
        return dict(self.table)[level]


@dataclass
class Ramp:
    """Rate limiter on the signed duty. ``accel`` limits |v| increases (PWM/s), ``decel`` decreases
    (inf = at once). ``step(target, dt)`` returns the new value; ``stop()`` zeroes it at once.
    The limits come from the ``[decision]`` settings (``accel_limit``, ``decel_limit``); ``value`` is
    state (the current duty)."""

    accel: float
    decel: float
    value: float = 0.0

    def stop(self) -> float:
        self.value = 0.0
        return 0.0

    def step(self, target: float, dt: float) -> float:
        dt = max(0.0, dt)
        v = self.value
        if target == 0.0:
            # Any request for zero is a STOP: never ramped.
            self.value = 0.0
            return 0.0
        if v != 0.0 and (v > 0) != (target > 0):
            # Reversal: come down to zero first (at the decel limit), then go the other way next time.
            v = _towards(v, 0.0, self.decel * dt)
            self.value = v
            return v
        if abs(target) > abs(v):
            v = _towards(v, target, self.accel * dt)
        else:
            v = _towards(v, target, self.decel * dt)
        self.value = v
        return v


def _towards(v: float, target: float, max_step: float) -> float:
    if math.isinf(max_step) or abs(target - v) <= max_step:
        return target
    return v + math.copysign(max_step, target - v)


@dataclass(frozen=True)
class Decision:
    """One output: the command to send now, the unramped target and why."""

    command: Action
    target: Action
    reason: str


@dataclass
class DriveDecision:
    """Mode + policy + ramp. Call :meth:`update` on every obstacle state and on a timer.

    ``policy``, ``ramp`` and ``max_manual_speed`` come from the ``[decision]`` settings; ``mode``
    and ``manual_speed`` are state (their values at start)."""

    policy: Policy
    ramp: Ramp
    max_manual_speed: int
    mode: Mode = "auto"
    manual_speed: int = 0

    # -- modes (the control commands) ---------------------------------------------------------------
    def hold(self) -> None:
        self.mode = "hold"
        self.manual_speed = 0

    def resume(self) -> None:
        self.mode = "auto"
        self.manual_speed = 0

    def manual(self, direction: str, speed: int) -> None:
        if direction not in ("forward", "backward"):
            raise ValueError("direction must be forward or backward")
        if not isinstance(speed, int) or isinstance(speed, bool):
            raise ValueError("speed must be an integer")
        if not 0 <= speed <= 255:
            raise ValueError("speed must be 0..255")
        if speed > self.max_manual_speed:
            raise ValueError(f"speed above manual_max_speed ({self.max_manual_speed})")
        self.mode = direction  # type: ignore[assignment]
        self.manual_speed = speed

    def direction(self) -> str:
        """The travel direction whose sector the obstacle classifier must watch."""
        return "backward" if self.mode == "backward" else "forward"

    # -- the decision ---------------------------------------------------------------------------------
    def target_for(self, level: Optional[str]) -> Tuple[Action, str]:
        """The unramped command for ``level`` in the current mode, and why."""
        if self.mode == "hold":
            return STOP, "held (drive stop)"
        if level is None:
            return STOP, "no perception"
        table = self.policy[level]
        if table.action == "stop" or table.speed == 0:
            return STOP, f"{level.lower()}"
        if self.mode == "auto":
            return table, f"{level.lower()}: policy {table}"
        cap = table.speed
        speed = min(self.manual_speed, cap)
        if speed == 0:
            return STOP, f"manual {self.mode} 0"
        return Action(self.mode, speed), f"manual {self.mode} {self.manual_speed} (cap {cap} at {level.lower()})"

    def update(self, level: Optional[str], failsafe: Sequence[str], dt: float) -> Decision:
        """The command to send now. ``failsafe`` non-empty -> STOP with its first reason."""
        if failsafe:
            self.ramp.stop()
            return Decision(STOP, STOP, "failsafe: " + "; ".join(failsafe))
        target, why = self.target_for(level)
        if target == STOP:
            self.ramp.stop()
            return Decision(STOP, STOP, why)
        v = self.ramp.step(float(target.signed), dt)
        cmd = Action.from_signed(v)
        if cmd != target:
            why = f"{why}, ramping"
        return Decision(cmd, target, why)
