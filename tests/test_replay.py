"""Replay on a finer step (vitraj.dynamics.replay) against the exact motion, and the
named errors for poses where the constraints cannot act (vitraj.dynamics.vi)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tests import builders
from vitraj.dynamics.discrete import DiscreteSystem, SingularStepError
from vitraj.dynamics.replay import replay_finer
from vitraj.dynamics.vi import MidpointVI, singular_constraints


def _pendulum_error(dt, T=4.0, theta0=1.0):
    """The undamped pendulum released at ``theta0``: its discrete system and trajectory."""
    model = builders.pendulum()
    sysd = DiscreteSystem(MidpointVI(model, dt, tol=1e-13))
    N = int(round(T / dt))
    X0 = np.array([theta0, sysd.vi.initial_momentum([theta0], [0.0])[0]])
    return sysd, sysd.simulate(X0, np.zeros((N, sysd.nU)))


@pytest.mark.parametrize("dt", [0.05, 0.02])
def test_replay_estimates_the_true_discretization_error(dt):
    """Pendulum released at 1 rad (no damping): the replay's difference equals the
    coarse trajectory's distance from the exact motion (solve_ivp) to within 15 %."""
    sysd, traj = _pendulum_error(dt)
    # the VI starts from the discrete momentum of rest; the exact motion from the same
    # continuous momentum (p0), which is what the replay assumes
    p0 = traj.X[0, 1]
    T = dt * traj.N
    exact = solve_ivp(lambda t, y: [y[1] / 1.0, -9.8 * np.sin(y[0])], (0, T), [1.0, p0],
                      t_eval=np.arange(traj.N + 1) * dt, rtol=1e-12, atol=1e-12).y[0]
    true_error = np.abs(traj.X[:, 0] - exact).max()
    check = replay_finer(sysd, traj, factor=10)
    assert not check.failed
    assert check.dt == dt and check.replay_dt == pytest.approx(dt / 10)
    assert check.worst == pytest.approx(true_error, rel=0.15)
    assert check.max_error["theta"] == check.worst and check.rms_error["theta"] < check.worst


def test_start_growth_of_the_upright_pendulum_is_cosh():
    """The pendulum balanced upright (an unstable equilibrium, theta = pi at rest): a
    small change of the start grows as cosh(w t), w = sqrt(g / l), so over 1 s the
    growth is cosh(sqrt(9.8)) = 11.5 (linearized motion, exact to O(dt^2) and
    O(1e-6)); hanging at rest and released at 1 rad it stays of order 1."""
    sysd, traj = _pendulum_error(0.01, T=1.0, theta0=np.pi)
    check = replay_finer(sysd, traj, factor=4)
    assert check.start_growth == pytest.approx(np.cosh(np.sqrt(9.8)), rel=1e-2)
    hanging = replay_finer(*_pendulum_error(0.01, T=4.0, theta0=1.0), factor=4)
    assert 0.5 < hanging.start_growth < 3.0


def test_replay_error_is_second_order():
    errors = [replay_finer(*_pendulum_error(dt)).worst for dt in (0.04, 0.02)]
    assert 3.5 < errors[0] / errors[1] < 4.5


def test_replay_of_the_string_arm_reports_tension():
    model = builders.string_arm()
    vi = MidpointVI(model, 0.01)
    q0 = np.array([0.9, 0.6, 0.1, 0.0])
    from vitraj.pipeline import consistent_pose

    q0 = consistent_pose(model, q0)
    sysd = DiscreteSystem(vi)
    rho = q0[2:] + np.linspace(0, 0.2, 100)[:, None] * np.array([1.0, 0.0])
    traj = sysd.from_trajectory(vi.simulate(q0, 100, rho=rho))
    check = replay_finer(sysd, traj, factor=5)
    assert set(check.max_error) == {"shoulder", "elbow"} and set(check.min_tension) == {"string"}
    assert 0 < check.worst < 0.05


def test_singular_constraints_of_the_hanging_arm():
    """Hanging straight below the string's origin, the string's gradient on the joints
    vanishes (it is collinear with both links); bent, it acts."""
    model = builders.string_arm()
    straight = np.array([0.0, 0.0, 0.0, 2.0 + 0.5077])
    assert singular_constraints(model, straight) == ["string"]
    assert singular_constraints(model, np.array([0.3, 0.5, 0.4, 1.8])) == []


def test_linearization_at_a_singular_pose_names_it():
    model = builders.string_arm()
    vi = MidpointVI(model, 0.01)
    sysd = DiscreteSystem(vi)
    straight = np.array([0.0, 0.0, 0.0, 2.0 + 0.5077])
    traj = sysd.from_trajectory(vi.simulate(straight, 5))  # rests there: the VI needs no solve
    with pytest.raises(SingularStepError, match="string"):
        sysd.linearize_full(traj)


def test_cli_warning_names_the_motions_sensitivity(capsys):
    """`vitraj optimize` warns when the finer replay differs by more than 0.02: for the
    step when the start's growth is small, for the motion's sensitivity when it is
    large (then a smaller --dt is no cure), and not at all below 0.02."""
    import types

    from vitraj.cli import _say_replay
    from vitraj.dynamics.replay import ReplayCheck

    args = types.SimpleNamespace(quiet=True)
    for growth, worst, needle in ((1.1, 0.5, "the time step 0.01 s is too coarse"),
                                  (3.6e4, 1.9, "grows 3.6e+04-fold over the run"), (3.6e4, 0.01, None)):
        check = ReplayCheck(0.01, 0.001, max_error={"elbow": worst}, worst=worst, start_growth=growth)
        _say_replay(args, check)
        err = capsys.readouterr().err
        if needle is None:
            assert err == ""
        else:
            assert err.count("\n") == 1 and needle in err and err.startswith("warning: replayed on a 0.001 s step")


def test_cli_warns_when_the_finer_replay_goes_slack(capsys):
    """The optimizer holds the tension floor at its own steps (the step's average
    tension); on the finer replay a string may pull less. The CLI warns when it goes
    slack (below 0: through the cubic spline the bundled wave's string fell to -2.4 N
    near 2.25 s), naming the string and the floor, and says it (no warning) when the
    string pulls everywhere but less than the floor within a step."""
    import types

    from vitraj.cli import _say_replay
    from vitraj.dynamics.replay import ReplayCheck

    check = ReplayCheck(0.01, 0.001, max_error={"elbow": 0.005}, worst=0.005, min_tension={"string": -2.37},
                        start_growth=1.1)
    _say_replay(types.SimpleNamespace(quiet=True), check, floor=0.5)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("warning: on the 0.001 s replay the string 'string' goes slack")
    assert "falls to -2.37 N" in err and "the 0.5 N floor holds for the tension averaged over each 0.01 s step" in err
    check.min_tension = {"string": 0.326}
    _say_replay(types.SimpleNamespace(quiet=False), check, floor=0.5)
    out = capsys.readouterr()
    assert out.err == "" and "every string pulls at every instant, 'string' with at least 0.326 N" in out.out
    _say_replay(types.SimpleNamespace(quiet=True), check, floor=0.5)   # quiet: not a warning, not said
    _say_replay(types.SimpleNamespace(quiet=True), ReplayCheck(0.01, 0.001, max_error={"elbow": 0.005},
                                                               worst=0.005, min_tension={"string": -2.37}),
                floor=None)   # no floor: strings may push
    assert capsys.readouterr() == ("", "")
