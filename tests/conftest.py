"""Shared test fixtures. ``SCOUT_LOOP=asyncio|uvloop`` picks the event loop for async tests."""

from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Coroutine

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def loop_kind() -> str:
    return os.environ.get("SCOUT_LOOP", "auto")


def run_async(coro: Coroutine[Any, Any, Any]) -> Any:
    """Run a coroutine on the loop chosen by SCOUT_LOOP (tests call this instead of asyncio.run)."""
    from runtime.loop import run

    return run(coro, loop_kind())  # type: ignore[arg-type]


async def eventually(cond: Callable[[], bool], timeout: float = 10.0, step: float = 0.01) -> bool:
    """Wait until ``cond()`` holds, ``timeout`` s at most; returns whether it held.

    Tests on live sockets and ptys wait for the condition they check instead of sleeping a fixed time
    and then reading a counter: a loaded machine runs the twins late, never wrong."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(step)
    return bool(cond())


async def quiet(value: Callable[[], Any], settle: float = 0.3, timeout: float = 10.0) -> Any:
    """Wait until ``value()`` has not changed for ``settle`` s (``timeout`` s at most) and return it:
    "the stream has drained" for a receiver whose sender stopped."""
    deadline = time.monotonic() + timeout
    last, since = value(), time.monotonic()
    while time.monotonic() < deadline:
        await asyncio.sleep(0.02)
        v = value()
        if v != last:
            last, since = v, time.monotonic()
        elif time.monotonic() - since >= settle:
            break
    return last


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture
def run_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private SCOUT_RUN_DIR (sockets, maps) for configs that use ${SCOUT_RUN_DIR}."""
    d = tmp_path / "run"
    d.mkdir()
    monkeypatch.setenv("SCOUT_RUN_DIR", str(d))
    return d


def pytest_collection_modifyitems(config, items):  # noqa: D103 - pytest hook
    """Long runs (marked ``slow``) run only with SCOUT_SLOW=1, so CI runs the short form."""
    if os.environ.get("SCOUT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: set SCOUT_SLOW=1 to run")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
