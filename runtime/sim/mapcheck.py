"""Check a saved map against the simulated world: is its free space where the building's free space is?

Why: a map can score a perfect trajectory and still be wrong where Nav2 looks, e.g. free space cleared
through walls by beams the sensor never measured (issue 14). This brings a session's ``map.pgm`` into
the simulator's frame and counts the free cells that lie **outside the building** (outside every
closed outline that contains the walked route) and **inside solid shapes** (closed outlines tall
enough for the scan plane that do not contain the route: the central block, shelves, columns).

* The map frame is the odometry's (its origin is the start pose); the world frame is the
  simulator's. The transform between them is the SE(2) alignment of the session's
  ``trajectory.tum`` to its ``ground_truth_world.tum`` (the world-frame copy of the ground truth the ATE uses), so a small
  trajectory error does not show up as map error and a large one does.
* A free cell is judged by its centre. Cells whose centre is within ``margin`` (default one cell) of
  a wall straddle it at the map's quantisation and are counted as neither: they say nothing about
  clearing *through* walls.

Pure geometry over numpy arrays; the only I/O is reading the session files in :func:`check_session`.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from algos import se2
from algos.metrics import ate
from runtime.commands.eval import load_tum
from runtime.sim.scenario import load_world

#: Nav2 trinary pixel value of a free cell in ``map.pgm`` (``negate: 0``).
PGM_FREE = 254


@dataclass(frozen=True)
class MapCheck:
    """Free cells of a map judged against the world (counts of cells)."""

    free: int
    outside: int
    in_solids: int
    #: the map-to-world SE(2) transform used, (x, y, yaw)
    alignment: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def outside_pct(self) -> float:
        return 100.0 * self.outside / self.free if self.free else 0.0

    @property
    def in_solids_pct(self) -> float:
        return 100.0 * self.in_solids / self.free if self.free else 0.0

    def as_dict(self) -> Dict[str, Any]:
        return {
            "free_cells": self.free,
            "outside": self.outside,
            "outside_pct": round(self.outside_pct, 3),
            "in_solids": self.in_solids,
            "in_solids_pct": round(self.in_solids_pct, 3),
            "alignment": [round(v, 6) for v in self.alignment],
        }


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Mask over ``points`` (K, 2): inside the closed ``polygon`` (M, 2) by the even-odd rule."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    x, y = p[:, 0], p[:, 1]
    out = np.zeros(p.shape[0], dtype=bool)
    for (x0, y0), (x1, y1) in zip(v, np.roll(v, -1, axis=0)):
        if y0 == y1:
            continue  # a horizontal edge is never crossed by a horizontal ray
        straddle = (y0 > y) != (y1 > y)
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        out ^= straddle & (x < xc)
    return out


def classify_points(
    world: Any,
    points: np.ndarray,
    route: np.ndarray,
    scan_height: float = 0.0,
    margin: float = 0.0,
) -> Tuple[np.ndarray, np.ndarray]:
    """Masks ``(outside, in_solid)`` over world-frame ``points`` (K, 2).

    The building is the union of the world's closed shapes that contain the first ``route`` point
    (where the sensor was); solids are the other closed shapes taller than ``scan_height``. Points
    within ``margin`` of a wall are in neither mask.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    start = np.asarray(route, dtype=np.float64).reshape(-1, 2)[:1]
    inside_building = np.zeros(pts.shape[0], dtype=bool)
    in_solid = np.zeros(pts.shape[0], dtype=bool)
    enclosures = 0
    for outline, height in world.shapes:
        if inside_polygon(start, outline)[0]:
            inside_building |= inside_polygon(pts, outline)
            enclosures += 1
        elif height > scan_height:
            in_solid |= inside_polygon(pts, outline)
    outside = ~inside_building if enclosures else np.zeros(pts.shape[0], dtype=bool)
    if margin > 0:
        for mask in (outside, in_solid):
            idx = np.flatnonzero(mask)
            if idx.size:
                mask[idx[world.distance_to_walls(pts[idx]) <= margin]] = False
    return outside, in_solid


def free_cell_centres(free: np.ndarray, origin: Sequence[float], resolution: float) -> np.ndarray:
    """Map-frame centres (K, 2) of the True cells of ``free`` (an image, row 0 = highest y)."""
    rows, cols = np.nonzero(np.asarray(free, dtype=bool))
    h = free.shape[0]
    x = float(origin[0]) + (cols + 0.5) * resolution
    y = float(origin[1]) + (h - 1 - rows + 0.5) * resolution
    return np.stack([x, y], axis=1)


def check_free_space(
    world: Any,
    free_map_xy: np.ndarray,
    map_to_world: Sequence[float],
    route: np.ndarray,
    scan_height: float = 0.0,
    margin: float = 0.0,
) -> MapCheck:
    """Judge free cell centres given in the map frame, moved into the world by ``map_to_world``."""
    xy = np.asarray(free_map_xy, dtype=np.float64).reshape(-1, 2)
    T = np.asarray(map_to_world, dtype=np.float64)
    poses = np.column_stack([xy, np.zeros(xy.shape[0])])
    w = se2.compose(np.broadcast_to(T, poses.shape), poses)[:, :2] if xy.size else xy
    outside, in_solid = classify_points(world, w, route, scan_height, margin)
    return MapCheck(
        free=int(xy.shape[0]),
        outside=int(np.count_nonzero(outside)),
        in_solids=int(np.count_nonzero(in_solid)),
        alignment=(float(T[0]), float(T[1]), float(T[2])),
    )


def read_pgm(path: Union[str, Path]) -> np.ndarray:
    """A binary (P5, maxval 255) PGM as a uint8 image."""
    data = Path(path).read_bytes()
    fields: List[bytes] = []
    i = 0
    while len(fields) < 4:
        while data[i : i + 1].isspace():
            i += 1
        if data[i : i + 1] == b"#":
            i = data.index(b"\n", i) + 1
            continue
        j = i
        while not data[j : j + 1].isspace():
            j += 1
        fields.append(data[i:j])
        i = j
    if fields[0] != b"P5" or fields[3] != b"255":
        raise ValueError(f"{path}: not a binary 8-bit PGM")
    w, h = int(fields[1]), int(fields[2])
    return np.frombuffer(data, dtype=np.uint8, count=w * h, offset=i + 1).reshape(h, w)


def read_map_yaml(path: Union[str, Path]) -> Tuple[float, Tuple[float, float]]:
    """``(resolution, (origin x, origin y))`` from a map.yaml written by the mapper."""
    res: Optional[float] = None
    origin: Optional[Tuple[float, float]] = None
    for line in Path(path).read_text().splitlines():
        key, _, val = line.partition(":")
        if key.strip() == "resolution":
            res = float(val)
        elif key.strip() == "origin":
            nums = [float(v) for v in val.strip().strip("[]").split(",")]
            origin = (nums[0], nums[1])
    if res is None or origin is None:
        raise ValueError(f"{path}: needs resolution and origin")
    return res, origin


def check_session(
    folder: Union[str, Path], world: Any, scan_height: float = 0.0, margin: Optional[float] = None
) -> MapCheck:
    """Check the map a ``scout demo`` session saved (``map.pgm``, ``map.yaml``, ``trajectory.tum``,
    ``ground_truth_world.tum``) against ``world``; ``margin`` defaults to one map cell."""
    d = Path(folder)
    res, origin = read_map_yaml(d / "map.yaml")
    free = read_pgm(d / "map.pgm") == PGM_FREE
    ts, ps = load_tum(str(d / "trajectory.tum"))
    gs, gp = load_tum(str(d / "ground_truth_world.tum"))  # the world frame: the map is compared with the world
    T = ate(ts, ps, gs, gp, 0.02)["alignment"]
    route = gp[:1, :2]
    m = res if margin is None else margin
    return check_free_space(world, free_cell_centres(free, origin, res), T, route, scan_height, m)


def _main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m runtime.sim.mapcheck SESSION_DIR [--margin M] [--world FILE]``: print the figures."""
    ap = argparse.ArgumentParser(prog="python -m runtime.sim.mapcheck", description=__doc__.split("\n\n")[0])
    ap.add_argument("session", help="a session folder (map.pgm, map.yaml, trajectory.tum, ground_truth_world.tum)")
    ap.add_argument("--world", default="", help="world file (default: the shipped one)")
    ap.add_argument("--scan-height", type=float, default=0.3, help="scan plane height (m; default 0.3)")
    ap.add_argument("--margin", type=float, default=None, help="wall margin (m; default one cell)")
    a = ap.parse_args(argv)
    r = check_session(a.session, load_world(a.world), a.scan_height, a.margin)
    print(json.dumps(r.as_dict()))
    return 0


if __name__ == "__main__":  # pragma: no cover - a developer tool
    raise SystemExit(_main())
