"""Costs of continuous trajectories, as sums of terms (docs/continuous.md, section 1).

Convention, with the ½ of :mod:`vitraj.optimize.cost`: a term contributes
``∫_0^T l(x, u) dt + m(x(T))``; the tracking term is

    l = ½ (x - xd)ᵀ Q (x - xd) + ½ (u - ud)ᵀ R (u - ud),   m = ½ (x(T) - xd(T))ᵀ P1 (x(T) - xd(T))

(the seed paper writes it without ½: same optimum, twice the value). State ``x = (q, dq)``
and input ``u = (u, ddq^K)`` as :mod:`vitraj.dynamics.continuous`.

A term is any object with

* ``value(traj) -> float``;
* ``gradients(traj) -> (a, b, r_T)``: ``a = l_x`` and ``b = l_u`` along ``traj`` as
  :class:`~vitraj.dynamics.piecewise.Piecewise` on ``traj.t`` (``nx`` and ``nuc``
  values), ``r_T = m_x`` (nx,);
* ``hessians(traj) -> (Q, S, R, P_T)``: ``l_xx``, ``l_xu`` (or None), ``l_uu``, ``m_xx``,
  each a constant array or a Piecewise on ``traj.t`` (flattened row-major).

:class:`ContinuousCost` sums terms; the optimizer
(:class:`~vitraj.optimize.continuous.ContinuousProblem`) uses only these three methods, so
further terms (penalties, barriers) add without touching it.
"""

from __future__ import annotations

import numpy as np

from ..dynamics.piecewise import Piecewise, gauss_legendre

__all__ = ["ContinuousTrackingCost", "ContinuousCost", "on_knots", "directional_derivative"]


def _mat(W, n, name):
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n},) or ({n}, {n}); got {W.shape}")
    return W


def on_knots(pp: Piecewise, t) -> Piecewise:
    """``pp`` on the knots ``t``: itself when its breakpoints are ``t``, else the cubic
    Hermite interpolant of its values and slopes at ``t``."""
    t = np.asarray(t, float)
    if len(pp.t) == len(t) and np.array_equal(pp.t, t):
        return pp
    return Piecewise.hermite(t, pp(t), pp.derivative()(t))


def directional_derivative(gradients, traj, z, zdot, v, vdot=None) -> float:
    """``Dh . zeta = ∫ a.z + b.v dt + r_T.z(T)`` for the direction with knot values ``z``,
    slopes ``zdot`` (Hermite) and inputs ``v`` (Hermite with slopes ``vdot``, or the
    spline), by 4-point Gauss-Legendre on the knots: exact for the tracking term, whose
    ``a``, ``b`` are piecewise cubics there."""
    a, b, r_T = gradients
    t = traj.t
    tq, wq = gauss_legendre(t)
    zq = Piecewise.hermite(t, z, zdot)(tq)
    vq = (Piecewise.spline(t, v) if vdot is None else Piecewise.hermite(t, v, vdot))(tq)
    return float(wq @ (np.einsum("ni,ni->n", a(tq), zq) + np.einsum("ni,ni->n", b(tq), vq)) + r_T @ z[-1])


class ContinuousTrackingCost:
    """Quadratic tracking term with constant weights (module docstring).

    Parameters
    ----------
    t : array (n+1,)
        Knots of the desired trajectory (``t[0] = 0``, ``t[-1] = T``).
    xd : array (n+1, nx)
        Desired states.
    ud : array (n+1, nuc)
        Desired inputs.
    Q, R : array
        State and input weights (diagonal vectors or matrices), constant in time.
    P1 : array, optional
        Terminal weight (default ``Q``).
    xd_dot : array (n+1, nx), optional
        Slopes of ``xd``: when given, ``xd(t)`` is their cubic Hermite interpolant,
        otherwise the not-a-knot cubic spline of ``xd``. ``ud(t)`` is always the
        spline of ``ud``.
    """

    def __init__(self, t, xd, ud, Q, R, P1=None, xd_dot=None):
        self.t = np.asarray(t, dtype=float)
        self.xd = np.asarray(xd, dtype=float)
        self.ud = np.asarray(ud, dtype=float).reshape(len(self.t), -1)
        n1, nx = self.xd.shape
        if n1 != len(self.t):
            raise ValueError(f"xd must have {len(self.t)} rows (one per knot), got {n1}")
        self.nx, self.nuc = nx, self.ud.shape[1]
        self.Q = _mat(Q, nx, "Q")
        self.R = _mat(R, self.nuc, "R")
        self.P1 = self.Q.copy() if P1 is None else _mat(P1, nx, "P1")
        self.xd_pp = (Piecewise.spline(self.t, self.xd) if xd_dot is None
                      else Piecewise.hermite(self.t, self.xd, xd_dot))
        self.ud_pp = Piecewise.spline(self.t, self.ud)

    @property
    def T(self) -> float:
        return float(self.t[-1])

    def _quadrature(self, tk):
        tk = np.union1d(np.asarray(tk, float), self.t)
        return gauss_legendre(tk[(tk >= self.t[0]) & (tk <= self.T)])

    def value(self, traj) -> float:
        """Cost of a trajectory (exact for its piecewise-cubic interpolants)."""
        return self.value_of(traj.x_pp, traj.u_pp, traj.t)

    def value_of(self, x_of_t, u_of_t, knots) -> float:
        """Cost of arbitrary vectorized callables ``x(t)``, ``u(t)``; the quadrature
        uses 4 Gauss points on every interval between ``knots`` and the desired knots."""
        tq, wq = self._quadrature(knots)
        ex = x_of_t(tq) - self.xd_pp(tq)
        eu = u_of_t(tq) - self.ud_pp(tq)
        run = 0.5 * (np.einsum("ni,ij,nj->n", ex, self.Q, ex) + np.einsum("ni,ij,nj->n", eu, self.R, eu))
        eT = np.asarray(x_of_t(np.array([self.T])))[0] - self.xd[-1]
        return float(wq @ run + 0.5 * eT @ self.P1 @ eT)

    def gradients(self, traj):
        """``a = Q (x - xd)``, ``b = R (u - ud)`` as Piecewise on ``traj.t`` (exact when
        the desired knots are the trajectory's), and ``r_T = P1 (x(T) - xd(T))``."""
        t = traj.t
        ex = traj.x_pp.c - on_knots(self.xd_pp, t).c
        eu = traj.u_pp.c - on_knots(self.ud_pp, t).c
        a = Piecewise(t, ex @ self.Q.T)
        b = Piecewise(t, eu @ self.R.T)
        return a, b, self.P1 @ (traj.x[-1] - self.xd[-1])

    def hessians(self, traj):
        """The constant weights ``(Q, None, R, P1)``."""
        return self.Q, None, self.R, self.P1


def _sum_blocks(blocks, t):
    blocks = [b for b in blocks if b is not None]
    if not blocks:
        return None
    if all(not isinstance(b, Piecewise) for b in blocks):
        return sum(np.asarray(b, float) for b in blocks)
    out = np.zeros_like(next(b for b in blocks if isinstance(b, Piecewise)).c)
    for b in blocks:
        if isinstance(b, Piecewise):
            out += on_knots(b, t).c
        else:
            out[:, 3] += np.asarray(b, float).ravel()
    return Piecewise(t, out)


class ContinuousCost:
    """The sum of cost terms (module docstring); ``terms[0]`` sets ``t``, ``nx``,
    ``nuc`` and ``T``."""

    def __init__(self, terms):
        self.terms = list(terms)
        if not self.terms:
            raise ValueError("a cost needs at least one term")
        first = self.terms[0]
        self.t, self.nx, self.nuc = first.t, first.nx, first.nuc

    @property
    def T(self) -> float:
        return float(self.t[-1])

    def value(self, traj) -> float:
        return float(sum(term.value(traj) for term in self.terms))

    def gradients(self, traj):
        parts = [term.gradients(traj) for term in self.terms]
        t = traj.t
        a = Piecewise(t, sum(on_knots(p[0], t).c for p in parts))
        b = Piecewise(t, sum(on_knots(p[1], t).c for p in parts))
        return a, b, sum(np.asarray(p[2], float) for p in parts)

    def hessians(self, traj):
        parts = [term.hessians(traj) for term in self.terms]
        return tuple(_sum_blocks([p[i] for p in parts], traj.t) for i in range(4))
