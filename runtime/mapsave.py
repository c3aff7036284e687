"""Saving a mapping session: an occupancy grid and a trajectory as one folder of map files.

Files (BRIEF §2): ``map.pgm`` + ``map.yaml`` (Nav2 map_server, trinary), ``map.png`` (a preview with the
trajectory drawn), ``trajectory.tum`` (``timestamp x y z qx qy qz qw``, readable by ``evo``) and
``session.json`` (config snapshot, versions, durations, counters, timings). The formats are in
``drivers/formats`` (nav2map, preview, png, tum) and so is the storage (atomic: a save is one
two-phase commit); this module is the glue between them and the grid of ``algos.grid``, which is why
it is in the runtime (drivers do not import algos).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np

from algos.grid import OccupancyGrid
from drivers.formats.atomic import (
    MAP_PGM,
    MAP_PNG,
    MAP_YAML,
    SESSION_JSON,
    TRAJECTORY,
    Content,
    commit_files,
    content_parts,
    save_error,
)
from drivers.formats.foxglove_schemas import SESSION_MCAP, SessionExtras, session_mcap
from drivers.formats.nav2map import PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN, encode_map_yaml, pgm_parts
from drivers.formats.png import encode_png
from drivers.formats.preview import PREVIEW_PALETTE, preview_indices, render_preview
from drivers.formats.tum import encode_tum, trajectory_array
from runtime import __version__


@dataclass
class MapRaster:
    """The exported map: ``pgm`` rows top (highest y) to bottom, Nav2 pixel values, and the map-frame
    position of the lower-left pixel's corner."""

    pgm: np.ndarray
    origin: Tuple[float, float]
    resolution: float
    counts: Dict[str, int] = field(default_factory=dict)


def _pause() -> None:
    """Let other threads (the event loop) take the interpreter: a save runs on a worker thread and
    its many small numpy calls would otherwise keep it for whole switch intervals."""
    time.sleep(0)


def rasterize(
    grid: OccupancyGrid, occupied_thresh: float = 0.65, free_thresh: float = 0.196, pause: Any = None
) -> MapRaster:
    """Classify the grid into Nav2 trinary pixels (0 / 254 / 205), rows flipped for the image."""
    codes, (ix0, iy0) = grid.classify(
        occupied_thresh,
        free_thresh,
        occupied=PGM_OCCUPIED,
        free=PGM_FREE,
        unknown=PGM_UNKNOWN,
        dtype=np.uint8,
        pause=pause,
    )
    pgm = codes[::-1]
    n_occ = int(np.count_nonzero(codes == PGM_OCCUPIED))
    n_free = int(np.count_nonzero(codes == PGM_FREE))
    ox, oy = grid.origin_of((ix0, iy0))
    return MapRaster(
        pgm=pgm,
        origin=(ox, oy),
        resolution=grid.resolution,
        counts={"occupied": n_occ, "free": n_free, "unknown": int(codes.size) - n_occ - n_free},
    )


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (np.floating,)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    return str(x)


@dataclass
class SaveResult:
    """What a save wrote: folder, file sizes (bytes), timings (s), map facts."""

    folder: str
    files: Dict[str, int]
    timings: Dict[str, float]
    width: int
    height: int
    origin: Tuple[float, float]
    counts: Dict[str, int]


def _session_info(
    meta: Optional[Mapping[str, Any]],
    grid: OccupancyGrid,
    raster: MapRaster,
    traj: np.ndarray,
    occupied_thresh: float,
    free_thresh: float,
    timings: Dict[str, float],
) -> Dict[str, Any]:
    """session.json's content: ``meta`` as is, plus the ``map``, ``trajectory`` and ``save`` sections
    (``timings`` as far as the save has got)."""
    h, w = raster.pgm.shape
    info = dict(meta or {})
    info["map"] = {
        "width": w,
        "height": h,
        "resolution": raster.resolution,
        "origin": [raster.origin[0], raster.origin[1], 0.0],
        "size_m": [w * raster.resolution, h * raster.resolution],
        "cells": raster.counts,
        "occupied_thresh": occupied_thresh,
        "free_thresh": free_thresh,
        "grid_memory_bytes": grid.memory_bytes(),
        "grid": {
            "scans": grid.stats.scans,
            "empty_scans": grid.stats.empty,
            "rejected_extent": grid.stats.rejected_extent,
            "rays": grid.stats.rays,
            "hits": grid.stats.hits,
            "window_recentres": grid.recentres,
        },
    }
    info["trajectory"] = {"poses": int(traj.shape[0])}
    info["save"] = {
        "saved_at": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "timings_s": {k: round(v, 6) for k, v in timings.items()},
    }
    return info


def _add_mcap(files: Dict[str, Content], info: Dict[str, Any], raster: MapRaster, traj: np.ndarray,
              max_bytes: int, extras: Optional[SessionExtras]) -> None:
    """session.mcap (the same map and path for Foxglove, plus ``extras``) into ``files``; when the map
    alone is over ``max_bytes`` no file, and session.json says why."""
    mc = session_mcap(raster.pgm, raster.origin, raster.resolution, traj, max_bytes, extras=extras)
    if mc is not None:
        files[SESSION_MCAP] = mc
    else:
        info["mcap"] = f"not written: the map alone is over mcap_max_bytes ({max_bytes})"
    _pause()


def save_session(
    folder: Union[str, os.PathLike],
    grid: OccupancyGrid,
    trajectory: Any = (),
    meta: Optional[Mapping[str, Any]] = None,
    *,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
    png: bool = True,
    png_level: int = 1,
    mcap_max_bytes: int = 0,
    extra_files: Optional[Mapping[str, Content]] = None,
    mcap_extras: Optional[SessionExtras] = None,
) -> SaveResult:
    """Write a whole session folder (map.pgm, map.yaml, map.png, trajectory.tum, session.json) as one
    atomic commit; raises :class:`MapSaveError` with the reason when it cannot.

    ``trajectory``: ``(N, 4)`` ``[stamp, x, y, yaw]`` (or see :func:`trajectory_array`). ``meta`` goes
    into session.json as is (plus a ``map`` and a ``save`` section). CPU-heavy (classification,
    compression): call it off the event loop. This is also the entry point for offline tools
    (``scout replay``) that feed an :class:`~algos.grid.OccupancyGrid` themselves. ``extra_files``
    (name -> content) join the same commit and replace a file of the same name (the 3D pipeline's
    ``cloud.pcd`` and its 3D ``trajectory.tum``). ``mcap_max_bytes`` > 0 also writes session.mcap
    (the map, the path, the frames and ``mcap_extras``: scans, 3D cloud, obstacles, drive commands;
    the size rule is :func:`~drivers.formats.foxglove_schemas.session_mcap`'s).
    """
    d = Path(folder)
    timings: Dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise save_error(e, d) from e
    raster = rasterize(grid, occupied_thresh, free_thresh, pause=_pause)
    t1 = time.perf_counter()
    timings["classify_s"] = t1 - t0
    traj = trajectory_array(trajectory)
    h, w = raster.pgm.shape
    files: Dict[str, Content] = {}
    files[MAP_PGM] = pgm_parts(raster.pgm, f"CREATOR: scout {__version__} {raster.resolution:.3f} m/pix")
    _pause()
    files[MAP_YAML] = encode_map_yaml(
        MAP_PGM, raster.resolution, (raster.origin[0], raster.origin[1], 0.0), occupied_thresh, free_thresh
    )
    t2 = time.perf_counter()
    timings["pgm_yaml_s"] = t2 - t1
    if png:
        preview = render_preview(preview_indices(raster.pgm), raster.origin, raster.resolution, traj, _pause)
        _pause()
        files[MAP_PNG] = encode_png(preview, PREVIEW_PALETTE, level=png_level)
        _pause()
    t3 = time.perf_counter()
    timings["png_s"] = t3 - t2
    files[TRAJECTORY] = encode_tum(traj)
    files.update(extra_files or {})
    info = dict(meta or {})
    if mcap_max_bytes > 0:
        _add_mcap(files, info, raster, traj, mcap_max_bytes, mcap_extras)
    info = _session_info(info, grid, raster, traj, occupied_thresh, free_thresh, timings)
    files[SESSION_JSON] = (json.dumps(_jsonable(info), indent=2, allow_nan=False) + "\n").encode()
    t4 = time.perf_counter()
    commit_files(d, files)
    t5 = time.perf_counter()
    timings["encode_other_s"] = t4 - t3
    timings["write_s"] = t5 - t4
    timings["total_s"] = t5 - t0
    return SaveResult(
        folder=str(d),
        files={k: sum(p.nbytes for p in content_parts(v)) for k, v in files.items()},
        timings=timings,
        width=w,
        height=h,
        origin=raster.origin,
        counts=raster.counts,
    )


def versions() -> Dict[str, str]:
    """Versions for session.json."""
    import msgspec
    import scipy

    return {
        "scout": str(__version__),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "msgspec": msgspec.__version__,
    }


__all__ = ["MapRaster", "SaveResult", "rasterize", "save_session", "versions"]
