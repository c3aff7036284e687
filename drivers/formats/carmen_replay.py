"""CARMEN laser records as the messages a Scout driver publishes, streamed from a log for ``scout
replay`` (the log reader itself is :mod:`drivers.formats.carmen`).

The mounting offset of the laser comes from the configuration (the caller passes it), else from the
log: the laser and robot poses FLASER/ROBOTLASER carry, or PARAM ``robot_frontlaser_offset``.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from typing import Dict, Iterator, Optional, Sequence, Union

import numpy as np

from drivers.formats.carmen import CarmenParser, LaserRecord, Pose, iter_records, open_text_raw
from runtime.messages import LaserScan


def param_offset(params: Dict[str, str], kind: str) -> Optional[Pose]:
    """The laser's offset along the robot's heading from PARAM ``robot_frontlaser_offset`` (or the
    rear one for RLASER), as a pose; None when the log has no such PARAM."""
    key = "robot_rearlaser_offset" if kind == "RLASER" else "robot_frontlaser_offset"
    v = params.get(key)
    if v is None:
        return None
    try:
        x = float(v)
    except ValueError:
        return None
    if not math.isfinite(x):
        return None
    return (x, 0.0, math.pi if kind == "RLASER" else 0.0)


def record_to_scan(
    rec: LaserRecord,
    offset: Pose = (0.0, 0.0, 0.0),
    tolerance: float = 0.1,
    scan_time: float = 0.0,
    device: str = "carmen",
) -> LaserScan:
    """A laser record as the :class:`~runtime.messages.LaserScan` a Scout driver would publish: in
    base_link (the mounting ``offset`` puts the grid's zero at the laser's yaw and the ray origin at
    its position), no return as +inf, stamped with the record's ipc_timestamp. With ``scan_time``
    the beams get times spread over that span, ending at the stamp (CARMEN stamps a scan when it has
    been received)."""
    n = rec.n
    r = rec.clean_ranges(tolerance).astype(np.float32)
    if scan_time > 0.0 and n > 1:
        offs = (np.arange(n, dtype=np.float64) / (n - 1) - 1.0) * scan_time
    else:
        offs = np.zeros(n)
    return LaserScan(
        stamp=rec.timestamp,
        recv=rec.timestamp,
        device=device,
        frame_id="base_link",
        angle_min=rec.angle_min + offset[2],
        angle_increment=rec.angle_increment,
        range_min=0.0,
        range_max=float(rec.max_range),
        ranges=r,
        intensities=(rec.remissions.astype(np.float32) if rec.remissions is not None and rec.remissions.shape[0] == n
                     else np.zeros(n, dtype=np.float32)),
        time_offsets=offs.astype(np.float32),
        scan_time=scan_time,
        origin=(float(offset[0]), float(offset[1])),
    )


@dataclass
class ReplayItem:
    """One laser record ready for the pipeline: the scan, the odometry pose of the robot at it (None
    if the record has none) and the record itself."""

    scan: LaserScan
    odom_pose: Optional[Pose]
    record: LaserRecord


class CarmenReplay:
    """Streams a log as :class:`ReplayItem` s (one laser kind), working out the mounting offset.

    Offset precedence: the configured one; else the one implied by the record's laser and robot
    poses (FLASER/ROBOTLASER carry both); else PARAM ``robot_frontlaser_offset``; else none. It is
    fixed at the first laser record, so the whole log uses one mounting.
    """

    def __init__(
        self,
        path: Union[str, os.PathLike],
        flaser_step: str = "n-1",
        offset: Optional[Sequence[float]] = None,
        tolerance: float = 0.1,
        scan_time: float = 0.0,
        laser_kind: Optional[str] = None,
    ) -> None:
        self.path = os.fspath(path)
        self.parser = CarmenParser(flaser_step=flaser_step)
        self.configured_offset = tuple(float(v) for v in offset) if offset else None
        self.tolerance = tolerance
        self.scan_time = scan_time
        self.laser_kind = laser_kind
        self.offset: Optional[Pose] = None
        self.offset_source = ""
        self.other_lasers: Dict[str, int] = {}
        self.first_stamp: Optional[float] = None
        self.last_stamp: Optional[float] = None
        self._raw: Optional[io.BufferedReader] = None
        self._size = max(os.path.getsize(self.path), 1)

    def fraction(self) -> float:
        """How much of the file has been read (0..1), for progress display."""
        raw = self._raw
        if raw is None or raw.closed:
            return 0.0 if self.first_stamp is None else 1.0
        try:
            return min(raw.tell() / self._size, 1.0)
        except (OSError, ValueError):
            return 0.0

    def _fix_offset(self, rec: LaserRecord) -> Pose:
        if self.configured_offset is not None:
            self.offset_source = "config"
            return self.configured_offset  # type: ignore[return-value]
        off = rec.laser_offset()
        if off is not None:
            self.offset_source = "log poses"
            return (round(off[0], 4), round(off[1], 4), round(off[2], 5))
        p = param_offset(self.parser.params, rec.kind)
        if p is not None:
            self.offset_source = "PARAM"
            return p
        self.offset_source = "none"
        return (0.0, 0.0, 0.0)

    def __iter__(self) -> Iterator[ReplayItem]:
        f, self._raw = open_text_raw(self.path)
        with f:
            for rec in iter_records(f, self.parser):
                if not isinstance(rec, LaserRecord):
                    continue
                if self.laser_kind is None:
                    # the first laser kind seen is the one replayed (a log that logs one laser as
                    # both FLASER and ROBOTLASER1 would otherwise be replayed twice); others counted
                    self.laser_kind = rec.kind
                if rec.kind != self.laser_kind:
                    self.other_lasers[rec.kind] = self.other_lasers.get(rec.kind, 0) + 1
                    continue
                if self.offset is None:
                    self.offset = self._fix_offset(rec)
                if self.first_stamp is None:
                    self.first_stamp = rec.timestamp
                self.last_stamp = rec.timestamp
                scan = record_to_scan(rec, self.offset, self.tolerance, self.scan_time)
                yield ReplayItem(scan=scan, odom_pose=rec.robot_pose, record=rec)
