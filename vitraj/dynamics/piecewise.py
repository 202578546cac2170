"""Piecewise cubics on a grid of knots: the representation of every continuous-time
quantity (simulated trajectories, and in the continuous optimizer linearizations, gains,
Riccati and LQ solutions, cost gradients and weights; see docs/continuous.md, section 1).

A piecewise cubic with breakpoints ``t_0 < ... < t_n`` stores, for every interval
``[t_i, t_{i+1}]``, the coefficients of ``((c0 s + c1) s + c2) s + c3`` in the local time
``s = t - t_i``; the compiled ODE sweeps (:mod:`vitraj.dynamics.continuous_ode`) read
these arrays as they are.
"""

from __future__ import annotations

import bisect

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = ["Piecewise", "gauss_legendre"]

# 4-point Gauss-Legendre on [0, 1]: exact for polynomials of degree <= 7
_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def gauss_legendre(knots):
    """Nodes and weights of 4-point Gauss-Legendre quadrature on every interval between
    ``knots``: exact for piecewise polynomials of degree 7 on those knots (products of
    two piecewise cubics)."""
    tk = np.asarray(knots, float)
    h = np.diff(tk)
    return (tk[:-1, None] + h[:, None] * _GL_X).ravel(), (h[:, None] * _GL_W).ravel()


class Piecewise:
    """Vector-valued piecewise cubic ``p(t) = ((c0 s + c1) s + c2) s + c3``,
    ``s = t - t_i`` on ``[t_i, t_{i+1}]``, with fast scalar evaluation (for ODE
    right-hand sides) and vectorized evaluation. Outside ``[t_0, t_n]`` the end
    pieces are extended.

    Parameters
    ----------
    t : array (n+1,)
        Increasing breakpoints.
    c : array (n, 4, m)
        Coefficients, highest power first.
    """

    def __init__(self, t, c):
        self.t = np.asarray(t, dtype=float)
        self.c = np.ascontiguousarray(c, dtype=float)
        self._tl = self.t.tolist()
        self.n = len(self.t) - 1
        self.m = self.c.shape[2]

    @classmethod
    def hermite(cls, t, y, dy):
        """C¹ cubic Hermite interpolant of values ``y`` and slopes ``dy`` (n+1, m)."""
        t = np.asarray(t, float)
        y, dy = np.asarray(y, float), np.asarray(dy, float)
        h = np.diff(t)[:, None]
        y0, y1, d0, d1 = y[:-1], y[1:], dy[:-1], dy[1:]
        s = (y1 - y0) / h
        c2 = (3 * s - 2 * d0 - d1) / h
        c3 = (d0 + d1 - 2 * s) / h ** 2
        return cls(t, np.stack([c3, c2, d0, y0], axis=1))

    @classmethod
    def spline(cls, t, y):
        """Not-a-knot cubic spline through ``y`` (n+1, m) (linear for two knots)."""
        t = np.asarray(t, float)
        y = np.asarray(y, float).reshape(len(t), -1)
        if len(t) == 2:
            return cls.linear(t, y)
        cs = CubicSpline(t, y, axis=0)
        return cls(t, np.transpose(cs.c, (1, 0, 2)))

    @classmethod
    def linear(cls, t, y):
        t = np.asarray(t, float)
        y = np.asarray(y, float).reshape(len(t), -1)
        h = np.diff(t)[:, None]
        z = np.zeros_like(y[:-1])
        return cls(t, np.stack([z, z, (y[1:] - y[:-1]) / h, y[:-1]], axis=1))

    @classmethod
    def constant(cls, t, value):
        """The constant ``value`` (any shape, flattened) on the breakpoints ``t``."""
        t = np.asarray(t, float)
        v = np.asarray(value, float).ravel()
        c = np.zeros((len(t) - 1, 4, v.size))
        c[:, 3] = v
        return cls(t, c)

    @classmethod
    def stack(cls, parts):
        """Concatenate piecewise cubics with identical breakpoints along the value axis."""
        return cls(parts[0].t, np.concatenate([p.c for p in parts], axis=2))

    def derivative(self):
        c = self.c
        z = np.zeros_like(c[:, 0])
        return Piecewise(self.t, np.stack([z, 3 * c[:, 0], 2 * c[:, 1], c[:, 2]], axis=1))

    def at(self, t: float) -> np.ndarray:
        """Scalar evaluation, shape (m,)."""
        i = bisect.bisect_right(self._tl, t) - 1
        if i < 0:
            i = 0
        elif i >= self.n:
            i = self.n - 1
        s = t - self._tl[i]
        c = self.c[i]
        return ((c[0] * s + c[1]) * s + c[2]) * s + c[3]

    def __call__(self, t):
        """Evaluation at a scalar (shape (m,)) or an array of times (shape (len, m))."""
        tt = np.asarray(t, dtype=float)
        if tt.ndim == 0:
            return self.at(float(tt))
        i = np.clip(np.searchsorted(self.t, tt, side="right") - 1, 0, self.n - 1)
        s = (tt - self.t[i])[:, None]
        c = self.c[i]
        return ((c[:, 0] * s + c[:, 1]) * s + c[:, 2]) * s + c[:, 3]
