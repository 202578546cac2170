"""The continuous time base for :func:`vitraj.optimize.pronto.optimize` (the seed paper's
method): trajectories of ``xdot = f(x, u_c)`` (:mod:`vitraj.dynamics.continuous`),
time-varying continuous LQR projection gains, and the continuous LQ descent problem.

Conventions (stated here once)
------------------------------
* State ``x = (q, dq)`` (``nx = 2 nq``), input ``u_c = (u, ddq^K)`` (force inputs, then
  kinematic accelerations), as in :mod:`vitraj.dynamics.continuous`. Time in s.
* Tracking cost, with the ½ of :mod:`vitraj.optimize.cost`::

      h(x, u) = ∫_0^T [ ½ (x - xd)ᵀ Q (x - xd) + ½ (u - ud)ᵀ R (u - ud) ] dt
                + ½ (x(T) - xd(T))ᵀ P1 (x(T) - xd(T))

  (the seed paper writes it without ½: same optimum, twice the value).
* Projection ``P(alpha, mu) = (x, u)``: ``x(0) = alpha(0)``,
  ``u = mu + K(t) (alpha - x)``, ``xdot = f(x, u)``, integrated by
  :func:`scipy.integrate.solve_ivp` (``rtol``, ``atol``). ``K`` is the
  time-varying LQR gain (:func:`~vitraj.control.tv_clqr`, weights ``Q_proj``,
  ``R_proj``, ``P_proj``) about the current trajectory, redesigned every iteration.
* Tangent space ``zdot = A z + B v``, ``z(0) = 0``;
  ``Dg.zeta = ∫ aᵀz + bᵀv dt + r_Tᵀ z(T)`` with ``a = Q (x - xd)``,
  ``b = R (u - ud)``, ``r_T = P1 (x(T) - xd(T))``. The descent direction solves the
  LQ problem ``min Dg.zeta + ½ q(zeta, zeta)`` by :func:`~vitraj.control.solve_clq`:
  steepest (``Q = R = P = I``), quasi-Newton (the cost Hessians ``Q, R, P1``) or
  Newton (``Q + lam.f_xx``, ``S = lam.f_xu``, ``R + lam.f_uu``, ``P1``) with the
  costate of the closed loop ``lam' = -(A - B K)ᵀ lam - a + Kᵀ b``,
  ``lam(T) = r_T``. A Newton model that is not positive definite on the tangent space
  shows as a finite escape of its Riccati solution; the integration is stopped there
  and :class:`~vitraj.control.NotPositiveDefiniteError` makes the loop fall back to
  quasi-Newton. ``f`` is affine in ``u_c``, so ``lam.f_uu = 0``.
* Failures of the projection (singular KKT matrix when a string tears the arm straight,
  step-size collapse, too many evaluations) raise :class:`ProjectionError`, a
  :class:`~vitraj.dynamics.vi.ConvergenceError`, which the line search counts as a
  rejected step.

Representation of trajectories
------------------------------
A trajectory is a continuous object, stored on a fixed grid of *knots*
``t_0 = 0 < ... < t_n = T`` (by default the desired trajectory's grid): the state is
the C¹ cubic Hermite interpolant of the knot values with the exact slopes
``xdot_k = f(x_k, u_k)``; the input is the not-a-knot cubic spline of the knot values.
The ODEs themselves (projection: DOP853; Riccati, costate, LQ: LSODA, which switches to
BDF where the high-gain LQ closed loop is stiff) are integrated with adaptive,
error-controlled steps that do not depend on the knots; only their results are stored
at the knots. Features faster than the knot spacing (e.g. a string "whip") are not
represented: refine the knots (``ContinuousProblem(knots=...)``) for such motions. Evaluate a trajectory anywhere with ``x_at(t)``, ``u_at(t)``, or
sample it on a discrete grid with ``sample(times)``. The cost integral is evaluated
exactly for these piecewise polynomials (4-point Gauss-Legendre on every interval
between the knots of the trajectory and of the desired trajectory).

Constraint drift
----------------
The index-1 dynamics keep ``h = 0`` only up to integration error. The drift is
controlled by Baumgarte stabilization in the dynamics (``ContinuousDynamics(model,
baumgarte=(alpha, beta))``, recommended) and/or by projecting the stored knot states
onto ``h = 0, Dh dq = 0`` (``project_knots=True``); it is measured before any
projection and reported in ``trajectory.info["drift"]``.
"""

from __future__ import annotations

import bisect
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from ..control import NotPositiveDefiniteError, solve_clq, tv_clqr
from ..dynamics.continuous import ContinuousDynamics, KKTSingularError
from ..dynamics.vi import ConvergenceError
from .pronto import optimize

__all__ = [
    "Piecewise",
    "ContinuousTrajectory",
    "ContinuousTrackingCost",
    "ContinuousProblem",
    "ProjectionError",
    "desired_states",
    "initial_trajectory",
    "simulate",
]

# 4-point Gauss-Legendre on [0, 1]
_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


class _Escape(Exception):
    def __init__(self, t):
        super().__init__(t)
        self.t = float(t)


class ProjectionError(ConvergenceError):
    """The projection's integration failed (singular KKT matrix, non-finite state,
    step size collapse, or too many evaluations): the curve left the projection's
    domain. A :class:`~vitraj.dynamics.vi.ConvergenceError`, so the line search
    treats it as a rejected step."""

    def __init__(self, t, reason):
        RuntimeError.__init__(self, f"continuous projection failed at t = {t:.6g} s: {reason}")
        self.step, self.residual, self.iterations, self.reason = -1, float("nan"), 0, reason
        self.t = float(t)


# --------------------------------------------------------------------------
# piecewise cubics
# --------------------------------------------------------------------------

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


def _matrix_fn(pp, shape):
    def fn(t):
        return pp.at(t).reshape(shape)
    return fn


class _Memo:
    """Evaluates several piecewise cubics at one time and keeps the last result, so the
    many callables an ODE right-hand side asks for at the same ``t`` cost one lookup."""

    def __init__(self, *pps):
        self.pps = pps
        self.t = None
        self.vals = None

    def __call__(self, t):
        if t != self.t:
            self.vals = [p.at(t) for p in self.pps]
            self.t = t
        return self.vals


class _Along:
    """Callables ``A(t), B(t), a(t), b(t)`` along a trajectory (one memoized lookup)."""

    def __init__(self, eta, lin, cost):
        nx, nuc = cost.nx, cost.nuc
        self.nx, self.nuc = nx, nuc
        self.memo = _Memo(Piecewise.stack([lin.A_pp, lin.B_pp, eta.x_pp, eta.u_pp]),
                          Piecewise.stack([cost.xd_pp, cost.ud_pp]))
        self.iB = nx * nx
        self.ix = self.iB + nx * nuc
        self.iu = self.ix + nx
        self.Q, self.R = cost.Q, cost.R
        self.rT = cost.P1 @ (eta.x[-1] - cost.xd[-1])

    def A(self, t):
        return self.memo(t)[0][:self.iB].reshape(self.nx, self.nx)

    def B(self, t):
        return self.memo(t)[0][self.iB:self.ix].reshape(self.nx, self.nuc)

    def a(self, t):
        w, d = self.memo(t)
        return self.Q @ (w[self.ix:self.iu] - d[:self.nx])

    def b(self, t):
        w, d = self.memo(t)
        return self.R @ (w[self.iu:] - d[self.nx:])


# --------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------

@dataclass
class ContinuousTrajectory:
    """An (admissible) continuous trajectory stored at knots (see module docstring).

    Attributes
    ----------
    t : ndarray (n+1,)
        Knot times (s).
    x : ndarray (n+1, nx)
        States at the knots.
    xdot : ndarray (n+1, nx)
        ``f(x, u)`` at the knots (the Hermite slopes).
    u : ndarray (n+1, nuc)
        Inputs at the knots.
    lam : ndarray (n+1, nc)
        Constraint multipliers at the knots.
    info : dict
        ``nfev``, ``drift`` (max ``|h|`` and ``|Dh dq|`` before any knot projection),
        ``wall`` (s), ``cost`` (cached value).
    """

    t: np.ndarray
    x: np.ndarray
    xdot: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self._xpp = self._upp = None

    @property
    def T(self) -> float:
        return float(self.t[-1])

    @property
    def x_pp(self) -> Piecewise:
        if self._xpp is None:
            self._xpp = Piecewise.hermite(self.t, self.x, self.xdot)
        return self._xpp

    @property
    def u_pp(self) -> Piecewise:
        if self._upp is None:
            self._upp = Piecewise.spline(self.t, self.u)
        return self._upp

    def x_at(self, t):
        """State at time(s) ``t``."""
        return self.x_pp(t)

    def u_at(self, t):
        """Input at time(s) ``t``."""
        return self.u_pp(t)

    def sample(self, times):
        """``(x, u)`` sampled at ``times`` (e.g. a discrete optimizer's grid)."""
        times = np.asarray(times, float)
        return self.x_pp(times), self.u_pp(times)


@dataclass
class Curve:
    """A (generally not admissible) curve ``xi = (alpha, mu)`` at the knots: values and
    slopes of ``alpha`` (Hermite) and values of ``mu`` (spline)."""

    t: np.ndarray
    alpha: np.ndarray
    alpha_dot: np.ndarray
    mu: np.ndarray


@dataclass
class Linearization:
    """``A = f_x``, ``B = f_u`` at the knots, with their cubic-spline interpolants."""

    t: np.ndarray
    A: np.ndarray
    B: np.ndarray
    A_pp: Piecewise
    B_pp: Piecewise


@dataclass
class Gains:
    """Projection gains ``K`` (n+1, nuc, nx) at the knots (``u = mu + K (alpha - x)``),
    their spline, and the Riccati solution they come from."""

    t: np.ndarray
    K: np.ndarray
    K_pp: Piecewise
    riccati: object = None

    def at(self, t):
        return self.K_pp(t).reshape(np.shape(t) + self.K.shape[1:])


@dataclass
class Direction:
    """Descent direction ``zeta = (z, v)`` at the knots (``zdot = A z + B v``)."""

    z: np.ndarray
    zdot: np.ndarray
    v: np.ndarray
    lq: object = None


# --------------------------------------------------------------------------
# cost
# --------------------------------------------------------------------------

def _mat(W, n, name):
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n},) or ({n}, {n}); got {W.shape}")
    return W


class ContinuousTrackingCost:
    """Quadratic tracking cost of continuous trajectories (½ convention, module
    docstring) with constant weights.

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
        tk = tk[(tk >= self.t[0]) & (tk <= self.T)]
        h = np.diff(tk)
        tq = (tk[:-1, None] + h[:, None] * _GL_X).ravel()
        wq = (h[:, None] * _GL_W).ravel()
        return tq, wq

    def value(self, traj: ContinuousTrajectory) -> float:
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

    def terms(self, traj: ContinuousTrajectory):
        """Callables ``a(t) = Q (x - xd)``, ``b(t) = R (u - ud)`` and ``r_T``."""
        Q, R = self.Q, self.R
        xpp, upp, xdpp, udpp = traj.x_pp, traj.u_pp, self.xd_pp, self.ud_pp

        def a(t):
            return Q @ (xpp.at(t) - xdpp.at(t))

        def b(t):
            return R @ (upp.at(t) - udpp.at(t))

        rT = self.P1 @ (traj.x[-1] - self.xd[-1])
        return a, b, rT


# --------------------------------------------------------------------------
# simulation helpers
# --------------------------------------------------------------------------

def _integrate(dyn, rhs, x0, knots, rtol, atol, method, max_nfev, what="projection"):
    """Integrate ``rhs(t, x) -> (xdot, lam)`` over the knots; raise ProjectionError."""
    count = [0]
    last_t = [float(knots[0])]

    def fun(t, x):
        count[0] += 1
        last_t[0] = t
        if count[0] > max_nfev:
            raise ProjectionError(t, f"more than {max_nfev} evaluations of f")
        xd = rhs(t, x)
        if not np.all(np.isfinite(xd)):
            raise ProjectionError(t, "non-finite state derivative")
        return xd

    try:
        sol = solve_ivp(fun, (knots[0], knots[-1]), x0, method=method, t_eval=knots, rtol=rtol, atol=atol)
    except KKTSingularError as exc:
        raise ProjectionError(last_t[0], str(exc)) from None
    if not sol.success:
        raise ProjectionError(last_t[0], f"{what}: {sol.message}")
    X = sol.y.T
    if X.shape[0] != len(knots) or not np.all(np.isfinite(X)):
        raise ProjectionError(last_t[0], "non-finite state")
    return X, count[0]


def _finish(dyn, t, X, U, nfev, wall, project_knots):
    drift = dyn.max_constraint_violation(X)
    if project_knots and dyn.nc:
        X = dyn.project_state(X)
    try:
        xdot, lam = dyn.solve(X, U)
    except KKTSingularError as exc:
        raise ProjectionError(t[-1], str(exc)) from None
    return ContinuousTrajectory(t, X, xdot, U, lam,
                                info={"nfev": nfev, "drift": drift, "wall": wall})


def simulate(dyn: ContinuousDynamics, x0, knots, u, rtol=1e-8, atol=1e-10, method="DOP853",
             max_nfev=2_000_000, project_knots=False) -> ContinuousTrajectory:
    """Open-loop simulation ``xdot = f(x, u(t))`` from ``x0``.

    Parameters
    ----------
    dyn : ContinuousDynamics
    x0 : array (nx,)
    knots : array (n+1,)
        Output knots.
    u : array (n+1, nuc), array (nuc,) (constant), or callable ``t -> (nuc,)``
        Inputs (knot values are interpolated by a cubic spline).
    rtol, atol, method : integration options of :func:`scipy.integrate.solve_ivp`
    """
    t0 = time.perf_counter()
    knots = np.asarray(knots, dtype=float)
    if callable(u):
        u_fn = u
        U = np.array([np.asarray(u_fn(tk), float) for tk in knots]).reshape(len(knots), dyn.nuc)
    else:
        U = np.asarray(u, dtype=float)
        if U.ndim == 1:
            U = np.tile(U, (len(knots), 1))
        U = U.reshape(len(knots), dyn.nuc)
        pp = Piecewise.spline(knots, U)
        u_fn = pp.at
    pf = dyn._point.f
    X, nfev = _integrate(dyn, lambda t, x: pf(x, u_fn(t))[0], np.asarray(x0, float), knots,
                         rtol, atol, method, max_nfev, "simulation")
    return _finish(dyn, knots, X, U, nfev, time.perf_counter() - t0, project_knots)


def desired_states(dyn: ContinuousDynamics, t, qd, dqd=None, ddqd=None, u=None):
    """Desired states and inputs from desired configurations.

    Parameters
    ----------
    dyn : ContinuousDynamics
    t : array (n+1,)
    qd : array (n+1, nq)
    dqd, ddqd : array (n+1, nq), optional
        Velocities and accelerations (default: derivatives of the cubic spline of
        ``qd``, resp. of ``dqd``).
    u : array (n+1, nu), optional
        Desired force inputs (default 0).

    Returns
    -------
    xd : (n+1, nx)
        ``(qd, dqd)``.
    xd_dot : (n+1, nx)
        ``(dqd, ddqd)`` (slopes for a Hermite ``xd(t)``).
    ud : (n+1, nuc)
        ``(u, ddqd^K)``.
    """
    t = np.asarray(t, float)
    qd = np.asarray(qd, float)
    if dqd is None:
        dqd = CubicSpline(t, qd, axis=0)(t, 1)
    dqd = np.asarray(dqd, float)
    if ddqd is None:
        ddqd = CubicSpline(t, dqd, axis=0)(t, 1)
    ddqd = np.asarray(ddqd, float)
    u = np.zeros((len(t), dyn.nu)) if u is None else np.asarray(u, float).reshape(len(t), dyn.nu)
    xd = np.concatenate([qd, dqd], axis=1)
    xd_dot = np.concatenate([dqd, ddqd], axis=1)
    ud = np.concatenate([u, ddqd[:, dyn.K]], axis=1)
    return xd, xd_dot, ud


def initial_trajectory(dyn: ContinuousDynamics, q0, knots, dq0=None, u=None, accel=None,
                       **options) -> ContinuousTrajectory:
    """The seed paper's initial trajectory: a consistent state from ``q0`` (and ``dq0``,
    default 0; dynamic configurations projected onto the constraints), simulated with
    constant inputs (force inputs ``u``, default 0; kinematic accelerations ``accel``,
    default 0, i.e. the strings held still)."""
    x0 = dyn.consistent_state(q0, dq0)
    u = np.zeros(dyn.nu) if u is None else np.asarray(u, float)
    accel = np.zeros(dyn.nk) if accel is None else np.asarray(accel, float)
    return simulate(dyn, x0, knots, np.concatenate([u, accel]), **options)


# --------------------------------------------------------------------------
# the problem
# --------------------------------------------------------------------------

class ContinuousProblem:
    """Continuous trajectory optimization of ``dynamics`` for ``cost``; implements the
    :class:`~vitraj.optimize.pronto.Problem` protocol.

    Parameters
    ----------
    dynamics : ContinuousDynamics
    cost : ContinuousTrackingCost
    Q_proj, R_proj, P_proj : array, optional
        Projection LQR weights (default: the cost's ``Q``, ``R``, ``P1`` plus ``1e-6 I``
        so the gains exist where the cost gives zero weight).
    knots : array, optional
        Knot times of the trajectories (default: the cost's desired knots).
    rtol, atol : float
        Tolerances of the projection's integration.
    method : str
        :func:`~scipy.integrate.solve_ivp` method of the projection.
    lq_rtol, lq_atol, lq_method :
        The same for the Riccati, costate and LQ integrations.
    project_knots : bool
        Project the stored knot states onto ``h = 0, Dh dq = 0`` after each
        projection (the drift before it is reported either way).
    max_nfev : int, optional
        Evaluations of ``f`` after which a projection counts as failed (it left the
        projection's domain, e.g. by tearing the arm off its string: the integrator then
        creeps with ever smaller steps). Default: ``max(20000, 8 x`` the evaluations of
        the last successful projection or simulation).
    """

    def __init__(self, dynamics: ContinuousDynamics, cost: ContinuousTrackingCost, Q_proj=None,
                 R_proj=None, P_proj=None, knots=None, rtol=1e-8, atol=1e-10, method="DOP853",
                 lq_rtol=1e-7, lq_atol=1e-9, lq_method="LSODA", project_knots=False,
                 max_nfev=None):
        self.dyn = dynamics
        self.cost_fn = cost
        nx, nuc = dynamics.nx, dynamics.nuc
        if (cost.nx, cost.nuc) != (nx, nuc):
            raise ValueError(f"cost dimensions {(cost.nx, cost.nuc)} do not match the dynamics {(nx, nuc)}")
        eps = 1e-6
        self.Q_proj = cost.Q + eps * np.eye(nx) if Q_proj is None else _mat(Q_proj, nx, "Q_proj")
        self.R_proj = cost.R + eps * np.eye(nuc) if R_proj is None else _mat(R_proj, nuc, "R_proj")
        self.P_proj = cost.P1 + eps * np.eye(nx) if P_proj is None else _mat(P_proj, nx, "P_proj")
        self.knots = cost.t.copy() if knots is None else np.asarray(knots, dtype=float)
        if abs(self.knots[0]) > 0 or abs(self.knots[-1] - cost.T) > 1e-12 * max(1, cost.T):
            raise ValueError("knots must span the cost's interval [0, T]")
        self.rtol, self.atol, self.method = rtol, atol, method
        self.lq = dict(rtol=lq_rtol, atol=lq_atol, method=lq_method)
        self.project_knots = project_knots
        self.max_nfev = max_nfev
        self._last_nfev = 0
        self.stats = {"projections": 0, "projection_time": 0.0, "lq_time": 0.0, "riccati_time": 0.0,
                      "linearize_time": 0.0, "newton_terms_time": 0.0}

    # ------------------------------------------------------------ protocol
    def cost(self, eta: ContinuousTrajectory) -> float:
        if "cost" not in eta.info:
            eta.info["cost"] = self.cost_fn.value(eta)
        return eta.info["cost"]

    def linearize(self, eta: ContinuousTrajectory) -> Linearization:
        t0 = time.perf_counter()
        A, B = self.dyn.linearize(eta.x, eta.u)
        n = len(eta.t)
        lin = Linearization(eta.t, A, B, Piecewise.spline(eta.t, A.reshape(n, -1)),
                            Piecewise.spline(eta.t, B.reshape(n, -1)))
        self.stats["linearize_time"] += time.perf_counter() - t0
        return lin

    def _AB(self, lin):
        nx, nuc = self.dyn.nx, self.dyn.nuc
        return _matrix_fn(lin.A_pp, (nx, nx)), _matrix_fn(lin.B_pp, (nx, nuc))

    def projection_gains(self, eta, lin) -> Gains:
        t0 = time.perf_counter()
        A_fn, B_fn = self._AB(lin)
        ric = tv_clqr(A_fn, B_fn, self.Q_proj, self.R_proj, self.P_proj, eta.t[0], eta.t[-1], **self.lq)
        K = ric.K(eta.t)
        self.stats["riccati_time"] += time.perf_counter() - t0
        return Gains(eta.t, K, Piecewise.spline(eta.t, K.reshape(len(eta.t), -1)), ric)

    def costate(self, eta, lin, K: Gains):
        """Closed-loop costate ``lam(t)`` at the knots:
        ``lam' = -(A - B K)ᵀ lam - a + Kᵀ b``, ``lam(T) = r_T``."""
        al = _Along(eta, lin, self.cost_fn)
        nx, nuc = self.dyn.nx, self.dyn.nuc
        Kat = K.K_pp.at

        def rhs(t, lam):
            Kt = Kat(t).reshape(nuc, nx)
            Acl = al.A(t) - al.B(t) @ Kt
            return -Acl.T @ lam - al.a(t) + Kt.T @ al.b(t)

        sol = solve_ivp(rhs, (eta.t[-1], eta.t[0]), al.rT, t_eval=eta.t[::-1], **self.lq)
        if not sol.success or not np.all(np.isfinite(sol.y)):
            raise np.linalg.LinAlgError(f"costate integration failed: {sol.message}")
        return sol.y.T[::-1]

    def newton_weights(self, eta, lin, K):
        """``(Q + lam.f_xx, lam.f_xu, R + lam.f_uu)`` at the knots."""
        lam = self.costate(eta, lin, K)
        fxx, fxu, fuu = self.dyn.second_derivatives(eta.x, eta.u, lam)
        c = self.cost_fn
        return c.Q + fxx, fxu, c.R + fuu

    def descent(self, eta, lin, K, method):
        c = self.cost_fn
        nx, nuc = self.dyn.nx, self.dyn.nuc
        al = _Along(eta, lin, c)
        S = None
        if method == "steepest":
            Q, R, P = np.eye(nx), np.eye(nuc), np.eye(nx)
        elif method == "quasi-newton":
            Q, R, P = c.Q, c.R, c.P1
        elif method == "newton":
            t0 = time.perf_counter()
            Qk, Sk, Rk = self.newton_weights(eta, lin, K)
            n = len(eta.t)
            memo = _Memo(Piecewise.spline(eta.t, np.concatenate(
                [Qk.reshape(n, -1), Sk.reshape(n, -1), Rk.reshape(n, -1)], axis=1)))
            iS, iR = nx * nx, nx * nx + nx * nuc
            Q = lambda t: memo(t)[0][:iS].reshape(nx, nx)          # noqa: E731
            S = lambda t: memo(t)[0][iS:iR].reshape(nx, nuc)       # noqa: E731
            R = lambda t: memo(t)[0][iR:].reshape(nuc, nuc)        # noqa: E731
            P = c.P1
            self.stats["newton_terms_time"] += time.perf_counter() - t0
        else:
            raise ValueError(f"unknown descent method {method!r}")
        t0 = time.perf_counter()
        opts = dict(self.lq)
        if method == "newton":
            opts["events"] = self._escape_event(P)
        try:
            with np.errstate(invalid="ignore", over="ignore"):
                sol = solve_clq(al.A, al.B, Q, R, al.a, al.b, P, al.rT, eta.t[0], eta.t[-1], S_of_t=S,
                                **opts)
        except _Escape as esc:
            raise NotPositiveDefiniteError(
                f"the Newton model's Riccati solution escapes near t = {esc.t:.4g} s (not positive "
                "definite on the tangent space)", t=esc.t) from None
        except NotPositiveDefiniteError:
            raise
        except RuntimeError as exc:  # integration failure: a Riccati finite escape
            raise np.linalg.LinAlgError(f"{method} LQ problem: {exc}") from None
        finally:
            self.stats["lq_time"] += time.perf_counter() - t0
        z = sol.z(eta.t)
        v = sol.v(eta.t)
        Pk = sol.P(eta.t)
        if not (np.all(np.isfinite(Pk)) and np.all(np.isfinite(z)) and np.all(np.isfinite(v))):
            raise np.linalg.LinAlgError(f"{method} LQ problem: non-finite solution")
        zdot = np.einsum("nij,nj->ni", lin.A, z) + np.einsum("nij,nj->ni", lin.B, v)
        return Direction(z, zdot, v, sol), float(sol.linear_cost)

    def _escape_event(self, P):
        """An ``events`` callable for the LQ integrations that aborts (raises
        :class:`_Escape`) as soon as the solution grows past any plausible size: an
        indefinite model shows as a finite escape of the Riccati solution (a conjugate
        point), and stopping there avoids integrating toward the singularity."""
        c = self.cost_fn
        bound = 1e8 * max(1.0, np.abs(P).max(), np.abs(c.Q).max(), 1.0 / np.abs(np.diag(c.R)).min())

        def escape(t, y):
            if not np.abs(y).max() < bound:
                raise _Escape(t)
            return 1.0
        return escape

    def step(self, eta, zeta: Direction, gamma) -> Curve:
        return Curve(eta.t, eta.x + gamma * zeta.z, eta.xdot + gamma * zeta.zdot, eta.u + gamma * zeta.v)

    def project(self, xi: Curve, K: Gains) -> ContinuousTrajectory:
        """``P(alpha, mu)``; raises :class:`ProjectionError` when the integration fails."""
        t0 = time.perf_counter()
        nx, nuc = self.dyn.nx, self.dyn.nuc
        pp = Piecewise.stack([Piecewise.hermite(xi.t, xi.alpha, xi.alpha_dot),
                              Piecewise.spline(xi.t, xi.mu), K.K_pp])
        pf = self.dyn._point.f
        at = pp.at
        i_mu, i_K = nx, nx + nuc

        def rhs(t, x):
            w = at(t)
            u = w[i_mu:i_K] + w[i_K:].reshape(nuc, nx) @ (w[:nx] - x)
            return pf(x, u)[0]

        cap = self.max_nfev if self.max_nfev is not None else max(20_000, 8 * self._last_nfev)
        X, nfev = _integrate(self.dyn, rhs, xi.alpha[0], xi.t, self.rtol, self.atol, self.method, cap)
        self._last_nfev = nfev
        U = xi.mu + np.einsum("nij,nj->ni", K.K, xi.alpha - X)
        eta = _finish(self.dyn, xi.t, X, U, nfev, time.perf_counter() - t0, self.project_knots)
        self.stats["projections"] += 1
        self.stats["projection_time"] += eta.info["wall"]
        return eta

    # -------------------------------------------------------------- helpers
    def simulate(self, x0, u, **options) -> ContinuousTrajectory:
        """Open-loop simulation on this problem's knots (see :func:`simulate`)."""
        opts = dict(rtol=self.rtol, atol=self.atol, method=self.method, project_knots=self.project_knots)
        opts.update(options)
        traj = simulate(self.dyn, x0, self.knots, u, **opts)
        self._last_nfev = max(self._last_nfev, traj.info["nfev"])
        return traj

    def initial_trajectory(self, q0, dq0=None, u=None, accel=None) -> ContinuousTrajectory:
        """:func:`initial_trajectory` on this problem's knots and tolerances."""
        traj = initial_trajectory(self.dyn, q0, self.knots, dq0, u, accel, rtol=self.rtol, atol=self.atol,
                                  method=self.method, project_knots=self.project_knots)
        self._last_nfev = max(self._last_nfev, traj.info["nfev"])
        return traj

    def solve(self, eta0, **options):
        """Run :func:`~vitraj.optimize.pronto.optimize` on this problem."""
        return optimize(self, eta0, **options)
