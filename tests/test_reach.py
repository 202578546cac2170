"""The strings' reach rows (vitraj.optimize.constraints.ReachLimit, docs/constraints.md
eq. 1.3) against closed-form geometry of the marionette arm and finite differences; and
the held start chosen among several desired poses (vitraj.pipeline.tracking_problem)."""

import numpy as np
import pytest

from vitraj import pipeline
from vitraj.animation import load_mapping, read_animation
from vitraj.animation.mapping import desired_trajectory
from vitraj.dynamics.discrete import DiscreteSystem, DiscreteTrajectory
from vitraj.dynamics.holding import hold_pose, string_geometry
from vitraj.dynamics.strings import string_tensions, world_points
from vitraj.dynamics.vi import MidpointVI
from vitraj.model.files import load_model, models_dir
from vitraj.optimize.constraints import chain_reach, full_stretch_intervals, reach_limits

ROOT = models_dir().parent
UPPER, FORE, BAR = 0.25, 0.2577, 2.0   # m: models/marionette_arm.toml's links and bar height


@pytest.fixture(scope="module")
def arm():
    model = load_model(models_dir() / "marionette_arm.toml")
    return model, DiscreteSystem(MidpointVI(model, 0.01))


def _eta(sysd, U):
    N = len(U)
    return DiscreteTrajectory(np.zeros((N + 1, sysd.nx)), U, np.zeros((N, sysd.nc)))


def test_chain_reach_of_the_arm_is_its_links(arm):
    model, _ = arm
    (s,) = string_geometry(model)
    A, R = chain_reach(model, s.hook)
    np.testing.assert_allclose(A, 0.0, atol=1e-15)          # the shoulder, at the world origin
    assert R == pytest.approx(UPPER + FORE, abs=1e-12)


def test_reach_rows_are_the_extreme_distances(arm):
    """c_hi = d + R - L and c_lo = L - d + R with d = |origin - shoulder| (closed form), and
    d +- R are the largest / smallest hand-origin distances over every arm pose (a grid)."""
    model, sysd = arm
    con = reach_limits(sysd)
    x = np.array([-1.5, 0.0, 0.4, 2.3])
    L = np.array([2.2, 2.4, 2.6, 3.0])
    U = np.column_stack([x, L])
    c = con.values(_eta(sysd, U))
    d = np.hypot(x, BAR)
    np.testing.assert_allclose(c[:, 0], d + UPPER + FORE - L, atol=1e-12)
    np.testing.assert_allclose(c[:, 1], L - d + UPPER + FORE, atol=1e-12)
    a, b = np.meshgrid(np.linspace(-np.pi, np.pi, 181), np.linspace(-np.pi, np.pi, 181))
    for xi in x:
        q = np.column_stack([a.ravel(), b.ravel(), np.full(a.size, xi), np.full(a.size, 2.5)])
        hand, origin = np.moveaxis(world_points(model, q, [model.constraints[0].a, model.constraints[0].b]), 1, 0)
        dist = np.linalg.norm(hand - origin, axis=1)
        ref = con.values(_eta(sysd, np.array([[xi, 0.0]])))[0]
        assert dist.max() == pytest.approx(ref[0], abs=2e-4)       # d + R - 0
        assert dist.min() == pytest.approx(-ref[1], abs=2e-4)      # -(0 - d + R)
    # a margin keeps each string that far short of full stretch; the inner row is unchanged
    kept = reach_limits(sysd, margin=0.01)
    c_m = kept.values(_eta(sysd, U))
    np.testing.assert_allclose(c_m[:, 0], d + UPPER + FORE - L - 0.01, atol=1e-12)
    np.testing.assert_allclose(c_m[:, 1], c[:, 1], atol=0)
    assert kept.bound[0] == 0.01 and kept.bound[1] == 0.0
    assert kept.names[0] == "string length <= reach - 0.01 m" and con.names[0] == "string length <= reach"
    with pytest.raises(ValueError, match="non-negative length"):
        reach_limits(sysd, margin=-0.01)


def test_full_stretch_intervals_are_the_steps_within_one_percent_of_the_reach(arm):
    """constraints.full_stretch: the runs of steps whose string is within 1 % of R of
    d + R (closed form: string lengths set that far short of full stretch at x = 0.4 m),
    with their times (step k's input is the configuration at t = (k + 1) dt) and slack."""
    _, sysd = arm
    R = UPPER + FORE
    d = np.hypot(0.4, BAR)
    slack = np.full(12, 0.2)
    slack[[2, 3, 4]] = [0.004, 0.0005, 0.003]   # within 5.08 mm: one run of three steps
    slack[7] = 0.00507                          # just inside (1 % of R is 5.077 mm)
    slack[9] = 0.0051                           # just outside
    U = np.column_stack([np.full(12, 0.4), d + R - slack])
    out = full_stretch_intervals(sysd, _eta(sysd, U))
    assert [(r["t_start"], r["t_end"]) for r in out] == [pytest.approx((0.02, 0.05)), pytest.approx((0.07, 0.08))]
    assert out[0]["string"] == "string" and out[0]["min_slack_m"] == pytest.approx(0.0005, abs=1e-12)
    assert out[1]["min_slack_m"] == pytest.approx(0.00507, abs=1e-12) and out[0]["reach_m"] == pytest.approx(R)
    assert full_stretch_intervals(sysd, _eta(sysd, U), fraction=0.001) == [
        {"string": "string", "t_start": pytest.approx(0.03), "t_end": pytest.approx(0.04),
         "min_slack_m": pytest.approx(0.0005, abs=1e-12), "reach_m": pytest.approx(R)}]


def test_reach_jacobians_and_curvature_match_finite_differences(arm):
    _, sysd = arm
    con = reach_limits(sysd)
    rng = np.random.default_rng(3)
    U = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(2.0, 3.0, 5)])
    eta = _eta(sysd, U)
    cX, cU = con.jacobians(eta, None)
    assert not cX.any()
    W = rng.normal(size=(len(U), con.m))
    H = con.curvature(eta, None, W)["HUU"]
    h = 1e-6
    for i in range(sysd.nU):
        e = np.zeros(sysd.nU)
        e[i] = h
        fd = (con.values(_eta(sysd, U + e)) - con.values(_eta(sysd, U - e))) / (2 * h)
        np.testing.assert_allclose(cU[:, :, i], fd, atol=1e-8)
        gp = np.einsum("km,kmj->kj", W, con.jacobians(_eta(sysd, U + e), None)[1])
        gm = np.einsum("km,kmj->kj", W, con.jacobians(_eta(sysd, U - e), None)[1])
        np.testing.assert_allclose(H[:, i, :], (gp - gm) / (2 * h), atol=1e-7)


SLIDER = """
[model]
name = "slider"
gravity = [0.0, -9.8, 0.0]
[[frame]]
name = "cart"
parent = "world"
type = "tx"
config = "x"
[[frame]]
name = "hook"
parent = "cart"
type = "ty"
value = -0.5
[[frame]]
name = "origin"
parent = "world"
type = "tx"
config = "string_x"
kinematic = true
[[frame]]
name = "len"
parent = "world"
type = "tz"
config = "string_length"
kinematic = true
[[body]]
name = "cart"
frame = "hook"
mass = 1.0
[[constraint]]
name = "string"
type = "distance"
a = "hook"
b = "origin"
length_config = "string_length"
"""


def test_no_reach_for_a_chain_with_a_dynamic_translation(tmp_path):
    """A hook moved by a dynamic translation has no reach bound: no rows."""
    path = tmp_path / "slider.toml"
    path.write_text(SLIDER)
    model = load_model(path)
    (s,) = string_geometry(model)
    assert chain_reach(model, s.hook) is None
    assert reach_limits(DiscreteSystem(MidpointVI(model, 0.01))) is None


def test_held_start_is_the_cheapest_candidate():
    """bent_back's first pose is not held; the start is the held pose (tensions >= twice
    the floor, at rest) among the candidates whose initial trajectory tracks best, here
    cheaper than holding the first pose itself (docs/constraints.md §4)."""
    model = load_model(models_dir() / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(ROOT / "experiments" / "waves" / "bent_back.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01)
    system, cost, eta0, _ = pipeline.tracking_problem(model, desired, 0.01, min_tension=0.1)
    first = hold_pose(model, desired.q[0], weights=desired.weights, margin=0.2)
    _, _, eta_first, _ = pipeline.tracking_problem(model, desired, 0.01, min_tension=0.1, q0=first.q)
    g0, g_first = cost.value(eta0.X, eta0.U), cost.value(eta_first.X, eta_first.U)
    assert g0 < 0.6 * g_first
    T = string_tensions(model, eta0.X[:, :model.nq], eta0.lam, 0.01)["string"][1:]
    assert T.min() >= 0.2 - 1e-6
    np.testing.assert_allclose(eta0.X[:, :2], np.broadcast_to(eta0.X[0, :2], (len(eta0.X), 2)), atol=1e-6)   # held at rest


def test_held_start_within_the_stand_comes_first():
    """With the bundled stand, the cheapest held start of bent_back (origin 2.6 m in
    front of the shoulder) is outside the carriage's travel and could never become
    feasible (the initial state is fixed); the start chosen is within every stand row
    and still held, at a higher initial cost."""
    from vitraj.optimize.barrier import Barrier
    from vitraj.optimize.constraints import stand_limits
    from vitraj.playback.stand import load_stand

    model = load_model(models_dir() / "marionette_arm.toml")
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    desired = desired_trajectory(read_animation(ROOT / "experiments" / "waves" / "bent_back.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01)
    system, cost, free, _ = pipeline.tracking_problem(model, desired, 0.01, min_tension=0.1)
    _, _, held, _ = pipeline.tracking_problem(model, desired, 0.01, min_tension=0.1, stand=stand)
    rows = Barrier([stand_limits(system, stand)], 0.01)
    assert rows.min_scaled(free) < 0 < rows.min_scaled(held)
    assert cost.value(held.X, held.U) > cost.value(free.X, free.U)
    T = string_tensions(model, held.X[:, :model.nq], held.lam, 0.01)["string"][1:]
    assert T.min() >= 0.2 - 1e-6


def test_no_held_start_far_along_the_motion_when_the_first_pose_has_none():
    """The bundled wave with a 2 N floor: no string pulling 4 N holds the desired first
    pose (nor the rest at the end), though mid-wave poses are held; the initial state
    stays at the desired first pose instead of jumping to one of those (measured when the
    inputs were held too: 217 against 3,811 after 100 iterations, docs/constraints.md §4;
    the inputs from there are now the quasi-static ones, which track better)."""
    model = load_model(models_dir() / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01)
    assert not hold_pose(model, desired.q[0], weights=desired.weights, margin=4.0).held
    assert hold_pose(model, desired.q[600], weights=desired.weights, margin=4.0).held
    _, _, eta0, _ = pipeline.tracking_problem(model, desired, 0.01, min_tension=2.0)
    np.testing.assert_allclose(eta0.X[0, :model.nq], pipeline.consistent_pose(model, desired.q[0]), atol=1e-12)
