"""The discrete time base for :func:`vitraj.optimize.pronto.optimize`: trajectories of the
midpoint VI (:class:`~vitraj.dynamics.discrete.DiscreteTrajectory`), exact discrete
linearization, time-varying DLQR projection gains and the discrete LQ descent problem.

Tangent space: ``z_{k+1} = A_k z_k + B_k v_k``, ``z_0 = 0``. Descent models
(docs/algorithms.md §4): steepest ``Q = R = I``; quasi-Newton: the cost Hessians; Newton:
``Q_k = l_XX + z_{k+1}.f_XX``, ``S_k = z_{k+1}.f_XU``, ``R_k = l_UU + z_{k+1}.f_UU`` with
the closed-loop adjoint ``z`` of :meth:`DiscreteProblem.adjoint`; the barrier's Hessian
is its regularized primal-dual form, except in the continuation's final stage, where
it is the exact one while that model is positive definite (docs/constraints.md §3).
When the model is not positive definite on the tangent space (a ``Gamma_k`` of the LQ
problem is not), the dynamics' curvature terms ``z.f`` are scaled by
``theta = 1/2, 1/4, ...`` down to
``newton_min_theta`` (recorded as a fallback note); below that,
:class:`~vitraj.control.NotPositiveDefiniteError` makes the loop fall back to
quasi-Newton (globalizations measured and rejected, also with constraints:
docs/algorithms.md §4, docs/constraints.md §4). With the cost's ½
convention, ``Dg.zeta = sum_k (a_k.z_k + b_k.v_k) + r_N.z_N`` where ``a, b, r_N`` are
the cost gradients of :class:`~vitraj.optimize.cost.TrackingCost`. With constraints, a
rejected full step is corrected to second order before the line search backtracks
(:meth:`DiscreteProblem.correct`, docs/constraints.md §4, eqs. 4.1-4.2).
"""

from __future__ import annotations

import numpy as np

from ..control import NotPositiveDefiniteError
from ..control.fast import closed_loop_adjoint, riccati
from ..dynamics.discrete import DiscreteSystem, DiscreteTrajectory
from ..dynamics.vi import ConvergenceError, project_configuration
from .barrier import Barrier, solve_with_barrier
from .cost import TrackingCost, _weights
from .pronto import ProjectionFailure, optimize


def _pairing(g, d) -> float:
    """``sum_k (g_x,k . dX_k + g_u,k . dU_k) + g_N . dX_N`` for per-stage gradients
    ``g = (g_x (N, nx), g_u (N, nU), g_N (nx,))`` and a tangent vector ``d = (dX, dU)``
    (e.g. ``Dg.zeta``)."""
    (gx, gu, gN), (dX, dU) = g, d
    return float(np.einsum("ni,ni->", gx, dX[:-1]) + np.einsum("ni,ni->", gu, dU) + gN @ dX[-1])


class DiscreteProjectionFailure(ProjectionFailure, ConvergenceError):
    """The midpoint VI failed on a step of a projected curve (both a
    :class:`~vitraj.optimize.pronto.ProjectionFailure` and the integrator's
    :class:`~vitraj.dynamics.vi.ConvergenceError`, with its step and residual)."""

    def __init__(self, exc):
        ConvergenceError.__init__(self, exc.step, exc.residual, exc.iterations, exc.reason)


class DiscreteProblem:
    """Discrete trajectory optimization of ``system`` for ``cost``, subject to
    inequality constraints if given.

    Parameters
    ----------
    system : DiscreteSystem
    cost : TrackingCost
    Q_proj, R_proj, P_proj, S_proj : projection LQR weights (default: the cost's Q, R,
        P1 and S; a singular R gets a 1e-6 ridge so the gains exist)
    constraints : sequence, optional
        Constraint objects (:mod:`vitraj.optimize.constraints`). They enter the cost as
        a barrier (:class:`~vitraj.optimize.barrier.Barrier`, ``self.barrier``) whose
        parameters :func:`~vitraj.optimize.barrier.solve_with_barrier` sets; use that
        (or :meth:`solve`, which does) to optimize with constraints.
    """

    def __init__(self, system: DiscreteSystem, cost: TrackingCost, Q_proj=None, R_proj=None, P_proj=None,
                 S_proj=None, constraints=()):
        self.system = system
        self.cost_fn = cost
        constraints = tuple(c for c in constraints if c is not None)
        self.barrier = Barrier(constraints, system.dt) if constraints else None
        self.continuation = None  # set by solve_with_barrier while it runs
        N, nx, nU = cost.N, system.nx, system.nU
        # default projection weights: the cost's own (as trep does); R must be
        # positive definite for the gains to exist, so a singular R gets a small ridge
        R = cost.R if R_proj is None else R_proj
        if R_proj is None and np.linalg.eigvalsh(np.asarray(cost.R)).min() <= 0:
            R = cost.R + 1e-6 * np.eye(nU)
        self.Q_proj = _weights(cost.Q if Q_proj is None else Q_proj, N, nx, "Q_proj")
        self.R_proj = _weights(R, N, nU, "R_proj")
        self.P_proj = cost.P1 if P_proj is None else np.asarray(P_proj, float)
        self.notes: list[str] = []  # partial fallbacks inside a method, collected by the loop
        self.S_proj = (cost.S if Q_proj is None and R_proj is None else None) if S_proj is None else S_proj

    #: smallest fraction of the dynamics' curvature a Newton direction may keep
    newton_min_theta = 1.0 / 64

    def cost(self, eta: DiscreteTrajectory) -> float:
        """Tracking cost plus the barrier (when there are constraints); ``inf`` outside
        the exact barrier's domain."""
        g = self.cost_fn.value(eta.X, eta.U)
        return g if self.barrier is None else g + self.barrier.value(eta)

    #: fraction-to-the-boundary rule of the exact barrier: a line-search trial must keep
    #: every scaled constraint value above this fraction of the current smallest one
    boundary_fraction = 0.5

    def acceptable(self, trial, eta) -> bool:
        """A line-search trial is acceptable unless, with the exact barrier, it moves a
        constraint closer to its bound than :attr:`boundary_fraction` of the smallest
        constraint value of ``eta`` (an interior method's fraction-to-the-boundary rule:
        steps do not jam against the boundary), times the barrier's ``boundary_relax``
        (the factor by which ``eps`` last shrank: over a stage the central path moves
        the active rows that much closer; docs/constraints.md §4)."""
        if self.barrier is None or self.barrier.delta > 0:
            return True
        relax = getattr(self.barrier, "boundary_relax", 1.0)
        return self.barrier.min_scaled(trial) >= self.boundary_fraction * relax * self.barrier.min_scaled(eta)

    def tracking_cost(self, eta: DiscreteTrajectory) -> float:
        """The tracking cost alone (without the barrier)."""
        return self.cost_fn.value(eta.X, eta.U)

    def _gradients(self, eta, lin):
        a, b, rN = self.cost_fn.gradients(eta.X, eta.U)
        if self.barrier is not None:
            t = self.barrier.terms(eta, lin)
            a, b = a + t["a"], b + t["b"]
        return a, b, rN

    def _hessians(self, eta, lin, exact=False):
        """The cost's Hessian blocks plus the barrier's: its regularized primal-dual
        blocks, or with ``exact`` those of its own curvature (docs/constraints.md §3)."""
        Q, S, R, P = self.cost_fn.hessians(eta.X, eta.U)
        if self.barrier is not None:
            t = self.barrier.terms(eta, lin, exact=exact)
            bQ, bS, bR = t["exact"] if exact else (t["Q"], t["S"], t["R"])
            Q, R = Q + bQ, R + bR
            S = bS if S is None else S + bS
        return Q, S, R, P

    def linearize(self, eta):
        return self.system.linearize_full(eta)

    def projection_gains(self, eta, lin):
        return riccati(lin.A, lin.B, self.Q_proj, self.R_proj, self.P_proj, S=self.S_proj)["K"]

    def adjoint(self, eta, lin, K):
        """Closed-loop adjoint: ``z_N = m_X``,
        ``z_k = l_X - K_k^T l_U + (A_k - B_k K_k)^T z_{k+1}``; returns (N+1, nx)."""
        a, b, rN = self._gradients(eta, lin)
        return closed_loop_adjoint(lin.A, lin.B, K, a, b, rN)

    def descent(self, eta, lin, K, method):
        A, B = lin.A, lin.B
        a, b, rN = self._gradients(eta, lin)
        nx, nU = self.system.nx, self.system.nU
        if method == "steepest":
            Q, R, P = np.eye(nx), np.eye(nU), np.eye(nx)
            S = None
        elif method == "quasi-newton":
            Q, S, R, P = self._hessians(eta, lin)
        elif method == "newton":
            z = self.adjoint(eta, lin, K)
            Zf, Zlam, extra = z[1:], None, {}
            if self.barrier is not None:
                # the constraints' own curvature rides on the same contraction
                curv = self.barrier.terms(eta, lin, curvature=True)["curvature"]
                Zf = Zf if curv["Zf"] is None else Zf + curv["Zf"]
                Zlam = curv["Zlam"]
                extra = {k: curv[k] for k in ("HXX", "HXU", "HUU") if curv[k] is not None}
            fXX, fXU, fUU = self.system.second_derivatives(lin, Zf, Zlam=Zlam)
            fXX = fXX + extra.get("HXX", 0.0)
            fXU = fXU + extra.get("HXU", 0.0)
            fUU = fUU + extra.get("HUU", 0.0)
            fXX = 0.5 * (fXX + np.swapaxes(fXX, 1, 2))
            fUU = 0.5 * (fUU + np.swapaxes(fUU, 1, 2))
            # The barrier's exact curvature in the continuation's final stage, where
            # Newton's local rate counts; its regularized form before it, and whenever the
            # exact model is not positive definite (docs/constraints.md §3).
            cont = self.continuation
            exact = self.barrier is not None and cont is not None and cont.final and self.barrier.delta == 0.0
            cQ, cS, cR, cP = self._hessians(eta, lin, exact=exact)
            # Exact Newton (theta = 1) when its model is positive definite on the tangent
            # space; otherwise the dynamics' curvature is scaled by theta = 1/2, 1/4, ...
            # (between Newton and quasi-Newton), the largest that is; recorded.
            theta, first_error, regularized = 1.0, None, False
            while True:
                try:  # the curvature scaled inside the recursion, never summed as arrays
                    sol = riccati(A, B, cQ, cR, cP, S=cS, a=a, b=b, r_N=rN, curvature=(fXX, fXU, fUU),
                                  theta=theta)
                    break
                except NotPositiveDefiniteError as exc:
                    first_error = first_error or exc
                    if exact and not regularized:
                        regularized = True
                        cQ, cS, cR, cP = self._hessians(eta, lin)
                        continue
                    theta *= 0.5
                    if theta < self.newton_min_theta:
                        raise first_error from None
            self.newton_theta = theta
            self._model = (A, B, cQ, cS, cR, cP, (fXX, fXU, fUU), theta, exact and not regularized)
            if first_error is not None:
                self.notes.append(f"newton: {first_error}; " + ("barrier curvature regularized; " if regularized else "")
                                  + f"dynamics curvature scaled by {theta:g}")
            zeta = self._interior(eta, lin, (sol["dX"], sol["dU"]), (fXX, fXU, fUU), theta)
            dX, dU = zeta
            dgz = _pairing((a, b, rN), (dX, dU))
            return (dX, dU), dgz
        else:
            raise ValueError(f"unknown descent method {method!r}")
        sol = self._riccati_psd(A, B, Q, R, P, S=S, a=a, b=b, r_N=rN)
        self._model = (A, B, Q, S, R, P, None, 1.0, False)
        dX, dU = sol["dX"], sol["dU"]
        if method == "quasi-newton":
            dX, dU = self._interior(eta, lin, (dX, dU), None, 1.0)
        dgz = _pairing((a, b, rN), (dX, dU))
        return (dX, dU), dgz

    def _riccati_psd(self, *args, curvature=None, **kwargs):
        """:func:`~vitraj.control.fast.riccati` for a model; one positive semidefinite
        by construction (no ``curvature``: the cost's Hessians and the barrier's
        regularized blocks) that the fast recursion reports indefinite has lost its
        definiteness to rounding (barrier weights near a bound reach 1e15 against
        tracking weights of order 1) and is solved again in Joseph form (recorded)."""
        try:
            return riccati(*args, curvature=curvature, **kwargs)
        except NotPositiveDefiniteError:
            if curvature is not None:
                raise
            sol = riccati(*args, stabilized=True, **kwargs)
            self.notes.append("Riccati in Joseph form (rounding)")
            return sol

    def tracking_model(self, eta, curvature=None, theta=1.0):
        """The quadratic model of the tracking cost on the tangent space at ``eta``,
        ``m(d) = Dh.d + ½ d.H d`` with ``H`` the cost's Hessian blocks plus ``theta``
        times ``curvature = (fXX, fXU, fUU)`` (Newton's terms, as in the LQ problem of
        :meth:`descent`; no barrier). Returns ``(model, (Q, S, R, P))``: ``model(d)``
        gives ``(m(d), (Hx, Hu, HN))``, the value and the Hessian applied to ``d =
        (dX, dU)`` per stage and at the end; the blocks are the cost's (``S`` may be
        None)."""
        a_t, b_t, rN = self.cost_fn.gradients(eta.X, eta.U)
        Q, S, R, P = self.cost_fn.hessians(eta.X, eta.U)
        N = len(eta.U)
        Q = np.asarray(Q, float)
        Q = Q[:N] if Q.ndim == 3 else Q
        R, P = np.asarray(R, float), np.asarray(P, float)
        S = None if S is None else np.asarray(S, float)

        def times(M, v, transpose=False):
            """Per stage ``M_k v_k`` (``M_k^T v_k``), ``M`` one block or a stack."""
            if M.ndim == 2:
                return v @ (M if transpose else M.T)
            return np.einsum("kji,kj->ki" if transpose else "kij,kj->ki", M, v)

        def model(d):
            dX, dU = d
            dx, du = dX[:-1], dU
            hx = times(Q, dx)
            hu = times(R, du)
            if S is not None:
                hx += times(S, du)
                hu += times(S, dx, transpose=True)
            if curvature is not None:
                fXX, fXU, fUU = curvature
                hx += theta * (np.einsum("kij,kj->ki", fXX[:N], dx) + np.einsum("kij,kj->ki", fXU, du))
                hu += theta * (np.einsum("kji,kj->ki", fXU, dx) + np.einsum("kij,kj->ki", fUU, du))
            hN = P @ dX[-1]
            lin_part = np.einsum("ki,ki->", a_t, dx) + np.einsum("ki,ki->", b_t, du) + rN @ dX[-1]
            quad = np.einsum("ki,ki->", hx, dx) + np.einsum("ki,ki->", hu, du) + dX[-1] @ hN
            return float(lin_part + 0.5 * quad), (hx, hu, hN)

        return model, (Q, S, R, P)

    #: most inner iterations on the linearized barrier per descent direction (0: none)
    interior_iterations = 6
    #: per-row fraction-to-the-boundary rule of those inner iterations
    interior_fraction = 0.99

    def _interior(self, eta, lin, zeta, curvature, theta):
        """The descent direction kept inside the linearized constraints
        (docs/constraints.md §4, eqs. 4.3-4.5). When the model's minimizer ``zeta``
        would take a constraint row, to first order, out of the feasible set
        (``c + grad c . zeta <= 0``), a few Newton iterations on the convex model
        ``m(d) + eps dt sum b(y(d))``, the tracking model ``m`` (with the dynamics'
        curvature scaled by ``theta``) plus the exact barrier of the linearized rows
        ``y(d) = (c + grad c . d) / s``, each a Riccati solve, from ``d = 0`` with a
        fraction-to-the-boundary rule on ``y`` and Armijo backtracking on the model,
        bend it along the boundary, each step keeping the rows above the floor the
        line search accepts (:meth:`acceptable`). Returns ``zeta`` unchanged without
        the exact barrier, when no row would leave the set, or when the model is not
        positive definite."""
        bar = self.barrier
        if bar is None or bar.delta > 0 or self.interior_iterations <= 0:
            return zeta
        m0 = bar.min_scaled(eta)
        if not np.isfinite(m0) or m0 <= 0:
            return zeta
        first = bar.terms(eta, lin)
        x = first["_scaled"]
        floor = self.boundary_fraction * getattr(bar, "boundary_relax", 1.0) * m0

        def max_step(y_from, y_to):
            alpha = 1.0
            for yf, yt in zip(y_from, y_to):
                ok = np.isfinite(yf)
                lower = np.maximum((1.0 - self.interior_fraction) * yf, floor)
                down = ok & (yt < lower)
                if down.any():
                    alpha = min(alpha, float(np.min((yf[down] - lower[down]) / (yf[down] - yt[down]))))
            return max(alpha, 0.0)

        # only a direction that leaves the feasible set to first order is bent (one that
        # merely comes near the boundary is left to the line search: measured cheaper
        # and no worse, docs/constraints.md §4)
        if min(float(y[np.isfinite(y)].min(initial=np.inf)) for y in bar.predicted(eta, lin, zeta)) > 0:
            return zeta
        a_t, b_t, rN = self.cost_fn.gradients(eta.X, eta.U)
        model, (Q, S, R, P) = self.tracking_model(eta, curvature, theta)

        d = (np.zeros_like(zeta[0]), np.zeros_like(zeta[1]))
        y, phi = x, bar.linearized_value(x)
        full, moved = zeta, False
        hv = (np.zeros_like(a_t), np.zeros_like(b_t), np.zeros_like(rN))  # H d at d = 0
        g_bar = (first["a"], first["b"])  # the barrier's gradient at d = 0: its own
        for _ in range(self.interior_iterations):
            delta = (full[0] - d[0], full[1] - d[1])
            alpha = max_step(y, bar.predicted(eta, lin, full))
            if alpha <= 0:
                break
            # slope of the model along delta at d: tracking gradient + H d + barrier gradient
            slope = _pairing((a_t + hv[0] + g_bar[0], b_t + hv[1] + g_bar[1], rN + hv[2]), delta)
            if not slope < 0:
                break
            while alpha > 1e-8:
                trial = (d[0] + alpha * delta[0], d[1] + alpha * delta[1])
                y_trial = bar.predicted(eta, lin, trial)
                m_trial, hv_trial = model(trial)
                phi_trial = m_trial + bar.linearized_value(y_trial)
                if phi_trial <= phi + 1e-4 * alpha * slope:
                    break
                alpha *= 0.5
            else:
                break
            d, y, phi, hv, moved = trial, y_trial, phi_trial, hv_trial, True
            ga, gb, bQ, bS, bR, *g_bar = bar.linearized_terms(eta, lin, y, d, gradient=True)
            try:
                sol = self._riccati_psd(lin.A, lin.B, Q + bQ, R + bR, P, S=bS if S is None else S + bS, a=a_t + ga,
                                        b=b_t + gb, r_N=rN, curvature=curvature, theta=theta)
            except NotPositiveDefiniteError:
                break
            full = (sol["dX"], sol["dU"])
        if not moved:
            return zeta
        self.notes.append("kept inside the linearized constraints")
        return d

    #: correct a rejected full step to second order before backtracking (docs/constraints.md §4)
    second_order_correction = True

    def correct(self, eta, lin, zeta, gamma, trial, xi=None):
        """A second-order correction of the rejected line-search trial ``trial = P(xi)``,
        ``xi`` the curve ``eta + gamma zeta`` (default) or a previous correction of it
        (docs/constraints.md §4, eq. 4.1): ``xi + delta``, with ``delta`` the minimizer
        over the tangent space at ``eta`` of the last descent model with the linear term
        of :meth:`~vitraj.optimize.barrier.Barrier.correction_gradient`, which brings
        the constraint entries that ``trial`` left below their linearized prediction back
        toward it. None with the approximate barrier, when nothing fell below its
        prediction, or when a repeated correction did not shrink the largest such defect
        by 1 %."""
        if not self.second_order_correction or self.barrier is None or self.barrier.delta > 0 \
                or getattr(self, "_model", None) is None:
            return None
        A, B, Q, S, R, P, curvature, theta, exact = self._model
        terms = self.barrier.correction_gradient(eta, lin, trial, zeta, gamma, exact=exact)
        if terms is None:
            return None
        a, b, worst = terms
        if xi is not None and worst < 0.99 * self._correction_defect:  # both negative: not shrinking
            return None
        self._correction_defect = worst
        try:
            sol = self._riccati_psd(A, B, Q, R, P, S=S, a=a, b=b, r_N=np.zeros(A.shape[1]), curvature=curvature,
                                    theta=theta)
        except NotPositiveDefiniteError:
            return None
        if xi is None:
            xi = self.step(eta, zeta, gamma)
        return xi[0] + sol["dX"], xi[1] + sol["dU"]

    def step(self, eta, zeta, gamma):
        dX, dU = zeta
        return eta.X + gamma * dX, eta.U + gamma * dU

    def project(self, xi, K):
        """``P(xi)`` (:meth:`~vitraj.dynamics.discrete.DiscreteSystem.project`); an
        integrator failure becomes :class:`~vitraj.optimize.pronto.ProjectionFailure`."""
        alpha, mu = xi
        try:
            return self.system.project(alpha, mu, K)
        except ConvergenceError as exc:
            raise DiscreteProjectionFailure(exc) from exc

    def solve(self, eta0, **options):
        """Optimize from ``eta0``: :func:`~vitraj.optimize.pronto.optimize`, or with
        constraints :func:`~vitraj.optimize.barrier.solve_with_barrier` (options of
        either)."""
        if self.barrier is None:
            return optimize(self, eta0, **options)
        return solve_with_barrier(self, eta0, **options)


def desired_states(system: DiscreteSystem, qd, u=None):
    """Desired states and inputs from desired configurations alone.

    ``qd`` (N+1, nq): momenta are derived consistently from the midpoint rule
    (``p_k = D2 L_d(q_{k-1}, q_k)``, ``p_0 = -D1 L_d(q_0, q_1)``, no forcing) and
    kinematic velocities by differences; ``rho_k = qd_{k+1}[K]``; force inputs ``u``
    (default 0). Returns ``(Xd, Ud)``."""
    qd = np.asarray(qd, float)
    dt, K, D = system.dt, system.K, system.D
    kern = system.vi.kernels
    qm, v = 0.5 * (qd[1:] + qd[:-1]), np.diff(qd, axis=0) / dt
    lg = kern.lag2(qm, v)
    p = np.empty((len(qd), system.nd))
    p[1:] = (0.5 * dt * lg["Lq"] + lg["Ldq"])[:, D]
    p[0] = -(0.5 * dt * lg["Lq"][0] - lg["Ldq"][0])[D]
    vk = np.empty((len(qd), system.nk))
    vk[1:] = v[:, K]
    vk[0] = v[0, K]
    Xd = np.concatenate([qd, p, vk], axis=1)
    N = len(qd) - 1
    u = np.zeros((N, system.nu)) if u is None else np.asarray(u, float).reshape(N, system.nu)
    Ud = np.concatenate([u, qd[1:, K]], axis=1)
    return Xd, Ud


def initial_trajectory(system: DiscreteSystem, q0, steps, u=None, rho=None) -> DiscreteTrajectory:
    """The seed paper's initial trajectory: project ``q0`` onto the constraints (kinematic
    variables held), then simulate with constant inputs (``u`` default 0, ``rho``
    default the kinematic part of the projected ``q0``)."""
    q0 = project_configuration(system.model, q0)
    u = np.zeros(system.nu) if u is None else np.asarray(u, float)
    rho = q0[system.K] if rho is None else np.asarray(rho, float)
    U = np.tile(np.concatenate([u, rho]), (steps, 1))
    X0 = np.concatenate([q0, system.vi.initial_momentum(q0, np.zeros(system.nq)), np.zeros(system.nk)])
    return system.simulate(X0, U)
