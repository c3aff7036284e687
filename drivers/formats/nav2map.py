"""The Nav2 map_server map pair: ``map.pgm`` (binary PGM, trinary pixels) and ``map.yaml``.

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
"""

from __future__ import annotations

from typing import Any, List, Tuple

import numpy as np

from drivers.formats.atomic import content_bytes

#: Pixel values of Nav2's trinary saver.
PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205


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


__all__ = ["PGM_FREE", "PGM_OCCUPIED", "PGM_UNKNOWN", "encode_map_yaml", "encode_pgm", "pgm_parts"]
