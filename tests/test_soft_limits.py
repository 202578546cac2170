"""Soft limits on the stage variables: derivatives against finite differences, the
stand's limit rows against the playback preflight's own finite differences, and an
optimized waving arm that the preflight accepts."""

import warnings

import numpy as np
import pytest

from tests import builders
from vitraj.animation import load_mapping, read_animation
from vitraj.animation.mapping import desired_trajectory
from vitraj.dynamics.discrete import DiscreteSystem
from vitraj.dynamics.vi import MidpointVI
from vitraj.optimize.cost import SoftLimits, TrackingCost
from vitraj.pipeline import models_dir, run_tracking, stand_limits
from vitraj.playback.preflight import PreflightError, check_limits
from vitraj.playback.stand import load_stand

RNG = np.random.default_rng(7)


def _limits(nx=5, nU=3, m=4):
    return SoftLimits(RNG.normal(size=(m, nx)), RNG.normal(size=(m, nU)),
                      lower=[-0.5, -np.inf, -1.0, -0.2], upper=[0.5, 0.3, np.inf, 0.2],
                      weight=[2.0, 5.0, 1.0, 10.0], names=["a", "b", "c", "d"])


def test_penalty_is_its_definition_and_zero_inside():
    L = _limits()
    X, U = RNG.normal(size=(20, 5)), RNG.normal(size=(20, 3))
    r = X @ L.CX.T + U @ L.CU.T
    above, below = np.maximum(r - L.upper, 0), np.maximum(L.lower - r, 0)
    assert np.isclose(L.value(X, U), 0.5 * np.sum(L.weight * (above ** 2 + below ** 2)))
    assert (above > 0).any() and (below > 0).any()
    inside = SoftLimits(L.CX, L.CU, lower=-1e9, upper=1e9, weight=1.0)
    assert inside.value(X, U) == 0.0 and np.all(inside.gradients(X, U)[0] == 0)
    assert L.worst(X, U)["d"] == pytest.approx(max(above[:, 3].max(), below[:, 3].max()))


def test_gradients_and_hessians_match_finite_differences():
    L = _limits()
    X, U = RNG.normal(size=(6, 5)), RNG.normal(size=(6, 3))
    gX, gU = L.gradients(X, U)
    HX, HXU, HU = L.hessians(X, U)
    eps = 1e-6
    for k in range(6):
        for i in range(5):
            Xp, Xm = X.copy(), X.copy()
            Xp[k, i] += eps
            Xm[k, i] -= eps
            assert np.isclose((L.value(Xp, U) - L.value(Xm, U)) / (2 * eps), gX[k, i], rtol=1e-6, atol=1e-9)
            dgX = (L.gradients(Xp, U)[0][k] - L.gradients(Xm, U)[0][k]) / (2 * eps)
            dgU = (L.gradients(Xp, U)[1][k] - L.gradients(Xm, U)[1][k]) / (2 * eps)
            np.testing.assert_allclose(dgX, HX[k, :, i], atol=1e-6)
            np.testing.assert_allclose(dgU, HXU[k, i, :], atol=1e-6)
        for j in range(3):
            Up, Um = U.copy(), U.copy()
            Up[k, j] += eps
            Um[k, j] -= eps
            assert np.isclose((L.value(X, Up) - L.value(X, Um)) / (2 * eps), gU[k, j], rtol=1e-6, atol=1e-9)
            dgU = (L.gradients(X, Up)[1][k] - L.gradients(X, Um)[1][k]) / (2 * eps)
            np.testing.assert_allclose(dgU, HU[k, :, j], atol=1e-6)


def test_tracking_cost_adds_the_limits_to_value_gradient_and_hessian():
    N, nx, nU = 8, 5, 3
    L = _limits()
    Xd, Ud = np.zeros((N + 1, nx)), np.zeros((N, nU))
    base = TrackingCost(Xd, Ud, Q=np.ones(nx), R=np.ones(nU))
    lim = TrackingCost(Xd, Ud, Q=np.ones(nx), R=np.ones(nU), limits=L)
    X, U = RNG.normal(size=(N + 1, nx)), RNG.normal(size=(N, nU))
    assert np.isclose(lim.value(X, U) - base.value(X, U), L.value(X[:-1], U))
    a0, b0, r0 = base.gradients(X, U)
    a1, b1, r1 = lim.gradients(X, U)
    gX, gU = L.gradients(X[:-1], U)
    np.testing.assert_allclose(a1 - a0, gX)
    np.testing.assert_allclose(b1 - b0, gU)
    np.testing.assert_array_equal(r1, r0)
    Q, S, R, P1 = lim.hessians(X, U)
    HX, HXU, HU = L.hessians(X[:-1], U)
    np.testing.assert_allclose(Q - base.Q, HX)
    np.testing.assert_allclose(S, HXU)
    np.testing.assert_allclose(R - base.R, HU)
    with pytest.raises(ValueError, match="limits rows must act on X"):
        TrackingCost(Xd, Ud, Q=np.ones(nx), R=np.ones(nU), limits=_limits(nx=4))


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="lower bound must be <= its upper"):
        SoftLimits(np.ones((1, 2)), np.ones((1, 1)), lower=1.0, upper=0.0, weight=1.0)
    with pytest.raises(ValueError, match="positive and finite"):
        SoftLimits(np.ones((1, 2)), np.ones((1, 1)), lower=0.0, upper=1.0, weight=0.0)
    with pytest.raises(ValueError, match="same number of rows"):
        SoftLimits(np.ones((2, 2)), np.ones((1, 1)), lower=0.0, upper=1.0, weight=1.0)


def test_stand_rows_are_the_preflight_finite_differences():
    """Position, velocity and acceleration rows of stand_limits equal what the playback
    preflight computes from the same string sequence, so a trajectory inside the soft
    limits passes the preflight."""
    model = builders.string_arm()
    sysd = DiscreteSystem(MidpointVI(model, 0.01))
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    L = stand_limits(sysd, stand, margin=1.0)
    N = 50
    qK = np.cumsum(RNG.normal(scale=0.01, size=(N + 1, 2)), axis=0) + [0.5, 2.5]
    X = np.zeros((N + 1, sysd.nx))
    X[:, sysd.K] = qK
    X[1:, sysd.nq + sysd.nd:] = np.diff(qK, axis=0) / 0.01   # v_k = (q_k - q_{k-1}) / dt
    U = qK[1:].copy()                                           # rho_k = q_{k+1}^K
    rows = L.rows(X[:-1], U)
    pos = rows[:, [L.names.index(f"{c} position") for c in ("string_x", "string_length")]]
    vel = rows[:, [L.names.index(f"{c} velocity") for c in ("string_x", "string_length")]]
    acc = rows[:, [L.names.index(f"{c} acceleration") for c in ("string_x", "string_length")]]
    np.testing.assert_allclose(pos, qK[1:])
    np.testing.assert_allclose(vel, np.diff(qK, axis=0) / 0.01)
    np.testing.assert_allclose(acc[1:], np.diff(qK, 2, axis=0) / 0.01 ** 2, rtol=1e-9, atol=1e-6)
    # margin 1: the soft bounds are the stand's own
    i = L.names.index("string_x position")
    np.testing.assert_allclose([L.lower[i], L.upper[i]], [-0.8, 1.5], rtol=1e-15)
    with pytest.raises(ValueError, match="not a kinematic configuration"):
        stand_limits(DiscreteSystem(MidpointVI(builders.pendulum(), 0.01)), stand)


def test_waving_arm_within_the_stand_passes_its_preflight():
    model = builders.string_arm()
    desired = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01, duration=2.5)
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        free = run_tracking(model, desired, 0.01).result
        held = run_tracking(model, desired, 0.01, stand=stand).result
    cols = [model.config_index(a.drives) for a in stand.axes]
    # unconstrained, the raise sends the string origin beyond the carriage's end (1.5 m)
    assert free.trajectory.X[:, cols[0]].max() > 1.55
    assert check_limits(free.trajectory.X[:, cols], 0.01, stand)
    assert held.converged
    assert check_limits(held.trajectory.X[:, cols], 0.01, stand) == []
    assert held.cost > free.cost       # the limits cost some tracking
