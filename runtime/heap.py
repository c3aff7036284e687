"""glibc's heap: what it holds in use and free (``mallinfo2``), and giving its free pages back (``malloc_trim``).

Why: numpy's large arrays are ``mmap``-ed and go back to the system when freed, but the many middle-sized
blocks of a long run (a 3D odometry's per-frame arrays, the map's temporaries of each update) come from
glibc's arenas, which keep freed space for reuse; RSS then follows the largest the heap ever was, not
what is in use (issue 17's 30 min lio bench: arena 60 -> 120 MB while 28 -> 45 MB were in use).
``malloc_trim(0)`` releases the free pages of every arena (also the ones not at its top, since glibc
2.8). Both are looked up once through ``ctypes``; on another libc (musl, macOS) or without ``ctypes``
they are absent and the functions here return None / False, so callers need no platform test.
ctypes releases the interpreter lock during the call, so a worker thread trimming does not stall the loop.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from typing import Any, Dict, Optional

MB = 1024.0 * 1024.0


class _Mallinfo2(ctypes.Structure):
    """``struct mallinfo2`` (glibc >= 2.33): every field a ``size_t``."""

    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def _libc() -> Optional[Any]:
    if not sys.platform.startswith("linux"):
        return None
    # glibc's soname first: ctypes.util.find_library runs ldconfig (a subprocess) at import time.
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        pass
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


_LIBC = _libc()
_TRIM = getattr(_LIBC, "malloc_trim", None)
if _TRIM is not None:
    _TRIM.argtypes, _TRIM.restype = [ctypes.c_size_t], ctypes.c_int
_INFO = getattr(_LIBC, "mallinfo2", None)
if _INFO is not None:
    _INFO.argtypes, _INFO.restype = [], _Mallinfo2


def trim() -> bool:
    """Give glibc's free heap pages back to the system; False where there is no ``malloc_trim`` (or it
    found nothing to release)."""
    return bool(_TRIM(0)) if _TRIM is not None else False


def heap_info() -> Optional[Dict[str, float]]:
    """``{"in_use_mb", "free_mb", "mmap_mb"}`` of glibc's heap (all arenas; ``mmap_mb``: blocks mapped
    on their own, numpy's large arrays), or None without ``mallinfo2``."""
    if _INFO is None:
        return None
    m = _INFO()
    return {"in_use_mb": round((m.uordblks + m.hblkhd) / MB, 1), "free_mb": round(m.fordblks / MB, 1),
            "mmap_mb": round(m.hblkhd / MB, 1)}


__all__ = ["heap_info", "trim"]
