"""runtime.heap: glibc's heap figures and malloc_trim through ctypes, and the graceful absence elsewhere."""

from __future__ import annotations

import sys

import pytest

from runtime import heap


@pytest.mark.skipif(not sys.platform.startswith("linux") or heap._INFO is None, reason="glibc >= 2.33 only")
def test_heap_info_reports_the_heap_in_use_and_trim_runs() -> None:
    blocks = [bytearray(64 * 1024 - 64) for _ in range(200)]  # middle-sized: from the arenas, not mmap
    before = heap.heap_info()
    assert before is not None and set(before) == {"in_use_mb", "free_mb", "mmap_mb", "arena_mb"}
    assert before["in_use_mb"] >= 12.0  # the 200 blocks above (12.5 MB) are in use
    del blocks
    after = heap.heap_info()
    assert after is not None and after["in_use_mb"] < before["in_use_mb"]
    assert isinstance(heap.trim(), bool)


def test_without_glibc_the_functions_say_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(heap, "_TRIM", None)
    monkeypatch.setattr(heap, "_INFO", None)
    assert heap.trim() is False and heap.heap_info() is None


SMAPS = """\
55d0c0000000-55d0c0400000 rw-p 00000000 00:00 0                          [heap]
Size:               4096 kB
Rss:                3000 kB
7f0000000000-7f0000200000 rw-p 00000000 00:00 0 
Rss:                2048 kB
7f0000200000-7f0004000000 ---p 00000000 00:00 0 
Rss:                   0 kB
7f1000000000-7f1000100000 rw-p 00000000 00:00 0 
Rss:                1024 kB
7f2000000000-7f2000a00000 rw-p 00000000 00:00 0 
Rss:                 512 kB
7f3000000000-7f3000100000 r-xp 00000000 08:01 1234                       /usr/lib/libc.so.6
Rss:                 800 kB
7ffd00000000-7ffd00021000 rw-p 00000000 00:00 0                          [stack]
Rss:                 100 kB
"""


def test_mappings_places_resident_memory_by_kind(tmp_path) -> None:
    f = tmp_path / "smaps"
    f.write_text(SMAPS)
    m = heap.mappings(str(f))
    # a 64 MiB run of rw-p + ---p is a thread's arena; 1 MiB alone is pymalloc's; the rest anonymous
    assert m == {"heap_rss": 2.9, "arena_rss": 2.0, "pymalloc_rss": 1.0, "anon_rss": 0.5, "file_rss": 0.8,
                 "anon_maps": 1.0}
    assert heap.mappings(str(tmp_path / "absent")) is None
    if sys.platform.startswith("linux"):
        live = heap.mappings()
        assert live is not None and live["file_rss"] > 0


def test_configure_fixes_the_mmap_threshold_where_glibc_has_mallopt(monkeypatch: pytest.MonkeyPatch) -> None:
    assert heap.configure(0) is False  # 0: glibc's dynamic thresholds stay
    if heap._MALLOPT is not None:
        calls = []
        monkeypatch.setattr(heap, "_MALLOPT", lambda k, v: calls.append((k, v)) or 1)
        assert heap.configure(16 << 20) is True
        assert calls == [(heap.M_MMAP_THRESHOLD, 16 << 20), (heap.M_TRIM_THRESHOLD, 32 << 20)]
    monkeypatch.setattr(heap, "_MALLOPT", None)
    assert heap.configure(16 << 20) is False
