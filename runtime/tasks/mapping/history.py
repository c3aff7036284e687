"""Bounded histories a mapping session keeps for session.mcap (sans-IO, no clock: the stamps of the data).

* :class:`ScanHistory`: the scans the map integrated, over the whole session but at most
  ``capacity``: when full it keeps every other one and from then on takes every 2nd (then 4th ...)
  scan, so the history stays an even sample of the session (the start of a walk is not lost).
* :class:`RecentLog`: the latest ``capacity`` messages of a stream (obstacle states, drive commands),
  at most one every ``min_period`` seconds unless ``key`` of the message changed (a level or an
  action change is always kept): the tail of the session is what explains how it ended.
"""

from __future__ import annotations

import collections
from typing import Any, Callable, Deque, List, Optional

#: Scans kept for session.mcap (a 360-beam scan is about 4 KB of JSON; 500 of them about 2 MB).
SCAN_HISTORY = 500
#: Obstacle states / drive commands kept for session.mcap (the latest; at the rate bound below, the
#: last 5 minutes, plus every level or action change in them). Was 6,000 at 10 Hz: an obstacle state
#: with its clusters is a few kB, and the full log held ~25 MB of a handheld's 150 MB budget after
#: 10 minutes, still growing (`scout bench memory`, issue 15).
RECENT_LOG = 1500
#: Their rate bound (s between two kept messages with the same key): 5 Hz.
RECENT_PERIOD = 0.2


class ScanHistory:
    """An even sample of at most ``capacity`` items of a stream (see the module doc)."""

    def __init__(self, capacity: int = SCAN_HISTORY) -> None:
        self.capacity = max(2, int(capacity))
        self.items: List[Any] = []
        self.stride = 1
        self._seen = 0

    def add(self, item: Any) -> None:
        if self._seen % self.stride == 0:
            if len(self.items) >= self.capacity:
                self.items = self.items[::2]
                self.stride *= 2
            if self._seen % self.stride == 0:
                self.items.append(item)
        self._seen += 1

    def clear(self) -> None:
        self.items = []
        self.stride = 1
        self._seen = 0

    def __len__(self) -> int:
        return len(self.items)


class RecentLog:
    """The latest ``capacity`` messages (with a ``stamp``), rate-bounded (see the module doc)."""

    def __init__(self, capacity: int = RECENT_LOG, min_period: float = RECENT_PERIOD,
                 key: Optional[Callable[[Any], Any]] = None) -> None:
        self.items: Deque[Any] = collections.deque(maxlen=max(1, int(capacity)))
        self.min_period = min_period
        self.key = key or (lambda m: None)

    def add(self, msg: Any) -> bool:
        """Keep ``msg`` unless it comes less than ``min_period`` after the last kept one with the same key."""
        if self.items:
            last = self.items[-1]
            if msg.stamp - last.stamp < self.min_period and self.key(msg) == self.key(last):
                return False
        self.items.append(msg)
        return True

    def clear(self) -> None:
        self.items.clear()

    def __len__(self) -> int:
        return len(self.items)
