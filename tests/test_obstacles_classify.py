"""Obstacle classification on synthetic scans: zones, footprint corners, sectors, noise, clusters,
hysteresis."""

from __future__ import annotations

import math
from typing import Iterable, Tuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from algos.obstacles import (
    Hysteresis,
    ObstacleParams,
    classify_scan,
    cluster_labels,
    level_for,
    worst,
)
from tests import product_params as pp

N = 1440
AMIN = -0.75 * math.pi
INC = 1.5 * math.pi / N  # a 270° Lakibeam-like scan at 0.1875°
P = pp.obstacles()  # footprint 0.6 x 0.45 centred at the origin: front edge x = 0.3, sides y = ±0.225


def cast(circles: Iterable[Tuple[float, float, float]], origin=(0.0, 0.0), n=N, amin=AMIN, inc=INC) -> np.ndarray:
    """Ranges (float32, +inf no hit) of a scan from ``origin`` seeing circles (cx, cy, radius)."""
    a = amin + inc * np.arange(n)
    dx, dy = np.cos(a), np.sin(a)
    r = np.full(n, np.inf)
    for cx, cy, rad in circles:
        ox, oy = cx - origin[0], cy - origin[1]
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - rad * rad
        disc = b * b - c
        hit = (disc >= 0) & (b > 0)
        t = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        r = np.minimum(r, t)
    return r.astype(np.float32)


def classify(r: np.ndarray, direction: str = "forward", p: ObstacleParams = P, origin=(0.0, 0.0, 0.0), **kw):
    return classify_scan(r, kw.get("amin", AMIN), kw.get("inc", INC), 0.05, 30.0, p, origin=origin, direction=direction)


def pole_ahead(footprint_distance: float, y: float = 0.0, radius: float = 0.05) -> Tuple[float, float, float]:
    return (0.3 + footprint_distance + radius, y, radius)


@pytest.mark.parametrize(
    "dist, level",
    [(0.2, "CRITICAL"), (0.69, "CRITICAL"), (0.71, "MODERATE"), (1.4, "MODERATE"), (1.6, "FRIENDLY"),
     (1.99, "FRIENDLY"), (2.05, "CLEAR"), (6.0, "CLEAR")],
)
def test_obstacle_in_each_zone(dist: float, level: str) -> None:
    c = classify(cast([pole_ahead(dist)]))
    assert c.level == level
    assert c.nearest == pytest.approx(dist, abs=0.01)


def test_empty_scan_is_clear() -> None:
    c = classify(np.full(N, np.inf, np.float32))
    assert c.level == "CLEAR" and c.nearest == math.inf and c.clusters == ()


def test_distance_is_from_the_footprint_not_the_sensor() -> None:
    # 0.9 m from the sensor (would be MODERATE from the origin), 0.6 m from the front edge.
    c = classify(cast([(0.95, 0.0, 0.05)]))
    assert c.level == "CRITICAL" and c.nearest == pytest.approx(0.6, abs=0.01)
    # A longer rover reaches further: the same pole is then 0.3 m away.
    long = pp.obstacles(footprint=pp.footprint(length=1.2, width=0.45))
    assert classify(cast([(0.95, 0.0, 0.05)]), p=long).nearest == pytest.approx(0.3, abs=0.01)
    # Footprint centred ahead of base_link (base_link at the rear axle).
    fwd = pp.obstacles(footprint=pp.footprint(length=0.6, width=0.45, center_x=0.3))
    assert classify(cast([(1.25, 0.0, 0.05)]), p=fwd).nearest == pytest.approx(0.6, abs=0.01)


@pytest.mark.parametrize("sy", [1.0, -1.0])
def test_front_corners(sy: float) -> None:
    # Pole diagonally off the front corner at 0.35 m from the corner: CRITICAL, by the corner distance.
    d = 0.35 / math.sqrt(2)
    rad = 0.03
    k = (d + rad / math.sqrt(2))
    c = classify(cast([(0.3 + k, sy * (0.225 + k), rad)]))
    assert c.level == "CRITICAL"
    assert c.nearest == pytest.approx(0.35, abs=0.02)
    # Beside the front half of the rover, 0.5 m off its side: counts when driving forward.
    c = classify(cast([(0.15, sy * (0.225 + 0.5 + 0.05), 0.05)]))
    assert c.level == "CRITICAL" and c.nearest == pytest.approx(0.5, abs=0.01)


def test_rear_corners_and_behind_do_not_count_forward_but_do_backward() -> None:
    rear_corner = (-0.3 - 0.2, 0.225 + 0.2, 0.03)
    behind = (-0.3 - 0.4 - 0.05, 0.0, 0.05)
    # The Lakibeam's 270° leaves a blind cone behind; put the sensor where it can see behind.
    for pole in (rear_corner, behind):
        r = cast([pole], n=1440, amin=-math.pi, inc=2 * math.pi / 1440)
        fwd = classify(r, "forward", amin=-math.pi, inc=2 * math.pi / 1440)
        back = classify(r, "backward", amin=-math.pi, inc=2 * math.pi / 1440)
        anyd = classify(r, "any", amin=-math.pi, inc=2 * math.pi / 1440)
        assert fwd.level == "CLEAR", pole
        assert back.level == "CRITICAL" and anyd.level == "CRITICAL", pole
        assert len(fwd.clusters) == 1 and not fwd.clusters[0].in_sector


def test_noise_spikes_do_not_trigger_critical() -> None:
    rng = np.random.default_rng(7)
    r = cast([pole_ahead(3.0)])
    singles = np.arange(5, N - 5, 12)  # 120 isolated one-beam spikes (8 % of the beams), 0.35-0.6 m
    r[singles] = rng.uniform(0.35, 0.6, singles.size).astype(np.float32)
    pairs = np.arange(11, N - 10, 48)  # two-beam spikes survive the median but are below min_points
    r[pairs] = rng.uniform(0.35, 0.6, pairs.size).astype(np.float32)
    r[pairs + 1] = r[pairs] + 0.01
    c = classify(r)
    assert c.level == "CLEAR", (c.nearest, c.clusters[:3])
    # A real object a few beams wide at the same distance does trigger.
    r[700:712] = 0.5
    assert classify(r).level == "CRITICAL"


def test_invalid_values_are_rejected_and_counted() -> None:
    r = cast([pole_ahead(3.0)])
    r[0:10] = np.nan
    r[10:20] = -1.0
    r[20:30] = 0.01  # below range_min 0.05
    r[30:40] = 500.0  # above range_max
    r[600:700] = np.nan  # NaN right where the rover looks
    c = classify(r)
    assert c.level == "CLEAR"
    assert c.rejected >= 140
    # NaN / negative / tiny values never count as obstacles, even in a long run in front of the rover.
    r2 = np.full(N, np.nan, np.float32)
    r2[650:790] = 0.0
    assert classify(r2).level == "CLEAR"


def test_points_inside_the_footprint_are_the_rover_itself() -> None:
    r = np.full(N, np.inf, np.float32)
    r[700:740] = 0.2  # a mast 0.2 m ahead of the sensor, inside the 0.6 m long footprint
    c = classify(r)
    assert c.level == "CLEAR" and c.self_hits == 40


def test_cluster_statistics_of_a_pole() -> None:
    c = classify(cast([(2.0, 0.5, 0.1)]))
    assert len(c.clusters) == 1
    k = c.clusters[0]
    # The visible arc of a 0.1 m pole: centroid a little in front of its centre, radius <= 0.1.
    assert math.hypot(k.x - 2.0, k.y - 0.5) < 0.1
    assert 0.05 < k.radius <= 0.15  # farthest member from the (off-centre) centroid of the arc
    expect_span = 2 * math.asin(0.1 / math.hypot(2.0, 0.5))
    assert k.span == pytest.approx(expect_span, abs=2 * INC)
    assert k.count == pytest.approx(expect_span / INC, abs=2)
    assert k.distance == pytest.approx(math.hypot(2.0 - 0.3, 0.5 - 0.225) - 0.1, abs=0.01)


def test_adaptive_threshold_grows_with_range() -> None:
    p = pp.obstacles(cluster_alpha=0.15, cluster_r_max=10.0)
    # Two points 0.2 m apart: split near the rover (d = 0.165 at 1 m), joined far away (d = 0.285 at 9 m).
    for rng_, joined in ((1.0, False), (9.0, True)):
        x = np.array([rng_, rng_])
        y = np.array([0.0, 0.2])
        lab = cluster_labels(x, y, np.hypot(x, y), p, full_circle=False)
        assert (lab[0] == lab[1]) == joined


def test_two_poles_are_two_clusters() -> None:
    c = classify(cast([pole_ahead(1.0, y=-0.3), pole_ahead(1.0, y=0.3)]))
    assert len(c.clusters) == 2 and c.level == "MODERATE"


def test_full_circle_scan_merges_across_the_wrap() -> None:
    n = 720
    inc = 2 * math.pi / n
    r = cast([(-3.0, 0.0, 0.5)], n=n, amin=-math.pi, inc=inc)  # straddles ±pi
    assert np.isfinite(r[0]) and np.isfinite(r[-1])
    c = classify_scan(r, -math.pi, inc, 0.05, 30.0, P, direction="any")
    assert len(c.clusters) == 1


def test_sensor_offset_and_yaw() -> None:
    # A sensor mounted 0.25 m ahead of base_link, turned by +90°. A pole at base_link (1.5, 0) is, in
    # the sensor's frame, R(-90°) (1.5 - 0.25, 0) = (0, -1.25).
    r = cast([(0.0, -1.25, 0.05)], n=1440, amin=-math.pi, inc=2 * math.pi / 1440)
    c = classify_scan(r, -math.pi, 2 * math.pi / 1440, 0.05, 30, P, origin=(0.25, 0.0, math.pi / 2))
    assert c.nearest == pytest.approx(1.5 - 0.05 - 0.3, abs=0.01)
    assert c.level == "MODERATE"
    assert c.clusters[0].x == pytest.approx(1.46, abs=0.03) and abs(c.clusters[0].y) < 0.03


def test_hysteresis_enter_fast_leave_after_n_clean_scans() -> None:
    h = Hysteresis(clear_scans=3)
    assert h.update("CLEAR") == "CLEAR"
    assert h.update("CRITICAL") == "CRITICAL"  # at once
    assert [h.update("CLEAR") for _ in range(3)] == ["CRITICAL", "CRITICAL", "CLEAR"]
    # A single CRITICAL blip restarts the count.
    h.update("CRITICAL")
    seq = [h.update(x) for x in ("CLEAR", "CLEAR", "CRITICAL", "CLEAR", "CLEAR", "CLEAR")]
    assert seq == ["CRITICAL"] * 5 + ["CLEAR"]
    # Leaving goes to the most severe level seen during the calm scans.
    h.update("CRITICAL")
    seq = [h.update(x) for x in ("MODERATE", "CLEAR", "FRIENDLY")]
    assert seq == ["CRITICAL", "CRITICAL", "MODERATE"]
    assert h.update("MODERATE") == "MODERATE"
    assert h.update("FRIENDLY") == "MODERATE"


@settings(max_examples=100)
@given(st.lists(st.sampled_from(["CRITICAL", "MODERATE", "FRIENDLY", "CLEAR"]), max_size=60), st.integers(1, 5))
def test_hysteresis_never_calmer_than_the_last_n_scans(seq: list, n: int) -> None:
    from algos.obstacles import SEVERITY

    h = Hysteresis(clear_scans=n)
    for i, raw in enumerate(seq):
        out = h.update(raw)
        assert SEVERITY[out] >= SEVERITY[raw], "entering a worse level is immediate"
        window = seq[max(0, i - n + 1) : i + 1]
        assert SEVERITY[out] >= min(SEVERITY[w] for w in window)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=0, max_size=400))
def test_any_ranges_never_raise(values: list) -> None:
    r = np.array(values, dtype=np.float32)
    c = classify_scan(r, -1.0, 0.01, 0.05, 30.0, P)
    assert c.level in ("CRITICAL", "MODERATE", "FRIENDLY", "CLEAR")
    assert c.level == level_for(c.nearest, P)


def test_worst_and_level_for() -> None:
    assert worst([]) == "CLEAR"
    assert worst(["FRIENDLY", "CRITICAL", "CLEAR"]) == "CRITICAL"
    assert level_for(math.inf, P) == "CLEAR"
    with pytest.raises(ValueError):
        pp.obstacles(critical_radius=2.0, moderate_radius=1.0)
    with pytest.raises(ValueError):
        pp.obstacles(smooth_window=4)
