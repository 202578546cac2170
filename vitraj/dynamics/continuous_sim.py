"""Open-loop simulation in continuous time: trajectories of ``xdot = f(x, u_c)``
(:mod:`vitraj.dynamics.continuous`) on a grid of knots, the continuous counterpart of
:meth:`vitraj.dynamics.vi.MidpointVI.simulate`. The continuous optimizer
(:mod:`vitraj.optimize.continuous`) starts from and projects onto these trajectories.

Conventions (stated here once)
------------------------------
* State ``x = (q, dq)`` (``nx = 2 nq``), input ``u_c = (u, ddq^K)`` (force inputs, then
  kinematic accelerations), as in :mod:`vitraj.dynamics.continuous`. Time in s.
* A trajectory is a continuous object stored on *knots* ``t_0 = 0 < ... < t_n = T``
  (docs/continuous.md, section 1): the state is the C¹ cubic Hermite interpolant of the
  knot values with the exact slopes ``xdot_k = f(x_k, u_k)``; the input is the cubic
  Hermite interpolant of its knot values and knot slopes when these are known (a
  projection's input), otherwise the not-a-knot spline of its knot values
  (:mod:`vitraj.dynamics.piecewise`).
* Integration: the compiled knot-aligned Dormand-Prince 5(4) integrator of
  :mod:`vitraj.dynamics.continuous_ode` (docs/continuous.md, section 7), whose steps
  land on every knot; inputs given as a callable, or an explicit ``method``, go through
  :func:`scipy.integrate.solve_ivp`.
* Constraint drift: the index-1 dynamics keep ``h = 0`` only up to integration error
  (controlled by Baumgarte stabilization in the dynamics, ``ContinuousDynamics(model,
  baumgarte=(alpha, beta))``, and/or ``project_knots=True``, which projects the stored
  knot states onto ``h = 0, Dh dq = 0``); it is measured before any projection and
  reported in ``trajectory.info["drift"]``.
* Failures (singular KKT matrix when a string tears the arm straight, non-finite state,
  step-size collapse, too many evaluations) raise :class:`SimulationError`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from . import continuous_ode as ode
from .continuous import ContinuousDynamics, KKTSingularError
from .piecewise import Piecewise
from .vi import ConvergenceError

__all__ = [
    "ContinuousTrajectory",
    "SimulationError",
    "desired_states",
    "initial_trajectory",
    "simulate",
    "trajectory_from_knots",
]


class SimulationError(ConvergenceError):
    """The integration of ``xdot = f(x, u)`` failed at time ``t`` (s): singular KKT
    matrix, non-finite state, step size collapse, or too many evaluations. A
    :class:`~vitraj.dynamics.vi.ConvergenceError` (``step`` is -1: there are no steps).

    Attributes
    ----------
    t : float
        Time of the failure (s).
    reason : str
    """

    what = "continuous simulation"

    def __init__(self, t, reason):
        RuntimeError.__init__(self, f"{self.what} failed at t = {t:.6g} s: {reason}")
        self.step, self.residual, self.iterations, self.reason = -1, float("nan"), 0, reason
        self.t = float(t)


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
        ``wall`` (s), ``integration`` (the sweep's report: evaluations, steps,
        tolerances); the optimizer adds ``cost`` (cached value) and ``accuracy`` (when
        estimated).
    udot : ndarray (n+1, nuc), optional
        Slopes of the input at the knots: then ``u(t)`` is their cubic Hermite
        interpolant (as the projection returns it: its input is smooth within each knot
        interval but only C¹ across knots); None: the not-a-knot spline of ``u``.
    """

    t: np.ndarray
    x: np.ndarray
    xdot: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    info: dict = field(default_factory=dict)
    udot: np.ndarray | None = None

    def __post_init__(self):
        self._xpp = self._upp = None
        # what the layers above computed on this trajectory (it is never modified)
        self._grad = None  # (cost key, cost gradients)
        self._cache = {}  # constraint terms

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
            self._upp = (Piecewise.spline(self.t, self.u) if self.udot is None
                         else Piecewise.hermite(self.t, self.u, self.udot))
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


def trajectory_from_knots(dyn: ContinuousDynamics, t, X, U, info, wall, project_knots,
                          Udot=None) -> ContinuousTrajectory:
    """The trajectory of integrated knot states ``X`` and inputs ``U`` on the knots ``t``.

    Measures the drift, projects the knot states when ``project_knots``, and evaluates
    ``xdot = f(X, U)`` and the multipliers at the knots. ``info`` is the integration's
    :class:`~vitraj.dynamics.continuous_ode.SweepInfo`, ``wall`` its time (s);
    ``Udot`` the input slopes at the knots, or a callable ``(X, xdot) -> slopes``, or
    None (the spline of ``U``). Raises :class:`SimulationError` when the KKT matrix is
    singular at a knot.
    """
    drift = dyn.max_constraint_violation(X)
    if project_knots and dyn.nc:
        X = dyn.project_state(X)
    try:
        # the compiled integrator has evaluated f at every knot (and tested its KKT matrix)
        xdot, lam = dyn.solve(X, U, check=not info.compiled)
    except KKTSingularError as exc:
        raise SimulationError(t[-1], str(exc)) from None
    if callable(Udot):
        Udot = Udot(X, xdot)
    return ContinuousTrajectory(t, X, xdot, U, lam,
                                info={"nfev": info.nfev, "drift": drift, "wall": wall,
                                      "integration": info.as_dict()}, udot=Udot)


def _failure(exc: ode.SweepError) -> SimulationError:
    return SimulationError(exc.t, ode.CODES.get(exc.code, str(exc)))


def simulate(dyn: ContinuousDynamics, x0, knots, u, rtol=1e-9, atol=1e-11, method=None,
             max_nfev=2_000_000, project_knots=False) -> ContinuousTrajectory:
    """Open-loop simulation ``xdot = f(x, u(t))`` from ``x0``.

    Parameters
    ----------
    dyn : ContinuousDynamics
    x0 : array (nx,)
    knots : array (n+1,)
        Output knots (s).
    u : array (n+1, nuc), array (nuc,) (constant), or callable ``t -> (nuc,)``
        Inputs (knot values are interpolated by a cubic spline).
    rtol, atol : float
        Integration tolerances.
    method : str, optional
        None (default): the compiled knot-aligned integrator of
        :mod:`~vitraj.dynamics.continuous_ode` (callables ``u`` always use
        :func:`scipy.integrate.solve_ivp`, DOP853); a :func:`~scipy.integrate.solve_ivp`
        method name forces that integrator (e.g. for an independent replay).
    max_nfev : int
        Most evaluations of ``f`` before the integration gives up.
    project_knots : bool
        Project the stored knot states onto the constraints (module docstring).

    Returns
    -------
    ContinuousTrajectory

    Raises
    ------
    SimulationError
        When the integration fails.
    """
    t0 = time.perf_counter()
    knots = np.asarray(knots, dtype=float)
    x0 = np.asarray(x0, float)
    if not callable(u):
        U = np.asarray(u, dtype=float)
        if U.ndim == 1:
            U = np.tile(U, (len(knots), 1))
        U = U.reshape(len(knots), dyn.nuc)
        pp = Piecewise.spline(knots, U)
        if method is None:
            # the projection with zero gains is the open-loop simulation
            zero = Piecewise.constant(knots, np.zeros(dyn.nuc * dyn.nx))
            try:
                X, info = ode.project(dyn, knots, Piecewise.constant(knots, x0), pp, zero, x0, rtol, atol,
                                      max_nfev)
            except ode.SweepError as exc:
                raise _failure(exc) from None
            return trajectory_from_knots(dyn, knots, X, U, info, time.perf_counter() - t0, project_knots,
                                         pp.derivative()(knots))
        u_fn = pp.at
    else:
        u_fn = u
        U = np.array([np.asarray(u_fn(tk), float) for tk in knots]).reshape(len(knots), dyn.nuc)
    pf = dyn._point.f
    try:
        X, info = ode.solve_knots(lambda t, x: pf(x, u_fn(t))[0], knots, x0, rtol, atol, "simulation", max_nfev,
                                  method or "DOP853")
    except ode.SweepError as exc:
        raise _failure(exc) from None
    return trajectory_from_knots(dyn, knots, X, U, info, time.perf_counter() - t0, project_knots)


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
    default 0, i.e. the strings held still). ``options`` go to :func:`simulate`."""
    x0 = dyn.consistent_state(q0, dq0)
    u = np.zeros(dyn.nu) if u is None else np.asarray(u, float)
    accel = np.zeros(dyn.nk) if accel is None else np.asarray(accel, float)
    return simulate(dyn, x0, knots, np.concatenate([u, accel]), **options)
