"""Preflight: limit check report, resampling, ramps."""

from pathlib import Path

import numpy as np
import pytest

from vitraj.playback.preflight import (
    PHASE_PLAY,
    PHASE_RAMP_IN,
    PHASE_RAMP_OUT,
    PreflightError,
    boundary_state,
    build_plan,
    check_limits,
    prepare_sequence,
    quintic,
)
from vitraj.playback.result import load_result
from vitraj.playback.stand import load_stand
from vitraj.playback.synthetic import write_synthetic_result

BENCH = Path(__file__).resolve().parents[1] / "models" / "stand_bench.toml"


@pytest.fixture(scope="module")
def stand():
    return load_stand(BENCH)


def result(tmp_path, **kw):
    return load_result(write_synthetic_result(tmp_path / "r.npz", **kw))


def test_over_velocity_refused_with_first_violations(tmp_path, stand):
    # x1 = -0.17 + 0.35 sin^2(pi t / 1.5): peak speed 0.733 m/s > 0.6, peak acceleration
    # 3.07 m/s^2 < 6 and positions within limits: only the velocity limit is violated
    r = result(tmp_path, duration=1.5, shapes={"x1": (-0.17, 0.35, 1)})
    with pytest.raises(PreflightError) as e:
        prepare_sequence(r, stand)
    v = e.value.violations
    assert v, "violations must be listed"
    first = v[0]
    assert first.where == "optimizer sequence"
    assert (first.axis, first.drives, first.kind) == ("carriage_1", "x1", "velocity")
    assert abs(first.value) > 0.6 and first.limit == 0.6
    # the first reported violation is the earliest in time
    assert first.time == min(x.time for x in v)
    assert {x.kind for x in v} == {"velocity"} and {x.axis for x in v} == {"carriage_1"}
    # and it is exactly where the finite-difference speed first exceeds the limit
    x1 = r.q[:, 0]
    j = int(np.argmax(np.abs(np.diff(x1)) / r.dt > 0.6)) + 1
    assert first.index == j and first.time == pytest.approx(r.t[j])
    msg = str(e.value)
    assert "axis carriage_1 (x1) velocity" in msg and "limit 0.6 m/s" in msg


def test_check_limits_position_and_acceleration(stand):
    h = 0.01
    x = np.tile([0.0, 0.6, 0.0, 0.6], (5, 1))
    x[3, 3] = 0.95  # above L2 max 0.9, and a big second difference
    viol = check_limits(x, h, stand, where="t")
    kinds = {(v.axis, v.kind, v.index) for v in viol}
    assert ("winch_2", "position", 3) in kinds
    assert ("winch_2", "velocity", 3) in kinds       # 35 m/s step
    assert ("winch_2", "acceleration", 3) in kinds
    assert all(v.axis == "winch_2" for v in viol)
    assert check_limits(x[:3], h, stand) == []


def test_resampling_to_command_rate(tmp_path, stand):
    r = result(tmp_path, duration=1.2, dt=0.02)
    seq = prepare_sequence(r, stand, rate=250.0)
    assert seq.h == pytest.approx(0.004)
    assert len(seq.x) == 301
    # the quadratic B-spline of the samples: at the optimizer's sample times (every 5th
    # tick) it is the sample plus an eighth of its second difference, at the ends the sample
    q = r.kinematic(stand.drives)
    nodes = seq.x[::5]
    np.testing.assert_allclose(nodes[1:-1] - q[1:-1], np.diff(q, 2, axis=0) / 8, atol=1e-12)
    np.testing.assert_allclose(nodes[[0, -1]], q[[0, -1]], atol=1e-12)
    # at the ticks nearest the midpoints (a tenth of a step away) it is the midpoint
    # configuration to first order in that distance
    mid = 0.5 * (q[1:] + q[:-1])
    np.testing.assert_allclose(0.5 * (seq.x[2::5] + seq.x[3::5]), mid, atol=2e-5)
    # and it is close to the analytic motion (x1 = 0.1 sin^2(2 pi t / T)): the offset is of
    # second order in dt (dt^2 |x''| / 8 <= 2.8e-4 here)
    t = seq.t
    np.testing.assert_allclose(seq.x[:, 0], 0.1 * np.sin(2 * np.pi * t / 1.2) ** 2, atol=4e-4)


def test_quintic_boundary_conditions():
    T = 0.7
    s = np.linspace(0, T, 7001)
    x = quintic([0.1], [0.2], [-1.0], [0.5], [-0.1], [2.0], T, s)[:, 0]
    poly = np.polynomial.Polynomial.fit(s, x, 5)
    v, a = poly.deriv(1), poly.deriv(2)
    assert x[0] == pytest.approx(0.1, abs=1e-12) and x[-1] == pytest.approx(0.5, abs=1e-12)
    assert v(0) == pytest.approx(0.2, abs=1e-8) and v(T) == pytest.approx(-0.1, abs=1e-8)
    assert a(0) == pytest.approx(-1.0, abs=1e-6) and a(T) == pytest.approx(2.0, abs=1e-6)


def test_plan_ramps_from_present_to_home_within_margin(tmp_path, stand):
    r = result(tmp_path, duration=1.5)
    seq = prepare_sequence(r, stand)
    present = np.array([0.2, 0.35, -0.2, 0.85])  # far from the first set-point
    plan = build_plan(seq, stand, present)
    h = plan.h
    assert np.all(plan.x[0] == present)
    np.testing.assert_allclose(plan.x[-1], [0.0, 0.6, 0.0, 0.6], atol=1e-12)  # homes
    ps = plan.play_start
    np.testing.assert_array_equal(plan.x[ps:ps + len(seq.x)], seq.x)
    assert set(plan.phase[:ps]) == {PHASE_RAMP_IN}
    assert set(plan.phase[ps:ps + len(seq.x)]) == {PHASE_PLAY}
    assert set(plan.phase[ps + len(seq.x):]) == {PHASE_RAMP_OUT}
    rin = np.vstack([present, plan.x[:ps + 1]])
    assert np.max(np.abs(np.diff(rin, axis=0)) / h / stand.velocity_max) <= stand.ramp_margin + 1e-6
    assert np.max(np.abs(np.diff(rin, 2, axis=0)) / h**2 / stand.acceleration_max) <= 1.0
    assert check_limits(plan.x, h, stand) == []
    assert plan.t_result[ps] == r.t[0]


def test_plan_refuses_present_position_outside_limits(tmp_path, stand):
    seq = prepare_sequence(result(tmp_path, duration=1.5), stand)
    with pytest.raises(PreflightError, match="winch_1 .* outside its limits"):
        build_plan(seq, stand, np.array([0.0, 0.95, 0.0, 0.6]))


def test_stand_and_result_variables_must_match(tmp_path, stand):
    from vitraj.playback.result import save_result
    t = np.arange(11) * 0.1
    q = np.zeros((11, 3)) + [0.0, 0.6, 0.0]
    r = load_result(save_result(tmp_path / "r3.npz", t, q, ["x1", "L1", "x9"], ["x1", "L1", "x9"]))
    with pytest.raises(PreflightError, match=r"stand axes drive \['x2', 'L2'\]"):
        prepare_sequence(r, stand)


ARM_STAND = Path(__file__).resolve().parents[1] / "models" / "stand_marionette_arm.toml"


def _arm_result(tmp_path, string_x, dt=0.01):
    """A marionette-arm result whose carriage follows ``string_x`` (winch still)."""
    from vitraj.playback.result import save_result

    n = len(string_x)
    q = np.zeros((n, 4))
    q[:, 2], q[:, 3] = string_x, 2.5
    return load_result(save_result(tmp_path / "arm.npz", np.arange(n) * dt, q,
                                   ["shoulder", "elbow", "string_x", "string_length"], ["string_x", "string_length"]))


def test_boundary_state_of_a_constant_acceleration_is_exact():
    # x(t) = 0.3 + 0.7 t - 2.5 t^2 sampled at h: velocity 0.7 - 5 t, acceleration -5 at both ends
    h = 0.01
    t = np.arange(12) * h
    x = (0.3 + 0.7 * t - 2.5 * t**2)[:, None]
    v0, a0 = boundary_state(x, h)
    vn, an = boundary_state(x, h, end=True)
    assert v0[0] == pytest.approx(0.7, abs=1e-10) and a0[0] == pytest.approx(-5.0, abs=1e-8)
    assert vn[0] == pytest.approx(0.7 - 5 * t[-1], abs=1e-10) and an[0] == pytest.approx(-5.0, abs=1e-8)


def test_plan_joins_a_sequence_that_starts_and_ends_at_full_acceleration(tmp_path):
    # The carriage follows x(t) = 1 + 10.5 t^2 - 100/3 t^3 for 0.21 s: its second differences
    # x''(t_k) = 21 - 200 t_k are 19 (95 % of the 20 m/s^2 limit, as the optimizer keeps them)
    # at the second sample down to -19 at the last but one, every sample within the limits;
    # the curve's own acceleration at its ends is 21 and -21, beyond the limit, and a ramp meeting it
    # (the spline's end derivative, which reproduces a cubic) left the plan refused at the
    # junction (e.g. `vitraj optimize --animation` of a 1 s gesture, winch -15.26 m/s^2 > 15).
    stand = load_stand(ARM_STAND)
    t = np.arange(22) * 0.01
    r = _arm_result(tmp_path, 1 + 10.5 * t**2 - 100 / 3 * t**3)
    seq = prepare_sequence(r, stand)
    second = np.diff(seq.x[:, 0], 2) / seq.h**2
    # the resampled curve's second differences: the samples' own inside (their second
    # differences are linear in k, and the curve's at a node averages (1, 6, 1) / 8 of them),
    # an average with the straight end half steps at the ends; all within 19
    np.testing.assert_allclose(second[1:-1], 21 - 200 * t[2:-2], atol=1e-6)
    assert second[0] == pytest.approx(16.375, abs=1e-6) and second[-1] == pytest.approx(-16.375, abs=1e-6)
    present = np.array([0.5, 2.53])
    plan = build_plan(seq, stand, present)
    ps = plan.play_start
    np.testing.assert_array_equal(plan.x[ps:ps + len(seq.x)], seq.x)
    x = np.vstack([present, plan.x])
    vel, acc = np.diff(x, axis=0) / plan.h, np.diff(x, 2, axis=0) / plan.h**2
    assert np.all(np.abs(vel) <= stand.velocity_max * (1 + 1e-9))
    assert np.all(np.abs(acc) <= stand.acceleration_max * (1 + 1e-9))
    # the ramps meet the resampled samples' boundary state (their first and last second
    # differences), not a cubic's end curvature (21 and -21), and the junctions are within the limit
    assert seq.a[0] == pytest.approx(16.375, abs=1e-6) and seq.a_end[0] == pytest.approx(-16.375, abs=1e-6)
    assert abs(acc[ps, 0]) <= 20 and abs(acc[ps + len(seq.x) - 1, 0]) <= 20
