"""How complete a live stream's input is: a LiDAR frame's time coverage and holes in an IMU stream.

Why (issue 17): a loaded host loses point packets in runs (a starved sender's burst bound, a socket
buffer overrun), so a frame can carry a fraction of its sweep. Its point count alone cannot say so
when the stream as a whole is degraded: beside two CPU hogs no frame of the Mid-360 twin's stream was
full for minutes (at most 61 % of its points), so "fewer than a share of the fullest frame of the last
10 s" let frames of 15 % through, which matched too little and were rejected, or locked on metres off.
A frame's *time* coverage does not depend on what the stream did before: the sensor measures all the
time, so the share of the frame period in which points were measured is the share of the sweep that
arrived (a scene without returns, e.g. open sky, thins the points out but leaves the time covered,
since a bin holds a few packets' worth of points in every direction the pattern sweeps then).

Pure numpy; the caller (:class:`runtime.tasks.lio.LioRunner`) decides what to do with the figures.
"""

from __future__ import annotations

import numpy as np


def time_coverage(offsets: np.ndarray, period: float, bin_s: float) -> float:
    """The share of ``[0, period)`` whose bins of ``bin_s`` s hold at least one of the point times
    ``offsets`` (s from the frame's first point); 0 for an empty frame, 1 when ``period`` <= ``bin_s``."""
    t = np.asarray(offsets, dtype=np.float64)
    if t.size == 0:
        return 0.0
    bins = int(np.floor(period / bin_s))
    if bins <= 1:
        return 1.0
    idx = np.floor(t / bin_s).astype(np.int64)
    idx = idx[(idx >= 0) & (idx < bins)]
    return float(np.unique(idx).size) / bins


def largest_gap(times: np.ndarray) -> float:
    """The longest interval between consecutive sample times (s); 0 for fewer than two."""
    t = np.asarray(times, dtype=np.float64)
    return float(np.max(np.diff(t))) if t.size >= 2 else 0.0


__all__ = ["largest_gap", "time_coverage"]
