"""Sensor-to-host clock mapping of the Lakibeam1 stream (:class:`ClockMapper`)."""

from __future__ import annotations

import math
from typing import Optional


class ClockMapper:
    """Maps sensor seconds onto host monotonic seconds from (sensor time, receive time) pairs.

    ``recv − sensor`` is the clock offset plus a network/stack delay that is never negative, so the
    smallest value seen is the best offset estimate. A new minimum is adopted at once; otherwise the
    estimate creeps up by at most ``drift`` seconds per sensor second (crystal drift, ~100 ppm), so a
    burst of late packets (a loop stall) cannot drag the stamps late. When every sample for
    ``reset_after`` sensor seconds sits more than ``jump`` above the estimate, steadily (not falling
    by more than ``jump`` meanwhile), the sensor clock was reset or jumped: the estimate restarts
    (counted in ``resets``). A falling excess is a socket backlog draining after a stall of this
    process, not a clock step: restarting on it would map the backlog's packets onto the moment they
    were read and squeeze seconds of scans into milliseconds of stamps (issue 10: the odometry's
    constant-velocity model then saw tens of m/s and the pose ran away).
    """

    def __init__(self, drift: float = 1e-4, jump: float = 0.05, reset_after: float = 0.5) -> None:
        self.drift = drift
        self.jump = jump
        self.reset_after = reset_after
        self.offset: Optional[float] = None
        self._last: Optional[float] = None
        self._above_since: Optional[float] = None
        self._above_ref = math.inf  # the excess offset when the window at _above_since began
        self.resets = 0

    def update(self, sensor_s: float, recv: float) -> None:
        d = recv - sensor_s
        if self.offset is None or self._last is None:
            self.offset = d
            self._last = sensor_s
            return
        elapsed = max(0.0, sensor_s - self._last)
        self._last = sensor_s
        if d <= self.offset:
            self.offset = d
            self._above_since = None
            return
        self.offset += min(d - self.offset, self.drift * elapsed)
        if d - self.offset > self.jump:
            if self._above_since is None or d < self._above_ref - self.jump:
                # the first sample above, or the excess fell by more than ``jump`` since the window
                # began (a backlog draining): start the window again
                self._above_since = sensor_s
                self._above_ref = d
            elif sensor_s - self._above_since >= self.reset_after:
                self.offset = d
                self._above_since = None
                self.resets += 1
        else:
            self._above_since = None

    def to_host(self, sensor_s: float) -> float:
        return sensor_s + (self.offset if self.offset is not None else 0.0)

    def reset(self) -> None:
        self.offset = None
        self._last = None
        self._above_since = None
