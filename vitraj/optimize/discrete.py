"""The discrete time base for :func:`vitraj.optimize.pronto.optimize`: trajectories of the
midpoint VI (:class:`~vitraj.dynamics.discrete.DiscreteTrajectory`), exact discrete
linearization, time-varying DLQR projection gains and the discrete LQ descent problem.

Tangent space: ``z_{k+1} = A_k z_k + B_k v_k``, ``z_0 = 0``. With the cost's ½
convention, ``Dg.zeta = sum_k (a_k.z_k + b_k.v_k) + r_N.z_N`` where ``a, b, r_N`` are
the cost gradients of :class:`~vitraj.optimize.cost.TrackingCost`.
"""

from __future__ import annotations

import numpy as np

from ..control import solve_lq, tv_dlqr
from ..dynamics.discrete import DiscreteSystem, DiscreteTrajectory
from ..dynamics.vi import project_configuration
from .cost import TrackingCost, _weights
from .pronto import optimize


class DiscreteProblem:
    """Discrete trajectory optimization of ``system`` for ``cost``.

    Parameters
    ----------
    system : DiscreteSystem
    cost : TrackingCost
    Q_proj, R_proj, P_proj : projection LQR weights (default: the cost's Q, R, P1,
        plus a small identity so the gains exist where the cost gives zero weight)
    """

    def __init__(self, system: DiscreteSystem, cost: TrackingCost, Q_proj=None, R_proj=None, P_proj=None):
        self.system = system
        self.cost_fn = cost
        N, nx, nU = cost.N, system.nx, system.nU
        eps = 1e-6
        self.Q_proj = _weights(cost.Q + eps * np.eye(nx) if Q_proj is None else Q_proj, N, nx, "Q_proj")
        self.R_proj = _weights(cost.R + eps * np.eye(nU) if R_proj is None else R_proj, N, nU, "R_proj")
        self.P_proj = cost.P1 + eps * np.eye(nx) if P_proj is None else np.asarray(P_proj, float)

    def cost(self, eta: DiscreteTrajectory) -> float:
        return self.cost_fn.value(eta.X, eta.U)

    def linearize(self, eta):
        return self.system.linearize(eta)

    def projection_gains(self, eta, lin):
        A, B = lin
        K, _ = tv_dlqr(A, B, self.Q_proj, self.R_proj, self.P_proj)
        return K

    def descent(self, eta, lin, K, method):
        A, B = lin
        c = self.cost_fn
        a, b, rN = c.gradients(eta.X, eta.U)
        nx, nU = self.system.nx, self.system.nU
        if method == "steepest":
            Q, R, P = np.eye(nx), np.eye(nU), np.eye(nx)
            S = None
        elif method == "quasi-newton":
            Q, R, P, S = c.Q, c.R, c.P1, None
        else:
            raise NotImplementedError("Newton descent needs the contracted second derivatives of f, "
                                      "not available yet")
        sol = solve_lq(A, B, Q, R, a, b, P, rN, S=S)
        dX, dU = sol.dX, sol.dU
        dgz = float(np.einsum("ni,ni->", a, dX[:-1]) + np.einsum("ni,ni->", b, dU) + rN @ dX[-1])
        return (dX, dU), dgz

    def step(self, eta, zeta, gamma):
        dX, dU = zeta
        return eta.X + gamma * dX, eta.U + gamma * dU

    def project(self, xi, K):
        alpha, mu = xi
        return self.system.project(alpha, mu, K)

    def solve(self, eta0, **options):
        """Run :func:`~vitraj.optimize.pronto.optimize` on this problem."""
        return optimize(self, eta0, **options)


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
