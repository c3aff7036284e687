"""The health snapshot's memory figures (issue 14: status showed ``rss_mb`` above ``peak_rss_mb``)."""

from __future__ import annotations

import resource
from pathlib import Path

from runtime import config, health
from runtime.app import App


def test_peak_rss_is_never_below_the_current_rss(tmp_path: Path, monkeypatch) -> None:
    # getrusage's high-water mark is kept by the kernel and read at another moment than /proc's
    # current RSS: it can lag behind it. Make it lag by a lot, as a freshly grown heap does.
    real = resource.getrusage

    class Lagging:
        def __init__(self, ru) -> None:
            self._ru = ru
            self.ru_maxrss = 1  # 1 KiB: far below any real process

        def __getattr__(self, name):
            return getattr(self._ru, name)

    monkeypatch.setattr(health.resource, "getrusage", lambda who: Lagging(real(who)))
    cfg = config.parse({"control": {"socket": str(tmp_path / "ctl.sock")}, "mapping": {"enabled": False},
                        "odometry": {"enabled": False}})
    st = App(cfg).status()
    assert st["rss_mb"] > 1.0
    assert st["peak_rss_mb"] >= st["rss_mb"]
    assert health.peak_rss_bytes() >= health.rss_bytes()
