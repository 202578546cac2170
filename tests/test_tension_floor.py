"""The string-tension floor: tensions as vitraj.dynamics.strings computes them, exact
derivatives through the VI step (finite differences), and an optimum that meets it."""

import numpy as np
import pytest

from tests import builders
from vitraj.dynamics.discrete import DiscreteSystem
from vitraj.dynamics.strings import string_tensions
from vitraj.dynamics.vi import MidpointVI, project_configuration
from vitraj.optimize.cost import TrackingCost
from vitraj.optimize.discrete import DiscreteProblem, initial_trajectory
from vitraj.optimize.tension import TensionFloor


def _arm(N=60, dt=0.01):
    arm = builders.string_arm()
    vi = MidpointVI(arm, dt, tol=1e-13)
    sysd = DiscreteSystem(vi)
    q0 = project_configuration(arm, [0.9, 0.6, 0.1, 2.0])
    t = np.arange(1, N + 1) * dt
    rho = np.column_stack([0.1 + 0.3 * np.sin(4 * t), 2.0 - 0.1 * np.sin(6 * t)])
    eta = sysd.from_trajectory(vi.simulate(q0, N, rho=rho))
    return arm, sysd, eta, q0


def test_tensions_are_those_of_the_strings_module():
    arm, sysd, eta, q0 = _arm()
    floor = TensionFloor(sysd, min_tension=1.0)
    T = floor.tensions(eta)
    ref = string_tensions(arm, eta.X[:, :sysd.nq], eta.lam, sysd.dt)["string"]
    np.testing.assert_allclose(T[:, 0], ref, rtol=1e-9, atol=1e-9)
    assert floor.names == ("string",)
    with pytest.raises(ValueError, match="no distance constraint named"):
        TensionFloor(sysd, strings=["rope"])
    with pytest.raises(ValueError, match="no strings"):
        TensionFloor(DiscreteSystem(MidpointVI(builders.pendulum(), 0.01)))


def test_penalty_gradient_matches_finite_differences_of_the_step():
    """d(penalty)/d(X_k, U_k): perturb one stage's state or input, solve that VI step
    again, and difference the penalty of its tension."""
    arm, sysd, eta, q0 = _arm(N=40)
    floor = TensionFloor(sysd, min_tension=float(np.median(TensionFloor(sysd).tensions(eta)[1:, 0])),
                         weight=3.0)
    lin = sysd.linearize_full(eta)
    gX, gU = floor.gradients(eta, lin)
    active = np.nonzero(floor._shortfall(eta)[:, 0] > 0)[0]
    assert len(active) > 5
    vi, nq, nd = sysd.vi, sysd.nq, sysd.nd

    def stage_penalty(k, X, U):
        q1, p1 = X[:nq], X[nq:nq + nd]
        q2, p2, lam = vi.step(q1, p1, rho1=U[sysd.nu:], q2_guess=eta.X[k + 1, :nq], lam_guess=eta.lam[k])
        T = 2.0 * X[sysd.K[1]] * lam[0] / sysd.dt
        return 0.5 * floor.weight * max(floor.min_tension - T, 0.0) ** 2

    eps = 1e-6
    for k in active[::3]:
        for i in list(range(nq + nd)):
            Xp, Xm = eta.X[k].copy(), eta.X[k].copy()
            Xp[i] += eps
            Xm[i] -= eps
            fd = (stage_penalty(k, Xp, eta.U[k]) - stage_penalty(k, Xm, eta.U[k])) / (2 * eps)
            assert fd == pytest.approx(gX[k, i], rel=1e-5, abs=1e-7), (k, i)
        for j in range(sysd.nU):
            Up, Um = eta.U[k].copy(), eta.U[k].copy()
            Up[j] += eps
            Um[j] -= eps
            fd = (stage_penalty(k, eta.X[k], Up) - stage_penalty(k, eta.X[k], Um)) / (2 * eps)
            assert fd == pytest.approx(gU[k, j], rel=1e-5, abs=1e-7), (k, j)
    # velocity columns of X do not enter the step
    np.testing.assert_array_equal(gX[:, nq + nd:], 0.0)
    HX, HXU, HU = floor.hessians(eta, lin)
    k = active[0]
    TX, TU = floor._jacobians(eta, lin)
    np.testing.assert_allclose(HU[k], floor.weight * np.outer(TU[k, 0], TU[k, 0]))


@pytest.mark.parametrize("method", ["steepest", "quasi-newton"])
def test_descent_derivative_with_the_floor_matches_finite_differences(method):
    arm, sysd, ref, q0 = _arm(N=60)
    cost = TrackingCost(ref.X, ref.U, Q=np.diag([100, 100, 0.01, 0.01, 0, 0, 0.01, 0.01]), R=[0.01, 0.01])
    eta = initial_trajectory(sysd, q0, 60)
    floor = TensionFloor(sysd, min_tension=float(TensionFloor(sysd).tensions(eta)[1:, 0].max()) + 0.5)
    prob = DiscreteProblem(sysd, cost, tension_floor=floor)
    assert floor.value(eta) > 0
    lin = prob.linearize(eta)
    K = prob.projection_gains(eta, lin)
    zeta, dgz = prob.descent(eta, lin, K, method)
    # a step of 1e-6 in the largest component: the set of steps below the floor (a kink
    # of the penalty) must not change within the difference
    eps = 1e-6 / max(np.abs(zeta[0]).max(), np.abs(zeta[1]).max())
    gp = prob.cost(prob.project(prob.step(eta, zeta, eps), K))
    gm = prob.cost(prob.project(prob.step(eta, zeta, -eps), K))
    assert (gp - gm) / (2 * eps) == pytest.approx(dgz, rel=1e-6)
    assert dgz < 0


def test_waving_arm_within_the_stand_keeps_its_string_pulling_with_a_floor():
    """Within the stand's limits the optimum makes the string push for about 0.1 s; a
    0.5 N floor removes that at no visible cost in tracking."""
    import warnings

    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.dynamics.strings import tension_summary
    from vitraj.pipeline import models_dir, run_tracking
    from vitraj.playback.preflight import check_limits
    from vitraj.playback.stand import load_stand

    model = builders.string_arm()
    desired = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01)
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for floor in (None, 0.5):
            r = run_tracking(model, desired, 0.01, stand=stand, min_tension=floor).result
            q = r.trajectory.X[:, :model.nq]
            out[floor] = (r, tension_summary(string_tensions(model, q, r.trajectory.lam, 0.01), 0.01)["string"],
                          check_limits(q[:, 2:], 0.01, stand))
    free, floored = out[None], out[0.5]
    assert free[1]["pushing_s"] > 0.05 and free[1]["min_tension_N"] < -1.0
    assert floored[0].converged and floored[1]["pushing_s"] == 0.0 and floored[1]["min_tension_N"] > 0.3
    assert free[2] == [] and floored[2] == []
    assert floored[0].cost == pytest.approx(free[0].cost, rel=0.01)
