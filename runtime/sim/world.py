"""A 2D world of wall segments for the simulator and the sensor emulators, with vectorised ray casting.

The emulators (Lakibeam, Livox) and ``scout demo`` need ground truth a LiDAR can see: rooms, a
corridor, a loop (so loop closure has something to close), furniture that breaks the symmetry of
rectangular rooms. Everything is reduced to line segments ``World.segments`` (N, 4) float64
``[x0, y0, x1, y1]`` in metres in the world (``map``) frame, each with a ``height`` (m above the floor)
so 3D emulators can extrude walls, and furniture lower than a 2D LiDAR's scan plane can be ignored.

World file format (TOML; the shipped :file:`default_world.toml` is an example to copy and edit)::

    name = "my-flat"          # optional, shown in logs
    height = 2.5              # optional default height (m) of shapes that do not set one

    [[wall]]                  # an open polyline: each consecutive pair of points is one wall
    points = [[0, 0], [10, 0], [10, 5]]
    height = 2.5              # optional
    closed = false            # optional; true also joins the last point to the first

    [[polygon]]               # a closed polyline (same keys as [[wall]], always closed)
    points = [[2, 2], [3, 2], [3, 3], [2, 3]]

    [[box]]                   # a rectangle: furniture, pillars, crates
    center = [4.0, 3.0]       # m
    size = [1.6, 0.8]         # m, along the box's own x and y
    yaw = 0.0                 # degrees, counter-clockwise (optional)
    height = 0.75             # optional

    [[circle]]                # a round column as a regular polygon
    center = [15.0, 9.5]
    radius = 0.25
    sides = 16                # optional
    height = 2.5              # optional

    [route]                   # optional: waypoints through free space for scripted poses
    points = [[1, 1], [8, 1], [8, 4]]
    closed = true

Coordinates are x east / y north (REP-103 ``map`` frame), angles counter-clockwise from +x. Unknown
keys are errors, named with their path, like the main config.

Ray casting (:meth:`World.raycast`, :meth:`World.raycast_batch`) solves ray/segment intersection for
all rays × all segments at once with numpy, in chunks that bound the temporary arrays to about
``CHUNK_ELEMENTS`` elements (≈ 2 MB each), after dropping segments farther than ``max_range`` from
the origin. No return within ``max_range`` is ``+inf`` (REP-117).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import msgspec
import numpy as np

if sys.version_info >= (3, 11):  # pragma: no cover - depends on interpreter
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_WORLD = Path(__file__).with_name("default_world.toml")

#: Largest rays × segments block evaluated at once (bounds memory, keeps arrays in cache).
CHUNK_ELEMENTS = 1 << 18
#: fans of more rays than this are cast sector by sector (SECTORS equal slices of the circle)
SECTOR_SPLIT_MIN = 256
SECTORS = 16

Point = Tuple[float, float]


class WorldError(ValueError):
    """A world file that cannot be used; the message names the key path."""


# -- file schema ----------------------------------------------------------------------------------


class _Shape(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    height: Optional[float] = None


class _Wall(_Shape, forbid_unknown_fields=True, kw_only=True):
    points: List[Tuple[float, float]]
    closed: bool = False


class _Polygon(_Shape, forbid_unknown_fields=True, kw_only=True):
    points: List[Tuple[float, float]]


class _Box(_Shape, forbid_unknown_fields=True, kw_only=True):
    center: Tuple[float, float]
    size: Tuple[float, float]
    yaw: float = 0.0


class _Circle(_Shape, forbid_unknown_fields=True, kw_only=True):
    center: Tuple[float, float]
    radius: float
    sides: int = 16


class _Route(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    points: List[Tuple[float, float]]
    closed: bool = True


class _WorldFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: str = "world"
    height: float = 2.5
    wall: List[_Wall] = []
    polygon: List[_Polygon] = []
    box: List[_Box] = []
    circle: List[_Circle] = []
    route: Optional[_Route] = None


def _polyline(points: Sequence[Point], closed: bool) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if closed and len(p) >= 3:
        p = np.vstack([p, p[:1]])
    return np.hstack([p[:-1], p[1:]])


def box_segments(center: Point, size: Point, yaw_deg: float = 0.0) -> np.ndarray:
    """The 4 segments of a rectangle of ``size`` (w, h) centred at ``center``, rotated by ``yaw_deg``."""
    w, h = size[0] / 2.0, size[1] / 2.0
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    corners = [(-w, -h), (w, -h), (w, h), (-w, h)]
    pts = [(center[0] + c * x - s * y, center[1] + s * x + c * y) for x, y in corners]
    return _polyline(pts, True)


def circle_segments(center: Point, radius: float, sides: int = 16) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    pts = np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)
    return _polyline(pts, True)


class World:
    """Wall segments with heights, an optional route, and ray casting against them.

    ``segments`` (N, 4) float64 ``[x0, y0, x1, y1]`` (m, world frame) and ``heights`` (N,) (m) are
    read-only arrays; build a new World to change them. ``shapes`` keeps the closed outlines the
    file drew (polygons, boxes, circles, closed walls) as ``(points (K, 2), height)``: the segments
    alone cannot say what is inside a shape, and checking a map against the world needs that
    (:mod:`runtime.sim.mapcheck`).
    """

    def __init__(
        self,
        segments: np.ndarray,
        heights: Optional[np.ndarray] = None,
        name: str = "world",
        route: Optional[np.ndarray] = None,
        route_closed: bool = True,
        shapes: Sequence[Tuple[np.ndarray, float]] = (),
    ) -> None:
        seg = np.array(segments, dtype=np.float64).reshape(-1, 4)
        keep = (seg[:, 0] != seg[:, 2]) | (seg[:, 1] != seg[:, 3])  # zero-length segments hit nothing
        seg = seg[keep]
        if heights is None:
            h = np.full(len(seg), 2.5)
        else:
            h = np.array(heights, dtype=np.float64).reshape(-1)[keep]
        if not np.all(np.isfinite(seg)):
            raise WorldError("segments: coordinates must be finite")
        seg.setflags(write=False)
        h.setflags(write=False)
        self.segments = seg
        self.heights = h
        self.name = name
        r = np.zeros((0, 2)) if route is None else np.array(route, dtype=np.float64).reshape(-1, 2)
        r.setflags(write=False)
        self.route = r
        self.route_closed = route_closed
        self.shapes: List[Tuple[np.ndarray, float]] = [
            (np.asarray(pts, dtype=np.float64).reshape(-1, 2), float(hh)) for pts, hh in shapes
        ]
        # per-segment terms reused by every cast
        self._ex = seg[:, 2] - seg[:, 0]
        self._ey = seg[:, 3] - seg[:, 1]

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def default(cls) -> "World":
        """The shipped floor plan (:file:`default_world.toml`)."""
        return cls.load(DEFAULT_WORLD)

    @classmethod
    def load(cls, path: Union[str, Path]) -> "World":
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except OSError as e:
            raise WorldError(f"{p}: cannot read: {e.strerror or e}") from None
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise WorldError(f"{p}: {e}") from None
        try:
            return cls.from_dict(data)
        except WorldError as e:
            raise WorldError(f"{p}: {e}") from None

    @classmethod
    def from_dict(cls, data: Dict[str, Any]) -> "World":
        try:
            wf = msgspec.convert(data, _WorldFile)
        except msgspec.ValidationError as e:
            msg = str(e).replace("`$.", "`").replace("$", "(top level)")
            raise WorldError(msg) from None
        segs: List[np.ndarray] = []
        hs: List[np.ndarray] = []
        shapes: List[Tuple[np.ndarray, float]] = []

        def add(s: np.ndarray, height: Optional[float], where: str, closed: bool = True) -> None:
            h = wf.height if height is None else height
            if not h > 0:
                raise WorldError(f"{where}.height: must be > 0")
            segs.append(s)
            hs.append(np.full(len(s), float(h)))
            if closed and len(s) >= 3:
                shapes.append((s[:, :2].copy(), float(h)))

        for i, w in enumerate(wf.wall):
            if len(w.points) < 2:
                raise WorldError(f"wall[{i}].points: needs at least 2 points")
            add(_polyline(w.points, w.closed), w.height, f"wall[{i}]", closed=w.closed)
        for i, pg in enumerate(wf.polygon):
            if len(pg.points) < 3:
                raise WorldError(f"polygon[{i}].points: needs at least 3 points")
            add(_polyline(pg.points, True), pg.height, f"polygon[{i}]")
        for i, b in enumerate(wf.box):
            if not (b.size[0] > 0 and b.size[1] > 0):
                raise WorldError(f"box[{i}].size: both sides must be > 0")
            add(box_segments(b.center, b.size, b.yaw), b.height, f"box[{i}]")
        for i, c in enumerate(wf.circle):
            if not c.radius > 0 or c.sides < 3:
                raise WorldError(f"circle[{i}]: radius must be > 0 and sides >= 3")
            add(circle_segments(c.center, c.radius, c.sides), c.height, f"circle[{i}]")
        if not segs:
            raise WorldError("the world has no walls")
        route = None
        closed = True
        if wf.route is not None:
            if len(wf.route.points) < 2:
                raise WorldError("route.points: needs at least 2 points")
            route = np.asarray(wf.route.points, dtype=np.float64)
            closed = wf.route.closed
        return cls(np.vstack(segs), np.concatenate(hs), name=wf.name, route=route, route_closed=closed, shapes=shapes)

    # -- geometry ----------------------------------------------------------------------------------
    @property
    def waypoints(self) -> List[Tuple[float, float]]:
        """The route as a list of (x, y) tuples (empty when the file has none), closed routes
        ending where they start; this is what :mod:`runtime.sim.scenario` follows by default."""
        pts = [(float(x), float(y)) for x, y in self.route]
        if pts and self.route_closed and pts[0] != pts[-1]:
            pts.append(pts[0])
        return pts

    @property
    def bounds(self) -> Tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all segments."""
        s = self.segments
        return (
            float(min(s[:, 0].min(), s[:, 2].min())),
            float(min(s[:, 1].min(), s[:, 3].min())),
            float(max(s[:, 0].max(), s[:, 2].max())),
            float(max(s[:, 1].max(), s[:, 3].max())),
        )

    def distance_to_walls(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance (m) from each of ``points`` (K, 2) to the nearest segment."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty(len(p))
        step = max(1, CHUNK_ELEMENTS // max(1, len(self.segments)))
        for i in range(0, len(p), step):
            out[i : i + step] = self._point_seg_dist(p[i : i + step]).min(axis=1)
        return out

    def _point_seg_dist(self, p: np.ndarray) -> np.ndarray:
        s = self.segments
        ex, ey = self._ex, self._ey
        qx = p[:, 0:1] - s[:, 0]
        qy = p[:, 1:2] - s[:, 1]
        ll = ex * ex + ey * ey
        u = np.clip((qx * ex + qy * ey) / ll, 0.0, 1.0)
        dx = qx - u * ex
        dy = qy - u * ey
        return np.sqrt(dx * dx + dy * dy)

    def _select(self, origin: Optional[np.ndarray], max_range: float, z: Optional[float]) -> np.ndarray:
        """Indices of segments a ray could hit: tall enough, and within max_range of the origin."""
        mask = np.ones(len(self.segments), dtype=bool)
        if z is not None:
            mask &= self.heights > z
        if origin is not None and np.isfinite(max_range):
            mask &= self._point_seg_dist(origin.reshape(1, 2))[0] <= max_range
        return np.flatnonzero(mask)

    def _in_sector(self, o: np.ndarray, ang: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Mask over ``idx``: segments whose angular extent seen from ``o`` meets the rays' sector.

        Only applied when the rays span less than a half-turn (an emulator packet, a sensor FOV
        slice); it turns a cast of a narrow fan into work on the few walls in front of it.
        """
        keep = np.ones(idx.size, dtype=bool)
        if ang.size < 2:
            centre = float(ang[0]) if ang.size else 0.0
            half = 0.0
        else:
            centre = float(np.arctan2(np.sin(ang).sum(), np.cos(ang).sum()))
            half = float(np.abs(_wrap_arr(ang - centre)).max())
        if not half < 0.45 * np.pi:
            return keep
        s = self.segments[idx]
        p0 = _wrap_arr(np.arctan2(s[:, 1] - o[1], s[:, 0] - o[0]) - centre)
        p1 = _wrap_arr(np.arctan2(s[:, 3] - o[1], s[:, 2] - o[0]) - centre)
        lo = np.minimum(p0, p1)
        hi = np.maximum(p0, p1)
        m = half + 1e-6
        through_back = hi - lo > np.pi  # the short arc between the ends crosses ±pi
        keep = np.where(through_back, (hi <= m) | (lo >= -m), (lo <= m) & (hi >= -m))
        # a segment passing (almost) through the origin subtends ~pi: keep it to be safe
        return keep | (np.abs(hi - lo - np.pi) < 1e-3)

    # -- ray casting -------------------------------------------------------------------------------
    def raycast(
        self, origin_xy: Sequence[float], angles_world: np.ndarray, max_range: float = math.inf, z: Optional[float] = None
    ) -> np.ndarray:
        """Ranges (m, float64) from ``origin_xy`` along each world-frame angle (rad); +inf = no hit.

        ``z`` (m), when given, ignores segments whose height is not above it (a scan plane at ``z``
        passes over low furniture). Hits farther than ``max_range`` are +inf.
        """
        o = np.asarray(origin_xy, dtype=np.float64).reshape(2)
        ang = np.asarray(angles_world, dtype=np.float64)
        shape = ang.shape
        ang = ang.reshape(-1)
        idx = self._select(o, max_range, z)
        if ang.size > SECTOR_SPLIT_MIN and idx.size > 32:
            # a wide fan (a full scan): cast it as SECTORS narrow fans, each against the few walls
            # in front of it
            sector = np.floor((_wrap_arr(ang) + np.pi) * (SECTORS / (2 * np.pi))).astype(np.intp) % SECTORS
            order = np.argsort(sector, kind="stable")
            bounds = np.searchsorted(sector[order], np.arange(SECTORS + 1))
            out = np.empty(ang.size)
            for k in range(SECTORS):
                sel = order[bounds[k] : bounds[k + 1]]
                if sel.size:
                    out[sel] = self._cast(o, ang[sel], idx, max_range)
            return out.reshape(shape)
        return self._cast(o, ang, idx, max_range).reshape(shape)

    def _cast(self, o: np.ndarray, ang: np.ndarray, idx: np.ndarray, max_range: float) -> np.ndarray:
        out = np.full(ang.shape[0], np.inf)
        if idx.size and ang.size:
            idx = idx[self._in_sector(o, ang, idx)]
        if idx.size == 0 or ang.size == 0:
            return out
        s = self.segments[idx]
        ax = s[:, 0] - o[0]
        ay = s[:, 1] - o[1]
        ex = self._ex[idx]
        ey = self._ey[idx]
        axe = ax * ey - ay * ex  # (a × e): numerator of t
        c_all = np.cos(ang)
        s_all = np.sin(ang)
        step = max(1, CHUNK_ELEMENTS // idx.size)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for i in range(0, ang.size, step):
                c = c_all[i : i + step, None]
                sn = s_all[i : i + step, None]
                out[i : i + step] = _nearest(c, sn, ax, ay, ex, ey, axe)
        if np.isfinite(max_range):
            out[out > max_range] = np.inf
        return out

    def raycast_batch(
        self, origins: np.ndarray, angles: np.ndarray, max_range: float = math.inf, z: Optional[float] = None
    ) -> np.ndarray:
        """One ray per row: ``origins`` (M, 2), ``angles`` (M,) world-frame rad -> ranges (M,), +inf = no hit."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
        ang = np.asarray(angles, dtype=np.float64).reshape(-1)
        if len(o) != len(ang):
            raise ValueError(f"origins ({len(o)}) and angles ({len(ang)}) differ in length")
        out = np.full(len(ang), np.inf)
        idx = self._select(None, max_range, z)
        if idx.size == 0 or ang.size == 0:
            return out
        s = self.segments[idx]
        ex = self._ex[idx]
        ey = self._ey[idx]
        step = max(1, CHUNK_ELEMENTS // idx.size)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for i in range(0, ang.size, step):
                oo = o[i : i + step]
                ax = s[:, 0] - oo[:, 0:1]
                ay = s[:, 1] - oo[:, 1:2]
                axe = ax * ey - ay * ex
                a = ang[i : i + step, None]
                out[i : i + step] = _nearest(np.cos(a), np.sin(a), ax, ay, ex, ey, axe)
        if np.isfinite(max_range):
            out[out > max_range] = np.inf
        return out


def _nearest(
    c: np.ndarray, s: np.ndarray, ax: np.ndarray, ay: np.ndarray, ex: np.ndarray, ey: np.ndarray, axe: np.ndarray
) -> np.ndarray:
    """Distance to the nearest segment hit for rays (cos c, sin s) from the origin used for ``ax, ay``.

    Ray ``t·d`` meets segment ``a + u·e`` where ``t·d − u·e = a``: with ``D = d × e``,
    ``t = (a × e) / D`` and ``u = (a × d) / D``. A hit needs ``t > 0`` and ``0 <= u <= 1``; parallel
    rays (D = 0) never hit (grazing a wall end-on is not a return).
    """
    denom = c * ey - s * ex
    inv = 1.0 / denom
    t = axe * inv
    u = (ax * s - ay * c) * inv
    t[(u < 0.0) | (u > 1.0) | ~(t > 1e-9)] = np.inf
    return t.min(axis=1)


class RoutePose:
    """A scripted pose along a world's route: drive straight at ``speed``, turn on the spot at corners.

    Turning in place at ``yaw_rate`` keeps the pose continuous (an IMU emulator can differentiate it).
    ``pose_at(t)`` is periodic for a closed route; an open route ends at its last point. This is the
    pose source the emulators take (``pose_at(t) -> (x, y, yaw)``, t in seconds from the start).
    """

    def __init__(self, points: np.ndarray, speed: float = 0.5, yaw_rate: float = 0.8, closed: bool = True) -> None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 2:
            raise ValueError("a route needs at least 2 points")
        if not (speed > 0 and yaw_rate > 0):
            raise ValueError("speed and yaw_rate must be > 0")
        if closed and not np.allclose(pts[0], pts[-1]):
            pts = np.vstack([pts, pts[:1]])
        self.closed = closed
        legs = []  # (t0, duration, kind, data)
        t = 0.0
        d = np.diff(pts, axis=0)
        headings = np.arctan2(d[:, 1], d[:, 0])
        lengths = np.hypot(d[:, 0], d[:, 1])
        for i in range(len(d)):
            if lengths[i] == 0:
                continue
            dur = lengths[i] / speed
            legs.append((t, dur, "line", (pts[i], d[i] / lengths[i], headings[i], lengths[i])))
            t += dur
            nxt = i + 1 if i + 1 < len(d) else (0 if closed else None)
            if nxt is not None:
                dy = _wrap(headings[nxt] - headings[i])
                if abs(dy) > 1e-9:
                    dur = abs(dy) / yaw_rate
                    legs.append((t, dur, "turn", (pts[i + 1], headings[i], dy)))
                    t += dur
        self.legs = legs
        self.period = t
        self.speed = speed
        self.yaw_rate = yaw_rate

    @classmethod
    def for_world(cls, world: World, speed: float = 0.5, yaw_rate: float = 0.8) -> "RoutePose":
        if len(world.route) < 2:
            raise ValueError(f"world {world.name!r} has no route")
        return cls(world.route, speed, yaw_rate, world.route_closed)

    def pose_at(self, t: float) -> Tuple[float, float, float]:
        """(x, y, yaw) in the world frame at time ``t`` (s)."""
        if self.closed:
            t = t % self.period
        elif t >= self.period:
            t0, dur, kind, data = self.legs[-1]
            t = t0 + dur
        # legs are few (tens): a linear scan is cheaper than bisect's overhead here
        for t0, dur, kind, data in self.legs:
            if t <= t0 + dur:
                f = 0.0 if dur <= 0 else min(1.0, max(0.0, (t - t0) / dur))
                if kind == "line":
                    p0, u, yaw, length = data
                    return (float(p0[0] + u[0] * length * f), float(p0[1] + u[1] * length * f), float(yaw))
                p, yaw0, dyaw = data
                return (float(p[0]), float(p[1]), float(_wrap(yaw0 + dyaw * f)))
        t0, dur, kind, data = self.legs[-1]  # pragma: no cover - float edge at the period end
        return self.pose_at(t0 + dur)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _wrap_arr(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi
