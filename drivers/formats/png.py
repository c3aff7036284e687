"""PNG encoder (ISO/IEC 15948) for 8-bit greyscale, RGB and indexed-colour images: enough for the map
preview without an imaging library."""

from __future__ import annotations

import struct
import zlib
from typing import Optional

import numpy as np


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


__all__ = ["encode_png"]
