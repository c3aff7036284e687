"""The 2D pipeline shared by the live odometry task and ``scout replay``: scan (+ odometry, + IMU) ->
deskew -> PL-ICP against the keyframe map -> pose and deskewed scan, as one :class:`RegisteredScan`.

Why one class for both: the replay must measure exactly what runs on the robot, so the task and the
replay feed the same :class:`Pipeline2D`; only where the scans come from differs (bus vs log file).

Extension point for mapping: ``pipeline.on_registered.append(fn)`` registers ``fn(reg)``, called after
every scan with its :class:`runtime.messages.RegisteredScan` (the deskewed scan on its fixed angular
grid, all beams at the scan's stamp, with the pose in the odom frame, twist, covariance and keyframe
flag). The live odometry task publishes that same message (:meth:`Pipeline2D.last_registered`) on
``[odometry] publish_topic``, so an occupancy-grid builder gets identical input offline and live.
Hook time is measured as its own stage.

Per-stage timings (``prepare``: ranges to points, ``deskew``, ``match``: odometry step, ``hooks``)
are kept in fixed-size windows for status and session.json.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from algos import se2
from algos.deskew import deskew, deskew_constant_velocity, gyro_covers, yaw_from_gyro
from algos.icp import IcpParams
from algos.odometry import LaserOdometry, OdometryEstimate
from algos.odometry_params import OdometryParams
from runtime.messages import LaserScan, RegisteredScan
from runtime.settings.convert import to_params
from runtime.settings.deskew import DeskewSettings
from runtime.settings.odometry import OdometrySettings
from runtime.stats import Window

def icp_params(s: OdometrySettings) -> IcpParams:
    """The matcher parameters of an ``[odometry]`` section (``[odometry.icp]``)."""
    return to_params(s.icp, IcpParams)


def odometry_params(s: OdometrySettings) -> OdometryParams:
    """The odometry parameters of an ``[odometry]`` section."""
    return to_params(s, OdometryParams)


@dataclass
class PoseEstimate:
    """What the pipeline knows after one scan (odom frame; ``pose`` = (x, y, yaw) of base_link)."""

    stamp: float
    pose: np.ndarray
    twist: np.ndarray
    covariance: np.ndarray
    keyframe: bool
    matched: bool
    degenerate: Tuple[str, ...]
    prior: str
    deskew: str
    iterations: int
    reason: str = ""


def scan_to_points(scan: LaserScan, min_range: float, max_range: float) -> np.ndarray:
    """Ordered points ``(N, 2)`` of a scan in its frame (base_link), NaN rows for beams without a
    usable return (no return, or outside the scan's and the configured range limits)."""
    r = np.asarray(scan.ranges, dtype=np.float64)
    lo = max(min_range, float(scan.range_min))
    hi = min(max_range, float(scan.range_max)) if scan.range_max > 0 else max_range
    ok = np.isfinite(r) & (r >= lo) & (r <= hi)
    rr = np.where(ok, r, np.nan)
    a = scan.angles()
    ox, oy = scan.origin
    return np.stack([ox + rr * np.cos(a), oy + rr * np.sin(a)], axis=1)


def rebin_scan(scan: LaserScan, points: np.ndarray) -> LaserScan:
    """A LaserScan on ``scan``'s grid holding ``points`` (deskewed, scan frame): each point goes to the
    beam whose angle (from the scan origin) is nearest; a beam hit twice keeps the nearer point.
    A beam hit by none is NaN (nothing measured there) when its own return became a point that moved
    away, and otherwise keeps its input value: NaN stays NaN, +inf (no return within range) stays
    +inf, and (``points`` row-aligned with the beams) a reading the deskew did not use, outside its
    range limits, stays as read. So an unmeasured beam, or one whose return moved to a neighbour,
    never turns into a no-return the mapper would clear free space along (REP-117, issue 14). All
    beams then share the scan's stamp (time offsets 0)."""
    n = scan.ranges.shape[0]
    src = np.asarray(scan.ranges, dtype=np.float32)
    out = np.where(np.isfinite(src), np.float32(np.nan), src)
    if points.shape[0] == n:
        unused = np.isfinite(src) & ~np.isfinite(points[:, 0])
        out[unused] = src[unused]
    fin = np.isfinite(points[:, 0])
    if np.any(fin):
        ox, oy = scan.origin
        p = points[fin]
        dx = p[:, 0] - ox
        dy = p[:, 1] - oy
        r = np.hypot(dx, dy)
        a = np.arctan2(dy, dx)
        inc = scan.angle_increment if scan.angle_increment != 0 else 1.0
        half = 0.5 * (n - 1) * inc
        rel = se2.wrap(a - (scan.angle_min + half))  # relative to the grid's centre, in [-pi, pi)
        k = np.rint((rel + half) / inc).astype(np.int64)
        good = (k >= 0) & (k < n)
        k = k[good]
        r = r[good].astype(np.float32)
        order = np.argsort(-r, kind="stable")  # farthest first, so the nearest write wins
        out[k[order]] = r[order]
    inten = scan.intensities if scan.intensities.shape[0] == n else np.zeros(n, dtype=np.float32)
    return LaserScan(
        stamp=scan.stamp,
        recv=scan.recv,
        device=scan.device,
        frame_id=scan.frame_id,
        angle_min=scan.angle_min,
        angle_increment=scan.angle_increment,
        range_min=scan.range_min,
        range_max=scan.range_max,
        ranges=out,
        intensities=inten,
        time_offsets=np.zeros(n, dtype=np.float32),
        scan_time=scan.scan_time,
        origin=scan.origin,
    )


class GyroBuffer:
    """Recent yaw rates (rad/s, base_link z) with their stamps, for deskew and the rotation prior."""

    def __init__(self, horizon: float = 2.0) -> None:
        self.horizon = horizon
        self._t: Deque[float] = deque()
        self._w: Deque[float] = deque()
        #: the arrays of the samples as they stand (a scan asks three times between two samples)
        self._arrays: Optional[Tuple[np.ndarray, np.ndarray]] = None

    def add(self, stamp: float, wz: float) -> None:
        if self._t and stamp <= self._t[-1]:
            return
        self._arrays = None
        self._t.append(stamp)
        self._w.append(wz)
        cut = stamp - self.horizon
        while len(self._t) > 2 and self._t[1] < cut:
            self._t.popleft()
            self._w.popleft()

    def __len__(self) -> int:
        return len(self._t)

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """(stamps, rates) as arrays; the same (read-only) pair until the next :meth:`add`."""
        if self._arrays is None:
            t = np.fromiter(self._t, np.float64, len(self._t))
            w = np.fromiter(self._w, np.float64, len(self._w))
            t.flags.writeable = False
            w.flags.writeable = False
            self._arrays = (t, w)
        return self._arrays


class Pipeline2D:
    """Deskew + odometry for a stream of scans in time order (see the module doc)."""

    STAGES = ("prepare", "deskew", "match", "hooks")

    def __init__(self, odometry: OdometrySettings, deskew_cfg: Optional[DeskewSettings] = None) -> None:
        self.settings = odometry
        self.deskew_cfg = deskew_cfg if deskew_cfg is not None else DeskewSettings()
        self.odometry = LaserOdometry(odometry_params(odometry))
        self.gyro = GyroBuffer(self.deskew_cfg.imu_buffer)
        self.on_registered: List[Callable[[RegisteredScan], None]] = []
        self.timings: Dict[str, Window] = {k: Window(4096) for k in self.STAGES}
        self.totals: Dict[str, float] = {k: 0.0 for k in self.STAGES}
        self.counters: Dict[str, int] = {"scans": 0, "out_of_order": 0, "empty": 0, "deskew_imu": 0, "deskew_cv": 0}
        #: the largest step back in time seen (s; 0 while the stamps only grew)
        self.max_reversal_s = 0.0
        self.last: Optional[PoseEstimate] = None
        self._last_stamp: Optional[float] = None
        #: motion clock (see :meth:`_motion_time`): newest stamp seen, the previous scan's motion time, and
        #: recent forward intervals (the nominal scan period a reversed scan is given)
        self._high: Optional[float] = None
        self._t_prev: Optional[float] = None
        self._periods: Deque[float] = deque(maxlen=15)
        self._prev_t_real: Optional[float] = None
        self._desk_src: Optional[Tuple[LaserScan, np.ndarray, str]] = None
        self._desk: Optional[LaserScan] = None
        self._reg: Optional[RegisteredScan] = None
        #: (match time, pose) of recent scans, for the deskew velocity (see :meth:`deskew_velocity`)
        self._hist: Deque[Tuple[float, np.ndarray]] = deque()

    # -- inputs ------------------------------------------------------------------------------------
    def add_imu(self, stamp: float, gyro_z: float) -> None:
        """A bias-corrected yaw rate sample (rad/s about base_link z) at ``stamp``."""
        self.gyro.add(stamp, gyro_z)

    def _time(self, stage: str, t0: float) -> float:
        t1 = time.perf_counter()
        dt = t1 - t0
        self.timings[stage].add(dt)
        self.totals[stage] += dt
        return t1

    def _motion_time(self, stamp: float) -> float:
        """The scan's time on the motion clock: its stamp while stamps grow; else (a reversal,
        counted in ``out_of_order``) the previous time plus the nominal scan period.

        Why not drop such a scan (as before issue 16): a log with hundreds of reversals lost 12 %
        of its scans, and every relation that referenced them. File order is the order the robot
        lived, so scans are processed in it; but the motion model (twist, constant-velocity guess)
        needs intervals that are positive and about one period. The clock advances by ``stamp -
        newest stamp so far`` when the stamp is new, else by the median recent period: one scan
        stamped out of place then costs one period, and a clock that jumped back continues at
        one period per scan until its stamps pass the newest one again. While stamps only grow
        the motion clock is the stamp itself (bit-identical to the previous behaviour)."""
        hi = self._high
        if hi is None:
            self._high = stamp
            return stamp
        if stamp > hi:
            self._periods.append(stamp - hi)
            self._high = stamp
            if self._t_prev == self._last_stamp:
                return stamp  # no reversal so far (or caught up): the stamp itself
            assert self._t_prev is not None
            return self._t_prev + (stamp - hi)
        self.counters["out_of_order"] += 1
        self.max_reversal_s = max(self.max_reversal_s, hi - stamp)
        period = float(np.median(self._periods)) if self._periods else 0.1
        assert self._t_prev is not None
        return self._t_prev + period

    def process(self, scan: LaserScan, odom_pose: Optional[Sequence[float]] = None) -> Optional[PoseEstimate]:
        """One scan (in base_link); ``odom_pose`` is the wheel odometry pose at the scan's stamp when
        the input has one. Every scan gets an estimate, stamped with its own stamp, in the order it
        arrives, also when its stamp is not after the previous one (see :meth:`_motion_time`).

        Reference time: a scan whose beams carry time offsets is deskewed to, and matched at, the
        middle of its beam times, not its stamp (the first beam). Why: deskew's translation comes
        from the last estimated velocity, and an error in it moves every beam by velocity error ×
        time from the reference. With the first beam as reference the whole scan shifts by about
        half a scan period's worth of that error, the match absorbs the shift, the next velocity
        estimate (a difference of two such poses) carries it back with the opposite sign, and the
        loop oscillates and grows scan after scan (seen as a sideways slide of the handheld demo).
        Around the middle the same error only shears the scan by ± a quarter of it, which the
        match does not turn into a pose change. The estimate is then moved back to the stamp with
        the motion over that half scan (gyro yaw when it covers it, else the twist), and the
        published deskewed points are expressed at the stamp too, so pose and points still agree."""
        t0 = time.perf_counter()
        t_clock = self._motion_time(scan.stamp)
        s = self.settings
        pts = scan_to_points(scan, s.min_range, s.max_range)
        t0 = self._time("prepare", t0)
        mid = self._mid_offset(scan, pts.shape[0])
        pts, how = self._deskew(scan, pts, mid)
        t0 = self._time("deskew", t0)
        t_real = scan.stamp + mid
        t_match = t_clock + mid
        prior = s.prior
        use_odom = odom_pose if prior in ("auto", "odometry") else None
        rot = self._imu_rotation(t_real) if prior in ("auto", "imu") and use_odom is None else None
        if not np.any(np.isfinite(pts[:, 0])):
            self.counters["empty"] += 1
        est = self.odometry.update(t_match, pts, odom_pose=use_odom, prior_rotation=rot)
        self._remember(t_match, est.pose)
        back = None
        if mid != 0.0:
            back = self._half_motion(scan.stamp, t_real, est.twist)
            est.pose = se2.compose(est.pose, se2.inverse(back))
            pts = se2.transform_points(back, pts)
        est.stamp = scan.stamp
        t0 = self._time("match", t0)
        self.counters["scans"] += 1
        self._last_stamp = scan.stamp
        self._prev_t_real = t_real
        self._t_prev = t_clock
        pe = self._estimate(est, how)
        self.last = pe
        self._desk_src = (scan, pts, how)
        self._desk = None
        self._reg = None
        if self.on_registered:
            reg = self.last_registered()
            assert reg is not None
            for fn in self.on_registered:
                fn(reg)
            self._time("hooks", t0)
        return pe

    def _remember(self, t: float, pose: np.ndarray) -> None:
        h = self._hist
        if h and t - h[-1][0] > self.settings.max_scan_gap:
            h.clear()  # motion across a gap is unknown
        h.append((t, np.array(pose, dtype=np.float64)))
        keep = self.deskew_cfg.velocity_window
        while len(h) > 2 and h[1][0] <= t - keep:
            h.popleft()

    def deskew_velocity(self) -> Tuple[float, float]:
        """Body-frame linear velocity for deskew's translation: the constant twist that carries the
        pose of about ``[deskew] velocity_window`` s ago to the latest one (the SE(2) log, so a turn
        in between is accounted for), else the last interval's twist.

        Why not the last interval alone: that velocity is the difference of two matched poses, so
        any error of the last match, divided by one scan period, goes straight into the next scan's
        deskew, shifts its points and thereby its match: along a corridor, where the scan hardly
        constrains the axis, the loop ran away. Over ``velocity_window`` the same error is divided
        by a five times longer interval."""
        h = self._hist
        if self.deskew_cfg.velocity_window > 0 and len(h) >= 2:
            t0, p0 = h[0]
            t1, p1 = h[-1]
            if t1 - t0 > 1e-6:
                tw = se2.log(se2.between(p0, p1)) / (t1 - t0)
                return float(tw[0]), float(tw[1])
        tw = self.odometry.twist
        return float(tw[0]), float(tw[1])

    @staticmethod
    def _mid_offset(scan: LaserScan, n: int) -> float:
        """Middle of the beams' time offsets (s after the stamp); 0 when the scan has none."""
        dt = np.asarray(scan.time_offsets, dtype=np.float64)
        if dt.shape[0] != n or dt.shape[0] == 0:
            return 0.0
        lo = float(np.min(dt))
        hi = float(np.max(dt))
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
            return 0.0
        return 0.5 * (lo + hi)

    def _half_motion(self, stamp: float, t_match: float, twist: np.ndarray) -> np.ndarray:
        """The body's motion from ``stamp`` to ``t_match`` (pose of the later frame in the earlier
        one): the twist's translation, the gyro's yaw when its samples cover the interval."""
        h = t_match - stamp
        m = se2.exp(np.asarray(twist, dtype=np.float64) * h)
        if len(self.gyro) >= 2:
            t, w = self.gyro.arrays()
            if gyro_covers(t, stamp, t_match, self.deskew_cfg.max_imu_gap):
                yaw = float(yaw_from_gyro(t, w, np.array([t_match]), stamp)[0])
                m = se2.exp(np.array([float(twist[0]) * h, float(twist[1]) * h, yaw]))
        return m

    def last_deskewed(self) -> Optional[LaserScan]:
        """The last processed scan as the mapper gets it: re-binned onto its grid when it was
        corrected (see :func:`rebin_scan` for beams without a point), else unchanged."""
        if self._desk is None and self._desk_src is not None:
            scan, pts, how = self._desk_src
            self._desk = rebin_scan(scan, pts) if how != "none" else scan
        return self._desk

    def last_registered(self) -> Optional[RegisteredScan]:
        """The last processed scan with its estimate, as one message (built once per scan, on first
        use: the hooks and the odometry task's publication share it)."""
        if self._reg is None and self.last is not None:
            desk = self.last_deskewed()
            assert desk is not None
            self._reg = self.registered_message(self.last, desk)
        return self._reg

    # -- pieces ------------------------------------------------------------------------------------
    def _deskew(self, scan: LaserScan, pts: np.ndarray, mid: float = 0.0) -> Tuple[np.ndarray, str]:
        """Beams moved to the body frame at ``scan.stamp + mid``."""
        cfg = self.deskew_cfg
        if not cfg.enabled or cfg.mode == "off":
            return pts, "none"
        dt = np.asarray(scan.time_offsets, dtype=np.float64)
        if dt.shape[0] != pts.shape[0] or not np.any(dt):
            return pts, "none"
        rel = dt - mid
        twist = self.odometry.twist
        if cfg.mode in ("auto", "imu") and len(self.gyro) >= 2:
            t, w = self.gyro.arrays()
            lo = scan.stamp + float(dt.min())
            hi = scan.stamp + float(dt.max())
            if gyro_covers(t, lo, hi, cfg.max_imu_gap):
                yaw = yaw_from_gyro(t, w, scan.stamp + dt, scan.stamp + mid)
                vel = self.deskew_velocity() if cfg.use_translation else (0.0, 0.0)
                self.counters["deskew_imu"] += 1
                return deskew(pts, rel, yaw, vel), "imu"
        if cfg.mode == "imu":
            return pts, "none"
        if self.odometry.stamp is None:
            return pts, "none"
        vx, vy = self.deskew_velocity() if cfg.use_translation else (0.0, 0.0)
        tw = np.array([vx, vy, twist[2]])
        if abs(tw[2]) < cfg.min_rate and math.hypot(tw[0], tw[1]) < cfg.min_rate:
            return pts, "none"
        self.counters["deskew_cv"] += 1
        return deskew_constant_velocity(pts, rel, tw), "constant_velocity"

    def _imu_rotation(self, stamp: float) -> Optional[float]:
        """Yaw change since the previous scan from the gyro, when its samples cover the interval."""
        prev = self._prev_t_real  # the gyro's clock is the stamps' (not the motion clock)
        if prev is None or len(self.gyro) < 2:
            return None
        t, w = self.gyro.arrays()
        if not gyro_covers(t, prev, stamp, self.deskew_cfg.max_imu_gap):
            return None
        return float(yaw_from_gyro(t, w, np.array([stamp]), prev)[0])

    def _estimate(self, est: OdometryEstimate, how: str) -> PoseEstimate:
        return PoseEstimate(
            stamp=est.stamp,
            pose=est.pose,
            twist=est.twist,
            covariance=est.covariance,
            keyframe=est.keyframe,
            matched=est.matched,
            degenerate=est.degenerate,
            prior=est.prior,
            deskew=how,
            iterations=est.iterations,
            reason=est.reason,
        )

    # -- outputs -----------------------------------------------------------------------------------
    @staticmethod
    def registered_message(pe: PoseEstimate, desk: LaserScan, frame_id: str = "odom") -> RegisteredScan:
        """The :class:`RegisteredScan` of an estimate and its deskewed scan (the scan's stamp/recv)."""
        return RegisteredScan(
            stamp=desk.stamp,
            recv=desk.recv,
            scan=desk,
            frame_id=frame_id,
            pose=(float(pe.pose[0]), float(pe.pose[1]), float(pe.pose[2])),
            twist=(float(pe.twist[0]), float(pe.twist[1]), float(pe.twist[2])),
            covariance=np.array(pe.covariance, dtype=np.float64).reshape(3, 3),
            degenerate=tuple(pe.degenerate),
            keyframe=bool(pe.keyframe),
            matched=bool(pe.matched),
        )

    def timing_summary(self) -> Dict[str, Dict[str, float]]:
        """Per stage: p50/p99/max in ms, count, and the total in s."""
        out: Dict[str, Dict[str, float]] = {}
        for k, w in self.timings.items():
            d = dict(w.summary(1e3))
            d["total_s"] = round(self.totals[k], 4)
            out[k] = d
        return out

    def status(self) -> Dict[str, object]:
        """A JSON-friendly snapshot for ``scout status`` and session.json."""
        od = self.odometry
        last = self.last
        return {
            "counters": dict(self.counters),
            "max_reversal_s": round(self.max_reversal_s, 6),
            "odometry": dict(od.counters),
            "fail_reasons": dict(od.fail_reasons),
            "keyframes_in_map": len(od.keyframes),
            # the revisit archive follows the estimated map (issue 10: it grows while the estimate
            # drifts, up to [odometry] revisit_max_archive); its size says how much of RSS it holds
            "archived_keyframes": len(od.archive),
            "archive_mb": round(od.archive_bytes() / 2**20, 2),
            "pose": [round(float(v), 4) for v in last.pose] if last is not None else None,
            "prior": last.prior if last is not None else None,
            "degenerate": list(last.degenerate) if last is not None else [],
            "timings_ms": self.timing_summary(),
        }
