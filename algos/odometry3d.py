"""3D LiDAR(-inertial) odometry: scan-to-map registration against a bounded local voxel map.

The choice (issue 17 asked to study KISS-ICP and FAST-LIO2 and say why): KISS-ICP's structure.
FAST-LIO2's iterated EKF couples IMU propagation and a point-to-plane update against an incremental
k-d tree (ikd-Tree); its accuracy rests on a fast incremental tree and per-point plane fits that are
C++ territory, and on a well-calibrated IMU noise model. KISS-ICP's pipeline is a few vectorisable
steps (voxel downsampling, one nearest-neighbour query per iteration, a 6x6 solve) whose only tuning
is the voxel size, and it reaches FAST-LIO2-class accuracy on keyframe data. The IMU enters here as
(1) the rotation part of the motion prior when given, and (2) per-point deskew before registration
(:mod:`algos.deskew3d`), which is what it buys most on a handheld.

Per frame (points in the sensor frame, one stamp):

1. keep points with ``min_range <= |p| <= max_range``;
2. ``frame`` = one point per voxel of ``voxel_size * frame_voxel_ratio`` (what goes into the map),
   ``source`` = ``frame`` downsampled again at ``voxel_size * source_voxel_ratio`` (what is
   registered): KISS-ICP's two voxel sizes, 0.5 and 1.5;
3. prediction = last pose composed with the last frame-to-frame motion (constant velocity), its
   rotation replaced by the IMU's when the caller gives one; for a continuous stream
   (``time_scaled``) the velocity is per second, or the IMU's motion over the gap propagates the pose
   (:meth:`Odometry3D.prediction`);
4. :func:`algos.register3d.register` against the map with the adaptive threshold (then refined with
   ``refine_kernel``), guarded (:meth:`Odometry3D._register`: a result that hit the iteration cap or
   moved more than ``guard_deviation`` from the prediction is run again from the last pose, and the
   better fit kept); a registration that matched fewer than ``min_inliers`` points is rejected (the
   prediction stands, the map skips it);
5. on a keyframe (moved ``keyframe_distance`` m or turned ``keyframe_angle`` rad since the last
   one; 0 and 0 make every frame one) ``frame`` is added to the :class:`algos.voxelmap.VoxelMap`
   (``voxel_size``, ``max_points_per_voxel``, radius ``map_distance``, at most ``map_max_points``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from algos import se3
from algos.register3d import AdaptiveThreshold, Registration, RegisterParams, ThresholdParams, fit_score, register
from algos.voxelmap import VoxelMap, voxel_downsample

#: Shortest time between two frames that a velocity is taken from (s): a partial frame closed early
#: (a loaded host, lost packets) can end a few ms after the previous one, and the registration noise
#: over that span, as a velocity, would throw the next time-scaled prediction metres off.
MIN_VELOCITY_SPAN = 0.02

#: Longest stretch of rejected frames across which the IMU carries the last registered velocity on
#: (``MAX_CARRY`` s and ``MAX_CARRY_FRAMES`` frames, both: a loaded live run registers one frame in
#: 15 at times, and a walker keeps walking through such a gap): beyond it the velocity is taken as
#: zero. Carried on for good, the accelerometer's error (level, scale: ~0.1 m/s^2) integrates without
#: bound: a live run on a loaded host that lost the map (every frame rejected from 70 s on) was
#: predicted 17 km away 70 s later, at a growing speed.
MAX_CARRY = 1.0
MAX_CARRY_FRAMES = 5

#: ``(R_rel (3, 3), A (3,), D (3,))``: the IMU's motion between two frames (:func:`algos.deskew3d.imu_motion`)
ImuMotion = Tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Odometry3DParams:
    """Fields and types only; defaults live in ``runtime/settings/lio.py`` (``[lio]``)."""

    voxel_size: float
    frame_voxel_ratio: float
    source_voxel_ratio: float
    max_points_per_voxel: int
    neighbour_reach: float
    kernel_ratio: float
    point_to_plane: bool
    normal_neighbours: int
    planarity: float
    min_range: float
    max_range: float
    map_distance: float
    map_max_points: int
    initial_threshold: float
    min_motion: float
    max_iterations: int
    convergence: float
    prior_translation: float
    refine_kernel: float
    coarse_convergence: float
    guard_deviation: float
    guard_distance: float
    keyframe_distance: float
    keyframe_angle: float
    min_inliers: int


@dataclass(frozen=True)
class Frame3D:
    """The result of one frame: world-from-sensor pose, 6x6 covariance (tx ty tz rx ry rz), the
    registration's iterations / inliers / rms, the threshold used, whether it was a keyframe, and the
    points added to the map (world frame; empty when not a keyframe) with their indices in the input."""

    stamp: float
    pose: np.ndarray
    covariance: np.ndarray
    iterations: int
    inliers: int
    rms: float
    sigma: float
    keyframe: bool
    frame_world: np.ndarray
    frame_index: np.ndarray


class PoseTrack:
    """The trajectory so far: stamps ``(N,)`` and world-from-sensor poses as ``(N, 3, 4)`` (the last
    row of a pose is constant), in two buffers that grow by half when full.

    Why not a list of 4x4 arrays: each frame's pose was an ndarray object plus its 128-byte buffer,
    ~260 bytes a frame in small blocks of glibc's heap, interleaved with the frame's temporaries, and
    the one structure of the odometry that grows with the run by design (a 30 min walk: 18,000
    frames). Here a frame costs 104 bytes in two blocks that are reallocated a few dozen times a run."""

    def __init__(self) -> None:
        self._n = 0
        self._t = np.zeros(0)
        self._P = np.zeros((0, 3, 4))

    def __len__(self) -> int:
        return self._n

    @property
    def stamps(self) -> np.ndarray:
        """``(N,)`` (a view: copy to keep)."""
        return self._t[: self._n]

    def append(self, stamp: float, pose: np.ndarray) -> None:
        if self._n == self._t.shape[0]:
            cap = max(1024, self._n + self._n // 2)
            t, P = np.empty(cap), np.empty((cap, 3, 4))
            t[: self._n], P[: self._n] = self._t[: self._n], self._P[: self._n]
            self._t, self._P = t, P
        self._t[self._n] = stamp
        self._P[self._n] = pose[:3]
        self._n += 1

    def poses(self) -> np.ndarray:
        """``(N, 4, 4)`` (a copy)."""
        out = np.zeros((self._n, 4, 4))
        out[:, :3] = self._P[: self._n]
        out[:, 3, 3] = 1.0
        return out


class Odometry3D:
    """Stateful 3D odometry (see the module doc); world = the first frame's sensor frame, or the
    ``initial`` pose given (a gravity-aligned start)."""

    def __init__(self, params: Odometry3DParams, initial: Optional[np.ndarray] = None) -> None:
        self.p = params
        self.map = VoxelMap(params.voxel_size, params.max_points_per_voxel, params.map_distance, params.map_max_points)
        self.threshold = AdaptiveThreshold(ThresholdParams(params.initial_threshold, params.min_motion, params.max_range))
        self._reg = RegisterParams(params.max_iterations, params.convergence, params.prior_translation,
                                   params.refine_kernel, params.coarse_convergence)
        self.pose = np.eye(4) if initial is None else np.array(initial, dtype=np.float64)
        self.delta = np.eye(4)
        self._key_pose: Optional[np.ndarray] = None
        #: the trajectory (:meth:`trajectory`)
        self.track = PoseTrack()
        self.frames = 0
        self.keyframes = 0
        #: frames whose registration matched fewer than ``min_inliers`` points (the prediction was kept)
        self.rejected = 0
        #: the last motion per second in the sensor frame, ``(v m/s, w rad/s)`` (time-scaled prediction)
        self.velocity: Tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.zeros(3))
        #: the velocity at the last frame's time, world frame, from two registered poses and the IMU
        #: between them (None until a frame came with ``imu_motion``)
        self.world_velocity: Optional[np.ndarray] = None
        self._last_registered = False
        #: frames whose registration the guard re-ran from the last pose, and those where that won
        self.guarded = 0
        self.guard_wins = 0
        #: the stamp of the last frame whose registration was accepted, and the rejected ones since
        self._registered_at: Optional[float] = None
        self._rejected_run = 0

    @property
    def stamps(self) -> np.ndarray:
        """The frames' stamps so far (a view of :attr:`track`)."""
        return self.track.stamps

    def prediction(self, imu_rotation: Optional[np.ndarray] = None, stamp: Optional[float] = None,
                   imu_motion: Optional[ImuMotion] = None) -> np.ndarray:
        """The prior of the next pose: constant velocity, with the IMU's frame-to-frame rotation
        (sensor frame, previous -> current) in place of the last rotation when given.

        With ``stamp`` (the next frame's) the velocity is per second (:attr:`velocity`) and carried over
        the time since the last frame: a live stream whose frames are skipped latest-wins has irregular
        gaps (0.1 s, then 1.4 s, then 0.3 s on a loaded host), and repeating a 1.4 s motion over the
        next 0.3 s put the prior 1.4 m ahead, beyond the correspondence reach: in a corridor the frame
        then locked on there (issue 17, the 180 s demo's metres of ATE). Without it the motion is
        per frame, right for keyframe folders (frames spaced by motion, not by time: on the Avia
        keyframes, whose gaps run from 0.1 to 13 s, the time-scaled prior gave ATE 2.3 m, not 0.15).

        With ``imu_motion`` (``(R_rel, A, D)`` of :func:`algos.deskew3d.imu_motion` from the last
        frame to ``stamp``) the IMU propagates the pose: rotation ``R_rel``, position ``v dt + D`` with
        ``v`` the level velocity at the last frame (:attr:`world_velocity`, z 0: the prior holds the
        height, the registration moves it): a walker stopping at a corner within a skipped stretch is
        predicted where he stopped, not a metre on."""
        if imu_motion is not None and stamp is not None and len(self.track):
            R_rel, _A, D = imu_motion
            dt = float(stamp) - self.stamps[-1]
            v = (self.world_velocity if self.world_velocity is not None else self.pose[:3, :3] @ self.velocity[0]).copy()
            v[2] = 0.0  # level, as D: the registrations' z noise (1 cm a frame) as a velocity is 0.1 m/s
            out = self.pose.copy()
            out[:3, :3] = self.pose[:3, :3] @ R_rel
            out[:3, 3] = self.pose[:3, 3] + v * dt + D
            return out
        d = self.delta.copy()
        if stamp is not None and len(self.track):
            dt = float(stamp) - self.stamps[-1]
            v, w = self.velocity
            d[:3, :3] = se3.so3_exp(w * dt)
            d[:3, 3] = v * dt
        if imu_rotation is not None:
            d[:3, :3] = imu_rotation
        return self.pose @ d

    def _update_velocity(self, stamp: float, pose: np.ndarray, imu_motion: Optional[ImuMotion], registered: bool) -> None:
        """The per-second body-frame velocity ``(v, w)`` of the last motion and the world velocity at
        ``stamp`` (the IMU's, when given: ``v(t0) = (p1 - p0 - D) / dt``, ``v(t1) = v(t0) + A``), kept
        from before (carried on by the IMU's ``A``) when the frames are closer than
        :data:`MIN_VELOCITY_SPAN` or either pose is not a registration (``registered``: this one and the
        last one both are)."""
        if not len(self.track):
            return
        span = float(stamp) - self.stamps[-1]
        moved = pose[:3, 3] - self.pose[:3, 3]
        if span >= MIN_VELOCITY_SPAN:
            self.velocity = (self.delta[:3, 3] / span, se3.so3_log(self.delta[:3, :3]) / span)
        if span >= MIN_VELOCITY_SPAN and registered:
            self.world_velocity = moved / span if imu_motion is None else (moved - imu_motion[2]) / span + imu_motion[1]
        elif imu_motion is not None and self.world_velocity is not None:
            # one of the two poses is a prediction (a rejected frame): its error over the span would
            # be a velocity; the IMU carries the last one on instead, for MAX_CARRY s at most
            lost = self._rejected_run >= MAX_CARRY_FRAMES and (
                self._registered_at is None or float(stamp) - self._registered_at > MAX_CARRY)
            self.world_velocity = np.zeros(3) if lost else self.world_velocity + imu_motion[1]

    def preprocess(self, points: np.ndarray) -> tuple:
        """``(frame, source, frame_index)`` of a raw frame (see the module doc, steps 1-2);
        ``frame_index`` are the frame points' indices in ``points`` (for their intensities)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        r2 = np.einsum("ij,ij->i", p, p)
        keep = np.flatnonzero(np.isfinite(r2) & (r2 >= self.p.min_range ** 2) & (r2 <= self.p.max_range ** 2))
        fi = keep[voxel_downsample(p[keep], self.p.voxel_size * self.p.frame_voxel_ratio)]
        frame = p[fi]
        source = frame[voxel_downsample(frame, self.p.voxel_size * self.p.source_voxel_ratio)]
        return frame, source, fi

    def _register(self, source: np.ndarray, pred: np.ndarray, reach: float, kernel: float,
                  normals: Optional[np.ndarray]) -> Registration:
        """:func:`register` from the prediction, guarded (``guard_deviation > 0``): a result that did
        not converge, or moved more than ``guard_deviation`` m from the prediction, is registered again
        from the last pose (zero motion) and the two are ranked by :func:`fit_score`.

        Why: on keyframes far apart in rotation the constant-velocity prediction's rotation is off by
        up to 0.24 rad, and from there a registration can lock on to the wrong side of a structure
        (Avia keyframes 182 and 204, issue 17: 1.7-2 m off the true motion, mostly hitting the
        iteration cap) while the good ones of that walk move at most 0.41 m from the prediction. The
        velocity then carries the jump into the next frames. Started from zero motion the same frame
        registers to within 5 cm, and fits the map with twice the points within ``guard_distance``."""
        tree, pts = self.map.tree(), self.map.points
        r = register(source, tree, pts, pred, reach, kernel, self._reg, normals)
        if self.p.guard_deviation <= 0:
            return r
        dev = float(np.linalg.norm(r.pose[:3, 3] - pred[:3, 3]))
        if r.converged and dev <= self.p.guard_deviation:
            return r
        self.guarded += 1
        alt = register(source, tree, pts, self.pose, reach, kernel, self._reg, normals)
        if fit_score(source, tree, alt.pose, self.p.guard_distance) < fit_score(source, tree, r.pose, self.p.guard_distance):
            self.guard_wins += 1
            return alt
        return r

    def _is_keyframe(self, pose: np.ndarray) -> bool:
        if self._key_pose is None or (self.p.keyframe_distance <= 0 and self.p.keyframe_angle <= 0):
            return True
        d = se3.inv(self._key_pose) @ pose
        moved = float(np.linalg.norm(d[:3, 3]))
        turned = float(np.linalg.norm(se3.so3_log(d[:3, :3])))
        return (self.p.keyframe_distance > 0 and moved >= self.p.keyframe_distance) or (
            self.p.keyframe_angle > 0 and turned >= self.p.keyframe_angle)

    def process(self, points: np.ndarray, stamp: float, imu_rotation: Optional[np.ndarray] = None,
                time_scaled: bool = False, imu_motion: Optional[ImuMotion] = None,
                start: Optional[np.ndarray] = None, prepared: Optional[tuple] = None) -> Frame3D:
        """Register one frame (sensor-frame points, deskewed to ``stamp`` if they need it);
        ``time_scaled``: the frames are samples of a continuous stream; ``imu_motion``: the IMU's
        motion since the last frame (see :meth:`prediction`); ``start``: the registration's start in
        place of the prediction (a lost odometry's relocalisation, :mod:`algos.relocalise3d`);
        ``prepared``: :meth:`preprocess` of ``points`` when the caller has it already (that search)."""
        frame, source, fi = prepared if prepared is not None else self.preprocess(points)
        pred = self.prediction(imu_rotation, stamp if time_scaled else None, imu_motion if time_scaled else None)
        if start is not None:
            # the held pose moves with the start's correction, so the last motion (deskew, velocity)
            # is the carrier's, not the jump back onto the map
            self.pose = start @ se3.inv(pred) @ self.pose
            pred = start
        sigma = self.threshold.sigma
        rejected = False
        if self.map.empty:
            pose, cov, its, n_in, rms = pred, np.zeros((6, 6)), 0, 0, 0.0
        else:
            reach = min(3.0 * sigma, self.p.voxel_size * self.p.neighbour_reach)
            normals = None
            if self.p.point_to_plane:
                self.map.estimate_normals(self.p.normal_neighbours, self.p.planarity)
                normals = self.map.normals
            r = self._register(source, pred, reach, sigma * self.p.kernel_ratio, normals) if source.shape[0] >= 6 else None
            rejected = r is None or r.inliers < self.p.min_inliers
            if rejected:
                # Too little matched to trust (a partial frame closed early on a loaded host: 2,688 of
                # ~20,000 points, 12 matches, registered 0.45 m off and, added to the map, pulled the
                # next frames 1.8 m): the prediction stands, the map does not take the frame.
                pose, cov, its, n_in, rms = pred, np.full((6, 6), np.inf), (r.iterations if r else 0), \
                    (r.inliers if r else 0), (r.rms if r else 0.0)
                self.rejected += 1
                self._rejected_run += 1
            else:
                assert r is not None
                pose, cov, its, n_in, rms = r.pose, r.covariance, r.iterations, r.inliers, r.rms
                self.threshold.update(se3.inv(pred) @ pose)
        self.delta = se3.inv(self.pose) @ pose
        self._update_velocity(stamp, pose, imu_motion, not rejected and self._last_registered)
        self._last_registered = not rejected
        if not rejected:
            self._registered_at, self._rejected_run = float(stamp), 0
        self.pose = pose
        key = not rejected and self._is_keyframe(pose)
        fw = se3.transform(pose, frame) if key else np.zeros((0, 3))
        if key:
            self.map.update(fw, pose[:3, 3])
            self._key_pose = pose
            self.keyframes += 1
        self.frames += 1
        self.track.append(float(stamp), pose)
        return Frame3D(float(stamp), pose, cov, its, n_in, rms, sigma, key, fw, fi if key else fi[:0])

    def reset_map(self) -> None:
        """Start a new local map; the next frame seeds it at the pose held (a lost odometry's
        re-initialisation, :class:`runtime.pipeline3d.Pipeline3D`)."""
        m = self.map
        self.map = VoxelMap(m.voxel_size, m.cap, m.max_distance, m.max_points)
        self.map.trimmed = m.trimmed
        self._key_pose = None

    def trajectory(self) -> tuple:
        """``(stamps (N,), poses (N, 4, 4))`` so far."""
        return self.track.stamps.copy(), self.track.poses()


__all__ = ["Frame3D", "Odometry3D", "Odometry3DParams", "PoseTrack"]
