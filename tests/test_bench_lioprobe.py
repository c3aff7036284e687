"""scout bench lio-offline: the short form walks the handheld-3d twin's course offline and reports the
3D map structures per window (the first seconds are still filling the map: growth, and said so)."""

from __future__ import annotations

import argparse

from runtime.bench import lioprobe
from runtime.settings.lio import LioSettings


def test_short_walk_reports_structures_per_window_and_stays_on_course() -> None:
    res = lioprobe.run(argparse.Namespace(seconds=12.0, window=4.0, seed=0))
    rows = res["per_window"]
    assert [round(r["t_s"]) for r in rows] == [4, 8, 12]
    # 10 Hz frames, each registered (no host to starve it offline): ~40 a window
    assert [r["frames"] for r in rows] == sorted(r["frames"] for r in rows) and rows[-1]["frames"] >= 100
    assert all(r["err_max_m"] < 0.1 for r in rows), rows  # the walk's ATE is ~0.01 m
    cap = LioSettings()
    assert all(0 < r["map_points"] <= cap.map_max_points for r in rows)
    assert all(0 < r["cloud_points"] <= cap.cloud_max_points for r in rows)
    assert rows[-1]["map_resets"] == 0 and rows[-1]["rss_mb"] > 0
    # 12 s is not a lap of the course: the map is still growing, and the verdict says so
    assert rows[-1]["map_points"] > rows[0]["map_points"]
    assert res["verdict"] == "GROWS" and "map_points" in res["grown_since_mid_run"]
    assert {c["figure"].split(":")[0] for c in lioprobe.checks(res)} >= {"map_points", "cloud_points", "tiles", "RSS"}
