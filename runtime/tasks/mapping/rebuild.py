"""The occupancy grid rebuilt from corrected keyframes after the pose graph moved them (issue 16).

Why rebuild rather than move cells: a grid cell holds the evidence of every scan that crossed it;
once the poses under those scans change, the only faithful map is the scans integrated again at
their new poses. The cost is bounded by the number of nodes (one every ``[slam] node_distance``),
not by the number of scans. Offline (``scout replay``) it runs once at the end of the log.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from algos.grid import Keyframe, OccupancyGrid, build_from_keyframes
from runtime.messages import LaserScan
from runtime.settings.mapping import MappingSettings
from runtime.tasks.mapping.builder import grid_params


def keyframes(scans: Sequence[LaserScan], poses: np.ndarray) -> Iterable[Keyframe]:
    """Grid keyframes of ``scans`` (base_link, deskewed) at ``poses`` (map frame, one per scan)."""
    for scan, p in zip(scans, np.asarray(poses, dtype=np.float64).reshape(-1, 3)):
        yield Keyframe(
            pose=(float(p[0]), float(p[1]), float(p[2])), ranges=scan.ranges, angles=scan.angles(),
            origin=scan.origin, range_min=scan.range_min, range_max=scan.range_max, stamp=scan.stamp,
        )


def rebuild(settings: MappingSettings, scans: Sequence[LaserScan], poses: np.ndarray) -> OccupancyGrid:
    """A fresh grid with ``[mapping]``'s parameters from the scans at their corrected poses."""
    return build_from_keyframes(keyframes(scans, poses), grid_params(settings))
