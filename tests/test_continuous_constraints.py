"""Constraints of continuous trajectories (vitraj.optimize.continuous_constraints): the
rows against the strings module, every first and second derivative against central
finite differences, the barrier term's gradient against differences of its value, and
the quadrature's representers against exact integrals."""

import numpy as np
import pytest

from tests import builders
from vitraj.dynamics.continuous import ContinuousDynamics
from vitraj.dynamics.continuous_sim import ContinuousTrajectory, simulate
from vitraj.dynamics.piecewise import Piecewise, gauss_legendre
from vitraj.dynamics.strings import continuous_string_tensions
from vitraj.model.files import models_dir
from vitraj.optimize.continuous_constraints import (
    ContinuousBarrier,
    ContinuousTensionLimit,
    Samples,
    continuous_configuration_limits,
    continuous_constraints,
    continuous_stand_limits,
    lobatto_nodes,
    representer,
    smoothed_mean,
)
from vitraj.optimize.continuous_cost import directional_derivative
from vitraj.playback.stand import load_stand


def _arm(limits=True):
    arm = builders.string_arm()
    if limits:  # joint limits are data of the model, not of its mechanics
        arm.config_limits = {"shoulder": (-0.2, 1.4), "elbow": (0.05, 2.6)}
    return arm


def _moving_arm(T=1.0, n=51):
    """A trajectory of the string arm's own dynamics (the strings pulling) and its
    dynamics."""
    dyn = ContinuousDynamics(_arm(), baumgarte=(5.0, 5.0))
    x0 = dyn.consistent_state([0.9, 0.6, 0.1, 2.0], [0.0, 0.0, 0.2, -0.24])
    t = np.linspace(0, T, n)
    traj = simulate(dyn, x0, t, lambda s: np.array([-0.4 * np.sin(2 * s), 0.72 * np.sin(3 * s)]), rtol=1e-11,
                    atol=1e-12)
    return dyn, traj


def _fd(fun, x, eps=1e-6):
    cols = []
    for i in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[i] = eps
        cols.append((fun(x + e) - fun(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_tension_rows_are_the_strings_module_tensions():
    dyn, traj = _moving_arm()
    row = ContinuousTensionLimit(dyn, 0.25)
    s = Samples(dyn, traj.t, traj.x, traj.u)
    T = continuous_string_tensions(dyn.model, traj.x[:, :dyn.nq], traj.lam)["string"]
    # |p_a - p_b| is the string length on the constraint manifold (Baumgarte keeps it there)
    np.testing.assert_allclose(row.tensions(s)[:, 0], T, rtol=1e-8)
    np.testing.assert_allclose(row.values(s)[:, 0], T - 0.25, rtol=1e-8)
    assert T.min() > 0  # the string pulls on this motion
    assert row.names == ("string tension >= 0.25",) and row.kind == "tension"


def _points(dyn, traj, k=(5, 17, 33)):
    """A few states and inputs near the trajectory (off the constraint manifold a little:
    the rows are functions of any state)."""
    rng = np.random.default_rng(3)
    X = traj.x[list(k)] + 1e-3 * rng.normal(size=(len(k), dyn.nx))
    U = traj.u[list(k)] + 1e-2 * rng.normal(size=(len(k), dyn.nuc))
    return X, U


@pytest.mark.parametrize("kind", ["tension", "stand", "joint"])
def test_row_jacobians_match_finite_differences(kind):
    dyn, traj = _moving_arm()
    row = {"tension": lambda: ContinuousTensionLimit(dyn, 0.1),
           "stand": lambda: continuous_stand_limits(dyn, load_stand(models_dir() / "stand_marionette_arm.toml")),
           "joint": lambda: continuous_configuration_limits(dyn)}[kind]()
    X, U = _points(dyn, traj)
    cX, cU = row.jacobians(Samples(dyn, np.zeros(len(X)), X, U))
    for i in range(len(X)):
        def val(x, u):
            return row.values(Samples(dyn, [0.0], x[None], u[None]))[0]
        np.testing.assert_allclose(cX[i], _fd(lambda x: val(x, U[i]), X[i]), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(cU[i], _fd(lambda u: val(X[i], u), U[i]), rtol=1e-6, atol=1e-7)
    if kind == "stand":  # position, velocity and acceleration of both axes, two sides each
        assert row.m == 12 and {n.split(" ")[1] for n in row.names} == {"position", "velocity", "acceleration"}
    if kind == "joint":
        assert row.names == ("shoulder <= 1.4", "elbow <= 2.6", "shoulder >= -0.2", "elbow >= 0.05")


@pytest.mark.parametrize("primal_dual", [False, True])
def test_barrier_integrand_derivatives_match_finite_differences(primal_dual):
    """The barrier's integrand at a point: its gradient against differences of its value,
    its Hessian (Gauss-Newton part plus the rows' own curvature, the multipliers' second
    derivatives through the weight on lam) against differences of the gradient."""
    dyn, traj = _moving_arm()
    rows = continuous_constraints(dyn, load_stand(models_dir() / "stand_marionette_arm.toml"), min_tension=3.5)
    barrier = ContinuousBarrier(rows, dyn, epsilon=0.3, primal_dual=primal_dual)
    X, U = _points(dyn, traj)
    l, lx, lu, lxx, lxu, luu = barrier.integrand(X, U)
    # every kind acts somewhere: some row of each object lies within its scale of its bound
    s = Samples(dyn, np.zeros(len(X)), X, U)
    for c, v in zip(rows, barrier.row_values(s)):
        assert np.any((v / c.scale > 0) & (v / c.scale < 1)), c.kind
    for i in range(len(X)):
        def f(x, u, out=0):
            return barrier.integrand(x[None], u[None])[out][0]
        np.testing.assert_allclose(lx[i], _fd(lambda x: f(x, U[i]), X[i]), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(lu[i], _fd(lambda u: f(X[i], u), U[i]), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(lxx[i], _fd(lambda x: f(x, U[i], 1), X[i]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(lxu[i], _fd(lambda x: f(x, U[i], 2), X[i]).T, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(luu[i], _fd(lambda u: f(X[i], u, 2), U[i]), rtol=1e-5, atol=1e-5)
    # the Gauss-Newton part alone is positive semidefinite
    _, _, _, gxx, gxu, guu = barrier.integrand(X, U, curvature=False)
    H = np.block([[gxx, gxu], [np.swapaxes(gxu, 1, 2), guu]])
    assert np.linalg.eigvalsh(H).min() > -1e-9 * np.abs(H).max()


def test_barrier_gradient_is_the_derivative_of_its_value():
    """Dg.zeta of the barrier term, the quadrature of its gradient representers against a
    piecewise-cubic direction, against central differences of the barrier's value along
    that direction (value and slopes of state and input perturbed at every knot)."""
    dyn, traj = _moving_arm()
    rows = continuous_constraints(dyn, load_stand(models_dir() / "stand_marionette_arm.toml"), min_tension=0.1)
    barrier = ContinuousBarrier(rows, dyn, epsilon=0.3)
    udot = traj.u_pp.derivative()(traj.t)
    base = ContinuousTrajectory(traj.t, traj.x, traj.xdot, traj.u, traj.lam, udot=udot)
    assert np.isfinite(barrier.value(base)) and barrier.value(base) > 0
    rng = np.random.default_rng(7)
    n = len(traj.t)
    z, zdot = 1e-2 * rng.normal(size=(n, dyn.nx)), 1e-1 * rng.normal(size=(n, dyn.nx))
    v, vdot = 1e-1 * rng.normal(size=(n, dyn.nuc)), rng.normal(size=(n, dyn.nuc))

    def moved(e):
        return ContinuousTrajectory(traj.t, traj.x + e * z, traj.xdot + e * zdot, traj.u + e * v, traj.lam,
                                    udot=udot + e * vdot)
    e = 1e-5
    fd = (barrier.value(moved(e)) - barrier.value(moved(-e))) / (2 * e)
    dgz = directional_derivative(barrier.gradients(base), base, z, zdot, v, vdot)
    assert dgz == pytest.approx(fd, rel=1e-6)
    # Gauss-Newton blocks smoothed to the knots: positive semidefinite between them too
    Q, S, R, _ = barrier.hessians(base)
    tt = np.linspace(0, traj.T, 997)
    Rt = R(tt).reshape(-1, dyn.nuc, dyn.nuc)
    assert np.linalg.eigvalsh(Rt).min() > -1e-12 * np.abs(Rt).max()


def test_representers_of_the_quadrature():
    """The Galerkin representer reproduces C1 piecewise cubics and gives, for any data,
    the quadrature of g.p as the exact integral of a.p for C1 piecewise cubics p; the
    smoothed mean keeps positive data positive and their quadrature."""
    rng = np.random.default_rng(0)
    t = np.sort(np.r_[0.0, rng.uniform(0, 2, 9), 2.0])
    nodes, w = lobatto_nodes(t)
    assert len(nodes) == 4 * (len(t) - 1) + 1 and np.all(np.diff(nodes) > 0)
    assert w.sum() == pytest.approx(2.0)
    np.testing.assert_allclose(w @ nodes ** 7, 2.0 ** 8 / 8, rtol=1e-13)  # exact for degree 7
    p = Piecewise.hermite(t, rng.normal(size=(len(t), 2)), rng.normal(size=(len(t), 2)))
    tt = np.linspace(0, 2, 1001)
    np.testing.assert_allclose(representer(t, p(nodes))(tt), p(tt), atol=1e-10)
    g = np.sin(5 * nodes)[:, None] ** 9
    a = representer(t, g)
    tq, wq = gauss_legendre(t)
    for _ in range(3):
        q = Piecewise.hermite(t, rng.normal(size=(len(t), 1)), rng.normal(size=(len(t), 1)))
        assert wq @ (a(tq) * q(tq))[:, 0] == pytest.approx(w @ (g * q(nodes))[:, 0], rel=1e-12, abs=1e-14)
    m = smoothed_mean(t, g ** 2)
    assert m(tt).min() >= 0
    assert wq @ m(tq)[:, 0] == pytest.approx(w @ (g ** 2)[:, 0], rel=1e-12)


def test_constraint_sets_and_checks():
    dyn, traj = _moving_arm()
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    kinds = [c.kind for c in continuous_constraints(dyn, stand, 0.1)]
    assert kinds == ["tension", "stand", "joint"]
    assert [c.kind for c in continuous_constraints(dyn, None, None, joint_limits=False)] == []
    with pytest.raises(ValueError, match="min_tension"):
        ContinuousTensionLimit(dyn, -1.0)
    free = ContinuousDynamics(builders.string_arm())
    assert continuous_configuration_limits(free) is None
    # the worst violation at the nodes and between them, in the rows' units
    barrier = ContinuousBarrier(continuous_constraints(dyn, None, 50.0, joint_limits=False), dyn)
    T = continuous_string_tensions(dyn.model, traj.x[:, :dyn.nq], traj.lam)["string"]
    worst = barrier.worst(traj)["string tension >= 50"]
    assert worst == pytest.approx(50 - T.min(), rel=1e-3) and worst > 0
    assert barrier.worst_sampled(traj)["string tension >= 50"] >= worst - 1e-9
    assert barrier.value(traj) == np.inf and barrier.min_scaled(traj) < 0
