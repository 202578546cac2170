"""Projection-operator trajectory optimization (Hauser's PRONTO): one loop, any time base.

The method and its references: docs/algorithms.md §4 (discrete), docs/continuous.md
(continuous), docs/constraints.md §4 (the barrier continuation this loop drives).

The loop (:func:`optimize`) knows only the :class:`Problem` protocol: a time base
(discrete here, continuous in :mod:`vitraj.optimize.continuous`) supplies the
linearization, the projection, the LQ descent direction and the cost. Each iteration:

1. linearize along the admissible trajectory ``eta_i`` and redesign the projection's
   LQR gains about it (weights ``Q_proj``, ``R_proj``);
2. descent direction ``zeta = argmin Dg.zeta + ½ q(zeta, zeta)`` over the tangent
   space, with ``q`` the identity (steepest), the cost Hessians (quasi-Newton), or the
   full second derivative (Newton). When a direction is not a descent direction or
   the quadratic model is not positive definite on the tangent space, the next lower
   order is used; every fallback is recorded;
3. stop when ``-Dg.zeta <= max(atol, rtol * g(eta_i))``;
4. Armijo: the first ``gamma = beta^j`` with
   ``g(P(eta + gamma zeta)) <= g(eta) + alpha gamma Dg.zeta``; a trial whose projection
   fails to simulate, or that the problem does not find ``acceptable``, counts as
   rejected; a rejected full step (``gamma = 1``) is first corrected to second order
   when the problem can (``correct``, up to :data:`MAX_CORRECTIONS` times, each
   corrected trial tested by the same rule; docs/constraints.md §4);
5. ``eta_{i+1} = P(eta_i + gamma zeta)``.

Solvers know nothing about output: observers (callables) receive every
:class:`IterationRecord`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from ..control import NotPositiveDefiniteError

METHOD_ORDER = ("steepest", "quasi-newton", "newton")
#: most second-order corrections of one rejected trial (IPOPT's p_max)
MAX_CORRECTIONS = 4


class OptimizationWarning(UserWarning):
    """The optimizer stopped before converging; the best admissible trajectory is returned."""


class NotDescentError(ArithmeticError):
    """A descent direction with ``Dg.zeta >= 0``."""


@dataclass
class IterationRecord:
    """One iteration: cost before the step, ``Dg.zeta``, method used (after fallbacks),
    accepted step length, Armijo backtracks, wall time (s) and fallbacks taken."""

    iteration: int
    cost: float
    dgz: float
    method: str
    step: float
    backtracks: int
    time: float
    fallbacks: list = field(default_factory=list)


@dataclass
class OptimizationResult:
    """Result of :func:`optimize`.

    Attributes
    ----------
    trajectory : the final admissible trajectory (time-base specific; discrete: X, U, lam)
    gains : feedback gains of the projection designed about the final trajectory (so that
        it is a fixed point of that projection; the gains to use for closed-loop playback).
        Discrete: ``K`` (N, nU, nx), with ``U = mu + K (alpha - X)``.
    cost : final cost
    history : list of IterationRecord
    converged : bool
    message : str
    total_time : float (s)
    reached_max_iter : bool
        The loop stopped at ``max_iter`` rather than for a reason of the method.
    """

    trajectory: object
    gains: np.ndarray
    cost: float
    history: list
    converged: bool
    message: str
    total_time: float
    reached_max_iter: bool = False

    @property
    def iterations(self) -> int:
        return len(self.history)

    @property
    def costs(self) -> np.ndarray:
        return np.array([h.cost for h in self.history] + [self.cost])

    def history_arrays(self) -> dict:
        """Per-iteration arrays (for saving)."""
        return {
            "iteration": np.array([h.iteration for h in self.history], dtype=int),
            "cost": np.array([h.cost for h in self.history]),
            "dgz": np.array([h.dgz for h in self.history]),
            "method": np.array([h.method for h in self.history]),
            "step": np.array([h.step for h in self.history]),
            "backtracks": np.array([h.backtracks for h in self.history], dtype=int),
            "time": np.array([h.time for h in self.history]),
            "fallbacks": np.array(["; ".join(h.fallbacks) for h in self.history]),
        }


class Schedule:
    """Which descent method to use at each iteration.

    ``Schedule([("steepest", 4), ("newton", None)])``: steepest for iterations 0-3,
    then Newton. A plain string means that method throughout. Once every count is used
    up the last entry's method goes on (its own count does not stop the run: the
    optimizer's ``max_iter`` does).
    """

    def __init__(self, spec):
        if isinstance(spec, str):
            spec = [(spec, None)]
        self.spec = []
        for method, count in spec:
            if method not in METHOD_ORDER:
                raise ValueError(f"unknown descent method {method!r}; expected one of {METHOD_ORDER}")
            if count is not None and int(count) < 0:
                raise ValueError("iteration counts must be non-negative")
            self.spec.append((method, None if count is None else int(count)))

    def method(self, i: int) -> str:
        for method, count in self.spec:
            if count is None or i < count:
                return method
            i -= count
        return self.spec[-1][0]


def optimize(problem, eta0, schedule="quasi-newton", max_iter=50, atol=1e-9, rtol=1e-8,
             armijo_alpha=1e-4, armijo_beta=0.7, max_backtracks=30, observers=()):
    """Minimize ``g(xi) = h(P(xi))`` from the admissible trajectory ``eta0``.

    Parameters
    ----------
    problem : Problem
        A time base: see :class:`Problem`.
    eta0 : admissible initial trajectory
    schedule : str, list of (method, count), or Schedule
    max_iter : int
    atol, rtol : float
        Stop when ``-Dg.zeta <= max(atol, rtol * g)``: the model's predicted decrease
        (``-Dg.zeta / 2`` for a Newton step) is negligible in absolute terms or relative
        to the cost ``g``.
    armijo_alpha, armijo_beta : float
        Sufficient-decrease parameter and backtracking factor, both in (0, 1).
    max_backtracks : int
    observers : iterable of callables ``observer(record, problem, eta)``

    Returns
    -------
    OptimizationResult
        Never raises for non-convergence: it warns (:class:`OptimizationWarning`) and
        returns the best admissible trajectory found.
    """
    if not 0 < armijo_alpha < 1 or not 0 < armijo_beta < 1:
        raise ValueError("armijo_alpha and armijo_beta must lie in (0, 1)")
    sched = schedule if isinstance(schedule, Schedule) else Schedule(schedule)
    t_start = time.perf_counter()
    eta = eta0
    g = problem.cost(eta)
    history = []
    converged, message = False, f"maximum number of iterations ({max_iter}) reached"
    gains = None
    acceptable = getattr(problem, "acceptable", None)
    continuation = getattr(problem, "continuation", None)
    correct = getattr(problem, "correct", None)
    at_limit = False
    for i in range(max_iter + 1):
        t_it = time.perf_counter()
        lin = problem.linearize(eta)
        gains = problem.projection_gains(eta, lin)
        if i == max_iter:
            at_limit = True
            break
        wanted = sched.method(i)
        fallbacks = []
        zeta, dgz, method = _direction(problem, eta, lin, gains, wanted, fallbacks)
        # a continuation (the barrier method) moves to its next stage when this one is
        # solved well enough: the cost changes, so the direction is computed again
        while continuation is not None and dgz is not None:
            solved = zeta is None or -dgz <= max(atol, rtol * abs(g))
            note = continuation.advance(eta, g, dgz, solved, iteration=i)
            if note is None:
                break
            fallbacks.append(note)
            g = problem.cost(eta)
            zeta, dgz, method = _direction(problem, eta, lin, gains, wanted, fallbacks)
        final = continuation is None or continuation.final
        if zeta is None:
            message = "no descent direction found: " + "; ".join(fallbacks)
            if dgz is not None and abs(dgz) <= max(atol, rtol * abs(g)) and final:
                converged, message = True, "converged (|Dg.zeta| below tolerance)"
            history.append(IterationRecord(i, g, float(dgz or 0.0), "none", 0.0, 0,
                                           time.perf_counter() - t_it, fallbacks))
            _notify(observers, history[-1], problem, eta)
            break
        if -dgz <= max(atol, rtol * abs(g)) and final:
            converged, message = True, f"converged: -Dg.zeta = {-dgz:.3e} <= tolerance"
            history.append(IterationRecord(i, g, dgz, method, 0.0, 0, time.perf_counter() - t_it, fallbacks))
            _notify(observers, history[-1], problem, eta)
            break
        gamma, accepted = 1.0, None

        def passes(trial, g_trial):
            return (np.isfinite(g_trial) and g_trial <= g + armijo_alpha * gamma * dgz
                    and (acceptable is None or acceptable(trial, eta)))

        for j in range(max_backtracks + 1):
            try:
                trial = problem.project(problem.step(eta, zeta, gamma), gains)
                g_trial = problem.cost(trial)
                if passes(trial, g_trial):
                    accepted = (trial, g_trial, j)
                    break
                # a rejected full step: second-order corrections before backtracking [WB06]
                xi = None
                for p in range(MAX_CORRECTIONS if correct is not None and j == 0 else 0):
                    xi = correct(eta, lin, zeta, gamma, trial, xi)
                    if xi is None:
                        break
                    trial = problem.project(xi, gains)
                    g_trial = problem.cost(trial)
                    if passes(trial, g_trial):
                        accepted = (trial, g_trial, j)
                        fallbacks.append(f"second-order correction ({p + 1})")
                        break
                if accepted is not None:
                    break
            except ProjectionFailure:
                pass  # left the projection's domain: rejected
            gamma *= armijo_beta
        rec = IterationRecord(i, g, dgz, method, gamma if accepted else 0.0,
                              accepted[2] if accepted else max_backtracks, 0.0, fallbacks)
        if accepted is None:
            rec.time = time.perf_counter() - t_it
            note = None if continuation is None or continuation.final else \
                continuation.advance(eta, g, dgz, True, iteration=i)  # as solved as it gets
            if note is not None:
                rec.fallbacks.append(f"line search failed; {note}")
                history.append(rec)
                _notify(observers, rec, problem, eta)
                g = problem.cost(eta)
                continue
            history.append(rec)
            _notify(observers, rec, problem, eta)
            message = f"line search failed after {max_backtracks} backtracks"
            break
        eta, g = accepted[0], accepted[1]
        rec.time = time.perf_counter() - t_it
        history.append(rec)
        _notify(observers, rec, problem, eta)
    total = time.perf_counter() - t_start
    if not converged:
        warnings.warn(f"optimization did not converge: {message}; returning the best admissible "
                      "trajectory found", OptimizationWarning, stacklevel=2)
    return OptimizationResult(eta, gains, g, history, converged, message, total, reached_max_iter=at_limit)


def _direction(problem, eta, lin, gains, wanted, fallbacks):
    """The descent direction of the wanted method, falling back to lower orders; returns
    ``(zeta, Dg.zeta, method)`` with ``zeta`` None when none is found (the reasons are
    appended to ``fallbacks``)."""
    zeta = dgz = None
    method = wanted
    for method in METHOD_ORDER[:METHOD_ORDER.index(wanted) + 1][::-1]:
        try:
            notes = getattr(problem, "notes", None)
            if notes is not None:
                notes.clear()
            zeta, dgz = problem.descent(eta, lin, gains, method)
            if notes:
                fallbacks.extend(notes)
            if not dgz < 0:
                raise NotDescentError(f"Dg.zeta = {dgz:.3e} >= 0")
            return zeta, dgz, method
        except (NotPositiveDefiniteError, NotDescentError, np.linalg.LinAlgError) as exc:
            fallbacks.append(f"{method}: {exc}")
            zeta = None
    return None, dgz, method


def _notify(observers, record, problem, eta):
    for obs in observers:
        obs(record, problem, eta)


class ProjectionFailure(RuntimeError):
    """A time base could not project a curve onto a trajectory (the curve left the
    projection's domain: the integrator failed on it). The line search counts such a
    trial as rejected. Time bases raise it (or a subclass) from ``project``."""


@runtime_checkable
class Problem(Protocol):
    """The protocol a time base implements for :func:`optimize`.

    Optional members, used when present: ``acceptable(trial, eta) -> bool``, a further
    test a line-search trial must pass (the barrier's fraction-to-the-boundary rule);
    ``continuation``, an object with ``advance(eta, g, dgz, solved, iteration) -> note
    or None`` (move to the next stage of a continuation, changing the cost, when the
    current one is solved well enough) and ``final`` (the stop test applies only at the
    final stage); ``notes``, a list the loop reads partial fallbacks from;
    ``correct(eta, lin, zeta, gamma, trial, xi) -> curve or None``, a second-order
    correction of the rejected trial ``trial = P(xi)`` (``xi`` None: ``eta + gamma
    zeta``; else the previous correction), None when there is none.
    """

    def cost(self, eta) -> float:
        """The cost of an admissible trajectory (``inf`` outside its domain)."""

    def linearize(self, eta):
        """The linearization along ``eta`` (time-base specific)."""

    def projection_gains(self, eta, lin):
        """Feedback gains of the projection designed about ``eta``."""

    def descent(self, eta, lin, K, method):
        """``(zeta, Dg.zeta)`` of ``method``; may raise ``NotPositiveDefiniteError``."""

    def step(self, eta, zeta, gamma):
        """The curve ``eta + gamma zeta`` (not admissible)."""

    def project(self, xi, K):
        """The trajectory ``P(xi)``; raises :class:`ProjectionFailure` when it fails."""
