"""Foxglove's well-known message types as JSON: the schemas (JSON Schema, encoding ``jsonschema``) and
the message builders, shared by the session MCAP (:func:`session_mcap`, written by :mod:`runtime.mapsave`) and the
live view (:mod:`runtime.tasks.viz`) so both show the same thing.

Field names and types are those of Foxglove's schemas (https://docs.foxglove.dev/docs/visualization/
message-schemas: ``foxglove.Grid``, ``foxglove.PointCloud``, ``foxglove.LaserScan``,
``foxglove.PosesInFrame``, ``foxglove.FrameTransform``): times are ``{sec, nsec}``, byte fields are
base64 strings in JSON, ``PackedElementField.type`` is the ``NumericType`` enum (1 UINT8, 2 INT8,
7 FLOAT32, 8 FLOAT64). Obstacle state and drive commands have no Foxglove type; they are
``scout.ObstacleState`` / ``scout.DriveCommand`` with their message fields (Foxglove's Raw Messages
and Plot panels read any JSON).

Grid cells are int8 like ``nav_msgs/OccupancyGrid``: -1 unknown, 0 free, 100 occupied. JSON has no
infinity: a LaserScan's no-return beams are sent as 0 (Foxglove draws nothing useful for them either
way) and noted in the schema description.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from drivers.formats.mcap_writer import McapWriter

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_B64 = {"type": "string", "contentEncoding": "base64"}


def _obj(props: Dict[str, Any], title: str = "", description: str = "") -> Dict[str, Any]:
    d: Dict[str, Any] = {"type": "object", "properties": props}
    if title:
        d["title"] = title
    if description:
        d["description"] = description
    return d


_TIME = _obj({"sec": _INT, "nsec": _INT})
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_VEC2 = _obj({"x": _NUM, "y": _NUM})
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj({"position": _VEC3, "orientation": _QUAT})
_FIELD = _obj({"name": _STR, "offset": _INT, "type": _INT})

SCHEMAS: Dict[str, Dict[str, Any]] = {
    "foxglove.FrameTransform": _obj({"timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
                                     "translation": _VEC3, "rotation": _QUAT}, "foxglove.FrameTransform"),
    "foxglove.Grid": _obj({"timestamp": _TIME, "frame_id": _STR, "pose": _POSE, "column_count": _INT,
                           "cell_size": _VEC2, "row_stride": _INT, "cell_stride": _INT,
                           "fields": {"type": "array", "items": _FIELD}, "data": _B64}, "foxglove.Grid",
                          "occupancy: int8, -1 unknown, 0 free, 100 occupied"),
    "foxglove.LaserScan": _obj({"timestamp": _TIME, "frame_id": _STR, "pose": _POSE, "start_angle": _NUM,
                                "end_angle": _NUM, "ranges": {"type": "array", "items": _NUM},
                                "intensities": {"type": "array", "items": _NUM}}, "foxglove.LaserScan",
                               "no return = 0"),
    "foxglove.PointCloud": _obj({"timestamp": _TIME, "frame_id": _STR, "pose": _POSE, "point_stride": _INT,
                                 "fields": {"type": "array", "items": _FIELD}, "data": _B64}, "foxglove.PointCloud"),
    "foxglove.PosesInFrame": _obj({"timestamp": _TIME, "frame_id": _STR,
                                   "poses": {"type": "array", "items": _POSE}}, "foxglove.PosesInFrame"),
    "scout.ObstacleState": _obj({"timestamp": _TIME, "level": _STR, "nearest": _NUM, "source": _STR,
                                 "clusters": {"type": "array", "items": _obj(
                                     {k: _NUM for k in ("x", "y", "count", "radius", "span", "distance")})}},
                                "scout.ObstacleState", "nearest: m from the footprint (null = none)"),
    "scout.DriveCommand": _obj({"timestamp": _TIME, "action": _STR, "speed": _INT, "reason": _STR},
                               "scout.DriveCommand"),
}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def encode(msg: Dict[str, Any]) -> bytes:
    """A message dict as compact JSON (non-finite floats must be gone already)."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def ftime(t: float) -> Dict[str, int]:
    t = max(float(t), 0.0)
    sec = int(math.floor(t))
    nsec = min(int(round((t - sec) * 1e9)), 999_999_999)
    return {"sec": sec, "nsec": nsec}


def quat_yaw(yaw: float) -> Dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def pose2d(x: float, y: float, yaw: float, z: float = 0.0) -> Dict[str, Any]:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)}, "orientation": quat_yaw(float(yaw))}


def frame_transform(stamp: float, parent: str, child: str, xyz: Sequence[float] = (0.0, 0.0, 0.0),
                    yaw: float = 0.0, quat: Optional[Sequence[float]] = None) -> Dict[str, Any]:
    q = {"x": quat[0], "y": quat[1], "z": quat[2], "w": quat[3]} if quat is not None else quat_yaw(yaw)
    return {"timestamp": ftime(stamp), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2])}, "rotation": q}


def grid(stamp: float, frame: str, origin: Tuple[float, float], resolution: float, cells: np.ndarray) -> Dict[str, Any]:
    """``cells`` int8 (rows, cols), row 0 at the lowest y (the grid's origin corner)."""
    c = np.ascontiguousarray(cells, dtype=np.int8)
    h, w = c.shape
    return {"timestamp": ftime(stamp), "frame_id": frame, "pose": pose2d(origin[0], origin[1], 0.0),
            "column_count": int(w), "cell_size": {"x": float(resolution), "y": float(resolution)},
            "row_stride": int(w), "cell_stride": 1, "fields": [{"name": "occupancy", "offset": 0, "type": 2}],
            "data": base64.b64encode(c.tobytes()).decode("ascii")}


def pgm_to_cells(pgm: np.ndarray, occupied: int = 0, free: int = 254) -> np.ndarray:
    """Nav2 trinary pixels (rows top to bottom) -> Grid cells (rows bottom to top)."""
    cells = np.full(pgm.shape, -1, dtype=np.int8)
    cells[pgm == occupied] = 100
    cells[pgm == free] = 0
    return cells[::-1]


def laser_scan(stamp: float, frame: str, origin: Tuple[float, float], yaw0: float, angle_min: float,
               angle_increment: float, ranges: np.ndarray, intensities: Optional[np.ndarray] = None) -> Dict[str, Any]:
    r = np.asarray(ranges, dtype=np.float64)
    r = np.where(np.isfinite(r), r, 0.0)
    n = r.shape[0]
    inten = np.zeros(n) if intensities is None else np.nan_to_num(np.asarray(intensities, dtype=np.float64))
    return {"timestamp": ftime(stamp), "frame_id": frame, "pose": pose2d(origin[0], origin[1], yaw0),
            "start_angle": float(angle_min), "end_angle": float(angle_min + angle_increment * max(n - 1, 0)),
            "ranges": np.round(r, 4).tolist(), "intensities": inten.tolist()}


def point_cloud(stamp: float, frame: str, xyz: np.ndarray, intensity: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """x, y, z, intensity as float32, 16 bytes a point."""
    n = xyz.shape[0]
    a = np.zeros((n, 4), dtype=np.float32)
    a[:, :3] = xyz[:, :3]
    if intensity is not None:
        a[:, 3] = intensity
    fields = [{"name": k, "offset": 4 * i, "type": 7} for i, k in enumerate(("x", "y", "z", "intensity"))]
    return {"timestamp": ftime(stamp), "frame_id": frame, "pose": pose2d(0.0, 0.0, 0.0), "point_stride": 16,
            "fields": fields, "data": base64.b64encode(a.tobytes()).decode("ascii")}


def poses_in_frame(stamp: float, frame: str, poses: Iterable[Sequence[float]]) -> Dict[str, Any]:
    """``poses``: (x, y, yaw) rows."""
    return {"timestamp": ftime(stamp), "frame_id": frame, "poses": [pose2d(p[0], p[1], p[2]) for p in poses]}


def _fin(v: float) -> Optional[float]:
    return float(v) if math.isfinite(v) else None


def obstacle_state(msg: Any) -> Dict[str, Any]:
    """A :class:`runtime.messages.ObstacleState` (any object with its fields)."""
    return {"timestamp": ftime(msg.stamp), "level": msg.level, "nearest": _fin(msg.nearest), "source": msg.source,
            "clusters": [{"x": c.x, "y": c.y, "count": c.count, "radius": c.radius, "span": c.span,
                          "distance": _fin(c.distance)} for c in msg.clusters]}


def drive_command(msg: Any) -> Dict[str, Any]:
    return {"timestamp": ftime(msg.stamp), "action": msg.action, "speed": int(msg.speed), "reason": msg.reason}


# -- the session file --------------------------------------------------------------------------------

SESSION_MCAP = "session.mcap"
#: JSON bytes of one odom->base_link FrameTransform (at most), for the size budget
_TF_BYTES = 300
#: bytes of a Message record besides its data (opcode, length, channel, sequence, two times)
_RECORD = 1 + 8 + 2 + 4 + 8 + 8
#: bytes of one PointCloud point in JSON (16 bytes, base64)
_POINT_BYTES = 16 * 4 / 3


@dataclass
class SessionExtras:
    """What a session adds to the map and the path in session.mcap (each optional).

    ``scans``: :class:`runtime.messages.LaserScan` in base_link (the registered scans the session kept,
    see :class:`runtime.tasks.mapping.builder.ScanHistory`); ``cloud``: the 3D voxel map, ``(xyz (N, 3),
    intensity (N,) or None)`` in the map frame (the points of cloud.pcd); ``obstacles`` /
    ``drive``: :class:`runtime.messages.ObstacleState` / ``DriveCommand`` (any object with their fields)."""

    scans: Sequence[Any] = ()
    cloud: Optional[Tuple[np.ndarray, Optional[np.ndarray]]] = None
    obstacles: Sequence[Any] = ()
    drive: Sequence[Any] = ()


def _every(n: int, step: int) -> List[int]:
    """Every ``step``-th index of ``n``, the last one always included."""
    idx = list(range(0, n, step))
    if n and idx[-1] != n - 1:
        idx.append(n - 1)
    return idx


def _thin_cloud(cloud: Tuple[np.ndarray, Optional[np.ndarray]], budget: float) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    xyz, inten = cloud
    k = max(1, int(math.ceil(xyz.shape[0] * _POINT_BYTES / max(budget, 1.0))))
    return (xyz, inten) if k == 1 else (xyz[::k], None if inten is None else inten[::k])


def _step(sizes: Sequence[np.ndarray], budget: float) -> int:
    """The smallest k such that every k-th message of each stream (and its last) fits in ``budget``."""
    total = float(sum(float(a.sum()) for a in sizes))
    step = max(1, int(math.ceil(total / budget))) if total and budget > 0 else 1
    while True:
        kept = sum(float(a[_every(a.shape[0], step)].sum()) for a in sizes if a.shape[0])
        if kept <= budget or step >= max(a.shape[0] for a in sizes):
            break
        step += max(1, step // 8)
    return step


def session_mcap(pgm: np.ndarray, origin: Tuple[float, float], resolution: float, traj: np.ndarray,
                 max_bytes: int, sensors: Sequence[Tuple[str, Sequence[float], float]] = (),
                 extras: Optional[SessionExtras] = None) -> Optional[bytearray]:
    """A mapping session as MCAP. Foxglove's schemas: ``/map`` (foxglove.Grid, the saved map),
    ``/trajectory`` (foxglove.PosesInFrame, every pose), ``/tf`` (map -> odom, then odom -> base_link
    over time), ``/tf_static`` (base_link -> each of ``sensors``: ``(frame, xyz, yaw)``), and with
    ``extras``: ``/scan`` (foxglove.LaserScan in base_link at each scan's stamp; no-return beams are 0,
    JSON has no infinity) and ``/cloud`` (foxglove.PointCloud in map, x y z intensity float32). Scout's
    own schemas: ``/obstacles`` (scout.ObstacleState) and ``/drive`` (scout.DriveCommand). A channel
    without messages is left out.

    The size bound ``max_bytes``: the map and the whole path are always written (None when they
    alone do not fit); the cloud next, thinned to every k-th point when it would take more than half
    of what is left; then the streams (/tf, /scan, /obstacles, /drive) share the rest: when their
    total is over it, each keeps every k-th message (one k for all, the last message of each kept).
    The map, the path and the cloud are logged at the first stamp so Foxglove shows them from the
    start of playback; everything is stamped from the data, not from the save."""
    ex = extras or SessionExtras()
    traj = np.asarray(traj, dtype=np.float64).reshape(-1, 4)
    firsts = [float(traj[0, 0])] if traj.shape[0] else []
    firsts += [float(s[0].stamp) for s in (ex.scans, ex.obstacles, ex.drive) if len(s)]
    t0 = min(firsts) if firsts else 0.0  # the first stamp of the session
    ns = lambda t: int(round(max(t, 0.0) * 1e9))  # noqa: E731
    grid_msg = encode(grid(t0, "map", origin, resolution, pgm_to_cells(pgm)))
    path_msg = encode(poses_in_frame(t0, "odom", traj[:, 1:4]))
    budget = max_bytes - len(grid_msg) - len(path_msg) - 8192
    if budget < 0:
        return None
    cloud_msg = b""
    if ex.cloud is not None and ex.cloud[0].shape[0]:
        cloud_msg = encode(point_cloud(t0, "map", *_thin_cloud(ex.cloud, budget / 2)))
        budget -= len(cloud_msg)
    streams: List[Tuple[str, str, List[Tuple[float, bytes]]]] = [
        ("/scan", "foxglove.LaserScan", [(s.stamp, encode(laser_scan(s.stamp, "base_link", s.origin, 0.0, s.angle_min,
                                                                     s.angle_increment, s.ranges, s.intensities)))
                                         for s in ex.scans]),
        ("/obstacles", "scout.ObstacleState", [(m.stamp, encode(obstacle_state(m))) for m in ex.obstacles]),
        ("/drive", "scout.DriveCommand", [(m.stamp, encode(drive_command(m))) for m in ex.drive]),
    ]
    n = traj.shape[0]
    sizes = [np.full(n, _TF_BYTES + _RECORD)] + [np.array([len(b) + _RECORD for _, b in msgs]) for _, _, msgs in streams]
    step = _step(sizes, budget)
    w = McapWriter()
    ch = {}
    topics = [("/map", "foxglove.Grid"), ("/trajectory", "foxglove.PosesInFrame"), ("/tf", "foxglove.FrameTransform"),
              ("/tf_static", "foxglove.FrameTransform")]
    topics += [("/cloud", "foxglove.PointCloud")] if cloud_msg else []
    topics += [(t, schema) for t, schema, msgs in streams if msgs]
    for topic, schema in topics:
        ch[topic] = w.add_channel(topic, w.add_schema(schema, "jsonschema", schema_bytes(schema)), "json")
    w.add_message(ch["/tf"], ns(t0), encode(frame_transform(t0, "map", "odom")))
    for name, xyz, yaw in sensors:
        w.add_message(ch["/tf_static"], ns(t0), encode(frame_transform(t0, "base_link", name, xyz, yaw)))
    w.add_message(ch["/map"], ns(t0), grid_msg)
    w.add_message(ch["/trajectory"], ns(t0), path_msg)
    if cloud_msg:
        w.add_message(ch["/cloud"], ns(t0), cloud_msg)
    timed = [(ns(traj[i, 0]), ch["/tf"], encode(frame_transform(traj[i, 0], "odom", "base_link",
                                                               (traj[i, 1], traj[i, 2], 0.0), traj[i, 3])))
             for i in _every(n, step)]
    timed += [(ns(msgs[i][0]), ch[topic], msgs[i][1]) for topic, _, msgs in streams for i in _every(len(msgs), step)]
    del streams  # (the messages thinned out go now, not after the file is built)
    timed.sort(key=lambda m: m[0])  # in log-time order (stable: a topic keeps its order)
    for k in range(len(timed)):
        t, c, data = timed[k]
        timed[k] = None  # type: ignore[call-overload]  (each message leaves memory once it is in the file)
        w.add_message(c, t, data)
    return w.finish()
