"""Cloud-to-scan against a literal re-statement of pointcloud_to_laserscan's per-point loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from algos.cloud_to_scan import CloudToScanParams, cloud_to_scan
from tests import product_params as pp


def reference(xyz: np.ndarray, p: CloudToScanParams) -> np.ndarray:
    """The C++ node's loop (ros-perception/pointcloud_to_laserscan, cloudCallback), point by point."""
    n = int(math.ceil((p.angle_max - p.angle_min) / p.angle_increment - 1e-9))
    ranges = [math.inf] * n
    for x, y, z in xyz.astype(np.float64):
        x -= p.origin[0]
        y -= p.origin[1]
        if math.isnan(x) or math.isnan(y) or math.isnan(z):
            continue
        if z > p.max_height or z < p.min_height:
            continue
        r = math.hypot(x, y)
        if r < p.range_min or r > p.range_max:
            continue
        a = math.atan2(y, x)
        if a < p.angle_min or a > p.angle_max:
            continue
        i = min(int((a - p.angle_min) / p.angle_increment), n - 1)  # C++: int of the quotient
        if r < ranges[i]:
            ranges[i] = r
    return np.array(ranges, dtype=np.float32)


P = pp.cloud(min_height=0.0, max_height=1.0, angle_increment=math.radians(1.0), range_min=0.2, range_max=20.0)


def test_height_band_nearest_per_bin_and_inf_for_empty() -> None:
    xyz = np.array(
        [
            [2.0, 0.0, 0.5],   # kept
            [1.5, 0.0, 0.5],   # nearer in the same bin: wins
            [1.0, 0.0, 1.5],   # above the band: ignored
            [0.8, 0.0, -0.2],  # below the band (floor): ignored
            [0.1, 0.0, 0.5],   # inside range_min
            [30.0, 0.0, 0.5],  # beyond range_max
            [np.nan, 1.0, 0.5],
            [0.0, 3.0, 0.2],   # +90°
        ],
        dtype=np.float32,
    )
    out = cloud_to_scan(xyz, P, time_offsets=np.arange(8, dtype=np.float32) * 0.01, reflectivity=np.arange(8) * 10)
    assert out.ranges.shape == (360,) and out.ranges.dtype == np.float32
    i0 = int((0.0 - P.angle_min) / P.angle_increment)
    i90 = int((math.pi / 2 - P.angle_min) / P.angle_increment)
    assert out.ranges[i0] == pytest.approx(1.5)
    assert out.ranges[i90] == pytest.approx(3.0)
    assert np.isinf(np.delete(out.ranges, [i0, i90])).all()
    # The bin carries the time offset and reflectivity of the point it kept.
    assert out.time_offsets[i0] == pytest.approx(0.01) and out.intensities[i0] == 10
    assert out.time_offsets[i90] == pytest.approx(0.07) and out.intensities[i90] == 70
    assert out.used == 3 and out.total == 8
    np.testing.assert_array_equal(out.ranges, reference(xyz, P))


def test_beam_count_is_ceil_and_angle_max_goes_to_last_bin() -> None:
    p = pp.cloud(min_height=-1, max_height=1, angle_min=-1.0, angle_max=1.0, angle_increment=0.3)
    assert p.beams == 7  # ceil(2.0 / 0.3)
    xyz = np.array([[math.cos(1.0), math.sin(1.0), 0.0], [math.cos(-1.0), math.sin(-1.0), 0.0]])
    out = cloud_to_scan(xyz, p)
    assert out.ranges[-1] == pytest.approx(1.0) and out.ranges[0] == pytest.approx(1.0)
    # Outside the angular window: dropped.
    out = cloud_to_scan(np.array([[-1.0, 0.0, 0.0]]), p)
    assert np.isinf(out.ranges).all() and out.used == 0


def test_origin_offset_measures_from_the_sensor() -> None:
    p = pp.cloud(min_height=0.0, max_height=1.0, origin=(0.5, 0.0))
    out = cloud_to_scan(np.array([[2.5, 0.0, 0.5]]), p)
    assert np.nanmin(out.ranges) == pytest.approx(2.0)


def test_empty_cloud() -> None:
    out = cloud_to_scan(np.zeros((0, 3), np.float32), P)
    assert np.isinf(out.ranges).all() and out.total == 0


@settings(max_examples=80, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        st.tuples(st.integers(0, 300), st.just(3)),
        elements=st.floats(-25, 25, width=32) | st.just(float("nan")),
    )
)
def test_matches_the_reference_loop(xyz: np.ndarray) -> None:
    np.testing.assert_array_equal(cloud_to_scan(xyz, P).ranges, reference(xyz, P))
