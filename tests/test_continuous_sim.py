"""The continuous simulation in the dynamics layer (vitraj.dynamics.continuous_sim): the
layering (dynamics imports neither optimize nor control), the import paths of earlier
releases, the closed-form motion of a double integrator, and the errors a failed
integration raises in the dynamics layer and inside the optimizer."""

import json
import subprocess
import sys

import numpy as np
import pytest

from vitraj.dynamics.continuous import ContinuousDynamics
from vitraj.dynamics.continuous_sim import SimulationError, initial_trajectory, simulate
from vitraj.dynamics.vi import ConvergenceError
from vitraj.model.model import ModelBuilder
from vitraj.optimize.continuous import ContinuousProblem, ContinuousTrackingCost, ProjectionError
from vitraj.optimize.pronto import ProjectionFailure


def _run(code: str) -> dict:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_dynamics_imports_neither_optimize_nor_control():
    """Every module of vitraj.dynamics, imported in a fresh interpreter, leaves no module
    of vitraj.optimize or vitraj.control loaded (data flow: dynamics -> control ->
    optimize, never back)."""
    out = _run(
        "import importlib, json, pkgutil, sys\n"
        "import vitraj.dynamics as d\n"
        "names = sorted(m.name for m in pkgutil.iter_modules(d.__path__))\n"
        "for n in names:\n"
        "    importlib.import_module('vitraj.dynamics.' + n)\n"
        "bad = sorted(m for m in sys.modules if m.startswith(('vitraj.optimize', 'vitraj.control')))\n"
        "print(json.dumps({'modules': names, 'bad': bad}))\n")
    assert {"continuous_sim", "continuous_ode", "piecewise", "continuous", "vi"} <= set(out["modules"])
    assert out["bad"] == []


def test_old_import_paths_give_the_same_objects():
    """vitraj.optimize.continuous re-exports the simulation; vitraj.optimize.piecewise and
    vitraj.optimize.continuous_ode still import (with a DeprecationWarning naming the new
    path) and give the moved objects themselves."""
    out = _run(
        "import json, warnings\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import vitraj.optimize.continuous as oc\n"
        "    n_before = len(w)\n"
        "    import vitraj.optimize.piecewise as op\n"
        "    import vitraj.optimize.continuous_ode as oo\n"
        "    from vitraj.optimize import continuous_ode as oo2\n"
        "import vitraj.dynamics.continuous_sim as cs, vitraj.dynamics.piecewise as dp\n"
        "import vitraj.dynamics.continuous_ode as do\n"
        "same = {n: getattr(oc, n) is getattr(cs, n) for n in\n"
        "        ['ContinuousTrajectory', 'SimulationError', 'simulate', 'desired_states', 'initial_trajectory']}\n"
        "same['Piecewise'] = oc.Piecewise is dp.Piecewise and op.Piecewise is dp.Piecewise\n"
        "same['gauss_legendre'] = op.gauss_legendre is dp.gauss_legendre\n"
        "same['continuous_ode'] = oo is do and oo2 is do\n"
        "msgs = [str(x.message) for x in w if issubclass(x.category, DeprecationWarning)]\n"
        "print(json.dumps({'same': same, 'n_before': n_before, 'msgs': msgs,\n"
        "                  'all': sorted(set(oc.__all__) - set(dir(oc)))}))\n")
    assert all(out["same"].values()), out["same"]
    assert out["n_before"] == 0  # the optimizer itself uses the new paths
    assert any("vitraj.dynamics.piecewise" in m for m in out["msgs"])
    assert any("vitraj.dynamics.continuous_ode" in m for m in out["msgs"])
    assert out["all"] == []  # every name in __all__ is defined


def _double_integrator():
    b = ModelBuilder("double_integrator", gravity=(0, 0, 0))
    b.add_frame("x", "world", "tx", config="x")
    b.add_body("m", "x", 2.0)
    b.add_force_input("f", "x")
    return ContinuousDynamics(b.build())


@pytest.mark.parametrize("method", [None, "DOP853"])
def test_simulation_of_a_double_integrator_is_the_closed_form(method):
    """Mass 2 kg, constant force 3 N: x(t) = x0 + v0 t + 3/4 t^2, exactly a cubic in t (the
    Hermite representation reproduces it between the knots too)."""
    dyn = _double_integrator()
    t = np.linspace(0.0, 2.0, 11)
    traj = simulate(dyn, [0.5, -1.0], t, np.array([3.0]), method=method)
    x = lambda s: np.column_stack([0.5 - s + 0.75 * s ** 2, -1.0 + 1.5 * s])  # noqa: E731
    np.testing.assert_allclose(traj.x, x(t), atol=1e-9)
    np.testing.assert_allclose(traj.xdot, np.column_stack([-1.0 + 1.5 * t, np.full_like(t, 1.5)]), atol=1e-9)
    mid = 0.5 * (t[:-1] + t[1:])
    np.testing.assert_allclose(traj.x_at(mid), x(mid), atol=1e-9)
    assert traj.info["nfev"] > 0
    if method is not None:  # an explicit method is scipy's
        assert not traj.info["integration"]["compiled"]
    # the seed paper's start: at rest, no force, stays where it is
    rest = initial_trajectory(dyn, [0.25], t)
    np.testing.assert_allclose(rest.x, np.tile([0.25, 0.0], (len(t), 1)), atol=1e-12)


def test_a_failed_simulation_raises_simulation_error_and_projection_error_in_the_optimizer():
    """An integration that runs out of evaluations: the dynamics layer raises
    SimulationError (a ConvergenceError, with the time reached); the optimizer's own
    simulation raises ProjectionError, which is also a ProjectionFailure (the line search
    rejects it) and a SimulationError (so `except SimulationError` catches both)."""
    assert issubclass(ProjectionError, SimulationError) and issubclass(ProjectionError, ProjectionFailure)
    assert issubclass(SimulationError, ConvergenceError) and not issubclass(SimulationError, ProjectionFailure)
    dyn = _double_integrator()
    t = np.linspace(0.0, 2.0, 11)
    for u in (np.array([3.0]), lambda s: np.array([3.0 * np.sin(s)])):  # compiled and scipy paths
        with pytest.raises(SimulationError) as info:
            simulate(dyn, [0.0, 0.0], t, u, max_nfev=5)
        assert type(info.value) is SimulationError
        assert 0.0 <= info.value.t < 2.0
        assert info.value.reason == "too many evaluations"
        assert str(info.value).startswith("continuous simulation failed at t = ")
    cost = ContinuousTrackingCost(t, np.zeros((len(t), 2)), np.zeros((len(t), 1)), np.eye(2), np.eye(1))
    prob = ContinuousProblem(dyn, cost)
    with pytest.raises(ProjectionError) as info:
        prob.simulate(np.zeros(2), np.array([3.0]), max_nfev=5)
    assert info.value.reason == "too many evaluations" and 0.0 <= info.value.t < 2.0
    assert str(info.value).startswith("continuous projection failed at t = ")
