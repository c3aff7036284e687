"""Geometry of the Mid-360 twin: wire constants, the ray caster of the extruded world, the scan pattern.

The method is described in :mod:`runtime.emulators.livox`.
"""

from __future__ import annotations

import logging
import math
from typing import Any, List, Optional, Tuple

import numpy as np

from drivers import livox as wire


log = logging.getLogger("scout.emulator.livox")

G = wire.STANDARD_GRAVITY
POINTS = wire.POINTS_PER_PACKET
PACKET_PERIOD_NS = 480_000  # 96 points at 5 µs
POINT_STEP_NS = 5_000
TIME_INTERVAL = 4750  # 0.1 µs units: 95 gaps of 5 µs
IMU_PERIOD_NS = 5_000_000  # 200 Hz
FOV_MIN_DEG = -7.0
FOV_MAX_DEG = 52.0
LINES = 4
STEPS_PER_REV = 5000  # 200 000 points/s / 4 lines / 10 rev/s
# -- geometry -----------------------------------------------------------------------------------------


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return wire.rpy_matrix(roll, pitch, yaw)


class Caster3D:
    """Ray casting in the extruded world (see the module docstring for the method)."""

    def __init__(
        self,
        segments: np.ndarray,
        heights: np.ndarray,
        ceiling: Optional[float] = None,
        floor: float = 0.0,
        az_bins: int = 2880,
        relut_distance: float = 0.05,
    ) -> None:
        seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
        h = np.asarray(heights, dtype=np.float64).reshape(-1)
        self.ceiling = float(h.max()) if ceiling is None else float(ceiling)
        self.floor = float(floor)
        h = np.minimum(h, self.ceiling)
        self.az_bins = int(az_bins)
        self.relut_distance = relut_distance
        self.groups: List[Tuple[float, np.ndarray, np.ndarray]] = []  # (height, segments, global ids)
        for hv in np.unique(np.round(h, 3)):
            ids = np.flatnonzero(np.isclose(np.round(h, 3), hv))
            self.groups.append((float(hv), seg[ids], ids))
        self._lut_origin: Optional[np.ndarray] = None
        self._lut_seg: Optional[np.ndarray] = None  # (G, B) local segment index, -1 = none
        self._lut_edge: np.ndarray = np.zeros((0, 0), dtype=bool)  # (G, B) the segment changes here
        self.lut_builds = 0

    @classmethod
    def from_world(cls, world: Any, ceiling: Optional[float] = None, **kw: Any) -> "Caster3D":
        return cls(world.segments, world.heights, ceiling=ceiling, **kw)

    def _build_lut(self, ox: float, oy: float) -> None:
        b = self.az_bins
        ang = (np.arange(b) + 0.5) * (2 * math.pi / b)
        c = np.cos(ang)[:, None]
        s = np.sin(ang)[:, None]
        segs = np.full((len(self.groups), b), -1, dtype=np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            for g, (_h, sg, _ids) in enumerate(self.groups):
                ax = sg[:, 0] - ox
                ay = sg[:, 1] - oy
                ex = sg[:, 2] - sg[:, 0]
                ey = sg[:, 3] - sg[:, 1]
                denom = c * ey - s * ex
                t = (ax * ey - ay * ex) / denom
                u = (ax * s - ay * c) / denom
                t[(u < 0.0) | (u > 1.0) | ~(t > 1e-9)] = np.inf
                k = np.argmin(t, axis=1)
                d = t[np.arange(b), k]
                segs[g] = np.where(np.isfinite(d), k, -1)
        self._lut_seg = segs
        self._lut_edge = (np.roll(segs, 1, axis=1) != segs) | (np.roll(segs, -1, axis=1) != segs)
        self._lut_origin = np.array([ox, oy])
        self.lut_builds += 1

    @staticmethod
    def _exact(
        sg: np.ndarray, k: np.ndarray, o: np.ndarray, cx: np.ndarray, cy: np.ndarray
    ) -> Tuple[np.ndarray, np.ndarray]:
        """Horizontal distance along (cx, cy) from ``o`` to segment ``sg[k]`` (inf: none or a miss)."""
        has = k >= 0
        kk = np.where(has, k, 0)
        s = sg[kk]
        ax = s[:, 0] - o[:, 0]
        ay = s[:, 1] - o[:, 1]
        ex = s[:, 2] - s[:, 0]
        ey = s[:, 3] - s[:, 1]
        denom = cx * ey - cy * ex
        t = (ax * ey - ay * ex) / denom
        u = (ax * cy - ay * cx) / denom
        hit = has & (u >= 0.0) & (u <= 1.0) & (t > 1e-9)
        return np.where(hit, t, np.inf), kk

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Ranges (m, +inf = nothing) along unit ``dirs`` (N, 3) from ``origins`` (N, 3), and the
        surface hit: -1 none, -2 floor, -3 ceiling, else the world segment index."""
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        n = d.shape[0]
        centre = o[:, :2].mean(axis=0) if n else np.zeros(2)
        if self._lut_origin is None or np.hypot(*(centre - self._lut_origin)) > self.relut_distance:
            self._build_lut(float(centre[0]), float(centre[1]))
        assert self._lut_seg is not None
        hn = np.hypot(d[:, 0], d[:, 1])
        hn = np.maximum(hn, 1e-12)
        cx = d[:, 0] / hn
        cy = d[:, 1] / hn
        slope = d[:, 2] / hn  # dz per horizontal metre
        oz = o[:, 2]
        best = np.full(n, np.inf)
        surf = np.full(n, -1, dtype=np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(slope < 0, (oz - self.floor) / -slope, np.inf)
            t_ceil = np.where(slope > 0, (self.ceiling - oz) / slope, np.inf)
            az = np.arctan2(cy, cx) % (2 * math.pi)
            bins = np.minimum((az * (self.az_bins / (2 * math.pi))).astype(np.int64), self.az_bins - 1)
            for g, (h, sg, ids) in enumerate(self.groups):
                k = self._lut_seg[g, bins]
                t, kk = self._exact(sg, k, o, cx, cy)
                # A bin's segment can miss a ray near its end (the table holds the bin centre's
                # nearest): where the table changes segment at this bin, try the neighbours' too.
                retry = np.flatnonzero(~np.isfinite(t) & self._lut_edge[g, bins])
                if retry.size:
                    for off in (-1, 1):
                        k2 = self._lut_seg[g, (bins[retry] + off) % self.az_bins]
                        t2, kk2 = self._exact(sg, k2, o[retry], cx[retry], cy[retry])
                        better = t2 < t[retry]
                        t[retry] = np.where(better, t2, t[retry])
                        kk[retry] = np.where(better, kk2, kk[retry])
                z = oz + t * slope
                ok = (z >= self.floor) & (z <= h) & (t < best)
                best = np.where(ok, t, best)
                surf = np.where(ok, ids[kk], surf)
            fl = t_floor < best
            best = np.where(fl, t_floor, best)
            surf = np.where(fl, -2, surf)
            ce = t_ceil < best
            best = np.where(ce, t_ceil, best)
            surf = np.where(ce, -3, surf)
        ranges = best * np.sqrt(1.0 + slope * slope)
        return ranges, surf


class ScanPattern:
    """Sensor-frame beam directions of point number ``n`` (a running count since power-on).

    Four lines fire together (``n mod 4`` is the line, as livox_ros_driver2's Mid-360 line number);
    the head turns one revolution per 5000 steps (10 Hz). Each line zig-zags through its quarter of the
    −7°..52° elevation range; with ``repetitive = False`` the zig-zag rate is incommensurate with the
    revolution (non-repetitive), otherwise it divides it exactly (the same points every revolution).
    Angles are produced in the protocol's 0.01° units so type-3 packets are exact.
    """

    def __init__(self, repetitive: bool = False) -> None:
        self.repetitive = repetitive
        self.omega = 1.0 / 40.0 if repetitive else 0.0270509831  # zig-zags per step ((√5 − 1) / 2 / 22.85)
        self.precession = 0.0 if repetitive else 0.6180339887e-5  # extra turn per step

    def angles(self, n: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(theta zenith, phi azimuth) in 0.01° (uint16) for point numbers ``n`` (int64)."""
        k = n // LINES
        line = n % LINES
        # repetitive: a function of the step within the revolution only (exact, integer), so every
        # revolution repeats bit for bit
        kf = (k % STEPS_PER_REV if self.repetitive else k).astype(np.float64)
        phase = np.mod(kf * self.omega + line * 0.25, 1.0)
        tri = np.abs(2.0 * phase - 1.0)  # 1 -> 0 -> 1 triangle: even coverage of the band
        band = (FOV_MAX_DEG - FOV_MIN_DEG) / LINES
        elev = FOV_MIN_DEG + band * (line + tri)
        az = np.mod(kf * (1.0 / STEPS_PER_REV + self.precession), 1.0) * 360.0
        theta = np.round((90.0 - elev) * 100.0).astype(np.uint16)
        phi = (np.round(az * 100.0).astype(np.int64) % 36000).astype(np.uint16)
        return theta, phi

    @staticmethod
    def directions(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Unit vectors (N, 3) of the Livox spherical convention (x = sinθ cosφ, y = sinθ sinφ, z = cosθ)."""
        th = theta.astype(np.float64) * (math.pi / 18000.0)
        ph = phi.astype(np.float64) * (math.pi / 18000.0)
        st = np.sin(th)
        return np.column_stack([st * np.cos(ph), st * np.sin(ph), np.cos(th)])
