"""A floor on string tension for discrete trajectory optimization: strings only pull.

The tracking cost knows nothing of the sign of the constraint forces, and the string
model is bilateral, so an optimum may make a string push. :class:`TensionFloor` adds

    ½ w sum_{k=1}^{N-1} sum_s max(0, T_min - T_ks)^2

over the strings ``s`` (the model's distance constraints, or a chosen subset), with the
tension ``T_ks = 2 L_ks lam_ks / dt`` [N] of :mod:`vitraj.dynamics.strings`, where the
string's length ``L`` replaces ``|p_a - p_b|`` (equal on the constraint, to the VI's
tolerance). Step 0 is left out: its multiplier only reproduces the initial velocity.

``lam_k`` is a function of ``(X_k, U_k)`` through the VI step; its derivatives are
those of the step's solution (:attr:`vitraj.dynamics.discrete.Linearization.dy`), so the
penalty's gradient is exact. Its Hessian is the Gauss-Newton one, ``w g g^T`` over the
steps below the floor (the second derivatives of ``lam`` are left out; they vanish with
the violation at an optimum that meets the floor).
"""

from __future__ import annotations

import numpy as np

from ..dynamics.strings import string_rows

__all__ = ["TensionFloor"]


class TensionFloor:
    """Soft lower bound on string tensions (module docstring).

    Parameters
    ----------
    system : DiscreteSystem
    min_tension : float
        ``T_min`` [N].
    weight : float
        ``w`` [1/N^2 per step].
    strings : sequence of str, optional
        Names of the distance constraints to hold (default: all).
    """

    def __init__(self, system, min_tension=0.0, weight=0.1, strings=None):
        self.system = system
        self.min_tension = float(min_tension)
        self.weight = float(weight)
        if not (np.isfinite(self.weight) and self.weight > 0):
            raise ValueError(f"weight must be positive and finite; got {weight}")
        m = system.model
        rows = string_rows(m)
        wanted = list(rows) if strings is None else list(strings)
        unknown = [s for s in wanted if s not in rows]
        if unknown:
            raise ValueError(f"{m.name}: no distance constraint named {unknown} (strings: {list(rows)})")
        if not wanted:
            raise ValueError(f"{m.name} has no strings (distance constraints) to hold")
        self.names = tuple(wanted)
        self.rows = np.array([rows[s][1] for s in wanted])
        # the length: a kinematic configuration's column in X, or a constant
        self.length_col = np.array([m.config_index(rows[s][0].length_config) if rows[s][0].length_config
                                    else -1 for s in wanted])
        self.length_fixed = np.array([rows[s][0].length for s in wanted], dtype=float)

    def _lengths(self, X):
        L = np.broadcast_to(self.length_fixed, (len(X), len(self.names))).copy()
        var = self.length_col >= 0
        L[:, var] = X[:, self.length_col[var]]
        return L

    def tensions(self, eta) -> np.ndarray:
        """``T`` (N, n_strings) [N] along ``eta`` (a DiscreteTrajectory)."""
        X, lam = eta.X[:-1], np.atleast_2d(eta.lam)
        return 2.0 * self._lengths(X) * lam[:, self.rows] / self.system.dt

    def _shortfall(self, eta):
        s = np.maximum(self.min_tension - self.tensions(eta), 0.0)
        s[0] = 0.0  # step 0: no physical tension
        return s

    def value(self, eta) -> float:
        s = self._shortfall(eta)
        return float(0.5 * self.weight * np.sum(s * s))

    def _jacobians(self, eta, lin):
        """``dT/dX_k`` (N, ns, nx) and ``dT/dU_k`` (N, ns, nU)."""
        sysd, dt = self.system, self.system.dt
        nq, nd = sysd.nq, sysd.nd
        X, lam = eta.X[:-1], np.atleast_2d(eta.lam)[:, self.rows]
        L = self._lengths(X)
        dlam = lin.dy[:, nd + self.rows, :]          # (N, ns, nq + nd + nu + nk)
        TX = np.zeros((len(X), len(self.names), sysd.nx))
        TX[:, :, :nq + nd] = 2.0 * L[:, :, None] * dlam[:, :, :nq + nd] / dt
        for j, col in enumerate(self.length_col):
            if col >= 0:
                TX[:, j, col] += 2.0 * lam[:, j] / dt
        TU = 2.0 * L[:, :, None] * dlam[:, :, nq + nd:] / dt
        return TX, TU

    def gradients(self, eta, lin):
        """``(d/dX_k, d/dU_k)`` of the penalty, shapes (N, nx) and (N, nU)."""
        s = self._shortfall(eta)
        TX, TU = self._jacobians(eta, lin)
        ws = -self.weight * s
        return np.einsum("ns,nsi->ni", ws, TX), np.einsum("ns,nsi->ni", ws, TU)

    def hessians(self, eta, lin):
        """Gauss-Newton ``(H_XX, H_XU, H_UU)`` over the steps below the floor."""
        active = (self._shortfall(eta) > 0) * self.weight
        TX, TU = self._jacobians(eta, lin)
        return (np.einsum("ns,nsi,nsj->nij", active, TX, TX), np.einsum("ns,nsi,nsj->nij", active, TX, TU),
                np.einsum("ns,nsi,nsj->nij", active, TU, TU))
