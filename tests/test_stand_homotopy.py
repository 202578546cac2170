"""The homotopy through the stand-free problem (vitraj.pipeline.run_tracking,
``stand_homotopy``; docs/constraints.md §5): a run within the stand that does not
converge tries again from the stand-free optimum and keeps the better feasible result.
The reference is IPOPT's optimum of the same discrete problem from the same start,
recorded by experiments/ipopt_hard_waves.py."""

import json
import sys
import warnings

import pytest

from vitraj.animation import load_mapping, read_animation
from vitraj.animation.mapping import desired_trajectory
from vitraj.model.files import load_model, models_dir
from vitraj.optimize.constraints import TensionLimit
from vitraj.pipeline import run_tracking
from vitraj.playback.stand import load_stand

ROOT = models_dir().parent


@pytest.fixture(scope="module")
def gesture_11(tmp_path_factory):
    """Random gesture 11 of experiments/bench_random_waves.py (3.5 s) within the bundled
    stand, and IPOPT's tracking cost for it."""
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import bench_random_waves
    finally:
        sys.path.remove(str(ROOT / "experiments"))
    path = tmp_path_factory.mktemp("gesture") / "random_11.anim.toml"
    path.write_text(bench_random_waves.animation_text(11))
    model = load_model(models_dir() / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(path), load_mapping(models_dir() / "waving_arm.map.toml"), model,
                                 0.01)
    ipopt = json.loads((ROOT / "experiments" / "results" / "ipopt_hard_waves.json").read_text())
    (ref,) = [c for c in ipopt["cases"] if c["case"] == "random_11"]
    assert ref["ipopt_status"] == "Solve_Succeeded"
    return model, desired, load_stand(models_dir() / "stand_marionette_arm.toml"), ref["ipopt_cost"]


def _run(gesture, **kw):
    model, desired, stand, _ = gesture
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_tracking(model, desired, 0.01, stand=stand, max_iter=150, **kw)


def test_a_run_that_does_not_converge_within_the_stand_reaches_ipopts_optimum_through_the_homotopy(gesture_11):
    ipopt_cost = gesture_11[3]
    run = _run(gesture_11)
    h = run.start["homotopy"]
    # the direct run stops far from the optimum (a failed line search at 3.1 times its cost)
    assert not h["direct"]["converged"] and h["direct"]["feasible"]
    assert h["direct"]["tracking_cost"] > 3 * ipopt_cost
    assert h["without_stand"]["converged"] and h["without_stand"]["tracking_cost"] < ipopt_cost
    # from the stand-free optimum the run within the stand converges to IPOPT's optimum
    assert h["kept"] == "within_stand" and run.result.converged and run.result.feasible
    cost = run.problem.tracking_cost(run.result.trajectory)
    assert cost == pytest.approx(h["within_stand"]["tracking_cost"], rel=1e-12)
    assert cost == pytest.approx(ipopt_cost, rel=5e-4)
    assert run.result.iterations == h["within_stand"]["iterations"]
    assert run.result.total_time == pytest.approx(sum(h[k]["time_s"] for k in ("direct", "without_stand",
                                                                               "within_stand")))
    # the kept result keeps every constraint: the strings pull, the problem's rows hold
    assert TensionLimit(run.system).tensions(run.result.trajectory).min() >= 0.5 - 1e-6
    assert run.problem.barrier.min_scaled(run.result.trajectory) > 0
    assert len(run.problem.barrier.constraints) == 2  # the tension and the stand's rows


def test_without_the_homotopy_the_direct_run_is_the_result(gesture_11):
    run = _run(gesture_11, stand_homotopy=False)
    assert "homotopy" not in run.start and not run.result.converged
    assert run.problem.tracking_cost(run.result.trajectory) > 3 * gesture_11[3]


def test_the_homotopy_without_other_constraints_runs_the_free_problem_unconstrained(tmp_path):
    """With the stand the only constraint (no floor, no joint limits) the stand-free run
    has no barrier, and the barrier's options given to the run do not reach it."""
    from vitraj.pipeline import stand_free_homotopy, tracking_constraints, tracking_optimizer, tracking_problem

    model = load_model(models_dir() / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01, duration=1.0)
    stand = load_stand(models_dir() / "stand_marionette_arm.toml")
    system, cost, eta0, _ = tracking_problem(model, desired, 0.01, min_tension=None, stand=stand)
    rows = tracking_constraints(system, stand, None, joint_limits=False)
    assert [c.kind for c in rows] == ["stand"]
    problem = tracking_optimizer(system, cost, rows)
    options = {"schedule": "newton", "max_iter": 3, "epsilon": (100.0, 0.01)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = problem.solve(eta0, **options)
        start = {}
        kept_problem, kept = stand_free_homotopy(system, cost, eta0, problem, direct, stand, None, False, start,
                                                 **options)
    h = start["homotopy"]
    assert h["without_stand"]["iterations"] == 3 and h["within_stand"]["iterations"] == 3
    assert kept_problem.barrier is not None and [c.kind for c in kept_problem.barrier.constraints] == ["stand"]
    if h["kept"] == "direct":
        assert kept is direct and kept_problem is problem
    else:
        assert h["kept"] == "within_stand" and kept is not direct and h["within_stand"]["feasible"]
    assert kept.total_time == pytest.approx(sum(h[k]["time_s"] for k in ("direct", "without_stand", "within_stand")))
