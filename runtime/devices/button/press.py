"""Sans-IO press timing and feedback: levels + times -> press events; mapping state -> LED/buzzer.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple


# ---------------------------------------------------------------------------------------------
# Sans-IO: levels + times -> press events
# ---------------------------------------------------------------------------------------------


class PressClassifier:
    """Debounced press classification from a level signal.

    Feed raw levels with :meth:`update` (edges or periodic samples, time in seconds on one clock) and
    call :meth:`poll` at :meth:`deadline` (or whenever). A level counts only after it has been stable
    for ``debounce`` seconds; the press then dates from its first edge. Events: ``"press"`` when a
    press is accepted, ``"long"`` as soon as it has been held ``long_press`` seconds (so the user gets
    feedback while still holding), ``"short"`` on release of a press that never became long, and
    ``"release"``.
    """

    def __init__(self, debounce: float = 0.03, long_press: float = 3.0) -> None:
        if debounce < 0 or long_press <= debounce:
            raise ValueError("need 0 <= debounce < long_press")
        self.debounce = debounce
        self.long_press = long_press
        self.raw = False
        self.raw_since = -math.inf
        self.pressed = False
        self.pressed_at = 0.0
        self.long_fired = False
        self.last_t = -math.inf
        self.bounces = 0

    def update(self, level: bool, t: float) -> List[str]:
        if t < self.last_t:  # a clock step backwards: treat as now
            t = self.last_t
        out = self.poll(t)
        if level != self.raw:
            if self.raw != self.pressed:
                self.bounces += 1  # the previous change did not last long enough
            self.raw = level
            self.raw_since = t
        out += self.poll(t)
        return out

    def poll(self, t: float) -> List[str]:
        if t < self.last_t:
            t = self.last_t
        self.last_t = t
        out: List[str] = []
        # Same expressions as deadline(), so polling exactly at the deadline always decides.
        if self.raw != self.pressed and t >= self.raw_since + self.debounce:
            self.pressed = self.raw
            if self.pressed:
                self.pressed_at = self.raw_since
                self.long_fired = False
                out.append("press")
            else:
                if not self.long_fired:
                    out.append("short")
                out.append("release")
        if self.pressed and not self.long_fired and t >= self.pressed_at + self.long_press:
            self.long_fired = True
            out.append("long")
        return out

    def deadline(self) -> Optional[float]:
        """When :meth:`poll` next has something to decide (None: only a new level can change it)."""
        if self.raw != self.pressed:
            return self.raw_since + self.debounce
        if self.pressed and not self.long_fired:
            return self.pressed_at + self.long_press
        return None


# ---------------------------------------------------------------------------------------------
# Sans-IO: mapping state/events -> LED and buzzer levels
# ---------------------------------------------------------------------------------------------

#: One-shot patterns: list of (on_s, off_s).
_BEEP = [(0.08, 0.0)]
_TWO_BEEPS = [(0.08, 0.08), (0.08, 0.0)]
_THREE_BEEPS = [(0.08, 0.08), (0.08, 0.08), (0.08, 0.0)]
_LONG_BEEP = [(1.0, 0.0)]
_BLIP = [(0.03, 0.0)]


class Feedback:
    """What the LED and the buzzer do at time ``t``, from the mapping state and recent events.

    LED: off while idle, on while mapping, blinking 4 Hz while saving; after a save 3 quick blinks,
    after an error 2 s of 10 Hz flicker. Buzzer: one beep when mapping starts, two when a save is done,
    three on discard, one long beep on an error, a blip when a long press is recognised.
    """

    def __init__(self) -> None:
        self.state = "idle"
        self._led_shot: Optional[Tuple[float, List[Tuple[float, float]], float]] = None  # start, pattern, flicker
        self._buzz_shot: Optional[Tuple[float, List[Tuple[float, float]]]] = None

    def set_state(self, state: str) -> None:
        self.state = state

    def on_event(self, event: str, t: float) -> None:
        if event == "started":
            self._buzz_shot = (t, _BEEP)
        elif event == "saved":
            self._buzz_shot = (t, _TWO_BEEPS)
            self._led_shot = (t, [(0.1, 0.1)] * 3, 0.0)
        elif event == "discarded":
            self._buzz_shot = (t, _THREE_BEEPS)
        elif event in ("save_failed", "error"):
            self._buzz_shot = (t, _LONG_BEEP)
            self._led_shot = (t, [(2.0, 0.0)], 0.05)
        elif event == "long":
            self._buzz_shot = (t, _BLIP)

    @staticmethod
    def _shot_level(start: float, pattern: List[Tuple[float, float]], t: float) -> Optional[bool]:
        dt = t - start
        if dt < 0:
            return None
        for on, off in pattern:
            if dt < on:
                return True
            dt -= on
            if dt < off:
                return False
            dt -= off
        return None  # finished

    def led(self, t: float) -> bool:
        if self._led_shot is not None:
            start, pattern, flicker = self._led_shot
            lvl = self._shot_level(start, pattern, t)
            if lvl is None:
                self._led_shot = None
            elif flicker > 0:
                return lvl and int((t - start) / flicker) % 2 == 0
            else:
                return lvl
        if self.state == "mapping":
            return True
        if self.state == "saving":
            return int(t * 8) % 2 == 0
        return False

    def buzzer(self, t: float) -> bool:
        if self._buzz_shot is None:
            return False
        lvl = self._shot_level(self._buzz_shot[0], self._buzz_shot[1], t)
        if lvl is None:
            self._buzz_shot = None
            return False
        return lvl

    def busy(self, t: float) -> bool:
        """Whether outputs change by themselves soon (blinking, a pattern playing)."""
        if self._led_shot is not None and self._shot_level(self._led_shot[0], self._led_shot[1], t) is None:
            self._led_shot = None
        if self._buzz_shot is not None and self._shot_level(self._buzz_shot[0], self._buzz_shot[1], t) is None:
            self._buzz_shot = None
        return self._led_shot is not None or self._buzz_shot is not None or self.state == "saving"
