"""Quadratic tracking cost of discrete trajectories.

Convention (with the ½ factor, as trep's discrete optimizer)::

    h(X, U) = sum_{k<N} [ ½ (X_k - Xd_k)^T Q_k (X_k - Xd_k) + ½ (U_k - Ud_k)^T R_k (U_k - Ud_k) ]
              + ½ (X_N - Xd_N)^T P1 (X_N - Xd_N)

``Q`` is ``(nx, nx)`` or ``(N, nx, nx)``, ``R`` is ``(nU, nU)`` or ``(N, nU, nU)``;
``P1`` defaults to ``Q`` (its last entry). Layouts of ``X`` and ``U`` are those of
:mod:`vitraj.dynamics.discrete`. The seed paper writes the same cost without the ½;
its optimum is the same and its value is twice ours.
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
    """

    Xd: np.ndarray
    Ud: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P1: np.ndarray | None = None

    def __post_init__(self):
        self.Xd = np.asarray(self.Xd, dtype=float)
        self.Ud = np.asarray(self.Ud, dtype=float)
        N, nx = len(self.Ud), self.Xd.shape[1]
        if self.Xd.shape[0] != N + 1:
            raise ValueError(f"Xd must have N+1 = {N + 1} rows (Ud has N = {N}); got {self.Xd.shape[0]}")
        nU = self.Ud.shape[1]
        self.Q = _weights(self.Q, N, nx, "Q")
        self.R = _weights(self.R, N, nU, "R")
        P1 = self.Q[-1] if self.P1 is None else np.asarray(self.P1, dtype=float)
        self.P1 = np.diag(P1) if P1.ndim == 1 else P1
        if self.P1.shape != (nx, nx):
            raise ValueError(f"P1 must be ({nx}, {nx}); got {self.P1.shape}")

    @property
    def N(self) -> int:
        return len(self.Ud)

    def value(self, X, U) -> float:
        eX, eU = X[:-1] - self.Xd[:-1], U - self.Ud
        eN = X[-1] - self.Xd[-1]
        return float(0.5 * np.einsum("ni,nij,nj->", eX, self.Q, eX)
                     + 0.5 * np.einsum("ni,nij,nj->", eU, self.R, eU)
                     + 0.5 * eN @ self.P1 @ eN)

    def gradients(self, X, U):
        """``a_k = l_X`` (N, nx), ``b_k = l_U`` (N, nU), ``r_N = m_X`` (nx,)."""
        a = np.einsum("nij,nj->ni", self.Q, X[:-1] - self.Xd[:-1])
        b = np.einsum("nij,nj->ni", self.R, U - self.Ud)
        return a, b, self.P1 @ (X[-1] - self.Xd[-1])
