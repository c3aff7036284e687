"""``map.png``: the map a person looks at, with the trajectory, a scale bar and a legend.

Palette indices, not RGB: a 16 M-cell map stays a 16 MB index image (the PNG is indexed colour).

Layout: the map, pixel for pixel as in ``map.pgm`` (walls drawn thicker on big maps), with the
trajectory in red, a green square at its start and a blue one at its end; under it a strip (so
nothing covers the map) with a scale bar, its length in metres, and the legend of the three
trajectory colours. The bar's length is a round number (1, 2 or 5 times a power of ten) of at most a
quarter of the map's width, and it is exactly that many metres long in map pixels. When the map is
narrower than the strip, the image is widened with the strip's colour to the right of the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

import numpy as np

from drivers.formats import glyphs
from drivers.formats.nav2map import PGM_FREE, PGM_OCCUPIED

#: Preview palette: index -> RGB.
(PREVIEW_UNKNOWN, PREVIEW_FREE, PREVIEW_OCCUPIED, PREVIEW_PATH, PREVIEW_START, PREVIEW_END, PREVIEW_MARGIN,
 PREVIEW_INK) = range(8)
PREVIEW_PALETTE = np.array(
    [
        (205, 205, 205),  # unknown: the Nav2 grey
        (254, 254, 254),  # free
        (0, 0, 0),  # occupied
        (220, 30, 30),  # trajectory
        (20, 160, 20),  # start
        (30, 60, 220),  # end
        (240, 240, 240),  # the strip under the map
        (20, 20, 20),  # scale bar and text
    ],
    dtype=np.uint8,
)

#: The legend: palette index and word, left to right after the scale bar.
LEGEND = ((PREVIEW_START, "START"), (PREVIEW_END, "END"), (PREVIEW_PATH, "TRAJECTORY"))


def preview_indices(pgm: np.ndarray) -> np.ndarray:
    """Palette indices of the trinary pixels (0 -> occupied, 254 -> free, others -> unknown), with
    comparisons only: a table lookup would first widen 16 M indices to 64-bit integers."""
    idx = np.zeros(pgm.shape, dtype=np.uint8)  # PREVIEW_UNKNOWN
    np.copyto(idx, np.uint8(PREVIEW_FREE), where=pgm == PGM_FREE)
    np.copyto(idx, np.uint8(PREVIEW_OCCUPIED), where=pgm == PGM_OCCUPIED)
    return idx


@dataclass(frozen=True)
class ScaleBar:
    """The scale bar: ``metres`` (a round number, as ``label`` prints it) drawn ``pixels`` long."""

    metres: float
    label: str
    pixels: int


def scale_bar(width_px: int, resolution: float) -> ScaleBar:
    """The largest length of 1, 2 or 5 times a power of ten metres that is at most a quarter of the
    map's width (so the bar fits beside the legend and a person reads it at a glance)."""
    target = max(width_px, 1) * resolution / 4.0
    k = math.floor(math.log10(target))
    decimals = max(0, -k)
    for m in (5, 2, 1):
        metres = round(m * 10.0**k, decimals)
        if metres <= target * (1 + 1e-9) or m == 1:
            break
    return ScaleBar(metres, f"{metres:.{decimals}f}", max(1, int(round(metres / resolution))))


def strip_unit(height: int, width: int) -> int:
    """Font pixel size of the strip: one image pixel per font pixel up to 750-pixel maps, more on
    bigger ones so the text stays readable when the preview is shown scaled down."""
    return max(1, int(round(max(height, width) / 500)))


def _legend_parts(u: int, bar: ScaleBar) -> Tuple[List[Tuple[int, str, object]], int, int]:
    """Where each piece of the strip goes: ``[(x, kind, what)]``, the strip's width and height."""
    pad = 2 * u
    parts: List[Tuple[int, str, object]] = [(pad, "bar", bar.pixels)]
    x = pad + bar.pixels + 3 * u
    label = glyphs.render(f"{bar.label} m", u)
    parts.append((x, "text", label))
    x += label.shape[1] + 4 * u
    for colour, word in LEGEND:
        parts.append((x, "line" if colour == PREVIEW_PATH else "square", colour))
        x += 6 * u
        text = glyphs.render(word, u)
        parts.append((x, "text", text))
        x += text.shape[1] + 3 * u
    return parts, x - 3 * u + pad, glyphs.HEIGHT * u + 2 * pad


def draw_strip(strip: np.ndarray, u: int, bar: ScaleBar) -> None:
    """Draw the scale bar, its label and the legend into ``strip`` (palette indices, already filled
    with the margin colour, at least as wide as :func:`_legend_parts` says)."""
    parts, _, _ = _legend_parts(u, bar)
    top, tall = 2 * u, glyphs.HEIGHT * u
    for x, kind, what in parts:
        if kind == "bar":
            n = int(what)  # type: ignore[call-overload]
            strip[top + tall - u : top + tall, x : x + n] = PREVIEW_INK  # the bar, on the baseline
            strip[top : top + tall, x : x + min(u, n)] = PREVIEW_INK  # end ticks, inside its length
            strip[top : top + tall, x + n - min(u, n) : x + n] = PREVIEW_INK
        elif kind == "text":
            mask = what  # type: ignore[assignment]
            np.copyto(strip[top : top + tall, x : x + mask.shape[1]], np.uint8(PREVIEW_INK), where=mask)
        elif kind == "square":
            strip[top : top + tall, x : x + 5 * u] = what
        else:  # the trajectory: a line through the middle
            strip[top + 2 * u : top + 3 * u, x : x + 5 * u] = what


def render_preview(
    codes_img: np.ndarray,
    origin: Tuple[float, float],
    resolution: float,
    trajectory: np.ndarray,
    pause: Optional[Callable[[], None]] = None,
) -> np.ndarray:
    """Palette indices for ``map.png``: the trinary map (top row = highest y) with the trajectory
    drawn as a line, a start and an end marker, and the strip with scale bar and legend under it (see
    the module doc); on big maps walls and line are drawn thicker so a person can see them when the
    image is scaled down. ``pause`` is called between the heavy steps (a save on a worker thread uses
    it to let the event loop run)."""
    h, w = codes_img.shape
    u = strip_unit(h, w)
    bar = scale_bar(w, resolution)
    _, strip_w, strip_h = _legend_parts(u, bar)
    out = np.full((h + strip_h, max(w, strip_w)), PREVIEW_MARGIN, dtype=np.uint8)
    draw_strip(out[h:], u, bar)
    img = out[:h, :w]  # the map, drawn in place
    np.copyto(img, codes_img)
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
    if trajectory.shape[0]:
        _draw_trajectory(img, origin, resolution, trajectory, thick)
    return out


def _draw_trajectory(
    img: np.ndarray, origin: Tuple[float, float], resolution: float, trajectory: np.ndarray, thick: int
) -> None:
    """The trajectory as a line ``thick`` pixels wide, then the start and end squares on top."""
    h, w = img.shape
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

__all__ = [
    "PREVIEW_END",
    "PREVIEW_FREE",
    "PREVIEW_INK",
    "PREVIEW_MARGIN",
    "PREVIEW_OCCUPIED",
    "PREVIEW_PALETTE",
    "PREVIEW_PATH",
    "PREVIEW_START",
    "PREVIEW_UNKNOWN",
    "LEGEND",
    "ScaleBar",
    "draw_strip",
    "preview_indices",
    "render_preview",
    "scale_bar",
    "strip_unit",
]
