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


def _run(gesture, max_iter=150, **kw):
    model, desired, stand, _ = gesture
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_tracking(model, desired, 0.01, stand=stand, max_iter=max_iter, **kw)


@pytest.fixture(scope="module")
def homotopy_run(gesture_11):
    return _run(gesture_11)


def test_a_run_that_does_not_converge_within_the_stand_reaches_ipopts_optimum_through_the_homotopy(gesture_11,
                                                                                                    homotopy_run):
    ipopt_cost = gesture_11[3]
    run = homotopy_run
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


def test_without_the_homotopy_the_direct_run_is_the_result(gesture_11, homotopy_run):
    """stand_homotopy=False returns the direct run, the same run the homotopy recorded
    (so the homotopy does not change the run before it)."""
    run = _run(gesture_11, stand_homotopy=False)
    direct = homotopy_run.start["homotopy"]["direct"]
    assert "homotopy" not in run.start and not run.result.converged and not run.result.reached_max_iter
    assert run.result.iterations == direct["iterations"] and run.result.message == direct["message"]
    assert run.problem.tracking_cost(run.result.trajectory) == pytest.approx(direct["tracking_cost"], rel=1e-12)


def test_a_run_stopped_by_the_iteration_limit_takes_no_homotopy(gesture_11):
    """--max-iter keeps its meaning: a run that reaches it is not followed by more runs."""
    run = _run(gesture_11, max_iter=5)
    assert run.result.reached_max_iter and run.result.iterations == 5 and "homotopy" not in run.start


def test_a_failing_second_attempt_keeps_the_direct_run(gesture_11):
    """An error inside the homotopy's extra runs does not lose the direct result: it is
    kept and the error recorded."""
    from vitraj.pipeline import stand_free_homotopy, tracking_constraints, tracking_optimizer, tracking_problem

    model, desired, stand, _ = gesture_11
    system, cost, eta0, _ = tracking_problem(model, desired, 0.01, stand=stand)
    problem = tracking_optimizer(system, cost, tracking_constraints(system, stand))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = problem.solve(eta0, schedule="newton", max_iter=2)
        start = {}
        kept_problem, kept = stand_free_homotopy(system, cost, eta0, problem, direct, stand, 0.5, True, start,
                                                 schedule="no such method", max_iter=2)
    assert kept is direct and kept_problem is problem
    h = start["homotopy"]
    assert h["kept"] == "direct" and h["error"].startswith("ValueError: unknown descent method")
    assert h["iterations_total"] == 2 and "within_stand" not in h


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
    barriers = []

    def watch(record, prob, eta):
        barriers.append(prob.barrier)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = problem.solve(eta0, **options)
        start = {}
        kept_problem, kept = stand_free_homotopy(system, cost, eta0, problem, direct, stand, None, False, start,
                                                 observers=[watch], **options)
    h = start["homotopy"]
    assert h["without_stand"]["iterations"] == 3 and h["within_stand"]["iterations"] == 3
    # the first three iterations were the stand-free run's, without a barrier; then the stand's
    assert barriers[:3] == [None] * 3 and all(b is not None for b in barriers[3:]) and len(barriers) == 6
    assert h["iterations_total"] == 9
    assert kept_problem.barrier is not None and [c.kind for c in kept_problem.barrier.constraints] == ["stand"]
    if h["kept"] == "direct":
        assert kept is direct and kept_problem is problem
    else:
        assert h["kept"] == "within_stand" and kept is not direct and h["within_stand"]["feasible"]
    assert kept.total_time == pytest.approx(sum(h[k]["time_s"] for k in ("direct", "without_stand", "within_stand")))
