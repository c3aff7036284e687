"""Reader for CARMEN log files (``.clf`` / ``.log``, plain, ``.bz2`` or ``.gz``).

Why it is written this way:

* The format is one message per text line, ``NAME fields... ipc_timestamp ipc_hostname
  logger_timestamp`` (format lines at the top of every log, e.g. ``# FLASER num_readings
  [range_readings] x y theta odom_x odom_y odom_theta``; field lists in ../shared/data/carmen/README.md).
  Real logs contain truncated last lines, foreign message types and the odd corrupted line, so parsing
  is per line: a line that does not parse is counted (by reason) and skipped, never fatal.
* :class:`CarmenParser` is sans-IO: text lines in, records out; :func:`open_text` and
  :func:`read_log` are the thin file layer. Records become Scout messages in
  :mod:`drivers.formats.carmen_replay`.
* Ranges are kept as logged (metres, float64) plus the sentinel rule: a reading at or above the
  laser's maximum range (minus ``max_range_tolerance``) is "no return" and becomes ``+inf`` in
  :meth:`LaserRecord.clean_ranges`.
* FLASER/RLASER carry no angles. By convention the n beams cover 180° starting at -90° (CARMEN's and
  CSM's readers step 180°/(n-1), others 180°/n): the step rule is a parameter, ``"n-1"`` by default,
  which is what the relations of the shared benchmark logs favour (see the odometry tests/README).

Records (all stamped with ``timestamp`` = ipc_timestamp, in the log's own clock, seconds):

* :class:`LaserRecord` for FLASER, RLASER, ROBOTLASER0/1 and RAWLASER1..4, with the beam grid, the
  laser's pose and the robot's odometry pose when the message has them;
* :class:`OdomRecord` for ODOM;
* :class:`ParamRecord` for PARAM.
"""

from __future__ import annotations

import bz2
import gzip
import io
import math
import os
from dataclasses import dataclass, field
from typing import Dict, Iterable, Iterator, List, Optional, Tuple, Union

import numpy as np

Pose = Tuple[float, float, float]

#: Step rules for FLASER/RLASER: beam i is at -90° + i·180°/(n-1) ("n-1") or -90° + i·180°/n ("n").
FLASER_STEPS = ("n-1", "n")
#: FLASER max range when the log has no PARAM for it: SICK LMS "no return" codes are 81.91/81.83 m,
#: some logs (ACES) clip at 50.0 m. A reading at or above this is treated as no return.
DEFAULT_FLASER_MAX_RANGE = 50.0
#: Message types that are valid CARMEN but carry nothing the 2D pipeline uses (counted, not errors).
IGNORED_KINDS = frozenset(
    {"SYNC", "TRUEPOS", "NMEA-GGA", "NMEA-RMC", "SONAR", "BUMPER", "SCANMARK", "POSITIONLASER", "GPS",
     "VECTORMOVE", "ROBOTVELOCITY", "LASER3", "LASER4", "RLASER3", "RLASER4", "IMU", "BASEVELOCITY",
     "REMISSIONFLASER", "REMISSIONRLASER"}
)


@dataclass(frozen=True)
class LaserRecord:
    """One laser message. ``laser_pose``/``robot_pose`` are the logged poses in the log's odometry
    frame (None for RAWLASER, which has none); ``tv``/``rv`` the logged velocities (nan if absent)."""

    kind: str
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    max_range: float
    timestamp: float
    laser_pose: Optional[Pose] = None
    robot_pose: Optional[Pose] = None
    tv: float = math.nan
    rv: float = math.nan
    remissions: Optional[np.ndarray] = None
    host: str = ""
    logger_timestamp: float = math.nan
    line: int = 0

    @property
    def n(self) -> int:
        return int(self.ranges.shape[0])

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.ranges.shape[0], dtype=np.float64)

    def clean_ranges(self, tolerance: float = 0.1, min_range: float = 0.0) -> np.ndarray:
        """Ranges with "no return" as +inf: readings >= max_range - tolerance, <= min_range, or not
        finite."""
        r = self.ranges.copy()
        bad = ~np.isfinite(r) | (r >= self.max_range - tolerance) | (r <= min_range)
        r[bad] = np.inf
        return r

    def laser_offset(self) -> Optional[Pose]:
        """The laser's pose in the robot frame, from the two logged poses (None if either is absent)."""
        if self.laser_pose is None or self.robot_pose is None:
            return None
        lx, ly, lt = self.laser_pose
        rx, ry, rt = self.robot_pose
        c, s = math.cos(rt), math.sin(rt)
        dx, dy = lx - rx, ly - ry
        dt = (lt - rt + math.pi) % (2 * math.pi) - math.pi
        return (c * dx + s * dy, -s * dx + c * dy, dt)


@dataclass(frozen=True)
class OdomRecord:
    """An ODOM message: the robot's odometry pose and velocities."""

    pose: Pose
    tv: float
    rv: float
    accel: float
    timestamp: float
    host: str = ""
    logger_timestamp: float = math.nan
    line: int = 0


@dataclass(frozen=True)
class ParamRecord:
    """A PARAM line: ``name value`` (the value kept as text)."""

    name: str
    value: str
    line: int = 0


Record = Union[LaserRecord, OdomRecord, ParamRecord]


@dataclass
class CarmenStats:
    """What the parser saw: lines, records per kind, ignored kinds, and skipped lines by reason."""

    lines: int = 0
    comments: int = 0
    blank: int = 0
    records: Dict[str, int] = field(default_factory=dict)
    ignored: Dict[str, int] = field(default_factory=dict)
    skipped: Dict[str, int] = field(default_factory=dict)
    #: The first few skipped lines as ``(line number, reason)``, for diagnosis.
    examples: List[Tuple[int, str]] = field(default_factory=list)

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())

    def as_dict(self) -> Dict[str, object]:
        return {
            "lines": self.lines,
            "comments": self.comments,
            "records": dict(self.records),
            "ignored": dict(self.ignored),
            "skipped": dict(self.skipped),
            "skipped_total": self.skipped_total,
            "examples": [f"line {n}: {r}" for n, r in self.examples],
        }


class BadLine(ValueError):
    """A line that is not a valid message of its type; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _floats(tokens: List[str], what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        raise BadLine("bad_number", what) from None


def _float(tok: str, what: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise BadLine("bad_number", what) from None
    return v


def _int(tok: str, what: str) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise BadLine("bad_count", what) from None
    if v < 0 or v > 100_000:
        raise BadLine("bad_count", f"{what} = {v}")
    return v


def _pose(tokens: List[str], what: str) -> Pose:
    a = _floats(tokens, what)
    if not np.all(np.isfinite(a)):
        raise BadLine("non_finite", what)
    return (float(a[0]), float(a[1]), float(a[2]))


class CarmenParser:
    """Sans-IO CARMEN line parser: feed lines with :meth:`feed`, read :attr:`stats`.

    PARAM values that matter for lasers (``robot_front_laser_max``, ``robot_rear_laser_max``) are
    remembered as they stream past and used for the FLASER/RLASER no-return threshold.
    """

    def __init__(
        self,
        flaser_step: str = "n-1",
        flaser_fov: float = math.pi,
        flaser_max_range: Optional[float] = None,
        max_examples: int = 20,
    ) -> None:
        if flaser_step not in FLASER_STEPS:
            raise ValueError(f"flaser_step must be one of {FLASER_STEPS}, got {flaser_step!r}")
        self.flaser_step = flaser_step
        self.flaser_fov = flaser_fov
        self._forced_max = flaser_max_range
        self.params: Dict[str, str] = {}
        self.stats = CarmenStats()
        self._max_examples = max_examples

    # -- public --------------------------------------------------------------------------------
    def feed(self, line: str, lineno: int = 0) -> Optional[Record]:
        """Parse one line; returns a record, or None for comments, blanks, ignored kinds and bad
        lines (each counted in :attr:`stats`)."""
        st = self.stats
        st.lines += 1
        s = line.strip()
        if not s:
            st.blank += 1
            return None
        if s[0] == "#":
            st.comments += 1
            return None
        tokens = s.split()
        kind = tokens[0]
        try:
            rec = self._dispatch(kind, tokens, lineno)
        except BadLine as e:
            st.skipped[e.reason] = st.skipped.get(e.reason, 0) + 1
            if len(st.examples) < self._max_examples:
                st.examples.append((lineno, f"{kind[:20]}: {e}"))
            return None
        if rec is None:
            st.ignored[kind] = st.ignored.get(kind, 0) + 1
            return None
        st.records[kind] = st.records.get(kind, 0) + 1
        return rec

    def flaser_max_range(self, kind: str) -> float:
        if self._forced_max is not None:
            return self._forced_max
        key = "robot_rear_laser_max" if kind == "RLASER" else "robot_front_laser_max"
        v = self.params.get(key)
        if v is not None:
            try:
                f = float(v)
                if f > 0 and math.isfinite(f):
                    return f
            except ValueError:
                pass
        return DEFAULT_FLASER_MAX_RANGE

    # -- per type ------------------------------------------------------------------------------
    def _dispatch(self, kind: str, tokens: List[str], lineno: int) -> Optional[Record]:
        if kind in ("FLASER", "RLASER"):
            return self._flaser(kind, tokens, lineno)
        if kind in ("ROBOTLASER0", "ROBOTLASER1", "ROBOTLASER2"):
            return self._robotlaser(kind, tokens, lineno)
        if kind.startswith("RAWLASER") and kind[8:].isdigit():
            return self._rawlaser(kind, tokens, lineno)
        if kind == "ODOM":
            return self._odom(tokens, lineno)
        if kind == "PARAM":
            return self._param(tokens, lineno)
        if kind in IGNORED_KINDS:
            return None
        if not kind.replace("_", "").replace("-", "").isalnum() or not kind[0].isalpha():
            raise BadLine("garbage", repr(kind[:20]))
        return None

    @staticmethod
    def _tail(tokens: List[str], what: str) -> Tuple[float, str, float]:
        ts = _float(tokens[-3], f"{what} ipc_timestamp")
        if not math.isfinite(ts):
            raise BadLine("non_finite", f"{what} ipc_timestamp")
        lt = _float(tokens[-1], f"{what} logger_timestamp")
        return ts, tokens[-2], lt

    def _flaser(self, kind: str, tokens: List[str], lineno: int) -> LaserRecord:
        if len(tokens) < 2:
            raise BadLine("truncated", kind)
        n = _int(tokens[1], "num_readings")
        if n < 2:
            raise BadLine("bad_count", f"num_readings = {n}")
        if len(tokens) != n + 11:
            raise BadLine("field_count", f"{kind} with {n} readings needs {n + 11} fields, has {len(tokens)}")
        ranges = _floats(tokens[2 : 2 + n], "range")
        laser = _pose(tokens[2 + n : 5 + n], "laser pose")
        robot = _pose(tokens[5 + n : 8 + n], "odometry pose")
        ts, host, lt = self._tail(tokens, kind)
        step = self.flaser_fov / ((n - 1) if self.flaser_step == "n-1" else n)
        return LaserRecord(
            kind=kind,
            ranges=ranges,
            angle_min=-0.5 * self.flaser_fov,
            angle_increment=step,
            max_range=self.flaser_max_range(kind),
            timestamp=ts,
            laser_pose=laser,
            robot_pose=robot,
            host=host,
            logger_timestamp=lt,
            line=lineno,
        )

    def _grid(self, tokens: List[str], kind: str) -> Tuple[float, float, float, int, np.ndarray, np.ndarray, int]:
        # type start_angle fov angular_res max_range accuracy remission_mode n r1..rn k rem1..remk
        if len(tokens) < 10:
            raise BadLine("truncated", kind)
        head = _floats(tokens[2:7], f"{kind} header")
        start, fov, res, max_range = (float(v) for v in head[:4])
        if not (math.isfinite(start) and math.isfinite(res) and res > 0 and max_range > 0):
            raise BadLine("bad_header", f"{kind} start/res/max_range")
        n = _int(tokens[8], "num_readings")
        if n < 2 or len(tokens) < 10 + n:
            raise BadLine("truncated", f"{kind} with {n} readings")
        ranges = _floats(tokens[9 : 9 + n], "range")
        k = _int(tokens[9 + n], "num_remissions")
        if len(tokens) < 10 + n + k:
            raise BadLine("truncated", f"{kind} remissions")
        rem = _floats(tokens[10 + n : 10 + n + k], "remission") if k else None
        return start, res, max_range, n, ranges, rem if rem is not None else np.empty(0), 10 + n + k

    def _robotlaser(self, kind: str, tokens: List[str], lineno: int) -> LaserRecord:
        start, res, max_range, n, ranges, rem, i = self._grid(tokens, kind)
        # laser x y theta, robot x y theta, tv rv forward_safety side_safety turn_axis, ts host lt
        if len(tokens) != i + 14:
            raise BadLine("field_count", f"{kind} needs {i + 14} fields, has {len(tokens)}")
        laser = _pose(tokens[i : i + 3], "laser pose")
        robot = _pose(tokens[i + 3 : i + 6], "robot pose")
        tv = _float(tokens[i + 6], "tv")
        rv = _float(tokens[i + 7], "rv")
        ts, host, lt = self._tail(tokens, kind)
        return LaserRecord(
            kind=kind,
            ranges=ranges,
            angle_min=start,
            angle_increment=res,
            max_range=max_range,
            timestamp=ts,
            laser_pose=laser,
            robot_pose=robot,
            tv=tv,
            rv=rv,
            remissions=rem if rem.size else None,
            host=host,
            logger_timestamp=lt,
            line=lineno,
        )

    def _rawlaser(self, kind: str, tokens: List[str], lineno: int) -> LaserRecord:
        start, res, max_range, n, ranges, rem, i = self._grid(tokens, kind)
        if len(tokens) != i + 3:
            raise BadLine("field_count", f"{kind} needs {i + 3} fields, has {len(tokens)}")
        ts, host, lt = self._tail(tokens, kind)
        return LaserRecord(
            kind=kind,
            ranges=ranges,
            angle_min=start,
            angle_increment=res,
            max_range=max_range,
            timestamp=ts,
            remissions=rem if rem.size else None,
            host=host,
            logger_timestamp=lt,
            line=lineno,
        )

    def _odom(self, tokens: List[str], lineno: int) -> OdomRecord:
        if len(tokens) != 10:
            raise BadLine("field_count", f"ODOM needs 10 fields, has {len(tokens)}")
        pose = _pose(tokens[1:4], "odometry pose")
        tv = _float(tokens[4], "tv")
        rv = _float(tokens[5], "rv")
        acc = _float(tokens[6], "accel")
        ts, host, lt = self._tail(tokens, "ODOM")
        return OdomRecord(pose=pose, tv=tv, rv=rv, accel=acc, timestamp=ts, host=host, logger_timestamp=lt, line=lineno)

    def _param(self, tokens: List[str], lineno: int) -> ParamRecord:
        if len(tokens) < 3:
            raise BadLine("field_count", "PARAM needs a name and a value")
        name = tokens[1]
        # newer logs append "ipc_timestamp host logger_timestamp", old ones "nohost 0"-style tails
        value = tokens[2]
        self.params[name] = value
        return ParamRecord(name=name, value=value, line=lineno)


def open_text(path: Union[str, os.PathLike]) -> io.TextIOBase:
    """Open a log as text, decompressing ``.bz2``/``.gz`` (by magic bytes, not only by name).

    Undecodable bytes are replaced rather than raised: a corrupted line then fails to parse and is
    counted, instead of aborting the whole log.
    """
    return open_text_raw(path)[0]


def open_text_raw(path: Union[str, os.PathLike]) -> Tuple[io.TextIOBase, io.BufferedReader]:
    """:func:`open_text`, plus the underlying file of stored bytes (whose ``tell()`` over the file
    size is the fraction read, for a progress bar). Closing the text stream closes both."""
    p = os.fspath(path)
    raw = open(p, "rb")
    try:
        magic = raw.read(3)
        raw.seek(0)
        if magic[:3] == b"BZh":
            inner: io.BufferedIOBase = bz2.BZ2File(raw, "rb")  # type: ignore[assignment]
        elif magic[:2] == b"\x1f\x8b":
            inner = gzip.GzipFile(fileobj=raw, mode="rb")  # type: ignore[assignment]
        else:
            inner = raw
        text = _ClosingText(inner, raw)
    except BaseException:
        raw.close()
        raise
    return text, raw  # type: ignore[return-value]


class _ClosingText(io.TextIOWrapper):
    """A text wrapper that also closes the raw file under a decompressor."""

    def __init__(self, inner: io.BufferedIOBase, raw: io.BufferedReader) -> None:
        super().__init__(inner, encoding="utf-8", errors="replace")  # type: ignore[arg-type]
        self._raw = raw

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._raw.close()


def iter_records(lines: Iterable[str], parser: Optional[CarmenParser] = None) -> Iterator[Record]:
    """Records from an iterable of lines (a file object or a list), in log order."""
    parser = parser if parser is not None else CarmenParser()
    for i, line in enumerate(lines, 1):
        rec = parser.feed(line, i)
        if rec is not None:
            yield rec


@dataclass
class CarmenLog:
    """A whole log in memory: laser records (one laser kind), odometry records, params, stats."""

    lasers: List[LaserRecord]
    odometry: List[OdomRecord]
    params: Dict[str, str]
    stats: CarmenStats
    laser_kind: str = ""

    @property
    def duration(self) -> float:
        """Seconds between the first and the last laser record."""
        if len(self.lasers) < 2:
            return 0.0
        return self.lasers[-1].timestamp - self.lasers[0].timestamp


def read_log(
    path: Union[str, os.PathLike],
    flaser_step: str = "n-1",
    laser_kind: Optional[str] = None,
    flaser_max_range: Optional[float] = None,
) -> CarmenLog:
    """Read a whole CARMEN log. ``laser_kind`` picks the laser messages to keep (default: FLASER if
    the log has any, else ROBOTLASER1, else the most frequent laser kind); others are counted only."""
    parser = CarmenParser(flaser_step=flaser_step, flaser_max_range=flaser_max_range)
    lasers: Dict[str, List[LaserRecord]] = {}
    odom: List[OdomRecord] = []
    with open_text(path) as f:
        for rec in iter_records(f, parser):
            if isinstance(rec, LaserRecord):
                lasers.setdefault(rec.kind, []).append(rec)
            elif isinstance(rec, OdomRecord):
                odom.append(rec)
    kind = laser_kind or _pick_kind(lasers)
    return CarmenLog(
        lasers=lasers.get(kind, []) if kind else [],
        odometry=odom,
        params=dict(parser.params),
        stats=parser.stats,
        laser_kind=kind or "",
    )


def _pick_kind(lasers: Dict[str, List[LaserRecord]]) -> Optional[str]:
    for k in ("FLASER", "ROBOTLASER1", "ROBOTLASER0"):
        if lasers.get(k):
            return k
    if not lasers:
        return None
    return max(lasers, key=lambda k: len(lasers[k]))


def sniff(path: Union[str, os.PathLike], max_lines: int = 200) -> bool:
    """Whether a file looks like a CARMEN log: among its first lines, one starts with a known
    message name (comments and blank lines aside)."""
    known = {"FLASER", "RLASER", "ROBOTLASER0", "ROBOTLASER1", "ODOM", "PARAM", "SYNC", "TRUEPOS"}
    try:
        with open_text(path) as f:
            for i, line in enumerate(f):
                if i >= max_lines:
                    break
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                head = s.split(None, 1)[0]
                if head in known or (head.startswith("RAWLASER") and head[8:].isdigit()):
                    return True
    except (OSError, EOFError, ValueError):
        return False
    return False

