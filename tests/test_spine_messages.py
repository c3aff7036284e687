"""Every message type round-trips bit-exactly through the recording codec."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from runtime import wire
from runtime.messages import (
    ALL_MESSAGES,
    DeviceStatus,
    DriveCommand,
    ImuSample,
    LaserScan,
    MappingEvent,
    ObstacleCluster,
    ObstacleState,
    Odometry,
    PointCloud,
    RawInput,
    RegisteredScan,
)


def _scan(rng, ranges):
    return LaserScan(stamp=2.0, recv=2.01, device="lidar", angle_min=-2.35, angle_increment=np.deg2rad(0.25),
                     range_min=0.1, range_max=100.0, ranges=ranges, intensities=rng.uniform(0, 255, 1440).astype(np.float32),
                     time_offsets=np.linspace(0, 0.075, 1440, dtype=np.float32), scan_time=0.1, origin=(0.1, 0.0))


def _samples():
    rng = np.random.default_rng(1)
    ranges = rng.uniform(0.1, 30, 1440).astype(np.float32)
    ranges[::7] = np.inf
    ranges[3] = -0.0
    weird = np.array([np.nan], dtype=np.float32).view(np.uint32) | np.uint32(0x12345)
    ranges[5] = weird.view(np.float32)[0]  # a NaN with a payload: must survive bit-exactly
    return [
        ImuSample(stamp=1.5, recv=1.501, device="imu", accel=(0.1, -0.2, 9.81), gyro=(0.0, 1e-3, -3.0),
                  device_rpy=(0.1, 0.2, -3.1), temperature=37.5),
        LaserScan(stamp=2.0, recv=2.01, device="lidar", angle_min=-2.35, angle_increment=np.deg2rad(0.25),
                  range_min=0.1, range_max=100.0, ranges=ranges, intensities=rng.uniform(0, 255, 1440).astype(np.float32),
                  time_offsets=np.linspace(0, 0.075, 1440, dtype=np.float32), scan_time=0.1, origin=(0.1, 0.0)),
        PointCloud(stamp=3.0, recv=3.1, device="mid360", xyz=rng.normal(size=(960, 3)).astype(np.float32),
                   reflectivity=rng.integers(0, 255, 960).astype(np.uint8), tag=np.zeros(960, np.uint8),
                   time_offsets=np.linspace(0, 0.1, 960, dtype=np.float32)),
        Odometry(stamp=4.0, recv=4.0, position=(1.0, 2.0, 0.0), orientation=(0, 0, math.sin(0.3), math.cos(0.3)),
                 covariance=np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-5]), degenerate=("x",), keyframe=True),
        RegisteredScan(stamp=2.0, recv=2.01, scan=_scan(rng, ranges), pose=(1.0, -2.0, 0.3), twist=(0.5, 0.0, -0.1),
                       covariance=np.diag([1e-4, 2e-4, 1e-5]), degenerate=("x",), keyframe=True, matched=False),
        ObstacleState(stamp=5.0, recv=5.0, level="MODERATE", nearest=1.2,
                      clusters=(ObstacleCluster(1.0, 0.5, 12, 0.2, 0.1, 1.2),), source="lidar"),
        DriveCommand(stamp=6.0, recv=6.0, action="forward", speed=150, reason="CLEAR"),
        MappingEvent(stamp=7.0, recv=7.0, event="saved", state="idle", session="2026-12-12T10-03-22", path="/x"),
        DeviceStatus(stamp=8.0, recv=8.0, device="imu", device_type="wt61c", state="connected", rate_hz=100.0,
                     last_seen_age=0.01, counters={"checksum": 2}),
        RawInput(recv=9.0, device="lidar", data=b"\x00\xff" * 603, source="192.168.198.2:2368"),
    ]


def test_catalogue_covers_every_type():
    assert {type(m) for m in _samples()} == set(ALL_MESSAGES)


def _assert_same(msg, back):
    assert type(back) is type(msg)
    for name in msg.__struct_fields__:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert a.tobytes() == b.tobytes()
        elif isinstance(a, float) and math.isnan(a):
            assert math.isnan(b)
        elif isinstance(a, msgspec.Struct):  # a nested message (RegisteredScan's scan)
            _assert_same(a, b)
        else:
            assert a == b, name


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_round_trip_bit_exact(msg):
    _assert_same(msg, wire.decode(wire.encode(msg)))


def test_to_builtins_makes_json_safe_values():
    import json

    scan = _samples()[1]
    data = wire.to_builtins(scan)
    assert data["ranges"][0] is None or isinstance(data["ranges"][0], float)
    assert data["ranges"][7] is None  # +inf -> null
    json.dumps(data, allow_nan=False)


def test_hot_types_are_frozen():
    imu = _samples()[0]
    with pytest.raises(AttributeError):
        imu.stamp = 3.0  # type: ignore[misc]
