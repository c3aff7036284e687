"""Replayable input formats for ``scout replay``: each is an :class:`InputFormat` with a
``sniff(path)`` test and an ``open(path, cfg)`` that yields items with ``.scan`` (a LaserScan in
base_link) and ``.odom_pose`` (the motion prior, or None), through the same 2D pipeline.

CARMEN logs and ROS bags are built in; :func:`register_format` adds another. Scout recordings and pcaps
are not InputFormats: they replay through the live App (:mod:`runtime.replay_live`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional

from runtime import bagsource
from runtime.settings.sections import ScoutConfig


class InputFormat:
    """A replayable input format. Subclass and :func:`register_format` to add one."""

    name = ""
    description = ""

    def sniff(self, path: Path) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def open(self, path: Path, cfg: ScoutConfig) -> Any:  # pragma: no cover - interface
        """An iterable of items with ``.scan`` (LaserScan in base_link) and ``.odom_pose``, with
        ``info() -> dict`` for session.json and optionally ``fraction() -> float`` for progress."""
        raise NotImplementedError


class CarmenFormat(InputFormat):
    name = "carmen"
    description = "CARMEN log (.clf/.log; plain, .bz2, .gz)"

    def sniff(self, path: Path) -> bool:
        # Deferred, as the parsers are only needed once a CARMEN log is replayed: `scout` imports this
        # module with the replay command to build its parser.
        from drivers.formats.carmen import sniff

        return sniff(path)

    def open(self, path: Path, cfg: ScoutConfig) -> Any:
        from drivers.formats.carmen_replay import CarmenReplay

        c = cfg.odometry.carmen
        src = CarmenReplay(
            path,
            flaser_step=c.flaser_step,
            offset=c.laser_offset or None,
            tolerance=c.max_range_tolerance,
            scan_time=c.scan_time,
        )
        return CarmenSource(src)


class CarmenSource:
    def __init__(self, src: Any) -> None:
        self.src = src

    def __iter__(self) -> Any:
        return iter(self.src)

    def fraction(self) -> float:
        return float(self.src.fraction())

    def info(self) -> Dict[str, Any]:
        s = self.src
        return {
            "laser_kind": s.laser_kind,
            "laser_offset": list(s.offset) if s.offset is not None else None,
            "laser_offset_source": s.offset_source,
            "flaser_step": s.parser.flaser_step,
            "other_lasers": dict(s.other_lasers),
            "parser": s.parser.stats.as_dict(),
            "first_stamp": s.first_stamp,
            "last_stamp": s.last_stamp,
        }

    @property
    def laser_offset(self) -> Any:
        return self.src.offset


class RosbagFormat(InputFormat):
    name = "rosbag"
    description = "ROS bag (ROS 1 .bag, ROS 2 .db3/.mcap file or bag folder; needs scout[ros])"

    def sniff(self, path: Path) -> bool:
        return bagsource.sniff(path) is not None

    def open(self, path: Path, cfg: ScoutConfig) -> Any:
        """A :class:`BagSource`; 3D bags (no scan topic) replay through the live App instead."""
        return BagSource(bagsource.BagInput(path, cfg.rosbag))


class BagSource:
    def __init__(self, bag: Any) -> None:
        self.bag = bag

    def __iter__(self) -> Any:
        return self.bag.scan_items()

    def fraction(self) -> float:
        return float(self.bag.fraction())

    def info(self) -> Dict[str, Any]:
        return self.bag.info()

    @property
    def laser_offset(self) -> Any:
        return self.bag.laser_offset


FORMATS: List[InputFormat] = [CarmenFormat(), RosbagFormat()]
#: Inputs replayed through the live App (runtime.replay_live) rather than an InputFormat.
LIVE_FORMATS = ("scoutrec", "pcap")


def register_format(fmt: InputFormat) -> None:
    """Add an input format (tried after the ones already registered)."""
    if any(f.name == fmt.name for f in FORMATS):
        raise ValueError(f"input format {fmt.name!r} registered twice")
    FORMATS.append(fmt)


def detect(path: Path, name: Optional[str] = None) -> Optional[InputFormat]:
    """The format named ``name``, or the first whose ``sniff`` accepts the file."""
    if name and name != "auto":
        for f in FORMATS:
            if f.name == name:
                return f
        return None
    for f in FORMATS:
        try:
            if f.sniff(path):
                return f
        except OSError:
            continue
    return None
