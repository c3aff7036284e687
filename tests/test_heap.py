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
