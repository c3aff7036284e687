"""Foxglove's well-known message types as JSON: the schemas (JSON Schema, encoding ``jsonschema``) and
the message builders, shared by the session MCAP (:mod:`runtime.sessionmcap`) and the live view
(:mod:`runtime.viz`) so both show the same thing.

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
from typing import Any, Dict, Iterable, Optional, Sequence, Tuple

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
#: JSON bytes of one odom->base_link FrameTransform, for the size budget
_TF_BYTES = 260


def session_mcap(pgm: np.ndarray, origin: Tuple[float, float], resolution: float, traj: np.ndarray,
                 max_bytes: int, sensors: Sequence[Tuple[str, Sequence[float], float]] = ()) -> Optional[bytes]:
    """A mapping session as MCAP: ``/map`` (foxglove.Grid, the saved map), ``/trajectory``
    (foxglove.PosesInFrame, every pose), ``/tf`` (map -> odom, then odom -> base_link over time, one
    per pose or fewer to stay under ``max_bytes``) and ``/tf_static`` (base_link -> each of
    ``sensors``: ``(frame, xyz, yaw)``). Everything is stamped from the trajectory; the map and the
    whole path are logged at its first stamp so Foxglove shows them from the start of playback.
    None when the grid alone would not fit in ``max_bytes``."""
    traj = np.asarray(traj, dtype=np.float64).reshape(-1, 4)
    t0 = float(traj[0, 0]) if traj.shape[0] else 0.0
    ns = lambda t: int(round(max(t, 0.0) * 1e9))  # noqa: E731
    grid_msg = encode(grid(t0, "map", origin, resolution, pgm_to_cells(pgm)))
    path_msg = encode(poses_in_frame(t0, "odom", traj[:, 1:4]))
    budget = max_bytes - len(grid_msg) - len(path_msg) - 8192
    if budget < 0:
        return None
    n = traj.shape[0]
    step = max(1, int(math.ceil(n * _TF_BYTES / budget))) if n else 1
    w = McapWriter()
    ch = {}
    for topic, schema in (("/map", "foxglove.Grid"), ("/trajectory", "foxglove.PosesInFrame"),
                          ("/tf", "foxglove.FrameTransform"), ("/tf_static", "foxglove.FrameTransform")):
        ch[topic] = w.add_channel(topic, w.add_schema(schema, "jsonschema", schema_bytes(schema)), "json")
    w.add_message(ch["/tf"], ns(t0), encode(frame_transform(t0, "map", "odom")))
    for name, xyz, yaw in sensors:
        w.add_message(ch["/tf_static"], ns(t0), encode(frame_transform(t0, "base_link", name, xyz, yaw)))
    w.add_message(ch["/map"], ns(t0), grid_msg)
    w.add_message(ch["/trajectory"], ns(t0), path_msg)
    idx = list(range(0, n, step))
    if n and idx[-1] != n - 1:
        idx.append(n - 1)
    for i in idx:
        t, x, y, yaw = traj[i]
        w.add_message(ch["/tf"], ns(t), encode(frame_transform(t, "odom", "base_link", (x, y, 0.0), yaw)))
    return w.finish()
