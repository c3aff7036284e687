"""The place search must not close a loop onto one of two look-alike wings (issue 16).

A synthetic world: two rooms ("wings") 26 m apart along a corridor, as the hospital's look-alike
wings. The walk visits wing A, goes down the corridor into wing B, comes back, and enters wing A
again while the odometry has lost 25 % of the way back along the featureless corridor and a few
degrees at the turn into the room: by the estimate the revisit is metres from wing A (beyond the
local search's radius, set small here so that only the place search can close it). When the
wings differ, the place search finds wing A and its confirming hit agrees: the loop closes and
the revisit lands where it is. When wing B is a copy of wing A, both wings explain the scan
equally at the revisit: no hit (the margin over a distinct place is 0); on wing B's first visit the
copy of wing A wins, but its 26 m correction after 40 m of walk is beyond the place search's drift
bound: no loop either way.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from algos import se2
from algos.loops import LoopCloser
from algos.placesearch import PlaceSearch
from runtime.pipeline2d import icp_params
from runtime.settings.odometry import OdometrySettings
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.slam import loop_params

Seg = Tuple[float, float, float, float]
WING_DX = 26.0


def _wing(dx: float, variant: bool) -> List[Seg]:
    """An 8 x 6 m room with its door (x 3-5) in the wall on the corridor, and its furniture."""
    s: List[Seg] = [(0, 0, 0, 6), (0, 6, 8, 6), (8, 6, 8, 0), (0, 0, 3, 0), (5, 0, 8, 0),
                    (1.5, 3.5, 2.3, 3.5), (2.3, 3.5, 2.3, 4.3), (2.3, 4.3, 1.5, 4.3), (1.5, 4.3, 1.5, 3.5),  # a pillar
                    (6, 6, 6, 4.5), (6, 4.5, 7.2, 4.5)]  # an alcove
    if variant:  # a different room: the pillar elsewhere, a shelf instead of the alcove
        s = s[:5] + [(5.5, 2.0, 6.3, 2.0), (6.3, 2.0, 6.3, 2.8), (6.3, 2.8, 5.5, 2.8), (5.5, 2.8, 5.5, 2.0),
                     (0, 4.0, 1.4, 4.0), (1.4, 4.0, 1.4, 5.2)]
    return [(a + dx, b, c + dx, d) for a, b, c, d in s]


def _world(lookalike: bool) -> np.ndarray:
    corridor: List[Seg] = [(-2, -2, 36, -2), (-2, -2, -2, 0), (36, -2, 36, 0), (-2, 0, 0, 0), (8, 0, 26, 0), (34, 0, 36, 0),
                           (14, -2, 14, -1.6), (19, 0, 19, -0.4)]  # two door frames along the corridor
    return np.array(_wing(0.0, False) + _wing(WING_DX, not lookalike) + corridor, dtype=np.float64)


def _scan(world: np.ndarray, pose: np.ndarray, beams: int = 360, max_range: float = 20.0) -> np.ndarray:
    """Ray-cast ``beams`` beams over the full turn from ``pose``: points in the body frame, NaN rows for no return."""
    ang = pose[2] + np.linspace(-np.pi, np.pi, beams, endpoint=False)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (B, 2)
    a, b = world[:, :2], world[:, 2:] - world[:, :2]  # segment origins and directions (S, 2)
    o = pose[:2]
    den = d[:, None, 0] * b[None, :, 1] - d[:, None, 1] * b[None, :, 0]  # (B, S)
    w = a[None, :, :] - o[None, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * b[None, :, 1] - w[..., 1] * b[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    t = np.where((np.abs(den) > 1e-12) & (t > 0.05) & (u >= 0) & (u <= 1), t, np.inf)
    r = t.min(axis=1)
    r[r > max_range] = np.nan
    body = ang - pose[2]
    return np.stack([r * np.cos(body), r * np.sin(body)], axis=1)


def _path() -> Tuple[np.ndarray, np.ndarray]:
    """Truth poses every 0.25 m, and the odometry's: 25 % of the way back along the corridor lost
    and 6 degrees of the turn into wing A."""
    way = [(4, 3), (6.5, 3), (6.5, 1.5), (4, 1.0), (4, -1), (30, -1), (30, 3), (32, 1.5), (30, 1), (30, -1), (4, -1), (4, 3), (6.5, 3), (6.5, 1.5), (4, 1.0), (1, 1.0), (1, 2.5), (4, 3), (6.5, 3)]
    pts = []
    for (x0, y0), (x1, y1) in zip(way[:-1], way[1:]):
        n = max(1, int(np.hypot(x1 - x0, y1 - y0) / 0.25))
        pts += [(x0 + (x1 - x0) * f, y0 + (y1 - y0) * f) for f in np.arange(n) / n]
    P = np.array(pts)
    yaw = np.arctan2(np.gradient(P[:, 1]), np.gradient(P[:, 0]))
    truth = np.column_stack([P, yaw])
    back = int(np.flatnonzero((np.abs(P[:, 0] - 30) < 1e-9) & (np.abs(P[:, 1] + 1) < 1e-9))[-1])  # start of the way back
    turn = int(np.flatnonzero((np.abs(P[:, 0] - 4) < 1e-9) & (np.abs(P[:, 1] + 1) < 1e-9))[-1])  # end of it
    odom = [truth[0]]
    for i in range(1, len(truth)):
        d = se2.between(truth[i - 1], truth[i])
        if back < i <= turn:
            d = d * np.array([0.75, 0.75, 1.0])
        elif turn < i <= turn + 8:
            d = d + np.array([0.0, 0.0, np.radians(6.0) / 8])
        odom.append(se2.compose(odom[-1], d))
    return truth, np.array(odom)


def _closer(place: bool) -> LoopCloser:
    """No local search (a radius of 1 mm), and a whole pass at every loop search (100 submaps), so
    the outcome does not hang on which nodes the passes happen to query."""
    od = OdometrySettings()
    s = SlamSettings(enabled=True, loop_radius=1e-3, loop_radius_per_m=0.0, loop_max_radius=1e-3, loop_min_travel=15.0,
                     loop_place_after=20.0 if place else 0.0, loop_place_max_range=12.0, loop_place_submaps=100)
    return LoopCloser(loop_params(s, od), icp_params(od))


def _walk(lookalike: bool, place: bool = True) -> Tuple[LoopCloser, np.ndarray, np.ndarray]:
    world = _world(lookalike)
    truth, odom = _path()
    closer = _closer(place)
    for i, (t, o) in enumerate(zip(truth, odom)):
        closer.add(float(i), o, _scan(world, t).astype(np.float32))
    closer.finish()
    return closer, truth, closer.trajectory()


def _revisit_error(truth: np.ndarray, poses: np.ndarray) -> float:
    """Position error of the last pose (in wing A again) relative to the first (in wing A), m."""
    e = se2.between(poses[0], poses[-1]) - se2.between(truth[0], truth[-1])  # noqa: the path ends in wing A
    return float(np.hypot(e[0], e[1]))


def test_distinct_wings_the_place_search_closes_the_revisit() -> None:
    closer, truth, poses = _walk(lookalike=False)
    assert closer.place.counters["place_hits"] >= 2, closer.status()
    assert closer.counters["loops_accepted"] >= 2, closer.status()
    assert _revisit_error(truth, poses) < 0.3, (_revisit_error(truth, poses), closer.status())


def test_distinct_wings_without_the_place_search_stay_off() -> None:
    closer, truth, poses = _walk(lookalike=False, place=False)
    assert closer.counters["loops_accepted"] == 0, closer.status()
    assert _revisit_error(truth, poses) > 3.0


def test_lookalike_wings_are_not_closed() -> None:
    """No loop: at the revisit both wings are in the map and neither wins by the margin; on the
    first visit of wing B the copy of wing A wins, but 26 m after 40 m of travel is beyond the
    place search's drift bound (``place_drift``)."""
    closer, truth, poses = _walk(lookalike=True)
    assert closer.place.counters["place_passes"] > 0
    assert closer.graph.loop_count() == 0, closer.status()
    assert closer.rejected.get("place_drift", 0) >= 1, closer.status()
    assert _revisit_error(truth, poses) > 3.0


def test_a_pass_between_two_copies_has_no_hit() -> None:
    """The margin itself: the same scan against two identical submaps 26 m apart scores the same
    on both, so the pass has no hit; with one of them alone it has."""
    world = _world(lookalike=True)
    centre = np.array([4.0, 3.0, 0.0])
    sub = _scan(world, centre)
    sub = sub[np.isfinite(sub[:, 0])]
    query = _scan(world, np.array([5.0, 2.0, 0.4]))
    od = OdometrySettings()
    prm = loop_params(SlamSettings(enabled=True, loop_place_after=1.0, loop_place_submaps=10), od).loop_place
    poses = np.array([centre, centre + np.array([WING_DX, 0.0, 0.0])])
    for centres, hit in ((np.array([0, 1]), False), (np.array([0]), True)):
        search = PlaceSearch(prm)
        got = search.step(5, centres, lambda k: sub, lambda q: query, poses)
        assert (got is not None) == hit, (centres, got)
        if got is not None:  # the query's pose in the wing's frame
            assert np.allclose(got.pose, se2.between(centre, np.array([5.0, 2.0, 0.4])), atol=0.35)
