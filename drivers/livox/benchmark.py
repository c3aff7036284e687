"""Decode throughput of :class:`~drivers.livox.decoder.LivoxDecoder` (``scout bench``, the budget in BRIEF §1)."""

from __future__ import annotations

import time
from typing import Any, Dict, List

import numpy as np

from drivers.livox.decoder import LivoxDecoder
from drivers.livox.wire import (
    DATA_CARTESIAN_MM,
    DATA_SPHERICAL,
    LINE_RATE_PACKETS,
    POINT_DTYPES,
    POINTS_PER_PACKET,
    encode_imu,
    encode_packet,
)
from runtime.messages import PointCloud


def bench(packets: int = 20_000, data_type: int = DATA_CARTESIAN_MM, repeats: int = 5) -> Dict[str, float]:
    """Decode throughput of :class:`LivoxDecoder` on synthetic line-rate traffic, one core, no sockets.

    Packets are built once (96 points each, 480 µs apart, 1 in 50 points zero, IMU every ~10th packet
    as on the wire: 200 Hz vs 2083/s); the timed part is feeding all of them and the flush, the median of
    ``repeats`` runs. Returns packets/s, points/s and the multiple of the 200 k points/s line rate.
    """

    rng = np.random.default_rng(1)
    dt = POINT_DTYPES[data_type]
    step_ns = 480_000
    datagrams = []
    imu_cnt = 0
    for i in range(packets):
        s = np.zeros(POINTS_PER_PACKET, dtype=dt)
        if data_type == DATA_SPHERICAL:
            s["depth"] = rng.integers(100, 40000, POINTS_PER_PACKET)
            s["theta"] = rng.integers(3800, 9700, POINTS_PER_PACKET)
            s["phi"] = rng.integers(0, 36000, POINTS_PER_PACKET)
            s["depth"][::50] = 0
        else:
            lim = 30000 if data_type == DATA_CARTESIAN_MM else 3000
            s["xyz"] = rng.integers(-lim, lim, (POINTS_PER_PACKET, 3))
            s["xyz"][::50] = 0
        s["reflectivity"] = rng.integers(0, 255, POINTS_PER_PACKET)
        ts = 1_000_000_000 + i * step_ns
        datagrams.append(encode_packet(data_type, s, udp_cnt=i, timestamp=ts, time_interval=4750))
        if i % 10 == 0:
            datagrams.append(encode_imu((0.0, 0.0, 0.01), (0.0, 0.0, 1.0), udp_cnt=imu_cnt, timestamp=ts))
            imu_cnt += 1
    times = []
    npoints = 0
    for _ in range(repeats):
        dec = LivoxDecoder("bench")
        t = time.perf_counter()
        recv = 100.0
        out: List[Any] = []
        for d in datagrams:
            recv += 0.00044
            out += dec.feed(d, recv)
        out += dec.flush()
        times.append(time.perf_counter() - t)
        npoints = sum(m.xyz.shape[0] for m in out if isinstance(m, PointCloud))
    med = sorted(times)[len(times) // 2]
    pps = packets / med
    return {
        "packets": packets,
        "data_type": data_type,
        "seconds_median": round(med, 5),
        "point_packets_per_s": round(pps),
        "points_per_s": round(packets * POINTS_PER_PACKET / med),
        "points_published": npoints,
        "line_rate_multiple": round(pps / LINE_RATE_PACKETS, 1),
    }
