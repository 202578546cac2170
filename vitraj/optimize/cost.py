"""Quadratic tracking cost of discrete trajectories.

Convention (with the ½ factor, as trep's discrete optimizer)::

    h(X, U) = sum_{k<N} [ ½ eX_k^T Q_k eX_k + eX_k^T S_k eU_k + ½ eU_k^T R_k eU_k ]
              + ½ eX_N^T P1 eX_N,        eX = X - Xd,  eU = U - Ud

``Q`` is ``(nx, nx)`` or ``(N, nx, nx)``, ``R`` is ``(nU, nU)`` or ``(N, nU, nU)``, the
optional cross weight ``S`` is ``(nx, nU)`` or ``(N, nx, nU)``; ``P1`` defaults to
``Q`` (its last entry). The cross weight expresses penalties on quantities that mix
state and input, such as the kinematic accelerations
(:func:`kinematic_acceleration_weights`). Layouts of ``X`` and ``U`` are those of
:mod:`vitraj.dynamics.discrete`. The seed paper writes the same cost without the ½;
its optimum is the same and its value is twice ours.

Optional soft limits (:class:`SoftLimits`) add, for rows ``r_k = CX X_k + CU U_k``
(``k < N``) with bounds ``lower <= r <= upper``, the one-sided quadratic penalty
``½ w_i (r_ki - upper_i)^2`` above and ``½ w_i (lower_i - r_ki)^2`` below. The cost is
then piecewise quadratic: :meth:`TrackingCost.hessians` gives its Hessian blocks at a
trajectory (the rows outside their bounds add ``w c c^T``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _weights(W, N, n, name):
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape == (n, n):
        return np.broadcast_to(W, (N, n, n))
    if W.shape == (N, n, n):
        return W
    raise ValueError(f"{name} must have shape ({n},), ({n}, {n}) or ({N}, {n}, {n}); got {W.shape}")


@dataclass
class TrackingCost:
    """Quadratic tracking cost (see module docstring).

    Parameters
    ----------
    Xd : (N+1, nx) desired states
    Ud : (N, nU) desired inputs
    Q, R : weights (diagonal vectors, matrices, or time-varying stacks)
    P1 : terminal weight (default: ``Q`` of the last step)
    S : cross weight, optional
    limits : SoftLimits, optional
    """

    Xd: np.ndarray
    Ud: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P1: np.ndarray | None = None
    S: np.ndarray | None = None
    limits: "SoftLimits | None" = None

    def __post_init__(self):
        self.Xd = np.asarray(self.Xd, dtype=float)
        self.Ud = np.asarray(self.Ud, dtype=float)
        N, nx = len(self.Ud), self.Xd.shape[1]
        if self.Xd.shape[0] != N + 1:
            raise ValueError(f"Xd must have N+1 = {N + 1} rows (Ud has N = {N}); got {self.Xd.shape[0]}")
        nU = self.Ud.shape[1]
        self.Q = _weights(self.Q, N, nx, "Q")
        self.R = _weights(self.R, N, nU, "R")
        if self.S is not None:
            S = np.asarray(self.S, dtype=float)
            if S.shape == (nx, nU):
                S = np.broadcast_to(S, (N, nx, nU))
            if S.shape != (N, nx, nU):
                raise ValueError(f"S must have shape ({nx}, {nU}) or ({N}, {nx}, {nU}); got {S.shape}")
            self.S = S
        P1 = self.Q[-1] if self.P1 is None else np.asarray(self.P1, dtype=float)
        self.P1 = np.diag(P1) if P1.ndim == 1 else P1
        if self.P1.shape != (nx, nx):
            raise ValueError(f"P1 must be ({nx}, {nx}); got {self.P1.shape}")
        if self.limits is not None and (self.limits.CX.shape[1], self.limits.CU.shape[1]) != (nx, nU):
            raise ValueError(f"limits rows must act on X ({nx}) and U ({nU}); got "
                             f"{self.limits.CX.shape[1]} and {self.limits.CU.shape[1]} columns")

    @property
    def N(self) -> int:
        return len(self.Ud)

    def value(self, X, U) -> float:
        eX, eU = X[:-1] - self.Xd[:-1], U - self.Ud
        eN = X[-1] - self.Xd[-1]
        cross = 0.0 if self.S is None else np.einsum("ni,nij,nj->", eX, self.S, eU)
        limits = 0.0 if self.limits is None else self.limits.value(X[:-1], U)
        return float(0.5 * np.einsum("ni,nij,nj->", eX, self.Q, eX) + cross
                     + 0.5 * np.einsum("ni,nij,nj->", eU, self.R, eU)
                     + 0.5 * eN @ self.P1 @ eN + limits)

    def gradients(self, X, U):
        """``a_k = l_X`` (N, nx), ``b_k = l_U`` (N, nU), ``r_N = m_X`` (nx,)."""
        eX, eU = X[:-1] - self.Xd[:-1], U - self.Ud
        a = np.einsum("nij,nj->ni", self.Q, eX)
        b = np.einsum("nij,nj->ni", self.R, eU)
        if self.S is not None:
            a = a + np.einsum("nij,nj->ni", self.S, eU)
            b = b + np.einsum("nji,nj->ni", self.S, eX)
        if self.limits is not None:
            ga, gb = self.limits.gradients(X[:-1], U)
            a, b = a + ga, b + gb
        return a, b, self.P1 @ (X[-1] - self.Xd[-1])

    def hessians(self, X, U):
        """``(Q, S, R, P1)``: the cost's Hessian blocks at ``(X, U)`` (stacks over
        ``k < N``; ``S`` may be None). Without limits these are the weights themselves."""
        if self.limits is None:
            return self.Q, self.S, self.R, self.P1
        HX, HXU, HU = self.limits.hessians(X[:-1], U)
        S = HXU if self.S is None else self.S + HXU
        return self.Q + HX, S, self.R + HU, self.P1


@dataclass
class SoftLimits:
    """Soft bounds ``lower <= CX X_k + CU U_k <= upper`` on rows of the stage variables,
    penalized by ``½ w (violation)^2`` (module docstring).

    Parameters
    ----------
    CX : (m, nx)
    CU : (m, nU)
    lower, upper : (m,), with ``-inf`` / ``inf`` for a missing side
    weight : (m,) or scalar
    names : m labels, for reports
    """

    CX: np.ndarray
    CU: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    names: tuple = ()

    def __post_init__(self):
        self.CX = np.atleast_2d(np.asarray(self.CX, dtype=float))
        self.CU = np.atleast_2d(np.asarray(self.CU, dtype=float))
        m = self.CX.shape[0]
        if self.CU.shape[0] != m:
            raise ValueError(f"CX and CU must have the same number of rows; got {m} and {self.CU.shape[0]}")
        self.lower = np.broadcast_to(np.asarray(self.lower, dtype=float), (m,)).copy()
        self.upper = np.broadcast_to(np.asarray(self.upper, dtype=float), (m,)).copy()
        self.weight = np.broadcast_to(np.asarray(self.weight, dtype=float), (m,)).copy()
        if np.any(self.lower > self.upper):
            raise ValueError("each lower bound must be <= its upper bound")
        if np.any(self.weight <= 0) or not np.all(np.isfinite(self.weight)):
            raise ValueError("limit weights must be positive and finite")
        self.names = tuple(self.names) if self.names else tuple(f"row {i}" for i in range(m))

    def rows(self, X, U) -> np.ndarray:
        """``r_k = CX X_k + CU U_k``, shape (N, m)."""
        return np.asarray(X, float) @ self.CX.T + np.asarray(U, float) @ self.CU.T

    def excess(self, X, U) -> np.ndarray:
        """Signed violation (N, m): ``r - upper`` above, ``r - lower`` below, else 0."""
        r = self.rows(X, U)
        return np.where(r > self.upper, r - self.upper, np.where(r < self.lower, r - self.lower, 0.0))

    def value(self, X, U) -> float:
        e = self.excess(X, U)
        return float(0.5 * np.sum(self.weight * e * e))

    def gradients(self, X, U):
        """``(d/dX_k, d/dU_k)`` of the penalty, shapes (N, nx) and (N, nU)."""
        we = self.weight * self.excess(X, U)
        return we @ self.CX, we @ self.CU

    def hessians(self, X, U):
        """``(H_XX, H_XU, H_UU)`` stacks over k: ``sum_i w_i c_i c_i^T`` over active rows."""
        active = (self.excess(X, U) != 0.0) * self.weight  # (N, m)
        HX = np.einsum("nm,mi,mj->nij", active, self.CX, self.CX)
        HXU = np.einsum("nm,mi,mj->nij", active, self.CX, self.CU)
        HU = np.einsum("nm,mi,mj->nij", active, self.CU, self.CU)
        return HX, HXU, HU

    def worst(self, X, U) -> dict:
        """Per row name: the largest violation (>= 0) over the trajectory."""
        e = np.abs(self.excess(X, U)).max(axis=0) if len(U) else np.zeros(len(self.names))
        return {n: float(v) for n, v in zip(self.names, e)}


def kinematic_acceleration_weights(system, weight):
    """``(Q, S, R)`` terms of ``½ sum_k weight_j a_kj^2`` on the kinematic accelerations
    ``a_k = (rho_k - q_k[K] - dt v_k) / dt^2`` (a linear map of ``(X_k, U_k)``), to add to
    a :class:`TrackingCost`'s weights. It keeps string motion smooth, as the
    continuous formulation does by weighting string accelerations (its inputs).

    ``weight``: scalar or per kinematic configuration (``nk``)."""
    nq, nd, nk, nu, dt = system.nq, system.nd, system.nk, system.nu, system.dt
    w = np.broadcast_to(np.asarray(weight, dtype=float), (nk,))
    CX = np.zeros((nk, system.nx))
    CU = np.zeros((nk, system.nU))
    CX[np.arange(nk), system.K] = -1.0 / dt ** 2
    CX[np.arange(nk), nq + nd + np.arange(nk)] = -1.0 / dt
    CU[np.arange(nk), nu + np.arange(nk)] = 1.0 / dt ** 2
    W = np.diag(w)
    return CX.T @ W @ CX, CX.T @ W @ CU, CU.T @ W @ CU
