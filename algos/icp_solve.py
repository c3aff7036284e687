"""Small dense linear algebra of PL-ICP (see :mod:`algos.icp`) on Python floats.

Why not LAPACK: the systems are 3×3 and solved in every iteration of every match; Cramer's rule and
the closed-form eigenvalue on Python floats cost a fraction of a ``numpy.linalg`` call at this size.

Pure numpy: no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np


def solve3(h: List[List[float]], g: List[float]) -> Optional[Tuple[float, float, float]]:
    """Solve the symmetric 3×3 system ``h x = g`` by Cramer's rule; None when singular."""
    a, b, c = h[0]
    _, e, f = h[1]
    i = h[2][2]
    co0 = e * i - f * f
    co1 = c * f - b * i
    co2 = b * f - c * e
    det = a * co0 + b * co1 + c * co2
    if not (abs(det) > 1e-300):
        return None
    co4 = a * i - c * c
    co5 = b * c - a * f
    co8 = a * e - b * b
    g0, g1, g2 = g
    x0 = (co0 * g0 + co1 * g1 + co2 * g2) / det
    x1 = (co1 * g0 + co4 * g1 + co5 * g2) / det
    x2 = (co2 * g0 + co5 * g1 + co8 * g2) / det
    return x0, x1, x2


def eig3_min(a00: float, a11: float, a22: float, a01: float, a02: float, a12: float) -> float:
    """Smallest eigenvalue of a symmetric 3×3 matrix (trigonometric closed form)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    qm = (a00 + a11 + a22) / 3.0
    b00 = a00 - qm
    b11 = a11 - qm
    b22 = a22 - qm
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-30:
        return qm
    p = math.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    rr = det / (2.0 * p * p * p)
    rr = -1.0 if rr < -1.0 else (1.0 if rr > 1.0 else rr)
    phi = math.acos(rr) / 3.0
    return qm + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


def safe_inverse(m: np.ndarray, max_var: float = 1e6) -> np.ndarray:
    """Covariance from an information matrix: the inverse through its eigen-decomposition, with
    unconstrained directions (eigenvalue ~ 0: a corridor's axis) given variance ``max_var`` along
    their own eigenvector instead of poisoning every entry.

    When the smallest eigenvalue (closed form) is well above that floor no direction is clamped and
    the result is the plain inverse, computed by cofactors on Python floats (an eigen-decomposition
    costs tens of microseconds at this size, a noticeable part of a scan-to-scan match)."""
    (a, b, c), (_, e, f), (_, _, i) = (0.5 * (m + m.T)).tolist()
    if all(math.isfinite(v) for v in (a, b, c, e, f, i)) and eig3_min(a, e, i, b, c, f) > 1e3 / max_var:
        inv = solve3_inverse(a, b, c, e, f, i)
        if inv is not None:
            return inv
    sym = 0.5 * (m + m.T)
    try:
        lam, V = np.linalg.eigh(sym)
    except np.linalg.LinAlgError:
        return np.diag([max_var, max_var, max_var])
    if not np.all(np.isfinite(lam)):
        return np.diag([max_var, max_var, max_var])
    var = np.where(lam > 1.0 / max_var, 1.0 / np.maximum(lam, 1e-300), max_var)
    return (V * var[None, :]) @ V.T


def solve3_inverse(a: float, b: float, c: float, e: float, f: float, i: float) -> Optional[np.ndarray]:
    """Inverse of the symmetric 3×3 matrix [[a, b, c], [b, e, f], [c, f, i]] by cofactors."""
    co0 = e * i - f * f
    co1 = c * f - b * i
    co2 = b * f - c * e
    det = a * co0 + b * co1 + c * co2
    if not (det > 1e-300):
        return None
    co4 = a * i - c * c
    co5 = b * c - a * f
    co8 = a * e - b * b
    return np.array([[co0, co1, co2], [co1, co4, co5], [co2, co5, co8]]) / det
