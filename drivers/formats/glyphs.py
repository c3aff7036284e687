"""A tiny bitmap font for the labels of the map preview (scale bar length, legend words).

There is no font library on the boards (and none is wanted for a few words), so the glyphs are drawn
here on a 5-pixel-high grid, 1 to 5 pixels wide: digits, ``.``, ``m`` (the unit) and the capitals of
the legend words. ``#`` is ink. :func:`render` scales them by an integer so the labels stay readable
on a big map shown scaled down.
"""

from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

#: Glyph height in font pixels.
HEIGHT = 5

_GLYPHS: Dict[str, Tuple[str, ...]] = {
    "0": ("###", "#.#", "#.#", "#.#", "###"),
    "1": (".#.", "##.", ".#.", ".#.", "###"),
    "2": ("###", "..#", "###", "#..", "###"),
    "3": ("###", "..#", ".##", "..#", "###"),
    "4": ("#.#", "#.#", "###", "..#", "..#"),
    "5": ("###", "#..", "###", "..#", "###"),
    "6": ("###", "#..", "###", "#.#", "###"),
    "7": ("###", "..#", "..#", "..#", "..#"),
    "8": ("###", "#.#", "###", "#.#", "###"),
    "9": ("###", "#.#", "###", "..#", "###"),
    ".": (".", ".", ".", ".", "#"),
    " ": ("..", "..", "..", "..", ".."),
    "m": (".....", ".....", "####.", "#.#.#", "#.#.#"),
    "A": (".#.", "#.#", "###", "#.#", "#.#"),
    "C": (".##", "#..", "#..", "#..", ".##"),
    "D": ("##.", "#.#", "#.#", "#.#", "##."),
    "E": ("###", "#..", "##.", "#..", "###"),
    "J": ("..#", "..#", "..#", "#.#", ".#."),
    "N": ("#..#", "##.#", "#.##", "#..#", "#..#"),
    "O": (".#.", "#.#", "#.#", "#.#", ".#."),
    "R": ("##.", "#.#", "##.", "#.#", "#.#"),
    "S": (".##", "#..", ".#.", "..#", "##."),
    "T": ("###", ".#.", ".#.", ".#.", ".#."),
    "Y": ("#.#", "#.#", ".#.", ".#.", ".#."),
}

_MASKS: Dict[str, np.ndarray] = {
    c: np.array([[ch == "#" for ch in row] for row in rows], dtype=bool) for c, rows in _GLYPHS.items()
}


def render(text: str, scale: int = 1) -> np.ndarray:
    """``text`` as a boolean ink mask ``(HEIGHT * scale, width)``, one blank column between glyphs.

    Raises ``KeyError`` for a character the font does not have (the callers only print numbers and
    the legend's fixed words)."""
    masks = [_MASKS[c] for c in text]
    if not masks:
        return np.zeros((HEIGHT * scale, 0), dtype=bool)
    gap = np.zeros((HEIGHT, 1), dtype=bool)
    parts = [masks[0]]
    for m in masks[1:]:
        parts += [gap, m]
    line = np.hstack(parts)
    return np.repeat(np.repeat(line, scale, axis=0), scale, axis=1)


__all__ = ["HEIGHT", "render"]
