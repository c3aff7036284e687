"""PCD v0.7 point-cloud files (the Point Cloud Library's format, read by PCL, Open3D, CloudCompare).

Facts of the format (PCL, "The PCD (Point Cloud Data) file format", pointclouds.org documentation):
a text header of one keyword line each, in this order: ``VERSION 0.7``, ``FIELDS`` (names),
``SIZE`` (bytes per element), ``TYPE`` (``I`` signed int, ``U`` unsigned int, ``F`` float), ``COUNT``
(elements per field), ``WIDTH``, ``HEIGHT`` (1 for an unorganised cloud), ``VIEWPOINT`` (tx ty tz qw
qx qy qz), ``POINTS`` (= WIDTH * HEIGHT), ``DATA`` (``ascii``, ``binary`` or ``binary_compressed``);
``#`` lines are comments. ``DATA binary`` is the points as little-endian packed records, one after
another (array of structures), right after the ``DATA`` line's newline.

:func:`encode_pcd` writes what Scout saves (``x y z intensity`` float32, ``DATA binary``);
:func:`decode_pcd` reads ``ascii`` and ``binary`` files with any I/U/F fields of size 1/2/4/8 and
returns the named columns (``binary_compressed`` is refused with a clear error: it needs LZF).
Writing a file atomically is :func:`save_pcd` (through :mod:`drivers.formats.atomic`).
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from drivers.formats.atomic import Content, atomic_write

#: The field names, sizes and types Scout writes.
SCOUT_FIELDS = ("x", "y", "z", "intensity")

_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_KINDS = {"I": "i", "U": "u", "F": "f"}


class PcdError(ValueError):
    """A PCD file this module cannot read, with the reason."""


def header_text(fields: Sequence[str], sizes: Sequence[int], types: Sequence[str], n: int, data: str = "binary") -> str:
    """The PCD v0.7 header for an unorganised cloud of ``n`` points (HEIGHT 1, identity viewpoint)."""
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\n"
        f"SIZE {' '.join(str(s) for s in sizes)}\n"
        f"TYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        f"DATA {data}\n"
    )


def encode_pcd(xyz: np.ndarray, intensity: Optional[np.ndarray] = None) -> List[Content]:
    """A binary PCD v0.7 file of ``x y z intensity`` (float32) as ``[header, records]`` (written in
    order by :func:`drivers.formats.atomic.atomic_write`, no extra copy). ``intensity`` defaults to 0."""
    p = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = p.shape[0]
    rec = np.empty((n, 4), dtype="<f4")
    rec[:, :3] = p
    rec[:, 3] = 0.0 if intensity is None else np.asarray(intensity, dtype=np.float32).reshape(n)
    head = header_text(SCOUT_FIELDS, (4, 4, 4, 4), ("F", "F", "F", "F"), n).encode("ascii")
    return [head, rec.reshape(-1)]  # 1-D: an empty cloud is a zero-length buffer


def save_pcd(path: Union[str, os.PathLike], xyz: np.ndarray, intensity: Optional[np.ndarray] = None) -> None:
    """Write a binary PCD file atomically (raises :class:`drivers.formats.atomic.MapSaveError`)."""
    atomic_write(path, encode_pcd(xyz, intensity))


def _parse_header(data: bytes) -> Tuple[Dict[str, List[str]], int]:
    """Header keywords -> values, and the byte offset where the points start."""
    head: Dict[str, List[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise PcdError("header ends before a DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        head[key.upper()] = vals
        if key.upper() == "DATA":
            return head, pos


def _dtype(head: Dict[str, List[str]]) -> np.dtype:
    """The numpy record type of one point (fields with COUNT > 1 become sub-arrays)."""
    for k in ("FIELDS", "SIZE", "TYPE"):
        if k not in head:
            raise PcdError(f"header has no {k} line")
    names, sizes, types = head["FIELDS"], head["SIZE"], head["TYPE"]
    counts = head.get("COUNT", ["1"] * len(names))
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise PcdError("FIELDS, SIZE, TYPE and COUNT have different lengths")
    parts = []
    seen: Dict[str, int] = {}
    for name, size, typ, cnt in zip(names, sizes, types, counts):
        if typ.upper() not in _KINDS or size not in ("1", "2", "4", "8"):
            raise PcdError(f"field {name}: unsupported TYPE {typ} SIZE {size}")
        if typ.upper() == "F" and size not in ("4", "8"):
            raise PcdError(f"field {name}: float of size {size}")
        k = seen.get(name, 0)
        seen[name] = k + 1
        uname = name if k == 0 else f"{name}_{k}"  # PCL writes padding fields named "_" repeatedly
        c = int(cnt)
        fmt = f"<{_KINDS[typ.upper()]}{size}"
        parts.append((uname, fmt) if c == 1 else (uname, fmt, (c,)))
    return np.dtype(parts)


def decode_pcd(data: bytes) -> Dict[str, np.ndarray]:
    """Columns of a PCD file by field name (``{"x": (N,), ...}``; padding fields dropped)."""
    head, off = _parse_header(data)
    dt = _dtype(head)
    mode = head["DATA"][0].lower() if head["DATA"] else ""
    n = int(head.get("POINTS", [0])[0]) if "POINTS" in head else (
        int(head.get("WIDTH", ["0"])[0]) * int(head.get("HEIGHT", ["1"])[0]))
    if mode == "binary":
        need = n * dt.itemsize
        if len(data) - off < need:
            raise PcdError(f"binary data has {len(data) - off} bytes, {n} points need {need}")
        rec = np.frombuffer(data, dtype=dt, count=n, offset=off)
    elif mode == "ascii":
        text = data[off:].decode("ascii", errors="replace").split()
        flat = np.array(text, dtype=np.float64) if text else np.zeros(0)
        per = sum(int(np.prod(dt[i].shape)) if dt[i].shape else 1 for i in range(len(dt.names)))
        if flat.size < n * per:
            raise PcdError(f"ascii data has {flat.size} values, {n} points need {n * per}")
        flat = flat[: n * per].reshape(n, per)
        rec = np.zeros(n, dtype=dt)
        col = 0
        for name in dt.names:
            w = int(np.prod(dt[name].shape)) if dt[name].shape else 1
            rec[name] = flat[:, col] if w == 1 else flat[:, col:col + w]
            col += w
    else:
        raise PcdError(f"DATA {mode or '?'} is not supported (ascii and binary are)")
    return {name: np.array(rec[name]) for name in dt.names if not name.startswith("_")}


def load_pcd(path: Union[str, os.PathLike]) -> Dict[str, np.ndarray]:
    """Read a PCD file (see :func:`decode_pcd`)."""
    with open(path, "rb") as f:
        return decode_pcd(f.read())


def load_xyz(path: Union[str, os.PathLike]) -> Tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` float64 positions of the finite points and their intensity (zeros when absent)."""
    cols = load_pcd(path)
    for k in ("x", "y", "z"):
        if k not in cols:
            raise PcdError(f"{path}: no {k} field")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    inten = cols.get("intensity", np.zeros(xyz.shape[0])).astype(np.float64).reshape(-1)
    ok = np.isfinite(xyz).all(axis=1)
    return xyz[ok], inten[ok]


__all__ = ["PcdError", "SCOUT_FIELDS", "decode_pcd", "encode_pcd", "header_text", "load_pcd", "load_xyz", "save_pcd"]
