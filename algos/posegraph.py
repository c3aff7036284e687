"""A 2D pose graph (SE(2) nodes, relative-pose edges) and its sparse Levenberg-Marquardt solver.

Why hand-written: the problem has a fixed, known structure (each edge touches two nodes, three rows
each), so its Jacobian is built in one vectorised pass as a ``scipy.sparse`` matrix and the normal
equations ``JᵀΩJ dx = -JᵀΩe`` are solved with ``scipy.sparse.linalg.spsolve`` (SuperLU with a
fill-reducing ordering). A 3,500-node / 3,900-edge graph takes a few hundred ms per solve here;
``scipy.optimize.least_squares`` with finite differences did not converge in 50 evaluations.

Model. Node ``i`` is the pose ``x_i = (x, y, yaw)`` of a keyframe in the map frame. Edge ``(i, j, z,
Ω)`` says ``x_j`` seen from ``x_i`` is ``z`` with information ``Ω`` (3×3, x/y/yaw in the frame of
``x_i``). Residual: ``e = (R_zᵀ (R_iᵀ (t_j - t_i) - t_z), wrap(θ_j - θ_i - θ_z))``. The first node is
the anchor (its columns are removed: the gauge is fixed, and the others move relative to it).

Robust kernel (loop edges only): dynamic covariance scaling (Agarwal et al., ICRA 2013). Each loop
edge's information is scaled by ``s²`` with ``s = min(1, 2Φ / (Φ + χ²))``, ``χ² = eᵀΩ_g e`` at the
current estimate. An edge that agrees with the rest keeps ``s = 1``; a false loop, which would
need the odometry chain to bend far, gets ``χ²`` large and ``s`` small, so it cannot pull the map.
Odometry edges are not scaled: they are the graph's backbone and there is one per node.

Why a separate gate information ``Ω_g`` (given with the edge, default its own ``Ω``): before a loop
is closed its residual is the drift accumulated along the chain between its two nodes, which can be
metres while the match itself is good to centimetres. Judged by ``Ω`` alone a true loop after a long
walk would look as wrong as a false one and never be closed. ``Ω_g`` is the information of the
match *plus* the chain's expected drift (the caller knows the distance travelled), so ``χ²`` asks
"is this residual plausible given how far we walked", which a false loop across a building fails.
Weights are held fixed within one LM step (iteratively reweighted least squares) and recomputed
at each accepted step.

Pure numpy/scipy (algos/): no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from algos import se2

ODOM = 0
LOOP = 1


@dataclass(frozen=True)
class PoseGraphParams:
    """Solver settings. No defaults here: they live in the ``[slam]`` settings
    (runtime/settings/slam.py)."""

    #: Gauss-Newton/LM iterations per :meth:`PoseGraph.optimize` call (bounds its time).
    max_iterations: int
    #: Stop when the largest step is below this (m, and rad for yaw).
    epsilon: float
    #: Dynamic covariance scaling Φ (in χ² units; 0 = no robust kernel on loop edges).
    dcs_phi: float
    #: Initial Levenberg-Marquardt damping (relative to the diagonal of H).
    lm_lambda: float


@dataclass
class SolveStats:
    """What one :meth:`PoseGraph.optimize` did."""

    iterations: int = 0
    chi2_before: float = 0.0
    chi2_after: float = 0.0
    seconds: float = 0.0
    nodes: int = 0
    edges: int = 0
    #: loop edges whose DCS scale fell below 0.5 (effectively rejected)
    downweighted: int = 0
    converged: bool = False
    #: stopped by ``max_seconds`` before ``max_iterations`` or convergence
    timed_out: bool = False


@dataclass
class PoseGraph:
    """Nodes and edges, kept in growable arrays (see the module doc for the model)."""

    params: PoseGraphParams
    poses: List[np.ndarray] = field(default_factory=list)
    ei: List[int] = field(default_factory=list)
    ej: List[int] = field(default_factory=list)
    ez: List[np.ndarray] = field(default_factory=list)
    eo: List[np.ndarray] = field(default_factory=list)
    ekind: List[int] = field(default_factory=list)
    egate: List[np.ndarray] = field(default_factory=list)
    last: SolveStats = field(default_factory=SolveStats)
    #: how many of the edges are loops (callers ask per scan: "is there a loop yet?")
    loops: int = 0

    # -- building ----------------------------------------------------------------------------------
    def add_node(self, pose: Sequence[float]) -> int:
        """A new node at ``pose`` (the initial estimate); returns its index."""
        self.poses.append(np.array([float(v) for v in pose], dtype=np.float64))
        return len(self.poses) - 1

    def add_edge(
        self, i: int, j: int, z: Sequence[float], information: np.ndarray, kind: int = ODOM,
        gate_information: Optional[np.ndarray] = None,
    ) -> int:
        """An edge ``x_j`` seen from ``x_i`` is ``z`` (information 3×3); ``gate_information`` is what
        the robust kernel judges a loop edge's residual with (see the module doc). Returns its index."""
        n = len(self.poses)
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ValueError(f"edge {i}->{j} outside the graph's {n} nodes")
        om = np.asarray(information, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(om)):
            raise ValueError("edge information is not finite")
        self.ei.append(int(i))
        self.ej.append(int(j))
        self.ez.append(np.array([float(v) for v in z], dtype=np.float64))
        self.eo.append(0.5 * (om + om.T))
        self.ekind.append(int(kind))
        self.loops += int(kind) == LOOP
        g = om if gate_information is None else np.asarray(gate_information, dtype=np.float64).reshape(3, 3)
        self.egate.append(0.5 * (g + g.T))
        return len(self.ei) - 1

    def pose_array(self) -> np.ndarray:
        return np.array(self.poses, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.poses)

    def loop_count(self) -> int:
        return self.loops

    # -- residuals ---------------------------------------------------------------------------------
    def _arrays(self):  # type: ignore[no-untyped-def]
        return (np.array(self.ei, dtype=np.int64), np.array(self.ej, dtype=np.int64),
                np.array(self.ez, dtype=np.float64).reshape(-1, 3), np.array(self.eo, dtype=np.float64).reshape(-1, 3, 3),
                np.array(self.ekind, dtype=np.int64), np.array(self.egate, dtype=np.float64).reshape(-1, 3, 3))

    @staticmethod
    def residuals(X: np.ndarray, ei: np.ndarray, ej: np.ndarray, ez: np.ndarray) -> np.ndarray:
        """``e`` per edge (E, 3) at poses ``X`` (see the module doc)."""
        xi, xj = X[ei], X[ej]
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = np.cos(ez[:, 2]), np.sin(ez[:, 2])
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        lx = ci * dx + si * dy - ez[:, 0]
        ly = -si * dx + ci * dy - ez[:, 1]
        e = np.empty((ei.shape[0], 3))
        e[:, 0] = cz * lx + sz * ly
        e[:, 1] = -sz * lx + cz * ly
        e[:, 2] = se2.wrap(xj[:, 2] - xi[:, 2] - ez[:, 2])
        return e

    @staticmethod
    def _jacobians(X: np.ndarray, ei: np.ndarray, ej: np.ndarray, ez: np.ndarray):  # type: ignore[no-untyped-def]
        """``A = ∂e/∂x_i`` and ``B = ∂e/∂x_j`` per edge, (E, 3, 3) each."""
        xi, xj = X[ei], X[ej]
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = np.cos(ez[:, 2]), np.sin(ez[:, 2])
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        E = ei.shape[0]
        # M = R_zᵀ R_iᵀ  (rotation by -(θ_z + θ_i))
        c, s = ci * cz - si * sz, si * cz + ci * sz
        B = np.zeros((E, 3, 3))
        B[:, 0, 0], B[:, 0, 1] = c, s
        B[:, 1, 0], B[:, 1, 1] = -s, c
        B[:, 2, 2] = 1.0
        A = -B.copy()
        # ∂/∂θ_i of M (t_j - t_i): M' = d/dθ R(-(θ_z+θ_i)) applied
        A[:, 0, 2] = -s * dx + c * dy
        A[:, 1, 2] = -c * dx - s * dy
        return A, B

    def chi2(self) -> float:
        if not self.ei:
            return 0.0
        ei, ej, ez, eo, _, _ = self._arrays()
        e = self.residuals(self.pose_array(), ei, ej, ez)
        return float(np.einsum("ei,eij,ej->", e, eo, e))

    def _scales(self, e: np.ndarray, eg: np.ndarray, kind: np.ndarray) -> np.ndarray:
        """Per-edge factor on the information: DCS ``s²`` for loop edges, 1 for odometry."""
        phi = self.params.dcs_phi
        w = np.ones(e.shape[0])
        if phi <= 0.0:
            return w
        loop = kind == LOOP
        if np.any(loop):
            c2 = np.einsum("ei,eij,ej->e", e[loop], eg[loop], e[loop])
            s = np.minimum(1.0, 2.0 * phi / (phi + c2))
            w[loop] = s * s
        return w

    # -- solving -----------------------------------------------------------------------------------
    def _normal_equations(self, X: np.ndarray, arr):  # type: ignore[no-untyped-def]
        """(H, b, weighted χ², weights) at ``X`` for the free nodes (all but node 0)."""
        ei, ej, ez, eo, kind, eg = arr
        n = X.shape[0]
        e = self.residuals(X, ei, ej, ez)
        w = self._scales(e, eg, kind)
        om = eo * w[:, None, None]
        A, B = self._jacobians(X, ei, ej, ez)
        chi2 = float(np.einsum("ei,eij,ej->", e, om, e))
        # blocks: H_ii += AᵀΩA, H_ij += AᵀΩB, H_jj += BᵀΩB; b_i += AᵀΩe, b_j += BᵀΩe
        AtO = np.einsum("eki,ekl->eil", A, om)
        BtO = np.einsum("eki,ekl->eil", B, om)
        Hii = np.einsum("eil,elj->eij", AtO, A)
        Hij = np.einsum("eil,elj->eij", AtO, B)
        Hjj = np.einsum("eil,elj->eij", BtO, B)
        bi = np.einsum("eil,el->ei", AtO, e)
        bj = np.einsum("eil,el->ei", BtO, e)
        r3 = np.arange(3)
        rr = np.repeat(r3, 3)
        cc = np.tile(r3, 3)

        def blk(a: np.ndarray, b: np.ndarray):  # type: ignore[no-untyped-def]
            return ((3 * a)[:, None] + rr[None, :]).ravel(), ((3 * b)[:, None] + cc[None, :]).ravel()

        rows, cols, vals = [], [], []
        for (a, b_), M in (((ei, ei), Hii), ((ej, ej), Hjj), ((ei, ej), Hij), ((ej, ei), np.transpose(Hij, (0, 2, 1)))):
            r, c = blk(a, b_)
            rows.append(r)
            cols.append(c)
            vals.append(M.reshape(-1))
        H = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n)).tocsc()
        b = np.zeros(3 * n)
        np.add.at(b, (3 * ei)[:, None] + r3[None, :], bi)
        np.add.at(b, (3 * ej)[:, None] + r3[None, :], bj)
        return H[3:, 3:], b[3:], chi2, w

    def _weighted_chi2(self, X: np.ndarray, arr, w: np.ndarray) -> float:  # type: ignore[no-untyped-def]
        ei, ej, ez, eo = arr[:4]
        e = self.residuals(X, ei, ej, ez)
        return float(np.einsum("ei,eij,ej,e->", e, eo, e, w))

    def optimize(self, max_iterations: int = 0, max_seconds: float = 0.0) -> SolveStats:
        """Levenberg-Marquardt from the current estimate, at most ``max_iterations`` (default: the
        params') steps; node 0 stays fixed. ``max_seconds`` > 0 also stops it after the first step
        that ends past that much time (a live solve must not hold its worker for long: the next
        solve goes on from where this one stopped). Returns (and keeps in ``last``) what it did."""
        prm = self.params
        t0 = time.perf_counter()
        st = SolveStats(nodes=len(self.poses), edges=len(self.ei))
        if len(self.poses) < 2 or not self.ei:
            self.last = st
            return st
        arr = self._arrays()
        X = self.pose_array()
        iters = max_iterations if max_iterations > 0 else prm.max_iterations
        lam = prm.lm_lambda
        H, b, chi2, w = self._normal_equations(X, arr)
        st.chi2_before = chi2
        for it in range(iters):
            d = H.diagonal()
            Hd = H + sp.diags(lam * np.maximum(d, 1e-9), format="csc")
            dx = spsolve(Hd, -b)
            if not np.all(np.isfinite(dx)):
                break
            Xn = X.copy()
            Xn[1:] += dx.reshape(-1, 3)
            Xn[:, 2] = se2.wrap(Xn[:, 2])
            new = self._weighted_chi2(Xn, arr, w)  # weights of this linearisation (IRLS)
            st.iterations = it + 1
            if new <= chi2:
                X = Xn
                lam = max(lam / 3.0, 1e-9)
                step = float(np.max(np.abs(dx))) if dx.size else 0.0
                H, b, chi2, w = self._normal_equations(X, arr)
                if step < prm.epsilon:
                    st.converged = True
                    break
            else:
                lam *= 4.0
                if lam > 1e8:
                    break
            if max_seconds > 0 and time.perf_counter() - t0 >= max_seconds:
                st.timed_out = True
                break
        self.poses = [row.copy() for row in X]
        st.chi2_after = chi2
        st.downweighted = int(np.count_nonzero((arr[4] == LOOP) & (w < 0.25)))
        st.seconds = time.perf_counter() - t0
        self.last = st
        return st

    def edge_scales(self) -> np.ndarray:
        """The robust kernel's current factor per edge (1 for odometry edges)."""
        if not self.ei:
            return np.zeros(0)
        ei, ej, ez, _, kind, eg = self._arrays()
        return self._scales(self.residuals(self.pose_array(), ei, ej, ez), eg, kind)


def information_from_covariance(cov: np.ndarray, floor: Sequence[float]) -> np.ndarray:
    """The information of a matcher covariance, with each standard deviation at least ``floor``
    (x, y, yaw): a matcher's covariance is optimistic (it knows only the scan's noise, not the
    map's), and a near-singular one would make one edge dominate the graph."""
    c = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    c = 0.5 * (c + c.T)
    if not np.all(np.isfinite(c)):
        c = np.diag([1e2, 1e2, 1e2])
    c = c + np.diag([float(f) * float(f) for f in floor])
    try:
        om = np.linalg.inv(c)
    except np.linalg.LinAlgError:
        om = np.diag([1.0 / (float(f) * float(f)) for f in floor])
    return 0.5 * (om + om.T)


def gate_information(loop_information: np.ndarray, distance: float, xy_per_m: float, yaw_per_m: float) -> np.ndarray:
    """The kernel's information for a loop edge whose nodes are ``distance`` m of travel apart: the
    loop's covariance plus the drift an odometry chain that long is expected to have (standard
    deviations ``xy_per_m`` and ``yaw_per_m`` per metre, growing linearly as heading errors do)."""
    cov = np.linalg.inv(np.asarray(loop_information, dtype=np.float64).reshape(3, 3))
    d = max(float(distance), 0.0)
    cov = cov + np.diag([(xy_per_m * d) ** 2, (xy_per_m * d) ** 2, (yaw_per_m * d) ** 2])
    om = np.linalg.inv(cov)
    return 0.5 * (om + om.T)


def stats_dict(st: SolveStats) -> Dict[str, float]:
    """JSON-friendly :class:`SolveStats`."""
    return {
        "iterations": st.iterations, "chi2_before": round(st.chi2_before, 3), "chi2_after": round(st.chi2_after, 3),
        "seconds": round(st.seconds, 4), "nodes": st.nodes, "edges": st.edges,
        "downweighted": st.downweighted, "converged": st.converged, "timed_out": st.timed_out,
    }


__all__ = ["LOOP", "ODOM", "PoseGraph", "PoseGraphParams", "SolveStats", "gate_information", "information_from_covariance", "stats_dict"]
