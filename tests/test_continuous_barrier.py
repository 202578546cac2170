"""The continuous optimizer with constraints (ContinuousProblem.solve with a barrier):
a linear system with an input box against bounded least squares on a fine grid, and the
default marionette run with its string pulling and within its stand."""

import warnings

import numpy as np
import pytest
from scipy.linalg import cholesky, expm
from scipy.optimize import lsq_linear

from vitraj.dynamics.continuous import ContinuousDynamics
from vitraj.model.model import ModelBuilder
from vitraj.optimize.continuous import ContinuousProblem, ContinuousTrackingCost
from vitraj.optimize.continuous_constraints import ContinuousLinearLimits
from vitraj.optimize.pronto import OptimizationWarning

# x'' = u - 4 x (unit mass on a spring), tracking xd = 0.8 (1 - cos 2.5 t) for 3 s from
# rest: it needs up to 4.7 N, the box allows 4 N
T, UMAX, QX, RU = 3.0, 4.0, 50.0, 0.1


def _xd(t):
    return 0.8 * (1 - np.cos(2.5 * t))


def _box_reference(M=300):
    """The constrained optimum on a fine grid, independently: the input piecewise linear
    on M intervals (its box is then a box on the node values), the state exact for it
    (matrix exponential of the first-order hold), the tracking integral by Simpson's rule
    and the input's by its exact mass matrix: bounded least squares
    (scipy.optimize.lsq_linear). Returns (t, u, cost)."""
    A, B = np.array([[0.0, 1.0], [-4.0, 0.0]]), np.array([0.0, 1.0])
    h = T / M

    def hold(dt):  # x(dt) = F x(0) + G0 u(0) + G1 u(dt) for an input linear in time
        Z = np.zeros((4, 4))
        Z[:2, :2], Z[:2, 2], Z[2, 3] = A * dt, B * dt, 1.0
        E = expm(Z)
        return E[:2, :2], E[:2, 2] - E[:2, 3], E[:2, 3]
    F, G0, G1 = hold(h)
    Fh, H0, H1 = hold(h / 2)
    N = M + 1
    Xn, Xm = np.zeros((N, 2, N)), np.zeros((M, 2, N))  # states at nodes and midpoints, linear in u
    for k in range(M):
        Xn[k + 1] = F @ Xn[k]
        Xn[k + 1][:, k] += G0
        Xn[k + 1][:, k + 1] += G1
        Xm[k] = Fh @ Xn[k]
        Xm[k][:, k] += H0 + 0.5 * H1  # the midpoint's input is the mean of the two nodes'
        Xm[k][:, k + 1] += 0.5 * H1
    tn = np.linspace(0, T, N)
    wn, wm = np.full(N, h / 3), np.full(M, 2 * h / 3)
    wn[[0, -1]] = h / 6
    mass = np.zeros((N, N))
    for k in range(M):
        mass[k:k + 2, k:k + 2] += h / 6 * np.array([[2.0, 1.0], [1.0, 2.0]])
    rows = np.vstack([np.sqrt(QX * wn)[:, None] * Xn[:, 0], np.sqrt(QX * wm)[:, None] * Xm[:, 0],
                      np.sqrt(RU) * cholesky(mass)])
    rhs = np.concatenate([np.sqrt(QX * wn) * _xd(tn), np.sqrt(QX * wm) * _xd(tn[:-1] + h / 2), np.zeros(N)])
    sol = lsq_linear(rows, rhs, bounds=(-UMAX, UMAX), lsq_solver="exact", tol=1e-14)
    assert sol.success
    return tn, sol.x, 0.5 * float(np.sum((rows @ sol.x - rhs) ** 2))


def test_input_box_matches_bounded_least_squares():
    b = ModelBuilder("oscillator", gravity=(0, 0, 0))
    b.add_frame("x", "world", "tx", config="x")
    b.add_body("m", "x", mass=1.0)
    b.add_config_spring("k", "x", 4.0)
    b.add_force_input("f", "x")
    dyn = ContinuousDynamics(b.build())
    t = np.linspace(0, T, 301)
    xd = np.column_stack([_xd(t), 2.0 * np.sin(2.5 * t)])
    cost = ContinuousTrackingCost(t, xd, np.zeros((len(t), 1)), np.diag([QX, 0.0]), [[RU]], P1=np.zeros((2, 2)),
                                  xd_dot=np.column_stack([xd[:, 1], 5.0 * np.cos(2.5 * t)]))
    box = ContinuousLinearLimits(np.zeros((1, 2)), np.ones((1, 1)), -UMAX, UMAX, UMAX, names=["f"], kind="input")
    prob = ContinuousProblem(dyn, cost, rtol=1e-10, atol=1e-12, lq_rtol=1e-9, constraints=[box])
    eta0 = prob.simulate(np.zeros(2), np.zeros(1))
    res = prob.solve(eta0, schedule="newton", max_iter=80, epsilon=(10.0, 1e-6), atol=1e-12, rtol=1e-12)
    assert res.converged and res.feasible, res.message
    assert res.stages[-1].epsilon == pytest.approx(1e-6) and res.stages[-1].delta == 0.0
    tn, u_ref, J_ref = _box_reference()
    assert np.mean(np.abs(u_ref) >= UMAX - 1e-9) > 0.3  # the box is active for a good part of the time
    tr = res.trajectory
    # the optimum of the 301-knot problem against the fine reference: the cost to the
    # discretization error (1.7e-6 of it on 301 knots, 1.2e-5 on 151), the input to a few
    # hundredths at the ends of the arcs (where it has a kink) and a thousandth rms
    assert prob.tracking_cost(tr) == pytest.approx(J_ref, rel=1e-5)
    du = tr.u_at(tn)[:, 0] - u_ref
    assert np.abs(du).max() < 0.01 * UMAX and np.sqrt(np.mean(du ** 2)) < 1e-3 * UMAX
    # feasible at the quadrature nodes, and between them to the discretization error
    assert np.abs(tr.u).max() <= UMAX
    assert res.worst_sampled["f <= 4"] < 2e-5 * UMAX


def _default_desired(model, duration=None):
    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.model.files import models_dir

    return desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                              load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01, duration=duration)


def test_default_continuous_run_keeps_the_string_pulling_within_the_stand():
    """The problem of `vitraj optimize --method continuous` (the bundled wave, the string
    pulling at >= the default floor, the bundled stand): converged, the string pulling at the knots
    and between them (64 instants per knot interval), the axes within 95 % of the stand's
    limits there too, and the limits active where the unconstrained optimum breaks them."""
    from vitraj.model.files import load_model, models_dir
    from vitraj.optimize.constraints import DEFAULT_MIN_TENSION
    from vitraj.optimize.continuous_constraints import Samples
    from vitraj.pipeline import run_tracking_continuous
    from vitraj.playback.stand import load_stand

    model = load_model(models_dir() / "marionette_arm.toml")
    stand = load_stand(model.stand_path())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizationWarning)
        run = run_tracking_continuous(model, _default_desired(model), stand=stand, min_tension=DEFAULT_MIN_TENSION)
    res, prob = run.result, run.problem
    assert res.converged and res.feasible, res.message
    assert res.stages[-1].epsilon == pytest.approx(prob.barrier_epsilon[1]) and res.stages[-1].delta == 0.0
    tr = res.trajectory
    t = tr.t
    fine = np.concatenate([(t[:-1, None] + np.diff(t)[:, None] * np.arange(64) / 64).ravel(), t[-1:]])
    for where, s in (("knots", Samples(prob.dyn, t, tr.x, tr.u)),
                     ("64 per interval", Samples(prob.dyn, fine, tr.x_pp(fine), tr.u_pp(fine)))):
        for c in prob.barrier.constraints:
            if c.kind == "tension":
                assert c.tensions(s).min() >= DEFAULT_MIN_TENSION - 1e-6, where
            else:
                assert c.values(s).min() >= -1e-9 * c.scale.min(), (where, c.kind)
    # the carriage reaches its (95 %) end of travel, where the unconstrained optimum goes to 3 m
    position = [i for i, n in enumerate(prob.barrier.constraints[1].names) if n == "string_x position <= 1.4425"][0]
    assert prob.barrier.constraints[1].values(Samples(prob.dyn, t, tr.x, tr.u))[:, position].min() < 1e-3


def test_cli_continuous_result_passes_the_stand_preflight(tmp_path):
    """`vitraj optimize --method continuous` with no constraint flags keeps to the model's
    stand and the 0.1 N floor (result.json says so), and the playback preflight accepts
    the result."""
    import json

    from vitraj.cli import main
    from vitraj.playback.preflight import prepare_sequence
    from vitraj.playback.result import load_result
    from vitraj.playback.stand import load_stand

    out = tmp_path / "c"
    assert main(["optimize", "--method", "continuous", "--duration", "2.5", "--out", str(out), "-q",
                 "--no-figures"]) == 0
    meta = json.loads((out / "result.json").read_text())
    cons = meta["constraints"]
    assert meta["method"] == "continuous" and cons["feasible"] and cons["min_tension_N"] == 0.5
    assert cons["worst_violation_between_nodes"] == {}
    assert meta["stand"].endswith("stand_marionette_arm.toml") and cons["stages"][-1]["epsilon"] == pytest.approx(0.01)
    assert meta["final_cost"] < meta["initial_cost"] and meta["accuracy"]["of"] == "tracking cost"
    assert np.load(out / "result.npz")["tension"][:, 0].min() >= 0.5 - 1e-6
    assert prepare_sequence(load_result(out), load_stand("models/stand_marionette_arm.toml")).x.shape == (251, 2)
