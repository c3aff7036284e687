"""``map.png``: the map a person looks at, with the trajectory drawn on it.

Palette indices, not RGB: a 16 M-cell map stays a 16 MB index image (the PNG is indexed colour).
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import numpy as np

from drivers.formats.nav2map import PGM_FREE, PGM_OCCUPIED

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


def preview_indices(pgm: np.ndarray) -> np.ndarray:
    """Palette indices of the trinary pixels (0 -> occupied, 254 -> free, others -> unknown), with
    comparisons only: a table lookup would first widen 16 M indices to 64-bit integers."""
    idx = np.zeros(pgm.shape, dtype=np.uint8)  # PREVIEW_UNKNOWN
    np.copyto(idx, np.uint8(PREVIEW_FREE), where=pgm == PGM_FREE)
    np.copyto(idx, np.uint8(PREVIEW_OCCUPIED), where=pgm == PGM_OCCUPIED)
    return idx


def render_preview(
    codes_img: np.ndarray,
    origin: Tuple[float, float],
    resolution: float,
    trajectory: np.ndarray,
    pause: Optional[Callable[[], None]] = None,
) -> np.ndarray:
    """Palette indices for ``map.png``: the trinary map (top row = highest y) with the trajectory
    drawn as a line, a start and an end marker; on big maps walls and line are drawn thicker so a
    person can see them when the image is scaled down. ``pause`` is called between the heavy steps (a
    save on a worker thread uses it to let the event loop run)."""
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
        if pause is not None:
            pause()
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


__all__ = [
    "PREVIEW_END",
    "PREVIEW_FREE",
    "PREVIEW_OCCUPIED",
    "PREVIEW_PALETTE",
    "PREVIEW_PATH",
    "PREVIEW_START",
    "PREVIEW_UNKNOWN",
    "preview_indices",
    "render_preview",
]
