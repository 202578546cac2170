"""Inequality constraints in PRONTO by the barrier-function method (Hauser and Saccon).

J. Hauser and A. Saccon, "A barrier function method for the optimization of trajectory
functionals with constraints", Proc. 45th IEEE Conference on Decision and Control,
San Diego, 2006. The maths, as vitraj does it: docs/constraints.md.

Constraints ``c_ki >= 0`` (:mod:`vitraj.optimize.constraints`, each row with a scale
``s_i`` in its own units) enter the cost as ::

    B(eta) = eps * sum_k dt * sum_i beta_delta(c_ki / s_i)              (eq. 3)

with the approximate log barrier (docs/constraints.md, eqs. 1-2) ::

    b(x)          = -log x + (x - 1) - (x - 1)^2 / 2   0 < x < 1,   0 for x >= 1
    beta_delta(x) = b(x)                                x > delta
                  = b(delta) + b'(delta) e + ½ b''(delta) e^2,   e = x - delta,   x <= delta

``b`` is the log barrier relaxed to vanish (C2) at one scale ``s`` from the bound, so
rows far from their bounds do not act and a large ``eps`` does not reward
over-satisfying them; ``beta_delta`` is C2 at ``x = delta`` and finite for every ``x``
(Hauser and Saccon's quadratic extension), so that an infeasible trajectory has a
finite cost and can be improved; ``delta = 0`` is the exact barrier (``+inf``
outside). ``eps`` is a cost per second (``dt`` makes ``B`` a
quadrature of ``eps * integral sum_i beta(c_i(t)/s_i) dt``).

:func:`solve_with_barrier` runs the continuation (:class:`Continuation`) inside one
PRONTO run: while the trajectory violates a constraint, minimize with the approximate
barrier plus a penalty on the violations alone (docs/constraints.md, eq. 2.4) and shrink
``delta``; as soon as it is strictly feasible, switch to the exact
barrier (every trial that leaves the feasible set then costs ``+inf`` and is rejected
by the line search, so every later iterate is feasible) and shrink ``eps`` to its final
value. Each stage's end is recorded with its worst violation. Newton's model uses
primal-dual estimates ``nu`` of ``eps / c`` for the barrier's curvature (as interior
methods do), carried from iterate to iterate, so that a smaller ``eps`` does not
spoil the next step.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from .constraints import step_runs
from .pronto import OptimizationWarning, optimize

__all__ = ["beta", "Barrier", "BarrierStage", "Continuation", "conclude", "solve_with_barrier"]


def _relaxed_log(x):
    """``b(x) = -log x + (x - 1) - (x - 1)^2 / 2`` for ``0 < x < 1``, 0 for ``x >= 1``
    (docs/constraints.md, eq. 1), with its first two derivatives; ``x > 0``."""
    inside = x < 1
    safe = np.where(inside, x, 1.0)
    y = safe - 1.0
    v = np.where(inside, -np.log(safe) + y - 0.5 * y * y, 0.0)
    d1 = np.where(inside, -1.0 / safe + 1.0 - y, 0.0)
    d2 = np.where(inside, 1.0 / safe ** 2 - 1.0, 0.0)
    return v, d1, d2


def beta(x, delta, penalty=0.0, target=0.0):
    """The barrier ``beta_delta(x)`` of a scaled constraint value ``x = c / s`` and its
    first and second derivatives, elementwise (docs/constraints.md, eqs. 1-2).

    For ``x > delta`` it is the relaxed log barrier ``b(x)`` of :func:`_relaxed_log`:
    ``-log x`` near the bound, bent to reach zero with zero slope and curvature at
    ``x = 1`` and zero beyond, so a constraint farther than its scale ``s`` from its
    bound does not act at all (a plain ``-log x`` would reward over-satisfying it).
    For ``x <= delta`` it is the second-order Taylor polynomial of ``b`` at ``delta``
    (Hauser and Saccon's quadratic extension: finite for infeasible ``x``, C2).
    ``delta = 0``: the exact barrier (``inf`` and ``nan`` derivatives for ``x <= 0``).
    ``delta`` must be below 1. With ``penalty`` (> 0, ``delta > 0`` only) the feasibility
    phase's violation penalty ``penalty * ½ min(0, x - target)^2`` is added
    (docs/constraints.md, eq. 2.4): C1 at ``target``, zero above it."""
    x = np.asarray(x, dtype=float)
    if penalty > 0:
        if delta <= 0:
            raise ValueError("the violation penalty goes with the approximate barrier (delta > 0)")
        v, d1, d2 = beta(x, delta)
        m = np.minimum(x - target, 0.0)
        return v + 0.5 * penalty * m * m, d1 + penalty * m, d2 + penalty * (m < 0)
    if delta <= 0:
        ok = x > 0
        v, d1, d2 = _relaxed_log(np.where(ok, x, 1.0))
        return np.where(ok, v, np.inf), np.where(ok, d1, np.nan), np.where(ok, d2, np.nan)
    if not delta < 1:
        raise ValueError(f"delta must lie in [0, 1); got {delta}")
    inside = x > delta
    v, d1, d2 = _relaxed_log(np.where(inside, x, 1.0))
    b0, b1, b2 = (float(a) for a in _relaxed_log(np.array(delta)))
    e = x - delta
    return (np.where(inside, v, b0 + b1 * e + 0.5 * b2 * e * e), np.where(inside, d1, b1 + b2 * e),
            np.where(inside, d2, b2))


def _rows_times(J, v):
    """Per step ``J_k v_k``: ``J`` (N, m, n) (a zero-stride broadcast when the rows are
    the same at every step), ``v`` (N, n); returns (N, m)."""
    if J.strides[0] == 0:
        return v @ J[0].T
    return (J @ v[:, :, None])[:, :, 0]


def _weights_times(w, J):
    """Per step ``w_k^T J_k``: ``w`` (N, m), ``J`` (N, m, n); returns (N, n)."""
    if J.strides[0] == 0:
        return w @ J[0]
    return (w[:, None, :] @ J)[:, 0]


class Barrier:
    """The barrier term ``B`` of eq. (2) over a list of constraint objects.

    Parameters
    ----------
    constraints : sequence
        Objects of :mod:`vitraj.optimize.constraints`.
    dt : float
        Time step [s].
    epsilon : float
        ``eps`` [cost units per second], > 0.
    delta : float
        ``delta`` of the approximate barrier (scaled units), >= 0 (0: exact).
    """

    def __init__(self, constraints, dt, epsilon=1.0, delta=0.0, primal_dual=True):
        self.boundary_relax = 1.0  # set by Continuation when eps shrinks (docs/constraints.md §4)
        self.penalty = 0.0  # the feasibility phase's violation penalty, relative to eps (Continuation)
        self.constraints = tuple(constraints)
        self.dt = float(dt)
        self.epsilon = float(epsilon)
        self.delta = float(delta)
        self.primal_dual = bool(primal_dual)
        self._cache = {}
        self.reset_duals()

    #: safeguard of the dual estimates: ``eps / (kappa c) <= nu <= kappa eps / c``
    dual_kappa = 1e10
    #: floor of the dual estimates, ``nu >= dual_floor eps / c``: the primal-dual
    #: curvature ``nu / c`` stays at least this fraction of the log barrier's
    #: ``eps / c^2`` on a row that falls toward its bound, where the Newton update of
    #: ``nu`` lags (docs/constraints.md eq. 3.3a; 0 leaves only ``dual_kappa``)
    dual_floor = 0.75
    #: fraction-to-the-boundary rule of the dual step
    dual_fraction = 0.99

    def reset_duals(self):
        """Forget the dual estimates (they restart at ``eps / c`` on the next use)."""
        self.duals = None
        self._dual_eta = None

    def _update_duals(self, eta, scaled):
        """Primal-dual estimates ``nu`` of ``eps / c`` (scaled units, per entry), carried
        from the last trajectory seen to ``eta`` by one Newton step on the
        complementarity ``nu c = eps`` with the actual change of ``c``
        (docs/constraints.md, eq. 3.3), kept positive, within ``dual_kappa`` and above
        ``dual_floor``."""
        if self._dual_eta is not None and self._dual_eta[0] is eta:
            return
        eps = self.epsilon
        if self.duals is None or self._dual_eta is None or len(self.duals) != len(scaled) \
                or any(d.shape != x.shape for d, x in zip(self.duals, scaled)):
            self.duals = [np.where(np.isfinite(x) & (x > 0), eps / np.where(x > 0, x, 1.0), 0.0) for x in scaled]
        else:
            new = []
            for nu, x_old, x in zip(self.duals, self._dual_eta[1], scaled):
                ok = np.isfinite(x) & np.isfinite(x_old) & (x > 0) & (x_old > 0)
                xo = np.where(ok, x_old, 1.0)
                xn = np.where(ok, x, 1.0)
                d_nu = (eps - nu * xo - nu * (xn - xo)) / xo
                # largest dual step keeping nu >= (1 - fraction) nu
                with np.errstate(divide="ignore", invalid="ignore"):
                    limit = np.where(d_nu < 0, -self.dual_fraction * nu / d_nu, np.inf)
                alpha = min(1.0, float(np.min(limit[ok], initial=np.inf)))
                nu = nu + alpha * d_nu
                low = max(self.dual_floor, 1.0 / self.dual_kappa)
                nu = np.clip(nu, low * eps / xn, self.dual_kappa * eps / xn)
                new.append(np.where(ok, nu, np.where(np.isfinite(x) & (x > 0), eps / xn, 0.0)))
            self.duals = new
        self._dual_eta = (eta, scaled)

    #: where the violation penalty starts, in scaled units (a tenth of each row's scale):
    #: it pulls a violated row a little inside, so that the feasibility phase ends strictly
    #: feasible (measured against 0.01 and ``delta``: docs/constraints.md §4)
    penalty_target = 0.1

    def _beta(self, x):
        """``beta_delta`` of the scaled rows ``x`` with, in the feasibility phase, the
        violation penalty (:func:`beta`)."""
        if self.penalty > 0 and self.delta > 0:
            return beta(x, self.delta, self.penalty, self.penalty_target)
        return beta(x, self.delta)

    def scaled(self, eta):
        """Per constraint object: ``c / s`` (N, m) with unconstrained entries ``inf``."""
        out = []
        for c in self.constraints:
            x = c.values(eta) / c.scale
            out.append(np.where(c.mask(len(eta.U)), x, np.inf))
        return out

    def value(self, eta) -> float:
        total = 0.0
        for x in self.scaled(eta):
            v, _, _ = self._beta(x[np.isfinite(x) | (x < 0)])
            total += float(np.sum(v))
        return self.epsilon * self.dt * total

    def worst(self, eta) -> dict:
        """Per constraint row name: the largest violation ``max(0, -c)`` in the row's
        units (N, m, m/s, ...) over the trajectory."""
        out = {}
        for c in self.constraints:
            val = np.where(c.mask(len(eta.U)), c.values(eta), np.inf)
            worst = np.maximum(0.0, -val.min(axis=0)) if len(val) else np.zeros(c.m)
            out.update({n: float(w) for n, w in zip(c.names, worst)})
        return out

    def multipliers(self, eta) -> list:
        """Per constraint object: the barrier's estimate of each entry's Lagrange
        multiplier, ``-eps dt beta'(c / s) / s`` (N, m) [cost units per unit of the row]:
        how much the cost would fall if that entry's bound were relaxed by one unit."""
        out = []
        for c, x in zip(self.constraints, self.scaled(eta)):
            ok = np.isfinite(x)
            _, d1, _ = self._beta(np.where(ok, x, 1.0))
            out.append(np.where(ok, -self.epsilon * self.dt * d1 / c.scale, 0.0))
        return out

    def report(self, eta, active=0.02, min_duration=0.0) -> list:
        """Where the constraints shape the trajectory: one dict per interval of
        consecutive steps on which a row is active (``c <= active * s``, or violated),
        with its name and kind, ``t_start`` and ``t_end`` [s], the bound, the smallest
        value of ``c`` there (in the row's units; negative: violated by that much), and
        the summed multiplier estimate (``multiplier``: the tracking cost the bound costs
        over the interval, per unit of the row). Sorted by start time."""
        out = []
        for c, x, mult in zip(self.constraints, self.scaled(eta), self.multipliers(eta)):
            vals = c.values(eta)
            hit = np.isfinite(x) & (x <= active)
            for j in range(c.m):
                for run in step_runs(hit[:, j]):
                    t0, t1 = run[0] * self.dt, (run[-1] + 1) * self.dt
                    if t1 - t0 < min_duration:
                        continue
                    out.append({"constraint": c.names[j], "kind": c.kind, "t_start": float(t0), "t_end": float(t1),
                                "bound": float(c.bound[j]), "min_margin": float(vals[run, j].min()),
                                "multiplier": float(mult[run, j].sum())})
        return sorted(out, key=lambda r: (r["t_start"], r["constraint"]))

    def duration(self, eta) -> float:
        """``T = N dt`` [s] of ``eta``."""
        return len(eta.U) * self.dt

    def min_scaled(self, eta) -> float:
        """The smallest ``c / s`` over every constrained entry (``inf`` when none)."""
        return min((float(x.min()) for x in self.scaled(eta) if x.size), default=np.inf)

    def terms(self, eta, lin, curvature=False, exact=False) -> dict:
        """Gradients ``a (N, nx), b (N, nU)``, the Gauss-Newton Hessian blocks
        ``Q, S, R`` (``eps dt beta'' / s^2 grad c grad c^T``, positive semidefinite; with
        the exact barrier the *regularized* primal-dual form ``dt nu / (s^2 x)``, the
        plain log's curvature, docs/constraints.md §3), with ``exact`` also
        ``exact = (Q, S, R)``, the blocks of the relaxed barrier's own primal-dual
        curvature ``dt nu (1 - x^2) / (s^2 x)`` for ``x < 1`` and 0 beyond (eq. 3.2:
        exact where ``nu x = eps``; the same blocks as ``Q, S, R`` without primal-dual
        curvature or with ``delta > 0``), and, with ``curvature``, the weights of the
        constraints' own second derivatives (``eps dt beta' / s``) as ``Zf``, ``Zlam``
        and explicit ``HXX, HXU, HUU``."""
        key = (id(eta), id(lin), self.epsilon, self.delta, self.penalty)
        out = self._cache.get(key)
        if out is None:
            out = self._cache = {}
            out = self._cache[key] = self._first_terms(eta, lin)
        if curvature and "curvature" not in out:
            curv = {"Zf": None, "Zlam": None, "HXX": None, "HXU": None, "HUU": None}
            for c, g1 in zip(self.constraints, out["_g1"]):
                for name, block in c.curvature(eta, lin, g1).items():
                    curv[name] = block if curv[name] is None else curv[name] + block
            out["curvature"] = curv
        if exact and "exact" not in out:
            out["exact"] = self._exact_blocks(eta, lin, out) if out["_pd"] else (out["Q"], out["S"], out["R"])
        return out

    @staticmethod
    def _gauss_newton(cX, cU, g2, Q, S, R):
        """Add ``sum_i g2_i grad c_i grad c_i^T`` (per stage) to the blocks ``Q, S, R``."""
        steps = np.flatnonzero(np.any(g2 != 0, axis=1))  # most rows are beyond their scale
        if not steps.size:
            return
        g2 = g2[steps]
        if cX.strides[0] == 0 and cU.strides[0] == 0:
            # the same rows at every step (linear limits): one product with the rows' outer
            # products instead of a batch of small ones
            cx, cu = cX[0], cU[0]
            nx, nu = cx.shape[1], cu.shape[1]
            Q[steps] += (g2 @ np.einsum("mi,mj->mij", cx, cx).reshape(len(cx), -1)).reshape(-1, nx, nx)
            S[steps] += (g2 @ np.einsum("mi,mj->mij", cx, cu).reshape(len(cx), -1)).reshape(-1, nx, nu)
            R[steps] += (g2 @ np.einsum("mi,mj->mij", cu, cu).reshape(len(cu), -1)).reshape(-1, nu, nu)
            return
        cX, cU = cX[steps], cU[steps]
        gX, gU = np.swapaxes(cX * g2[:, :, None], 1, 2), np.swapaxes(cU * g2[:, :, None], 1, 2)
        Q[steps] += gX @ cX
        S[steps] += gX @ cU
        R[steps] += gU @ cU

    def _first_terms(self, eta, lin) -> dict:
        """Gradients and Gauss-Newton blocks of :meth:`terms` (and each row's ``d B / d c``
        for the curvature), as batched matrix products."""
        sysd_nx, N = eta.X.shape[1], len(eta.U)
        nU = eta.U.shape[1]
        a, b = np.zeros((N, sysd_nx)), np.zeros((N, nU))
        Q, S, R = np.zeros((N, sysd_nx, sysd_nx)), np.zeros((N, sysd_nx, nU)), np.zeros((N, nU, nU))
        w = self.epsilon * self.dt
        scaled = self.scaled(eta)
        pd = self.primal_dual and self.delta == 0.0
        if pd:
            self._update_duals(eta, scaled)
        g1s, g2s, jacobians = [], [], []
        for i, (c, x) in enumerate(zip(self.constraints, scaled)):
            active = np.isfinite(x)
            _, d1, d2 = self._beta(np.where(active, x, 1.0))
            g1 = np.where(active, w * d1 / c.scale, 0.0)          # d B / d c
            if pd:  # primal-dual, regularized: nu / c in place of eps / c^2 (the plain log's)
                d2 = self.duals[i] / (self.epsilon * np.where(active, x, 1.0))
            g2 = np.where(active, w * d2 / c.scale ** 2, 0.0)     # d2 B / d c2
            cX, cU = c.jacobians(eta, lin)
            a += _weights_times(g1, cX)
            b += _weights_times(g1, cU)
            self._gauss_newton(cX, cU, g2, Q, S, R)
            g1s.append(g1)
            g2s.append(g2)
            jacobians.append((cX, cU))
        return {"a": a, "b": b, "Q": Q, "S": S, "R": R, "_g1": g1s, "_g2": g2s, "_pd": pd, "_scaled": scaled,
                "_jacobians": jacobians}

    def _exact_blocks(self, eta, lin, first):
        """The Gauss-Newton blocks of eq. (3.2): the primal-dual curvature of the relaxed
        barrier, ``nu / (eps x) (1 - x^2)`` for ``0 < x < 1``, 0 for ``x >= 1``."""
        nx, N, nU = eta.X.shape[1], len(eta.U), eta.U.shape[1]
        Q, S, R = np.zeros((N, nx, nx)), np.zeros((N, nx, nU)), np.zeros((N, nU, nU))
        w = self.epsilon * self.dt
        first["_g2_exact"] = []
        for i, (c, x, (cX, cU)) in enumerate(zip(self.constraints, first["_scaled"], first["_jacobians"])):
            inside = np.isfinite(x) & (x < 1)
            xs = np.where(inside, x, 0.5)
            d2 = np.where(inside, self.duals[i] / (self.epsilon * xs) * (1.0 - xs * xs), 0.0)
            first["_g2_exact"].append(w * d2 / c.scale ** 2)
            if not d2.any():
                continue
            self._gauss_newton(cX, cU, w * d2 / c.scale ** 2, Q, S, R)
        return Q, S, R

    def defects(self, eta, lin, trial, zeta, gamma) -> list:
        """Per constraint object (N, m), in the row's units: how far each entry of
        ``trial = P(eta + gamma zeta)`` (or of a correction of it) fell below its
        linearized prediction, ``min(0, c(trial) - c(eta) - gamma grad c . zeta)``
        (docs/constraints.md, eq. 4.1); 0 where unconstrained. ``zeta = (dX, dU)``."""
        first = self.terms(eta, lin)
        dX, dU = zeta
        out = []
        for c, x, xt, (cX, cU) in zip(self.constraints, first["_scaled"], self.scaled(trial), first["_jacobians"]):
            ok = np.isfinite(x) & np.isfinite(xt)
            step = _rows_times(cX, dX[:-1]) + _rows_times(cU, dU)
            e = c.scale * (np.where(ok, xt, 0.0) - np.where(ok, x, 0.0)) - gamma * step
            out.append(np.where(ok, np.minimum(e, 0.0), 0.0))
        return out

    def predicted(self, eta, lin, zeta) -> list:
        """Per constraint object (N, m): the scaled rows' first-order prediction along
        the tangent vector ``zeta = (dX, dU)``, ``y = (c + grad c . zeta) / s``
        (docs/constraints.md, eq. 4.3); ``inf`` where unconstrained."""
        first = self.terms(eta, lin)
        dX, dU = zeta
        out = []
        for c, x, (cX, cU) in zip(self.constraints, first["_scaled"], first["_jacobians"]):
            step = (_rows_times(cX, dX[:-1]) + _rows_times(cU, dU)) / c.scale
            out.append(np.where(np.isfinite(x), x + step, np.inf))
        return out

    def linearized_value(self, ys) -> float:
        """``eps dt sum beta_0(y)`` of predicted rows ``ys`` (:meth:`predicted`): the
        exact barrier of the linearized constraints (``inf`` when a row is not strictly
        positive)."""
        total = 0.0
        for y in ys:
            y = y[np.isfinite(y)]
            if y.size and y.min() <= 0:
                return np.inf
            total += float(np.sum(_relaxed_log(y)[0]))
        return self.epsilon * self.dt * total

    def linearized_terms(self, eta, lin, ys, zeta=None, blocks=True, gradient=False):
        """Gradient and Gauss-Newton blocks, in the tangent space at ``eta``, of the
        quadratic model about ``zeta`` of the linearized barrier
        :meth:`linearized_value` (docs/constraints.md, eq. 4.4), written for the *total*
        tangent vector: ``sum_i (g1_i - g2_i grad c_i . zeta) grad c_i`` and
        ``sum_i g2_i grad c_i grad c_i^T`` with ``g1 = eps dt b'(y) / s``,
        ``g2 = eps dt b''(y) / s^2`` at the prediction ``ys`` of ``zeta``
        (``zeta`` None: the gradient itself, ``sum_i g1_i grad c_i``). Returns
        ``(a, b, Q, S, R)``, or ``(a, b)`` without ``blocks``; with ``gradient`` also the
        gradient itself ``(a0, b0)`` appended."""
        first = self.terms(eta, lin)
        nx, N, nU = eta.X.shape[1], len(eta.U), eta.U.shape[1]
        a, b = np.zeros((N, nx)), np.zeros((N, nU))
        a0, b0 = (np.zeros((N, nx)), np.zeros((N, nU))) if gradient else (None, None)
        Q, S, R = np.zeros((N, nx, nx)), np.zeros((N, nx, nU)), np.zeros((N, nU, nU))
        w = self.epsilon * self.dt
        for c, y, (cX, cU) in zip(self.constraints, ys, first["_jacobians"]):
            active = np.isfinite(y)
            _, d1, d2 = _relaxed_log(np.where(active, y, 1.0))
            g1 = np.where(active, w * d1 / c.scale, 0.0)
            g2 = np.where(active, w * d2 / c.scale ** 2, 0.0)
            if zeta is None:
                shifted = g1
            else:
                step = _rows_times(cX, zeta[0][:-1]) + _rows_times(cU, zeta[1])
                shifted = g1 - g2 * step
            a += _weights_times(shifted, cX)
            b += _weights_times(shifted, cU)
            if gradient:
                a0 += _weights_times(g1, cX)
                b0 += _weights_times(g1, cU)
            if blocks:
                self._gauss_newton(cX, cU, g2, Q, S, R)
        out = (a, b, Q, S, R) if blocks else (a, b)
        return out + (a0, b0) if gradient else out

    def correction_gradient(self, eta, lin, trial, zeta, gamma, exact=False):
        """The linear term of a second-order correction (docs/constraints.md, eq. 4.2):
        ``sum_i sigma_i e_i grad c_i`` per step, with ``e`` the :meth:`defects` of
        ``trial`` and ``sigma = d2 B / d c2`` the barrier's curvature in the descent
        model (``exact``: eq. 3.2, else the regularized form). Returns ``(a, b, e_min)``,
        the gradients (N, nx), (N, nU) and the most negative scaled defect, or None when
        no entry the barrier acts on fell below its prediction."""
        first = self.terms(eta, lin, exact=exact)
        g2s = first["_g2_exact"] if exact and first["_pd"] else first["_g2"]
        a, b = np.zeros((len(eta.U), eta.X.shape[1])), np.zeros(eta.U.shape)
        worst = 0.0
        for c, e, g2, (cX, cU) in zip(self.constraints, self.defects(eta, lin, trial, zeta, gamma), g2s,
                                      first["_jacobians"]):
            we = g2 * e
            if not we.any():
                continue
            worst = min(worst, float((e[we != 0] / np.broadcast_to(c.scale, e.shape)[we != 0]).min()))
            a += _weights_times(we, cX)
            b += _weights_times(we, cU)
        return None if worst == 0.0 else (a, b, worst)


@dataclass
class BarrierStage:
    """One stage of the continuation: its ``epsilon`` and ``delta``, the iteration at
    which it ended, its cost (tracking + barrier) and barrier value there, the worst
    violation per constraint row (0 where it holds), the smallest scaled row, and the
    weight of the violation penalty (``feasibility_epsilon`` in the feasibility phase,
    else 0)."""

    epsilon: float
    delta: float
    end_iteration: int
    cost: float
    barrier: float
    worst: dict = field(default_factory=dict)
    min_scaled: float = float("nan")
    penalty: float = 0.0

    def as_dict(self) -> dict:
        return {"epsilon": self.epsilon, "delta": self.delta, "penalty": self.penalty,
                "end_iteration": self.end_iteration,
                "cost": self.cost, "barrier": self.barrier, "min_scaled": self.min_scaled,
                "worst_violation": {k: v for k, v in self.worst.items() if v > 0}}


class Continuation:
    """The barrier method's continuation, driven from inside the PRONTO loop
    (:func:`vitraj.optimize.pronto.optimize` calls :meth:`advance` once the current
    stage is solved well enough; see the module docstring and docs/constraints.md).

    Phase 1, while the trajectory violates a constraint (a feasibility phase): the
    approximate barrier at :attr:`feasibility_barrier_factor` times the initial ``eps``
    plus the violation penalty
    ``feasibility_epsilon dt sum ½ min(0, x - t)^2`` (``t`` =
    :attr:`Barrier.penalty_target`; docs/constraints.md, eq. 2.4), so that the violated
    rows are pulled inside while the others keep their usual barrier, with ``delta``
    shrinking by ``delta_shrink`` per stage (a stage ends when ``-Dg.zeta <= 1e-3 g``; at
    most ``max_infeasible_stages``); it ends as soon as the trajectory is strictly
    feasible.
    Phase 2: the exact barrier, ``eps`` shrinking by ``shrink`` per stage to
    ``epsilon_final``. A stage other than the last is solved well enough when
    ``-Dg.zeta <= stage_tol * eps * T`` (``T = N dt``: the barrier's own size is
    ``eps T`` per constraint row), or the loop's stop test holds.

    Parameters
    ----------
    barrier : Barrier
    epsilon : (float, float)
        Initial and final ``eps`` [cost units per second], ``initial >= final > 0``.
    shrink : float in (0, 1)
    delta0 : float
        Initial ``delta`` of phase 1 (scaled units), in (0, 1).
    delta_shrink : float in (0, 1)
    max_infeasible_stages : int
    stage_tol : float
        Relative tolerance of intermediate stages (see above).
    feasibility_epsilon : float
        Weight of the violation penalty in phase 1 [cost units per second per squared
        scaled unit], at least the initial ``eps``.
    """

    #: the feasibility phase's barrier weight, in multiples of the initial ``eps``
    #: (docs/constraints.md, eq. 2.4): with the initial ``eps`` itself, rows near their bounds
    #: were pushed across them while the penalty repaired the violated ones (measured in §4:
    #: the bundled wave at a 2 N floor ended infeasible after 100 iterations)
    feasibility_barrier_factor = 10.0

    def __init__(self, barrier, epsilon=(100.0, 0.01), shrink=0.1, delta0=0.5, delta_shrink=0.2,
                 max_infeasible_stages=8, stage_tol=0.1, feasibility_epsilon=1e6):
        eps0, eps_final = (float(epsilon), float(epsilon)) if np.isscalar(epsilon) else map(float, epsilon)
        if not (np.isfinite(eps0) and eps0 >= eps_final > 0):
            raise ValueError(f"epsilon must be positive and not increasing; got {epsilon}")
        for name, v in (("shrink", shrink), ("delta_shrink", delta_shrink)):
            if not 0 < v < 1:
                raise ValueError(f"{name} must lie in (0, 1); got {v}")
        if not 0 < delta0 < 1:
            raise ValueError(f"delta0 must lie in (0, 1); got {delta0}")
        self.barrier = barrier
        self.epsilon0, self.epsilon_final = eps0, eps_final
        self.shrink, self.delta0, self.delta_shrink = float(shrink), float(delta0), float(delta_shrink)
        self.max_infeasible_stages = int(max_infeasible_stages)
        self.stage_tol = float(stage_tol)
        if not feasibility_epsilon >= eps0:
            raise ValueError(f"feasibility_epsilon must be at least the initial epsilon; got {feasibility_epsilon}")
        self.feasibility_epsilon = float(feasibility_epsilon)
        self.stages = []
        self.iteration = 0
        self.infeasible_stages = 0
        self.gave_up = False

    def start(self, eta):
        """Set the first stage for the initial trajectory ``eta``."""
        b = self.barrier
        feasible = b.min_scaled(eta) > 0
        eps_feasibility = self.feasibility_barrier_factor * self.epsilon0
        b.epsilon = self.epsilon0 if feasible else eps_feasibility
        b.penalty = 0.0 if feasible else self.feasibility_epsilon / eps_feasibility
        b.delta = 0.0 if feasible else self.delta0
        b.boundary_relax = 1.0  # a stage after a shrink relaxes it (advance); not the first
        b.reset_duals()
        self.stages, self.infeasible_stages, self.gave_up = [], 0, False

    @property
    def final(self) -> bool:
        b = self.barrier
        return self.gave_up or (b.delta == 0.0 and b.epsilon <= self.epsilon_final * (1 + 1e-12))

    def _close(self, eta, g, iteration):
        b = self.barrier
        self.stages.append(BarrierStage(b.epsilon, b.delta, iteration, float(g), b.value(eta), b.worst(eta),
                                        b.min_scaled(eta), b.epsilon * b.penalty))

    def advance(self, eta, g, dgz, solved, iteration=None):
        """Move to the next stage if this one is done; returns a note, or None."""
        b = self.barrier
        it = len(self.stages) if iteration is None else iteration
        if b.delta > 0:
            if b.min_scaled(eta) > 0:  # strictly feasible: the exact barrier from now on
                self._close(eta, g, it)
                b.delta, b.epsilon, b.penalty = 0.0, self.epsilon0, 0.0
                b.reset_duals()
                return f"barrier: feasible, exact barrier (eps {b.epsilon:g})"
            if not solved and -dgz > 1e-3 * abs(g):
                return None
            self._close(eta, g, it)
            self.infeasible_stages += 1
            if self.infeasible_stages >= self.max_infeasible_stages:
                self.gave_up = True
                return None
            b.delta *= self.delta_shrink
            return f"barrier: still infeasible, delta {b.delta:g}"
        if self.final:
            return None
        if not solved and -dgz > self.stage_tol * b.epsilon * b.duration(eta):
            return None
        self._close(eta, g, it)
        eps = max(self.epsilon_final, b.epsilon * self.shrink)
        b.boundary_relax = eps / b.epsilon  # the fraction rule lets this stage follow the path
        b.epsilon = eps
        return f"barrier: eps {b.epsilon:g}"

    def finish(self, eta, g, iteration):
        """Record the last stage at the end of the run."""
        self._close(eta, g, iteration)


def _worst_text(worst: dict, n=3) -> str:
    bad = sorted(((v, k) for k, v in worst.items() if v > 0), reverse=True)[:n]
    return "; ".join(f"{k} by {v:.3g}" for v, k in bad) or "none"


def solve_with_barrier(problem, eta0, epsilon=(100.0, 0.01), shrink=0.1, delta0=0.5, delta_shrink=0.2,
                       max_infeasible_stages=8, stage_tol=0.1, feasibility_epsilon=1e6, **options):
    """Minimize ``problem``'s tracking cost subject to its constraints (``problem.barrier``)
    by the barrier continuation (:class:`Continuation`, parameters there) inside one
    run of :func:`~vitraj.optimize.pronto.optimize` (``options``: its parameters).

    Returns
    -------
    OptimizationResult
        With ``stages`` (the :class:`BarrierStage` s) and ``feasible`` (every
        constraint holds at the end); ``converged`` is true only when the final stage
        converged with every constraint holding.
    """
    if problem.barrier is None:
        raise ValueError("the problem has no constraints")
    cont = Continuation(problem.barrier, epsilon, shrink, delta0, delta_shrink, max_infeasible_stages, stage_tol,
                        feasibility_epsilon)
    cont.start(eta0)
    problem.continuation = cont
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizationWarning)
            result = optimize(problem, eta0, **options)
    finally:
        problem.continuation = None
    eta = result.trajectory
    cont.finish(eta, result.cost, result.iterations)
    result.stages = cont.stages
    return conclude(result, cont, problem.barrier.min_scaled(eta) > 0)


def conclude(result, cont, feasible, stacklevel=2):
    """Say how a barrier run ended: ``result.feasible``; ``converged`` only if the final
    stage converged with every constraint holding, else the message says why; warns
    (:class:`~vitraj.optimize.pronto.OptimizationWarning`) when it did not converge,
    ``stacklevel`` counted from the caller of ``conclude``. Returns ``result``."""
    result.feasible = bool(feasible)
    if not feasible:
        result.converged = False
        result.message = "constraints violated: " + _worst_text(cont.stages[-1].worst) + f" ({result.message})"
    elif result.converged and not cont.final:
        result.converged = False
        result.message = "stopped before the final barrier stage"
    if not result.converged:
        warnings.warn(f"optimization did not converge: {result.message}", OptimizationWarning,
                      stacklevel=stacklevel + 1)
    return result
