"""A host stall across a Mid-360 time-base change (PTP lock) must not bunch or step the IMU stamps.

What went wrong before drivers/livox/decoder.py seeded the new time base's mapping (``_carry_over``): each
time base has its own minimum-delay clock mapping, and the new one learnt its offset from its first
packets; when the host's loop was held while the sensor switched, those all arrived late in one burst,
so the new base's IMU samples were stamped at their (bunched) receive times, up to the stall late,
until a fresh packet pulled the offset down, and the samples that would then step back were dropped
(steps 0.035 ms .. 104.8 ms, 14 samples dropped). In the live test
tests/test_livox_device.py::test_time_type_change_is_reported_and_stamps_do_not_jump this showed as an
IMU stamp step >= 0.05 s under CPU load. The packets around the change are consecutive in udp_cnt, so
the new mapping now starts from the old one (the last old-base stamp plus the counter gap times the
packet period), which is never earlier than the truth.
"""

from __future__ import annotations

import struct
from typing import List, Tuple

import numpy as np
import pytest

from drivers.livox import LivoxDecoder
from runtime.messages import ImuSample
from tests.test_livox_codec import hand_packet, type1_body

HOST = 100.0  # host monotonic = sensor-relative time + HOST, plus the delivery delay
PTP_AT = 1.2  # sensor time of the switch from time since power-on to PTP
IMU_PERIOD = 0.005
POINT_PERIOD = 0.00048


def _sensor(t: float) -> Tuple[int, int]:
    """(time_type, ns) the sensor stamps its packet of time ``t`` with."""
    if t >= PTP_AT:
        return 1, int(round((1_765_000_000.0 + t) * 1e9))
    return 0, int(round((25.0 + t) * 1e9))


def _imu_stamps(stall: Tuple[float, float]) -> np.ndarray:
    """Both streams for 2 s; packets of sensor time within ``stall`` reach the decoder at its end."""
    imu_body = struct.pack("<6f", 0, 0, 0, 0, 0, 1)
    pts_body = type1_body([(1000 + k, -2000, 300, 10, 0) for k in range(96)])
    packets: List[Tuple[float, float, int, int]] = [(i * IMU_PERIOD, 0.0, 0, i) for i in range(400)]
    packets += [(i * POINT_PERIOD, 0.0, 1, i) for i in range(int(2.0 / POINT_PERIOD))]

    def recv(t: float) -> float:
        return stall[1] if stall[0] <= t < stall[1] else t + 0.0003

    dec = LivoxDecoder()
    out: List[object] = []
    for t, _, kind, i in sorted(packets, key=lambda p: (recv(p[0]), p[0])):
        ttype, ts = _sensor(t)
        if kind == 0:
            data = hand_packet(0, imu_body, udp_cnt=i & 0xFFFF, ts=ts, time_interval=0, time_type=ttype)
        else:
            data = hand_packet(1, pts_body, udp_cnt=i & 0xFFFF, ts=ts, time_type=ttype)
        out += dec.feed(data, recv(t) + HOST)
    return np.array([m.stamp for m in out if isinstance(m, ImuSample)])


def test_a_stall_away_from_the_change_keeps_imu_stamps_even() -> None:
    d = np.diff(_imu_stamps((0.5, 0.8)))
    assert np.all(d > 0.004) and np.all(d < 0.05), (d.min(), d.max())


def test_a_stall_across_the_time_base_change_keeps_imu_stamps_even() -> None:
    d = np.diff(_imu_stamps((1.0, 1.3)))
    assert np.all(d > 0.004) and np.all(d < 0.05), (d.min(), d.max())
