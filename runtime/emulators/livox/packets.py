"""Point and IMU packet generation of the Mid-360 twin from the pose source and the world.
"""

from __future__ import annotations

import math
from typing import Any, List, Tuple

import numpy as np

from drivers import livox as wire

from .geometry import (
    Caster3D,
    G,
    PACKET_PERIOD_NS,
    POINTS,
    POINT_STEP_NS,
    ScanPattern,
    TIME_INTERVAL,
    rpy_matrix,
)
from .state import EmulatorOptions

# -- packet generation --------------------------------------------------------------------------------


class PacketSource:
    """Builds the byte-exact packets for a span of simulated time (no sockets, no clock)."""

    def __init__(self, opt: EmulatorOptions, world: Any, pose: Any) -> None:
        self.opt = opt
        self.pose = pose
        self.caster = Caster3D.from_world(world, ceiling=opt.ceiling)
        self.rng = np.random.default_rng(opt.seed)
        self.r_bs = rpy_matrix(*opt.mount_rpy)
        self.t_bs = np.asarray(opt.mount_xyz, dtype=np.float64)
        self.patterns = {0: ScanPattern(False), 1: ScanPattern(True), 2: ScanPattern(True)}
        self.refl_by_seg = (60 + (np.arange(len(world.segments)) * 37) % 140).astype(np.uint8)
        self.point_seq = 0  # packets since power-on
        self.imu_seq = 0
        self.point_cnt = 0  # udp_cnt
        self.imu_cnt = 0

    # sensor clock --------------------------------------------------------------------------------
    def sensor_time(self, t: float) -> Tuple[int, int]:
        """(time_type, ns timestamp) of simulated time ``t``."""
        o = self.opt
        if o.ptp_after is not None and t >= o.ptp_after:
            return 1, int(round((o.ptp_epoch + t) * 1e9))
        return 0, int(round((o.boot_time + t) * 1e9))

    def reboot(self, t: float) -> None:
        """Power-on again at simulated time ``t``: counters and the free-running clock restart."""
        self.opt.boot_time = -t
        self.point_cnt = self.imu_cnt = 0

    # attitude ------------------------------------------------------------------------------------
    def _attitude(self, t: float) -> Tuple[float, float]:
        m = getattr(self.pose, "motion_at", None)
        if m is None:
            return 0.0, 0.0
        rpy = m(t)[2]
        return float(rpy[0]), float(rpy[1])

    def _poses(self, ts: np.ndarray) -> np.ndarray:
        f = getattr(self.pose, "poses_at", None)
        if f is not None:
            return np.asarray(f(ts), dtype=np.float64).reshape(-1, 3)
        return np.array([self.pose.pose_at(float(t)) for t in ts], dtype=np.float64).reshape(-1, 3)

    # points --------------------------------------------------------------------------------------
    def point_packets(self, t_first: float, count: int, data_type: int, pattern: int) -> List[bytes]:
        """``count`` consecutive point packets, the first one's first point at simulated ``t_first``."""
        if count <= 0:
            return []
        o = self.opt
        n_pts = count * POINTS
        n = self.point_seq * POINTS + np.arange(n_pts, dtype=np.int64)
        t_pts = t_first + np.arange(n_pts, dtype=np.float64) * (POINT_STEP_NS * 1e-9)
        theta, phi = self.patterns.get(pattern, self.patterns[0]).angles(n)
        d_s = ScanPattern.directions(theta, phi)
        poses = self._poses(t_pts)
        roll, pitch = self._attitude(t_first + count * PACKET_PERIOD_NS * 0.5e-9)
        r_rp = rpy_matrix(roll, pitch, 0.0)
        d_b = d_s @ (r_rp @ self.r_bs).T  # level-rotated, before yaw
        o_b = r_rp @ self.t_bs
        cy, sy = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        d_w = np.column_stack([cy * d_b[:, 0] - sy * d_b[:, 1], sy * d_b[:, 0] + cy * d_b[:, 1], d_b[:, 2]])
        org = np.column_stack(
            [
                poses[:, 0] + cy * o_b[0] - sy * o_b[1],
                poses[:, 1] + sy * o_b[0] + cy * o_b[1],
                np.full(n_pts, o.base_height + o_b[2]),
            ]
        )
        r, surf = self.caster.cast(org, d_w)
        if o.range_noise > 0:
            r = r + self.rng.normal(0.0, o.range_noise, n_pts)
        hit = np.isfinite(r) & (r >= o.min_range) & (r <= o.max_range)
        refl = np.where(surf >= 0, self.refl_by_seg[np.maximum(surf, 0)], np.where(surf == -2, 25, 70)).astype(np.uint8)
        refl[~hit] = 0
        rr = np.where(hit, r, 0.0)
        samples = np.zeros(n_pts, dtype=wire.POINT_DTYPES[data_type])
        if data_type == wire.DATA_SPHERICAL:
            samples["depth"] = np.round(rr * 1000.0).astype(np.uint32)
            samples["theta"] = np.where(hit, theta, 0)
            samples["phi"] = np.where(hit, phi, 0)
        else:
            scale = 1000.0 if data_type == wire.DATA_CARTESIAN_MM else 100.0
            xyz = np.round(d_s * (rr * scale)[:, None])
            if data_type == wire.DATA_CARTESIAN_CM:
                xyz = np.clip(xyz, -32768, 32767)
            samples["xyz"] = xyz
        samples["reflectivity"] = refl
        body = samples.tobytes()
        size = wire.SAMPLE_SIZE[data_type]
        out = []
        for i in range(count):
            ttype, ts = self.sensor_time(t_first + i * PACKET_PERIOD_NS * 1e-9)
            chunk = body[i * POINTS * size : (i + 1) * POINTS * size]
            head = wire.encode_header(
                length=wire.HEADER_SIZE + len(chunk),
                data_type=data_type,
                dot_num=POINTS,
                udp_cnt=self.point_cnt,
                timestamp=ts,
                time_interval=TIME_INTERVAL,
                time_type=ttype,
            )
            out.append(head + chunk)
            self.point_cnt = (self.point_cnt + 1) & 0xFFFF
        self.point_seq += count
        return out

    def expected_ranges(self, t_first: float, count: int, pattern: int = 0) -> Tuple[np.ndarray, np.ndarray]:
        """Noise-free ranges and sensor-frame directions the next ``count`` packets would carry
        (for tests: the ground truth a decoded cloud is compared with). Does not advance the state."""
        saved = (self.point_seq, self.point_cnt, self.opt.range_noise)
        self.opt.range_noise = 0.0
        try:
            pk = self.point_packets(t_first, count, wire.DATA_SPHERICAL, pattern)
        finally:
            self.point_seq, self.point_cnt, self.opt.range_noise = saved
        s = np.frombuffer(b"".join(p[wire.HEADER_SIZE :] for p in pk), dtype=wire.POINT_DTYPES[3])
        return s["depth"] * 0.001, ScanPattern.directions(s["theta"], s["phi"])

    # IMU -----------------------------------------------------------------------------------------
    def _motion(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        m = getattr(self.pose, "motion_at", None)
        if m is not None:
            f_b, w_b, _ = m(t)
            return np.asarray(f_b, dtype=np.float64), np.asarray(w_b, dtype=np.float64)
        h = 0.005
        p0 = np.asarray(self.pose.pose_at(t - h))
        p1 = np.asarray(self.pose.pose_at(t))
        p2 = np.asarray(self.pose.pose_at(t + h))
        yaw = p1[2]
        wz = math.remainder(p2[2] - p0[2], 2 * math.pi) / (2 * h)
        a_w = (p2[:2] - 2 * p1[:2] + p0[:2]) / (h * h)
        c, s = math.cos(yaw), math.sin(yaw)
        a_b = np.array([c * a_w[0] + s * a_w[1], -s * a_w[0] + c * a_w[1], G])
        return a_b, np.array([0.0, 0.0, wz])

    def imu_packet(self, t: float) -> bytes:
        f_b, w_b = self._motion(t)
        f_s = self.r_bs.T @ f_b / G
        w_s = self.r_bs.T @ w_b
        o = self.opt
        if o.gyro_noise > 0:
            w_s = w_s + self.rng.normal(0.0, o.gyro_noise, 3)
        if o.accel_noise > 0:
            f_s = f_s + self.rng.normal(0.0, o.accel_noise, 3)
        ttype, ts = self.sensor_time(t)
        pkt = wire.encode_imu(tuple(w_s), tuple(f_s), udp_cnt=self.imu_cnt, timestamp=ts, time_type=ttype)
        self.imu_cnt = (self.imu_cnt + 1) & 0xFFFF
        self.imu_seq += 1
        return pkt
