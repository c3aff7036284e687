"""Map files of a mapping session, written so that a power cut or kill -9 never leaves a broken map.

Files (BRIEF §2): ``map.pgm`` + ``map.yaml`` (Nav2 map_server, trinary), ``map.png`` (a preview with the
trajectory drawn), ``trajectory.tum`` (``timestamp x y z qx qy qz qw``, readable by ``evo``) and
``session.json`` (config snapshot, versions, durations, counters, timings).

The Nav2 format, from ros-navigation/navigation2: nav2_map_server/src/map_io.cpp:

* ``map.yaml`` keys (``loadMapYaml``): ``image`` (relative paths are relative to the yaml's folder),
  ``resolution`` (m/pixel), ``origin`` ``[x, y, yaw]`` of the *lower-left* pixel, ``free_thresh``,
  ``occupied_thresh``, ``negate``; ``mode`` defaults to trinary. The saver (``tryWriteMapToFile``)
  writes them in the order image, mode, resolution, origin, negate, occupied_thresh, free_thresh,
  which is the order used here.
* Pixels (``loadMapFromFile``): ``occ = 1 - value / maxval`` (``negate`` 0); occupied when
  ``occupied_thresh < occ``, free when ``occ < free_thresh``, unknown otherwise; image row ``y`` is map
  row ``height - 1 - y`` (the image's top row is the map's highest y).
* The saver's trinary pixels are 0 (occupied), 254 (free) and 205 (unknown). With occupied_thresh 0.65
  and free_thresh 0.196 they load back as exactly those classes (occ = 1, 0.0039, 0.19608).

Atomicity. One file: a temp file in the same folder, write, fsync, rename over the old name, fsync the
folder (rename is atomic within a file system; the folder fsync makes the rename itself durable). A
session is several files that must agree (map.yaml's origin belongs to one map.pgm), and no order of
single renames keeps a pair consistent, so a save is a small two-phase commit:

1. every file is staged as ``.<name>.new`` and fsynced; a failure here (disk full, permission,
   read-only) deletes the staged files and leaves the previous session untouched;
2. a journal ``.commit`` listing the staged files is written atomically: the commit point;
3. the staged files are renamed over the old ones, the folder is fsynced, the journal is removed.

:func:`recover` finishes a commit that was interrupted after step 2 (it only renames complete,
fsynced files) and deletes staged leftovers of one interrupted before it. The mapping task runs it on
every session folder at start-up and before each save, so after a crash the folder holds either the
previous save or the new one, never a mixture.
"""

from __future__ import annotations

import datetime as _dt
import errno
import io
import json
import math
import os
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from algos.grid import OccupancyGrid

#: Pixel values of Nav2's trinary saver.
PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205

#: Names in a session folder.
MAP_PGM = "map.pgm"
MAP_YAML = "map.yaml"
MAP_PNG = "map.png"
TRAJECTORY = "trajectory.tum"
SESSION_JSON = "session.json"
JOURNAL = ".commit"
STAGED_SUFFIX = ".new"

# Indirections for the system calls, so tests can inject failures (disk full, EIO) precisely.
_open = os.open
_write = os.write
_fsync = os.fsync
_replace = os.replace
_close = os.close


class MapSaveError(Exception):
    """A save that failed; ``reason`` is a short cause a person understands ("no space left on
    device", "permission denied", "read-only file system", ...), ``path`` the file concerned."""

    def __init__(self, reason: str, path: str = "", errno_: Optional[int] = None) -> None:
        self.reason = reason
        self.path = path
        self.errno = errno_
        super().__init__(f"{reason}: {path}" if path else reason)


_REASONS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
    errno.ENOENT: "folder does not exist",
    errno.ENOTDIR: "not a folder",
    errno.EIO: "input/output error (failing storage?)",
    errno.EFBIG: "file too large for this file system",
    errno.ENAMETOOLONG: "path too long",
}


def describe_oserror(e: OSError) -> str:
    """The short reason for an OSError, for status and the log."""
    if e.errno in _REASONS:
        return _REASONS[e.errno]
    return e.strerror or str(e) or type(e).__name__


def _fail(e: OSError, path: Union[str, os.PathLike]) -> MapSaveError:
    return MapSaveError(describe_oserror(e), str(path), e.errno)


def fsync_dir(folder: Union[str, os.PathLike]) -> None:
    """fsync a folder so that renames and creations inside it survive a power cut."""
    fd = _open(str(folder), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        _fsync(fd)
    finally:
        _close(fd)


Content = Union[bytes, bytearray, memoryview, np.ndarray, Sequence[Any]]


def _parts(data: Content) -> List[memoryview]:
    """A file's content as byte views: one buffer, or a sequence of buffers written in order (so a
    header and a big array need not be concatenated into one more copy)."""
    if isinstance(data, (bytes, bytearray, memoryview, np.ndarray)):
        data = [data]
    out = []
    for part in data:
        if isinstance(part, np.ndarray):
            part = np.ascontiguousarray(part)
        out.append(memoryview(part).cast("B"))
    return out


def content_bytes(data: Content) -> bytes:
    """The bytes of a file content (see :func:`_parts`)."""
    return b"".join(bytes(p) for p in _parts(data))


def _write_fsynced(path: Path, data: Content) -> None:
    """Create ``path`` (must not exist), write everything, fsync, close; remove it on failure."""
    fd = _open(str(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
    ok = False
    try:
        for view in _parts(data):
            while view:
                n = _write(fd, view[: 1 << 22])
                if n <= 0:  # pragma: no cover - os.write raises instead
                    raise OSError(errno.EIO, "short write")
                view = view[n:]
        _fsync(fd)
        ok = True
    finally:
        try:
            _close(fd)
        except OSError:
            ok = False
        if not ok:
            try:
                os.unlink(path)
            except OSError:
                pass


def atomic_write(path: Union[str, os.PathLike], data: Content) -> None:
    """Replace ``path`` with ``data`` atomically and durably; raises :class:`MapSaveError`.

    On any failure the previous file is unchanged and no temp file is left behind.
    """
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp.{os.getpid()}.{time.monotonic_ns()}")
    try:
        _write_fsynced(tmp, data)
        try:
            _replace(str(tmp), str(p))
        except OSError:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        fsync_dir(p.parent)
    except OSError as e:
        raise _fail(e, p) from e


def commit_files(folder: Union[str, os.PathLike], files: Mapping[str, Content]) -> None:
    """Write several files in ``folder`` so that all or none of them change (see module doc)."""
    d = Path(folder)
    recover(d)
    staged: List[Path] = []
    try:
        for name, data in files.items():
            _check_name(name)
            sp = d / f".{name}{STAGED_SUFFIX}"
            try:
                os.unlink(sp)
            except FileNotFoundError:
                pass
            except OSError as e:
                raise _fail(e, sp) from e
            try:
                _write_fsynced(sp, data)
            except OSError as e:
                raise _fail(e, d / name) from e
            staged.append(sp)
        journal = json.dumps({"files": list(files), "written": time.time()}).encode()
        atomic_write(d / JOURNAL, journal)
    except BaseException:
        for sp in staged:
            try:
                os.unlink(sp)
            except OSError:
                pass
        raise
    # Past the commit point: from here on, recover() would finish the job after a crash.
    try:
        _finish(d, list(files))
    except OSError as e:
        raise _fail(e, d) from e


def _check_name(name: str) -> None:
    if not name or "/" in name or name.startswith(".") or name in (JOURNAL,):
        raise ValueError(f"bad session file name {name!r}")


def _finish(d: Path, names: Sequence[str]) -> None:
    for name in names:
        sp = d / f".{name}{STAGED_SUFFIX}"
        if sp.exists():
            _replace(str(sp), str(d / name))
    fsync_dir(d)
    try:
        os.unlink(d / JOURNAL)
    except FileNotFoundError:
        pass
    fsync_dir(d)


def recover(folder: Union[str, os.PathLike]) -> List[str]:
    """Finish or roll back an interrupted :func:`commit_files` in ``folder``; returns what it did.

    With a journal: rename the staged files it lists (they were complete and fsynced before the
    journal was written), then drop it. Without one: delete staged files and temp files (a save that
    died before its commit point; the previous files are the valid ones).
    """
    d = Path(folder)
    done: List[str] = []
    if not d.is_dir():
        return done
    jp = d / JOURNAL
    if jp.exists():
        try:
            names = json.loads(jp.read_bytes())["files"]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError("bad journal")
            for n in names:
                _check_name(n)
        except (ValueError, KeyError, TypeError, OSError):
            names = None
        if names is not None:
            _finish(d, names)
            done.append(f"completed an interrupted save of {', '.join(names)}")
        else:  # a journal is written atomically, so this means someone edited it: keep old files
            os.unlink(jp)
            done.append("removed an unreadable journal")
    for p in d.iterdir():
        n = p.name
        if n.startswith(".") and (n.endswith(STAGED_SUFFIX) or ".tmp." in n):
            try:
                p.unlink()
                done.append(f"removed {n}")
            except OSError:
                pass
    return done


# ---------------------------------------------------------------------------------------------
# Encoders (pure: arrays in, bytes out)
# ---------------------------------------------------------------------------------------------


def pgm_parts(image: np.ndarray, comment: str = "") -> List[Any]:
    """Binary PGM (P5, maxval 255) of a uint8 image whose row 0 is the top row, as
    ``[header bytes, raster array]`` (see :func:`encode_pgm`)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 2 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"a PGM needs a non-empty 2D image, got shape {img.shape}")
    head = b"P5\n"
    if comment:
        for line in comment.splitlines():
            head += b"# " + line.encode("ascii", "replace") + b"\n"
    head += f"{img.shape[1]} {img.shape[0]}\n255\n".encode()
    return [head, img]


def encode_pgm(image: np.ndarray, comment: str = "") -> bytes:
    """Binary PGM (P5, maxval 255) of a uint8 image whose row 0 is the top row.

    Header per the netpbm PGM spec: magic, width, height, maxval separated by whitespace, optional
    ``#`` comment lines, then exactly one whitespace byte before the raster.
    """
    return content_bytes(pgm_parts(image, comment))


def _fmt(v: float) -> str:
    """Shortest float text that reads back to the value rounded to 1e-9 (no 0.30000000000000004)."""
    v = round(float(v), 9)
    if v == 0:
        v = 0.0  # no "-0.0"
    return repr(v)


def encode_map_yaml(
    image: str,
    resolution: float,
    origin: Tuple[float, float, float],
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> bytes:
    """``map.yaml`` in Nav2 map_server's layout (keys in the order its saver writes them)."""
    lines = [
        f"image: {image}",
        "mode: trinary",
        f"resolution: {_fmt(resolution)}",
        f"origin: [{_fmt(origin[0])}, {_fmt(origin[1])}, {_fmt(origin[2])}]",
        "negate: 0",
        f"occupied_thresh: {_fmt(occupied_thresh)}",
        f"free_thresh: {_fmt(free_thresh)}",
    ]
    return ("\n".join(lines) + "\n").encode()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(pixels: np.ndarray, palette: Optional[np.ndarray] = None, level: int = 6) -> bytes:
    """A PNG (ISO/IEC 15948) of 8-bit pixels: 2D with ``palette`` (N×3 uint8) = indexed colour,
    2D without = greyscale, H×W×3 = RGB. Filter type 0 on every row, one zlib stream in one IDAT.
    """
    px = np.asarray(pixels)
    if px.dtype != np.uint8:
        raise ValueError("PNG pixels must be uint8")
    if px.ndim == 2:
        h, w = px.shape
        channels = 1
        color_type = 3 if palette is not None else 0
    elif px.ndim == 3 and px.shape[2] == 3:
        h, w = px.shape[:2]
        channels = 3
        color_type = 2
        if palette is not None:
            raise ValueError("a palette only goes with a 2D index image")
    else:
        raise ValueError(f"unsupported PNG pixel shape {px.shape}")
    if h < 1 or w < 1:
        raise ValueError("a PNG needs at least one pixel")
    rows = np.zeros((h, 1 + w * channels), dtype=np.uint8)  # column 0: filter type 0 (None)
    rows[:, 1:] = px.reshape(h, w * channels)
    out = [b"\x89PNG\r\n\x1a\n", _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))]
    if palette is not None:
        pal = np.asarray(palette, dtype=np.uint8).reshape(-1, 3)
        if not 1 <= pal.shape[0] <= 256 or int(px.max()) >= pal.shape[0]:
            raise ValueError("palette must have 1..256 entries covering every index used")
        out.append(_png_chunk(b"PLTE", pal.tobytes()))
    out.append(_png_chunk(b"IDAT", zlib.compress(memoryview(rows).cast("B"), level)))  # no copy
    out.append(_png_chunk(b"IEND", b""))
    return b"".join(out)


#: Preview palette: index -> RGB.
PREVIEW_UNKNOWN, PREVIEW_FREE, PREVIEW_OCCUPIED, PREVIEW_PATH, PREVIEW_START, PREVIEW_END = range(6)
PREVIEW_PALETTE = np.array(
    [
        (205, 205, 205),  # unknown: the Nav2 grey
        (254, 254, 254),  # free
        (0, 0, 0),  # occupied
        (220, 30, 30),  # trajectory
        (20, 160, 20),  # start
        (30, 60, 220),  # end
    ],
    dtype=np.uint8,
)


def trajectory_array(trajectory: Any) -> np.ndarray:
    """``(N, 4)`` float64 ``[stamp, x, y, yaw]`` from an array, or a sequence of tuples/objects with
    ``stamp, x, y, yaw`` attributes."""
    if isinstance(trajectory, np.ndarray):
        arr = np.asarray(trajectory, dtype=np.float64)
    else:
        items = list(trajectory)
        if items and hasattr(items[0], "stamp"):
            arr = np.array([(p.stamp, p.x, p.y, p.yaw) for p in items], dtype=np.float64)
        else:
            arr = np.array(items, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"a trajectory is (N, 4) [stamp, x, y, yaw], got shape {arr.shape}")
    return arr


def encode_tum(trajectory: Any) -> bytes:
    """TUM trajectory text: ``timestamp x y z qx qy qz qw`` per line (z = 0, rotation about z)."""
    arr = trajectory_array(trajectory)
    buf = io.StringIO()
    buf.write("# timestamp x y z qx qy qz qw\n")
    if arr.shape[0]:
        half = arr[:, 3] * 0.5
        cols = np.column_stack(
            [arr[:, 0], arr[:, 1], arr[:, 2], np.zeros(arr.shape[0]), np.zeros(arr.shape[0]),
             np.zeros(arr.shape[0]), np.sin(half), np.cos(half)]
        )
        np.savetxt(buf, cols, fmt=["%.6f", "%.6f", "%.6f", "%.6f", "%.1f", "%.1f", "%.9f", "%.9f"])
    return buf.getvalue().encode()


def preview_indices(pgm: np.ndarray) -> np.ndarray:
    """Palette indices of the trinary pixels (0 -> occupied, 254 -> free, others -> unknown), with
    comparisons only: a table lookup would first widen 16 M indices to 64-bit integers."""
    idx = np.zeros(pgm.shape, dtype=np.uint8)  # PREVIEW_UNKNOWN
    np.copyto(idx, np.uint8(PREVIEW_FREE), where=pgm == PGM_FREE)
    np.copyto(idx, np.uint8(PREVIEW_OCCUPIED), where=pgm == PGM_OCCUPIED)
    return idx


def render_preview(
    codes_img: np.ndarray, origin: Tuple[float, float], resolution: float, trajectory: np.ndarray
) -> np.ndarray:
    """Palette indices for ``map.png``: the trinary map (top row = highest y) with the trajectory
    drawn as a line, a start and an end marker; on big maps walls and line are drawn thicker so a
    person can see them when the image is scaled down."""
    img = codes_img.copy()
    h, w = img.shape
    thick = max(1, int(round(max(h, w) / 1000)))
    if thick > 1:
        # On a big map a one-pixel wall vanishes when the image is shown scaled down: thicken the
        # walls of the preview (map.pgm keeps the real cells).
        # (ufuncs and copyto release the interpreter lock; boolean-mask indexing would hold it.)
        occ = codes_img == PREVIEW_OCCUPIED
        wide = occ.copy()  # separable square dilation: along x, then along y
        for d in range(1, thick):
            np.logical_or(wide[:, d:], occ[:, : w - d], out=wide[:, d:])
        grown = wide.copy()
        for d in range(1, thick):
            np.logical_or(grown[d:], wide[: h - d], out=grown[d:])
        _pause()
        np.copyto(img, np.uint8(PREVIEW_OCCUPIED), where=grown)
    if trajectory.shape[0] == 0:
        return img
    # Continuous cell coordinates in the map (u right, v up); image row = h - 1 - floor(v).
    pts = np.column_stack([(trajectory[:, 1] - origin[0]) / resolution, (trajectory[:, 2] - origin[1]) / resolution])
    if pts.shape[0] >= 2:
        seg = np.diff(pts, axis=0)
        n = np.maximum(1, np.ceil(np.abs(seg).max(axis=1) * 2).astype(np.int64))
        start = np.repeat(pts[:-1], n, axis=0)
        step = np.repeat(seg / n[:, None], n, axis=0)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        line = np.vstack([start + step * k[:, None], pts[-1:]])
    else:
        line = pts
    cx = np.floor(line[:, 0]).astype(np.int64)
    cy = (h - 1) - np.floor(line[:, 1]).astype(np.int64)
    for dy in range(thick):
        for dx in range(thick):
            xx, yy = cx + dx, cy - dy
            ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
            img[yy[ok], xx[ok]] = PREVIEW_PATH
    r = max(2, 2 * thick)
    for (u, v), colour in ((pts[0], PREVIEW_START), (pts[-1], PREVIEW_END)):
        x0, y0 = int(math.floor(u)), (h - 1) - int(math.floor(v))
        ya, yb = max(0, y0 - r), min(h, y0 + r + 1)
        xa, xb = max(0, x0 - r), min(w, x0 + r + 1)
        if ya < yb and xa < xb:
            img[ya:yb, xa:xb] = colour
    return img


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
) -> SaveResult:
    """Write a whole session folder (map.pgm, map.yaml, map.png, trajectory.tum, session.json) as one
    atomic commit; raises :class:`MapSaveError` with the reason when it cannot.

    ``trajectory``: ``(N, 4)`` ``[stamp, x, y, yaw]`` (or see :func:`trajectory_array`). ``meta`` goes
    into session.json as is (plus a ``map`` and a ``save`` section). CPU-heavy (classification,
    compression): call it off the event loop. This is also the entry point for offline tools
    (``scout replay``) that feed an :class:`~algos.grid.OccupancyGrid` themselves.
    """
    d = Path(folder)
    timings: Dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _fail(e, d) from e
    raster = rasterize(grid, occupied_thresh, free_thresh, pause=_pause)
    t1 = time.perf_counter()
    timings["classify_s"] = t1 - t0
    traj = trajectory_array(trajectory)
    h, w = raster.pgm.shape
    files: Dict[str, Content] = {}
    files[MAP_PGM] = pgm_parts(raster.pgm, f"CREATOR: scout {_scout_version()} {raster.resolution:.3f} m/pix")
    _pause()
    files[MAP_YAML] = encode_map_yaml(
        MAP_PGM, raster.resolution, (raster.origin[0], raster.origin[1], 0.0), occupied_thresh, free_thresh
    )
    t2 = time.perf_counter()
    timings["pgm_yaml_s"] = t2 - t1
    if png:
        preview = render_preview(preview_indices(raster.pgm), raster.origin, raster.resolution, traj)
        _pause()
        files[MAP_PNG] = encode_png(preview, PREVIEW_PALETTE, level=png_level)
        _pause()
    t3 = time.perf_counter()
    timings["png_s"] = t3 - t2
    files[TRAJECTORY] = encode_tum(traj)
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
    files[SESSION_JSON] = (json.dumps(_jsonable(info), indent=2, allow_nan=False) + "\n").encode()
    t4 = time.perf_counter()
    commit_files(d, files)
    t5 = time.perf_counter()
    timings["encode_other_s"] = t4 - t3
    timings["write_s"] = t5 - t4
    timings["total_s"] = t5 - t0
    return SaveResult(
        folder=str(d),
        files={k: sum(p.nbytes for p in _parts(v)) for k, v in files.items()},
        timings=timings,
        width=w,
        height=h,
        origin=raster.origin,
        counts=raster.counts,
    )


def _scout_version() -> str:
    try:
        from runtime import __version__

        return str(__version__)
    except Exception:  # pragma: no cover
        return "?"


# ---------------------------------------------------------------------------------------------
# Session folders
# ---------------------------------------------------------------------------------------------

SESSION_NAME_FORMAT = "%Y-%m-%dT%H-%M-%S"
LATEST = "latest"


def check_writable(folder: Union[str, os.PathLike]) -> Optional[str]:
    """None when ``folder`` exists (or can be created) and accepts a new, fsynced file; otherwise the
    reason ("permission denied", "read-only file system", "no space left on device", ...)."""
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".scout-write-test.{os.getpid()}.{time.monotonic_ns()}"
        _write_fsynced(probe, b"scout")
        os.unlink(probe)
    except OSError as e:
        return f"{describe_oserror(e)} ({d})"
    return None


def new_session_folder(maps_dir: Union[str, os.PathLike], when: Optional[_dt.datetime] = None) -> Path:
    """Create ``maps_dir/<start time>`` (``2026-12-12T10-03-22``, local time; ``-2``, ``-3``... when a
    folder of that second exists) and point ``maps_dir/latest`` at it."""
    base = Path(maps_dir)
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _fail(e, base) from e
    name = (when or _dt.datetime.now()).strftime(SESSION_NAME_FORMAT)
    for k in range(1, 1000):
        cand = base / (name if k == 1 else f"{name}-{k}")
        try:
            cand.mkdir()
            break
        except FileExistsError:
            continue
        except OSError as e:
            raise _fail(e, cand) from e
    else:  # pragma: no cover - a thousand sessions in one second
        raise MapSaveError("too many sessions in one second", str(base))
    try:
        fsync_dir(base)
    except OSError as e:
        raise _fail(e, base) from e
    point_latest(base, cand)
    return cand


def point_latest(maps_dir: Union[str, os.PathLike], folder: Optional[Union[str, os.PathLike]]) -> None:
    """Atomically (re)point the ``latest`` symlink at ``folder`` (relative), or remove it (None)."""
    base = Path(maps_dir)
    link = base / LATEST
    try:
        if folder is None:
            if link.is_symlink():
                link.unlink()
                fsync_dir(base)
            return
        tmp = base / f".{LATEST}.tmp.{os.getpid()}.{time.monotonic_ns()}"
        os.symlink(Path(folder).name, tmp)
        try:
            _replace(str(tmp), str(link))
        except OSError:
            os.unlink(tmp)
            raise
        fsync_dir(base)
    except OSError as e:
        raise _fail(e, link) from e


def session_folders(maps_dir: Union[str, os.PathLike]) -> List[Path]:
    """Session folders under ``maps_dir``, oldest first (by name, which is the start time)."""
    base = Path(maps_dir)
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.is_symlink() and not p.name.startswith("."))


def recover_all(maps_dir: Union[str, os.PathLike]) -> Dict[str, List[str]]:
    """:func:`recover` every session folder (start-up after a crash); returns what was done."""
    out: Dict[str, List[str]] = {}
    for p in session_folders(maps_dir):
        try:
            done = recover(p)
        except OSError as e:
            done = [f"recovery failed: {describe_oserror(e)}"]
        if done:
            out[p.name] = done
    return out


def versions() -> Dict[str, str]:
    """Versions for session.json."""
    import msgspec
    import scipy

    return {
        "scout": _scout_version(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "msgspec": msgspec.__version__,
    }


__all__ = [
    "MapRaster",
    "MapSaveError",
    "SaveResult",
    "atomic_write",
    "check_writable",
    "commit_files",
    "describe_oserror",
    "encode_map_yaml",
    "encode_pgm",
    "pgm_parts",
    "encode_png",
    "encode_tum",
    "new_session_folder",
    "point_latest",
    "rasterize",
    "recover",
    "recover_all",
    "render_preview",
    "save_session",
    "session_folders",
    "trajectory_array",
    "versions",
]
