"""Scan-to-map registration in 3D: robust Gauss-Newton ICP and KISS-ICP's adaptive threshold.

Method (facts from Vizzo et al., "KISS-ICP: In Defense of Point-to-Point ICP", IEEE RA-L 8(2), 2023,
and its public C++ code, re-derived here in numpy):

* **Point-to-point** residuals ``r_i = T s_i - q_i`` against the nearest map point ``q_i`` within the
  correspondence distance, weighted by the Geman-McClure kernel ``w = k^2 / (k + |r|^2)^2`` (``k`` the
  kernel scale), solved by Gauss-Newton on a left perturbation ``T <- exp(dx) T`` with the Jacobian
  ``[I3 | -[T s]x]`` (translation first, then rotation). Point-to-point and not point-to-plane: no
  normals to estimate (a per-frame k-NN plus 3x3 eigen-solves would cost as much as the whole ICP),
  and on the sparse, non-repetitive Livox pattern KISS-ICP shows the same accuracy.
* **Adaptive threshold**: the deviation between the constant-velocity prediction and the registered
  pose, measured as the largest point displacement it causes within ``max_range`` (``|t| + 2
  max_range sin(theta / 2)``), is collected when it exceeds ``min_motion``; the
  threshold ``sigma`` is the root mean square of those deviations and ``initial_threshold``. Correspondences farther than ``3 sigma`` are rejected and the kernel scale is ``sigma / 3``.
* **Refinement** (``refine_kernel``, not KISS-ICP's): a second run from the first's result with a
  fixed small kernel; see :func:`register`. :func:`fit_score` ranks candidate poses (the odometry's guard).
* **Correspondences**: one ``cKDTree.query`` over all source points per iteration, with
  ``distance_upper_bound`` so rejected points cost nothing more.
* **Covariance** of the result (6x6, order tx ty tz rx ry rz, in the world frame of the left
  perturbation): ``s^2 (J^T W J)^-1`` with ``s^2`` the weighted residual variance per coordinate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from algos import se3


@dataclass(frozen=True)
class RegisterParams:
    """Gauss-Newton stopping rules (defaults live in the settings, ``runtime/settings/lio.py``)."""

    max_iterations: int
    convergence: float  # |dx| (m and rad together) below which the iteration stops
    prior_translation: float  # information of the prediction's translation, in inlier-point equivalents
    refine_kernel: float = 0.0  # > 0: a second stage from the first's result with this kernel scale
    coarse_convergence: float = 0.0  # with refine_kernel: the first stage stops at this |dx| (0: convergence)


@dataclass(frozen=True)
class Registration:
    """One registration: pose, 6x6 covariance, and what it took."""

    pose: np.ndarray
    covariance: np.ndarray
    iterations: int
    inliers: int
    rms: float
    converged: bool = True  # the last step was below ``convergence`` (not stopped by the iteration cap)


def _weights(r2: np.ndarray, kernel: float) -> np.ndarray:
    """Geman-McClure weights ``k^2 / (k + r^2)^2`` (KISS-ICP's form): a perfect match weighs 1 (a
    constant scale cancels in the step and the covariance; this one gives the prior and ``rms`` their
    units: inlier points, metres)."""
    if kernel <= 0:
        return np.ones(r2.shape)
    k2 = kernel * kernel
    return k2 / (kernel + r2) ** 2


def _cross_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """Row-wise ``a x b`` into ``out`` ((N, 3) each): ``np.cross`` costs ~100 us of axis handling
    a call, more than the arithmetic on a frame's few hundred rows, and it runs twice an iteration."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(ay * bz, az * by, out=out[:, 0])
    np.subtract(az * bx, ax * bz, out=out[:, 1])
    np.subtract(ax * by, ay * bx, out=out[:, 2])


def _point_step(src_w: np.ndarray, tgt: np.ndarray, kernel: float) -> Tuple[np.ndarray, np.ndarray, float]:
    """Weighted normal equations of point-to-point residuals ``src_w - tgt``: ``(H, g, sse)``
    (Jacobian ``[I3 | -[p]x]``, summed in closed form rather than through an (N, 3, 6) array)."""
    r = src_w - tgt
    r2 = np.einsum("ij,ij->i", r, r)
    w = _weights(r2, kernel)
    # J rows for residual components (tx ty tz | rx ry rz): d(Ts) = v - [Ts]x w_rot
    H = np.zeros((6, 6))
    g = np.zeros(6)
    sw = float(np.sum(w))
    mx, my, mz = w @ src_w  # sum w p: the translation-rotation block is sum w (-[p]x)
    H[:3, :3] = np.eye(3) * sw
    B = np.array([[0.0, mz, -my], [-mz, 0.0, mx], [my, -mx, 0.0]])
    H[:3, 3:] = B
    H[3:, :3] = B.T
    # rotation block: sum w * [p]x^T [p]x = sum w (|p|^2 I - p p^T)
    P = src_w.T @ (src_w * w[:, None])
    H[3:, 3:] = np.eye(3) * np.trace(P) - P
    g[:3] = w @ r
    # rotation part of J^T r: (-[p]x)^T r = [p]x r = p x r
    c = np.empty_like(src_w)
    _cross_into(src_w, r, c)
    g[3:] = w @ c
    return H, g, float(np.sum(w * r2))


def _plane_step(src_w: np.ndarray, tgt: np.ndarray, nrm: np.ndarray, kernel: float) -> Tuple[np.ndarray, np.ndarray, float]:
    """Weighted normal equations of point-to-plane residuals ``n . (src_w - tgt)``: ``(H, g, sse)``;
    Jacobian row ``[n | p x n]`` (``p`` the moved source point)."""
    r = np.einsum("ij,ij->i", src_w - tgt, nrm)
    r2 = r * r
    w = _weights(r2, kernel)
    J = np.empty((r.size, 6))
    J[:, :3] = nrm
    _cross_into(src_w, nrm, J[:, 3:])
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, float(np.sum(w * r2))


def _step(dx: np.ndarray) -> np.ndarray:
    """``se3.exp`` of a Gauss-Newton step ``(tx ty tz rx ry rz)`` written out for one 3-vector
    (``se3.so3_exp`` builds its skew matrix by stacking arrays, ~0.1 ms a call, once an iteration)."""
    wx, wy, wz = float(dx[3]), float(dx[4]), float(dx[5])
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    T = np.eye(4)
    T[:3, :3] += a * K + b * (K @ K)
    T[:3, 3] = dx[:3]
    return T


def _gauss_newton(source: np.ndarray, tree: cKDTree, map_points: np.ndarray, start: np.ndarray,
                  initial: np.ndarray, max_distance: float, kernel: float, params: RegisterParams,
                  normals: Optional[np.ndarray], max_iterations: int, tol: float = 0.0) -> Tuple[np.ndarray, np.ndarray, float, int, int, bool]:
    """One robust Gauss-Newton run from ``start``: ``(T, H, sse, inliers, iterations, converged)``
    (``initial``, the prediction, anchors the translation prior; ``tol`` the step size that stops it,
    0: ``params.convergence``)."""
    tol = tol or params.convergence
    T = np.array(start, dtype=np.float64)
    P = np.zeros((6, 6))
    P[:3, :3] = np.eye(3) * params.prior_translation
    H = np.eye(6)
    sse, n_in, it, converged = 0.0, 0, 0, False
    for it in range(1, max_iterations + 1):
        src_w = source @ T[:3, :3].T + T[:3, 3]
        dist, idx = tree.query(src_w, k=1, distance_upper_bound=max_distance)
        ok = np.isfinite(dist)
        n_in = int(np.count_nonzero(ok))
        if n_in < 6:
            break
        sw, tg = src_w[ok], map_points[idx[ok]]
        if normals is None:
            H, g, sse = _point_step(sw, tg, kernel)
        else:
            nr = normals[idx[ok]]
            pl = np.isfinite(nr[:, 0])
            H, g, sse = _plane_step(sw[pl], tg[pl], nr[pl], kernel)
            if not pl.all():
                H2, g2, sse2 = _point_step(sw[~pl], tg[~pl], kernel)
                H, g, sse = H + H2, g + g2, sse + sse2
        if params.prior_translation > 0:
            # The prediction as a prior on the translation (left perturbation: the pose's offset from
            # it in the world frame): pins the directions the geometry leaves free (a corridor, a
            # single wall) instead of letting the matches slide along them.
            dR = T[:3, :3] @ initial[:3, :3].T
            g = g.copy()
            g[:3] += params.prior_translation * (T[:3, 3] - dR @ initial[:3, 3])
            H = H + P
        dx = np.linalg.solve(H + np.eye(6) * 1e-9, -g)
        T = _step(dx) @ T
        if float(np.linalg.norm(dx)) < tol:
            converged = True
            break
    return T, H, sse, n_in, it, converged


def register(source: np.ndarray, tree: cKDTree, map_points: np.ndarray, initial: np.ndarray,
             max_distance: float, kernel: float, params: RegisterParams,
             normals: Optional[np.ndarray] = None) -> Registration:
    """Align ``source`` (sensor frame, (N, 3)) to the map starting from ``initial`` (4x4). With
    ``normals`` (one per map point, NaN where the map has no plane) a correspondence on a plane is a
    point-to-plane residual (one row), the others point-to-point (three rows).

    With ``params.refine_kernel > 0`` a second run starts from the first's result with that (smaller)
    kernel scale: the first, with KISS-ICP's kernel (on keyframes far apart in rotation its sigma is
    metres, so nearly flat), has the wide basin a poor prediction needs, but every match within reach
    weighs the same there, wrong ones too, and they bias the pose by a decimetre or more; the second,
    already in the basin, down-weights them (Avia keyframes, issue 17: ATE 0.15 m -> 0.04 m). The
    first only has to reach the basin, so it stops at ``coarse_convergence`` (1 cm: a sixth fewer
    iterations on the Avia walk, same ATE). The iterations of both count against ``max_iterations``."""
    T, H, sse, n_in, it, conv = _gauss_newton(source, tree, map_points, initial, initial, max_distance, kernel,
                                              params, normals, params.max_iterations,
                                              params.coarse_convergence if params.refine_kernel > 0 else 0.0)
    if params.refine_kernel > 0 and it < params.max_iterations and n_in >= 6:
        T, H, sse, n_in, it2, conv = _gauss_newton(source, tree, map_points, T, initial, max_distance,
                                                   params.refine_kernel, params, normals, params.max_iterations - it)
        it += it2
    dof = max(3 * n_in - 6, 1)
    s2 = sse / dof
    try:
        cov = np.linalg.inv(H) * s2
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), math.inf)
    rms = math.sqrt(sse / max(n_in, 1))
    return Registration(se3.orthonormalize(T), cov, it, n_in, rms, conv)


def fit_score(source: np.ndarray, tree: cKDTree, pose: np.ndarray, distance: float) -> float:
    """Mean of ``min(d, distance)^2`` over the source points moved by ``pose`` (``d`` the distance to
    the nearest map point): a truncated least-squares cost that ranks candidate poses of one frame by
    how much of it lies on the map, whatever kernel produced them (a lower score is a better fit)."""
    d, _ = tree.query(source @ pose[:3, :3].T + pose[:3, 3], k=1, distance_upper_bound=distance)
    return float(np.mean(np.minimum(d, distance) ** 2)) if d.size else math.inf


@dataclass(frozen=True)
class ThresholdParams:
    """KISS-ICP's adaptive threshold (defaults in the settings)."""

    initial_threshold: float  # m, sigma before any frame moved enough
    min_motion: float  # m, model deviations of frames that moved less are not collected
    max_range: float  # m, the range the rotation deviation is measured at


class AdaptiveThreshold:
    """Running RMS of the prediction's deviation (see the module doc)."""

    def __init__(self, params: ThresholdParams) -> None:
        self.p = params
        # The initial threshold counts as one sample, so the first deviations blend into it rather
        # than replacing it (KISS-ICP's estimator behaves this way: one 1.0 m deviation after the
        # 2.0 m start gives sqrt((4 + 1) / 2) = 1.58 m).
        self._sse = params.initial_threshold ** 2
        self._n = 1

    def update(self, deviation: np.ndarray) -> None:
        """Collect the deviation ``pred^-1 @ est`` (4x4) of a frame when it exceeds ``min_motion``."""
        th = float(np.linalg.norm(se3.so3_log(deviation[:3, :3])))
        err = float(np.linalg.norm(deviation[:3, 3])) + 2.0 * self.p.max_range * math.sin(0.5 * th)
        if err > self.p.min_motion:
            self._sse += err * err
            self._n += 1

    @property
    def sigma(self) -> float:
        return math.sqrt(self._sse / self._n)


__all__ = ["AdaptiveThreshold", "Registration", "RegisterParams", "ThresholdParams", "fit_score", "register"]
