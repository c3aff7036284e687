"""IMU estimation: stillness detection, gyro bias at standstill, roll/pitch from gravity, and a history
of bias-corrected rotation that answers "how did the body turn between t0 and t1".

Why it is built this way:

* **Yaw drifts because of gyro bias.** A MEMS gyro (the WT61C's MPU6050) has a bias of up to a few °/s
  that changes with temperature; integrated, even 0.05 °/s is 3°/min. Nothing observes yaw on this
  device (no magnetometer is trusted), so the bias must be measured when the true rate is known: at
  standstill, where it is zero. This is the zero-velocity idea: detect rest, and then (a) update the
  bias from what the gyro reads, (b) hold the output rate at exactly zero, so integrated yaw cannot
  wander while the device rests.
* **Stillness** is judged over a sliding time window: per-axis variance of the gyro and of the
  accelerometer below thresholds, the mean specific force close to 1 g, and the mean gyro (and the
  newest sample, within twice the limit) close to the current bias estimate. The last test matters: a steady rotation (a rover turning on the spot at a
  constant rate) has no variance at all, and without it would be taken for rest and its rate learnt
  as "bias".
* **Bias update** is a running mean of still samples (weight 1/n, so the first still seconds converge
  at once) that turns into an exponential average with time constant ``bias_tau`` (so it follows
  temperature drift but a short false "still" cannot pull it far).
* **Roll and pitch** come from gravity through a Mahony complementary filter on a quaternion:
  the gyro propagates, and the accelerometer direction pulls the estimated "up" towards the measured
  one with gain ``kp`` — only when the specific force is close to 1 g (otherwise linear acceleration
  would tilt the estimate). Yaw is the integrated bias-corrected gyro.
* **RotationHistory** keeps a bounded, contiguous ring of bias-corrected samples with the cumulative
  (gyro-only) orientation at each, so the relative rotation between any two times inside the window is
  two lookups and a product: what deskew (per-beam rotation) and the scan matcher (rotation prior) need.
  The accelerometer correction is deliberately left out of it: it repairs the attitude estimate's
  drift, it is not motion.

Pure Python floats per sample (a 3-vector in numpy costs more than it saves) and numpy for batch
queries. No I/O, no clock: every time is an argument.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Deque, NamedTuple, Optional, Sequence, Tuple

import numpy as np

STANDARD_GRAVITY = 9.80665

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]  # (w, x, y, z) in this module; ROS order is (x, y, z, w)


# -- small rotation helpers ---------------------------------------------------------------------


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_exp(wx: float, wy: float, wz: float, dt: float) -> Quat:
    """The rotation by angular rate (wx, wy, wz) rad/s held for dt s, as a unit quaternion."""
    ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
    if ang < 1e-12:
        h = 0.5 * dt
        return (1.0, wx * h, wy * h, wz * h)
    s = math.sin(0.5 * ang) / ang * dt
    return (math.cos(0.5 * ang), wx * s, wy * s, wz * s)


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> Quat:
    """ZYX Euler angles (REP-103: R = Rz(yaw) Ry(pitch) Rx(roll)) to (w, x, y, z)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def rpy_from_quat(q: Quat) -> Vec3:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def quat_to_matrix(q: Quat) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (child -> parent, e.g. imu_link -> base_link)."""
    return quat_to_matrix(quat_from_rpy(roll, pitch, yaw))


def _quats_to_matrices(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _quats_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quats_exp(w: np.ndarray, dt: np.ndarray) -> np.ndarray:
    ang = np.linalg.norm(w, axis=-1) * dt
    half = 0.5 * ang
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0) * dt, 0.5 * dt)
    return np.concatenate([np.cos(half)[..., None], w * s[..., None]], axis=-1)


# -- parameters ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuFilterParams:
    """Tuning of :class:`ImuEstimator`. No defaults here: they live, with units and ranges, in the
    ``[imu]`` settings (runtime/settings/imu.py; they suit an MPU6050-class IMU at 20-200 Hz)."""

    #: Length of the stillness window (s).
    still_window: float
    #: Per-axis standard deviation limits inside the window (rad/s, m/s²).
    still_gyro_std: float
    still_accel_std: float
    #: | |mean specific force| - g | must be below this (m/s²) to call it rest.
    still_gravity_tol: float
    #: |window mean gyro - bias| limit once a bias is known, and before (rad/s). The latter is wider
    #: because the unknown bias itself can be a few °/s.
    still_rate_max: float
    initial_rate_max: float
    #: Time constant of the bias average after the first ``bias_tau`` seconds of rest (s).
    bias_tau: float
    #: Output exactly zero angular rate while still (the zero-velocity update).
    zero_rate_when_still: bool
    #: Mahony proportional gain (1/s): how fast roll/pitch follow gravity.
    kp: float
    #: The accelerometer corrects attitude only when | |a| - g | is below this (m/s²).
    accel_gate: float
    #: Longest gap integrated as is (s); longer gaps are clipped (a lost stretch of samples).
    max_dt: float
    gravity: float

    def __post_init__(self) -> None:
        for name in ("still_window", "still_gyro_std", "still_accel_std", "still_gravity_tol",
                     "still_rate_max", "initial_rate_max", "bias_tau", "accel_gate", "max_dt", "gravity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.kp < 0:
            raise ValueError("kp must be >= 0")


# -- stillness ----------------------------------------------------------------------------------


class StillnessDetector:
    """Sliding-window variance test on gyro and accelerometer (constant time per sample).

    Running sums over the window; they are recomputed from the window's contents every ``_REFRESH``
    samples so rounding cannot accumulate over hours.
    """

    _REFRESH = 4096

    def __init__(self, params: ImuFilterParams) -> None:
        self.p = params
        self._win: Deque[Tuple[float, float, float, float, float, float, float]] = collections.deque()
        self._s = [0.0] * 6
        self._ss = [0.0] * 6
        self._since_refresh = 0
        self.mean_gyro: Vec3 = (0.0, 0.0, 0.0)
        self.mean_accel: Vec3 = (0.0, 0.0, 0.0)
        self.gyro_std: float = math.inf
        self.accel_std: float = math.inf

    def reset(self) -> None:
        self._win.clear()
        self._s = [0.0] * 6
        self._ss = [0.0] * 6
        self.gyro_std = self.accel_std = math.inf

    def update(self, t: float, accel: Sequence[float], gyro: Sequence[float]) -> bool:
        """Add a sample; True when the window is full and its statistics look like rest.

        (The rate-vs-bias test is the estimator's, since it needs the bias.)
        """
        v = (t, gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2])
        win = self._win
        if win and t < win[-1][0]:  # time went backwards (a new source): start over
            self.reset()
        win.append(v)
        s, ss = self._s, self._ss
        for k in range(6):
            x = v[k + 1]
            s[k] += x
            ss[k] += x * x
        horizon = t - self.p.still_window
        full = False
        while len(win) > 1 and win[1][0] <= horizon:
            old = win.popleft()
            full = True
            for k in range(6):
                x = old[k + 1]
                s[k] -= x
                ss[k] -= x * x
        if not full:
            full = win[0][0] <= horizon
        self._since_refresh += 1
        if self._since_refresh >= self._REFRESH:
            self._refresh()
        n = len(win)
        if n < 3:
            return False
        inv = 1.0 / n
        means = [x * inv for x in s]
        var = [max(0.0, ss[k] * inv - means[k] * means[k]) for k in range(6)]
        self.mean_gyro = (means[0], means[1], means[2])
        self.mean_accel = (means[3], means[4], means[5])
        self.gyro_std = math.sqrt(max(var[0], var[1], var[2]))
        self.accel_std = math.sqrt(max(var[3], var[4], var[5]))
        if not full:
            return False
        p = self.p
        if self.gyro_std > p.still_gyro_std or self.accel_std > p.still_accel_std:
            return False
        am = math.sqrt(means[3] ** 2 + means[4] ** 2 + means[5] ** 2)
        return abs(am - p.gravity) <= p.still_gravity_tol

    def _refresh(self) -> None:
        self._since_refresh = 0
        s = [0.0] * 6
        ss = [0.0] * 6
        for v in self._win:
            for k in range(6):
                x = v[k + 1]
                s[k] += x
                ss[k] += x * x
        self._s, self._ss = s, ss


# -- estimator ----------------------------------------------------------------------------------


class ImuEstimate(NamedTuple):
    """What :meth:`ImuEstimator.update` returns for one sample."""

    t: float
    gyro: Vec3  # bias-corrected angular rate (rad/s), zero while still when configured
    still: bool
    bias: Vec3  # current gyro bias estimate (rad/s)
    orientation: Quat  # (w, x, y, z), body -> world (gravity-aligned, yaw from integration)
    up: Vec3  # world "up" expressed in the body frame (unit)


class ImuEstimator:
    """Bias, stillness and attitude for one IMU stream (samples in the body frame, time-ordered)."""

    def __init__(self, params: ImuFilterParams, initial_bias: Vec3 = (0.0, 0.0, 0.0)) -> None:
        self.p = params
        self.detector = StillnessDetector(self.p)
        self.bias: Vec3 = tuple(float(b) for b in initial_bias)  # type: ignore[assignment]
        self.bias_samples = 0
        self.bias_valid = False
        self.q: Quat = (1.0, 0.0, 0.0, 0.0)
        self.initialised = False
        self.t_last: Optional[float] = None
        self.still = False
        self.still_since: Optional[float] = None
        self.still_time = 0.0
        self.samples = 0
        self.gaps = 0
        self.backwards = 0

    # -- control --
    def reset_bias(self) -> None:
        """Forget the bias estimate (e.g. after the device recalibrated itself)."""
        self.bias = (0.0, 0.0, 0.0)
        self.bias_samples = 0
        self.bias_valid = False
        self.detector.reset()

    def zero_yaw(self) -> None:
        """Set the integrated yaw to zero, keeping roll and pitch."""
        r, p, _ = rpy_from_quat(self.q)
        self.q = quat_from_rpy(r, p, 0.0)

    @property
    def rpy(self) -> Vec3:
        return rpy_from_quat(self.q)

    # -- per sample --
    def _attitude(self, ax: float, ay: float, az: float, wx: float, wy: float, wz: float, dt: float) -> None:
        """Attitude (Mahony, proportional term only: the bias is handled in :meth:`update`): the first
        sample with gravity in it sets roll and pitch, later ones integrate the corrected rate, pulled
        toward the measured gravity direction while the specific force is close to 1 g."""
        p = self.p
        an = math.sqrt(ax * ax + ay * ay + az * az)
        if not self.initialised:
            if an > 1e-6:
                roll = math.atan2(ay, az)
                pitch = math.atan2(-ax, math.sqrt(ay * ay + az * az))
                self.q = quat_from_rpy(roll, pitch, 0.0)
                self.initialised = True
        else:
            q0, q1, q2, q3 = self.q
            vx = 2.0 * (q1 * q3 - q0 * q2)
            vy = 2.0 * (q0 * q1 + q2 * q3)
            vz = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
            cx = wx
            cy = wy
            cz = wz
            if p.kp > 0 and an > 1e-6 and abs(an - p.gravity) < p.accel_gate:
                inv = 1.0 / an
                mx, my, mz = ax * inv, ay * inv, az * inv
                ex = my * vz - mz * vy
                ey = mz * vx - mx * vz
                ez = mx * vy - my * vx
                cx += p.kp * ex
                cy += p.kp * ey
                cz += p.kp * ez
            if dt > 0:
                self.q = quat_normalize(quat_mul(self.q, quat_exp(cx, cy, cz, dt)))

    def update(self, t: float, accel: Sequence[float], gyro: Sequence[float]) -> ImuEstimate:
        """One sample (body frame, time-ordered): stillness and gyro bias, then the attitude
        (:meth:`_attitude`)."""
        p = self.p
        ax, ay, az = float(accel[0]), float(accel[1]), float(accel[2])
        gx, gy, gz = float(gyro[0]), float(gyro[1]), float(gyro[2])
        if self.t_last is None or t < self.t_last:
            if self.t_last is not None:
                self.backwards += 1
            dt = 0.0
        else:
            dt = t - self.t_last
            if dt > p.max_dt:
                self.gaps += 1
                dt = p.max_dt
        self.t_last = t
        self.samples += 1

        quiet = self.detector.update(t, (ax, ay, az), (gx, gy, gz))
        still = False
        if quiet:
            mg = self.detector.mean_gyro
            b = self.bias
            lim = p.still_rate_max if self.bias_valid else p.initial_rate_max
            dev = math.sqrt((mg[0] - b[0]) ** 2 + (mg[1] - b[1]) ** 2 + (mg[2] - b[2]) ** 2)
            # The newest sample alone must also be near the bias: a turn that starts now moves the
            # window mean only slowly, but this sample at once.
            inst = math.sqrt((gx - b[0]) ** 2 + (gy - b[1]) ** 2 + (gz - b[2]) ** 2)
            still = dev <= lim and inst <= 2.0 * lim
        if still:
            if not self.still:
                self.still_since = t
            self.still_time += dt
            self.bias_samples += 1
            n = self.bias_samples
            alpha = 1.0 / n
            # After bias_tau seconds' worth of still samples the weight stops shrinking (EMA).
            if dt > 0:
                alpha = max(alpha, min(1.0, dt / p.bias_tau))
            b = self.bias
            self.bias = (b[0] + alpha * (gx - b[0]), b[1] + alpha * (gy - b[1]), b[2] + alpha * (gz - b[2]))
            if self.still_time >= 1.0:  # one second of rest: the bias is known well enough
                self.bias_valid = True
        else:
            self.still_since = None
        self.still = still

        b = self.bias
        if still and p.zero_rate_when_still:
            wx = wy = wz = 0.0
        else:
            wx, wy, wz = gx - b[0], gy - b[1], gz - b[2]

        self._attitude(ax, ay, az, wx, wy, wz, dt)
        q0, q1, q2, q3 = self.q
        up = (2.0 * (q1 * q3 - q0 * q2), 2.0 * (q0 * q1 + q2 * q3), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3)
        return ImuEstimate(t, (wx, wy, wz), still, self.bias, self.q, up)


# -- rotation history ---------------------------------------------------------------------------


class RotationHistory:
    """A bounded ring of bias-corrected angular rates with the integrated orientation at each sample.

    Between samples k and k+1 the rate of sample k+1 is assumed to have held (a zero-order hold on
    the *newer* sample: the gyro reports the mean rate over the interval before it). Queries at times
    inside the stored span are exact for that model; before the oldest sample they are clamped to it
    (nothing is known there), after the newest they extrapolate at its rate for at most
    ``max_extrapolation`` seconds. :meth:`covers` says whether a query is fully backed by data.

    Storage is contiguous (a buffer of twice the capacity, compacted when the end is reached), so
    batch queries are a ``searchsorted`` on a view: amortised O(1) per add, no per-query copies.
    """

    def __init__(self, capacity: int, max_extrapolation: float, max_dt: float) -> None:
        if capacity < 2:
            raise ValueError("capacity must be >= 2")
        self.capacity = capacity
        self.max_extrapolation = max_extrapolation
        self.max_dt = max_dt
        n = 2 * capacity
        self._t = np.empty(n)
        self._w = np.empty((n, 3))  # rate held over (t[k-1], t[k]]
        self._q = np.empty((n, 4))  # cumulative orientation at t[k], (w, x, y, z)
        self._yaw = np.empty(n)  # cumulative rotation about "up" at t[k] (unwrapped)
        self._yr = np.empty(n)  # yaw rate over (t[k-1], t[k]]
        self._lo = 0
        self._hi = 0
        self._qlast: Quat = (1.0, 0.0, 0.0, 0.0)
        self._ylast = 0.0
        self.dropped_out_of_order = 0

    def __len__(self) -> int:
        return self._hi - self._lo

    def span(self) -> Tuple[float, float]:
        """(oldest, newest) sample time; (nan, nan) when empty."""
        if self._hi == self._lo:
            return (math.nan, math.nan)
        return (float(self._t[self._lo]), float(self._t[self._hi - 1]))

    def covers(self, t0: float, t1: float) -> bool:
        """True when [t0, t1] lies inside the stored span (plus the allowed extrapolation)."""
        if len(self) < 2:
            return False
        a, b = self.span()
        return a <= min(t0, t1) and max(t0, t1) <= b + self.max_extrapolation

    def clear(self) -> None:
        self._lo = self._hi = 0
        self._qlast = (1.0, 0.0, 0.0, 0.0)
        self._ylast = 0.0

    def add(self, t: float, gyro: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> None:
        """Append a bias-corrected rate (rad/s, body frame) measured at ``t``.

        ``up`` is the world vertical in the body frame (from the attitude filter), so that
        :meth:`yaw_between` measures heading change about gravity even when the body is tilted.
        """
        wx, wy, wz = float(gyro[0]), float(gyro[1]), float(gyro[2])
        yr = wx * up[0] + wy * up[1] + wz * up[2]
        if self._hi > self._lo:
            tp = self._t[self._hi - 1]
            if t <= tp:
                self.dropped_out_of_order += 1
                return
            dt = min(t - tp, self.max_dt)
            self._qlast = quat_normalize(quat_mul(self._qlast, quat_exp(wx, wy, wz, dt)))
            self._ylast += yr * dt
        if self._hi == len(self._t):
            self._compact()
        k = self._hi
        self._t[k] = t
        self._w[k] = (wx, wy, wz)
        self._q[k] = self._qlast
        self._yaw[k] = self._ylast
        self._yr[k] = yr
        self._hi += 1
        if self._hi - self._lo > self.capacity:
            self._lo += 1

    def _compact(self) -> None:
        n = self._hi - self._lo
        for arr in (self._t, self._w, self._q, self._yaw, self._yr):
            arr[:n] = arr[self._lo : self._hi]
        self._lo, self._hi = 0, n

    # -- queries --
    def _locate(self, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """For each time: index k of the sample whose state it starts from, and the time offset."""
        ts = self._t[self._lo : self._hi]
        n = ts.shape[0]
        if n == 0:
            raise ValueError("rotation history is empty")
        t = np.asarray(t, dtype=float)
        # Sample k+1's rate holds on (t_k, t_{k+1}]: start from k = the last sample at or before t.
        k = np.searchsorted(ts, t, side="right") - 1
        before = k < 0
        k = np.clip(k, 0, n - 1)
        dt = t - ts[k]
        dt = np.where(before, 0.0, dt)
        last = k == n - 1
        dt = np.where(last, np.minimum(dt, self.max_extrapolation), dt)
        return k, dt

    def _rate_after(self, k: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Rate (3-vector and yaw rate) that holds after sample k: sample k+1's, or k's at the end."""
        n = self._hi - self._lo
        nxt = np.minimum(k + 1, n - 1)
        w = self._w[self._lo : self._hi]
        yr = self._yr[self._lo : self._hi]
        return w[nxt], yr[nxt]

    def orientations_at(self, times: np.ndarray) -> np.ndarray:
        """(N, 4) cumulative orientation quaternions (w, x, y, z) at the given times (arbitrary origin)."""
        k, dt = self._locate(np.atleast_1d(times))
        w, _ = self._rate_after(k)
        q = self._q[self._lo : self._hi][k]
        return _quats_mul(q, _quats_exp(w, dt))

    def yaw_at(self, times: np.ndarray) -> np.ndarray:
        """Cumulative (unwrapped) rotation about the vertical at the given times, rad (arbitrary origin).

        Vectorised for deskew: ``yaw_at(beam_times) - yaw_at(t_ref)`` is each beam's heading offset.
        """
        times = np.atleast_1d(np.asarray(times, dtype=float))
        k, dt = self._locate(times)
        _, yr = self._rate_after(k)
        return self._yaw[self._lo : self._hi][k] + yr * dt

    def rotation_between(self, t0: float, t1: float) -> np.ndarray:
        """3×3 rotation of the body at ``t1`` expressed in the body frame at ``t0`` (R_t0^T R_t1).

        A vector fixed in the body at t1 maps to body-t0 coordinates by this matrix; for deskew,
        a point measured at t1 is moved into the t0 frame by it.
        """
        q = self.orientations_at(np.array([t0, t1]))
        rel = quat_mul(quat_conj(tuple(q[0])), tuple(q[1]))  # type: ignore[arg-type]
        return quat_to_matrix(quat_normalize(rel))

    def rotations_between(self, t0: float, times: np.ndarray) -> np.ndarray:
        """(N, 3, 3) rotations R_t0^T R_t for many t at once (per-beam deskew)."""
        q0 = self.orientations_at(np.array([t0]))[0]
        q = self.orientations_at(times)
        conj = np.array([q0[0], -q0[1], -q0[2], -q0[3]])
        rel = _quats_mul(np.broadcast_to(conj, q.shape), q)
        rel /= np.linalg.norm(rel, axis=-1, keepdims=True)
        return _quats_to_matrices(rel)

    def yaw_between(self, t0: float, t1: float) -> float:
        """Heading change about the vertical from t0 to t1 (rad, not wrapped: two turns = 4π)."""
        y = self.yaw_at(np.array([t0, t1]))
        return float(y[1] - y[0])
