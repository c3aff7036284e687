"""glibc's heap: what it holds in use and free (``mallinfo2``), and giving its free pages back (``malloc_trim``).

Why: the many middle-sized blocks of a long run (a 3D odometry's per-frame arrays, the map's
temporaries of each update; also numpy's arrays of megabytes: glibc's mmap threshold is dynamic, it
rises to the largest mapped block freed, up to 32 MiB) come from glibc's arenas, which keep freed space
for reuse; RSS then follows the largest the heap ever was, not what is in use (issue 17's 30 min lio
bench: arena 60 -> 120 MB while 28 -> 45 MB were in use). What keeps that growth down is not
allocating long-lived arrays of a growing size (``algos/voxelmap.py``'s buffers), and a fixed mmap
threshold above the per-frame temporaries (:func:`configure`).
``malloc_trim(0)`` releases the free pages of every arena (also the ones not at its top, since glibc
2.8). Both are looked up once through ``ctypes``; on another libc (musl, macOS) or without ``ctypes``
they are absent and the functions here return None / False, so callers need no platform test.
ctypes releases the interpreter lock during the call, so a worker thread trimming does not stall the loop.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from typing import Any, Dict, List, Optional, Tuple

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


_MALLOPT = getattr(_LIBC, "mallopt", None)
if _MALLOPT is not None:
    _MALLOPT.argtypes, _MALLOPT.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int

#: ``mallopt``'s parameter numbers (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3


def configure(mmap_threshold: int) -> bool:
    """Fix glibc's mmap threshold at ``mmap_threshold`` bytes and its trim threshold at twice that
    (glibc's own ratio when it adjusts them); 0 leaves glibc's dynamic thresholds. False where there
    is no ``mallopt`` or glibc refused a value. Process-wide: every caller should pass the same value.

    Why (issue 17, ``scout bench lio-offline``): glibc's threshold starts at 128 KiB and rises to the
    size of each mapped block freed. A 3D odometry's per-frame temporaries are the size of its map,
    which grows by a few points a frame, so each frame's largest ones were just above the last
    threshold: mapped, faulted in page by page and unmapped again, 2,300 page faults a frame (200
    while freed map buffers of growing size happened to hold it higher, at the price of a fragmented
    heap). Fixed above them (the map at its cap: 6.7 MB a coordinate copy), they come from the heap,
    where the space of one frame's temporaries is the next one's; the trim threshold keeps glibc from
    giving the top of the heap back after every frame (``trim`` does it every ``[lio]
    heap_trim_interval``). Not lower: at 128 KiB, 16,000 faults a frame and +70 % CPU."""
    if _MALLOPT is None or mmap_threshold <= 0:
        return False
    ok = bool(_MALLOPT(M_MMAP_THRESHOLD, int(mmap_threshold)))
    return bool(_MALLOPT(M_TRIM_THRESHOLD, 2 * int(mmap_threshold))) and ok


def trim() -> bool:
    """Give glibc's free heap pages back to the system; False where there is no ``malloc_trim`` (or it
    found nothing to release)."""
    return bool(_TRIM(0)) if _TRIM is not None else False


#: glibc's reservation for a thread's arena (``HEAP_MAX_SIZE`` on 64-bit: 2 x the 32 MiB mmap threshold maximum)
ARENA_RESERVE = 64 << 20


def _smaps(path: str) -> List[Tuple[int, int, str, str, float]]:
    """``(start, end, perms, name, rss MiB)`` of every mapping in an smaps file."""
    rows: List[Tuple[int, int, str, str, float]] = []
    with open(path) as f:
        for line in f:
            head = line.split(None, 5)
            if len(head) >= 5 and "-" in head[0] and not head[0].endswith(":"):  # range perms offset dev inode [path]
                lo, hi = (int(v, 16) for v in head[0].split("-"))
                rows.append((lo, hi, head[1], head[5].strip() if len(head) > 5 else "", 0.0))
            elif head and head[0] == "Rss:" and rows:
                lo, hi, perms, name, _ = rows[-1]
                rows[-1] = (lo, hi, perms, name, int(head[1]) / 1024.0)
    return rows


def mappings(path: str = "/proc/self/smaps") -> Optional[Dict[str, float]]:
    """Where the resident memory is, from ``/proc/self/smaps`` (MiB): ``heap_rss`` (glibc's main
    arena, ``[heap]``), ``arena_rss`` (other threads' arenas: anonymous runs reserved
    :data:`ARENA_RESERVE` at a time, the unused rest ``---p``), ``pymalloc_rss`` (1 MiB anonymous
    mappings: CPython's small-object arenas), ``anon_rss`` (every other anonymous mapping: blocks above
    glibc's mmap threshold, numpy's large arrays), ``file_rss`` (the interpreter, libraries, files) and
    ``anon_maps`` (how many of the anonymous kind). None where the file is absent (not Linux).
    Why: ``mallinfo2`` sees neither pymalloc's arenas (Python maps them itself) nor free pages a heap
    keeps resident, so growth of RSS needs this split to be placed (issue 17)."""
    try:
        rows = _smaps(path)
    except OSError:
        return None
    out = dict.fromkeys(("heap_rss", "arena_rss", "pymalloc_rss", "anon_rss", "file_rss"), 0.0)
    maps, i = 0, 0
    while i < len(rows):
        lo, hi, perms, name, rss = rows[i]
        if name or perms == "---p":
            kind = "heap_rss" if name == "[heap]" else ("" if name.startswith("[") or not name else "file_rss")
            out[kind] = out.get(kind, 0.0) + rss
            i += 1
            continue
        # an anonymous run: this mapping and the anonymous ones right after it (an arena: rw-p + ---p)
        j, end, run_rss = i + 1, hi, rss
        while j < len(rows) and rows[j][0] == end and not rows[j][3] and rows[j][2] == "---p":
            end, run_rss, j = rows[j][1], run_rss + rows[j][4], j + 1
        if j > i + 1 and end - lo == ARENA_RESERVE:
            out["arena_rss"] += run_rss
        elif hi - lo == 1 << 20:
            out["pymalloc_rss"] += rss
        else:
            out["anon_rss"] += run_rss
            maps += 1
        i = j
    res = {k: round(v, 1) for k, v in out.items() if k}
    res["anon_maps"] = float(maps)
    return res


def heap_info() -> Optional[Dict[str, float]]:
    """``{"in_use_mb", "free_mb", "mmap_mb", "arena_mb"}`` of glibc's heap (all arenas; ``mmap_mb``:
    blocks mapped on their own, numpy's large arrays; ``arena_mb``: the arenas' size, in use + free),
    or None without ``mallinfo2``."""
    if _INFO is None:
        return None
    m = _INFO()
    return {"in_use_mb": round((m.uordblks + m.hblkhd) / MB, 1), "free_mb": round(m.fordblks / MB, 1),
            "mmap_mb": round(m.hblkhd / MB, 1), "arena_mb": round(m.arena / MB, 1)}


__all__ = ["ARENA_RESERVE", "configure", "heap_info", "mappings", "trim"]
