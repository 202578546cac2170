"""The continuous curve of a kinematic input sequence (vitraj.dynamics.input_curve):
against scipy's B-spline evaluation, the midpoint rule's samples, and the limits."""

import numpy as np
import pytest
from scipy.interpolate import BSpline, CubicSpline

from vitraj.dynamics.input_curve import midpoint_curve


def _scipy_curve(q, dt, t0):
    """The same curve built independently: a degree-2 scipy BSpline with knots at the
    midpoints and the samples plus the two straight-end ghosts as coefficients."""
    N = len(q) - 1
    coef = np.vstack([2 * q[0] - q[1], q, 2 * q[-1] - q[-2]])
    knots = t0 + (np.arange(N + 6) - 2.5) * dt
    return BSpline(knots, coef, 2)


def test_agrees_with_scipy_bspline_and_its_derivatives():
    rng = np.random.default_rng(3)
    q = rng.standard_normal((13, 2))
    dt, t0 = 0.02, 0.7
    t = np.linspace(t0, t0 + 12 * dt, 997)
    ref = _scipy_curve(q, dt, t0)
    for d in (0, 1, 2):
        np.testing.assert_allclose(midpoint_curve(q, dt, t, derivative=d, t0=t0), ref(t, d),
                                   rtol=1e-10, atol=1e-9 * 10**d)


def test_midpoints_carry_the_vi_configuration_and_velocity():
    rng = np.random.default_rng(4)
    q = np.cumsum(rng.standard_normal(21), axis=0)
    dt = 0.01
    mid = (np.arange(20) + 0.5) * dt
    np.testing.assert_allclose(midpoint_curve(q, dt, mid), 0.5 * (q[1:] + q[:-1]), atol=1e-12)
    np.testing.assert_allclose(midpoint_curve(q, dt, mid, 1), np.diff(q) / dt, rtol=1e-12, atol=1e-9)
    # the acceleration on the cell around t_k is the second difference; ends start and stop
    # at the samples, straight
    cells = np.arange(1, 20) * dt + 0.3 * dt
    np.testing.assert_allclose(midpoint_curve(q, dt, cells, 2), np.diff(q, 2) / dt**2, rtol=1e-10)
    assert midpoint_curve(q, dt, [0.0])[0] == pytest.approx(q[0], abs=1e-14)
    assert midpoint_curve(q, dt, [20 * dt])[0] == pytest.approx(q[-1], abs=1e-12)
    # at a node the offset from the sample is dt^2 q'' / 8
    k = np.arange(1, 20)
    np.testing.assert_allclose(midpoint_curve(q, dt, k * dt) - q[k], np.diff(q, 2) / 8, atol=1e-12)


def test_velocity_is_the_derivative_of_the_curve():
    q = np.sin(np.linspace(0, 3, 31))
    dt, h = 0.05, 1e-6
    t = np.linspace(h, 30 * dt - h, 401)
    fd = (midpoint_curve(q, dt, t + h) - midpoint_curve(q, dt, t - h)) / (2 * h)
    np.testing.assert_allclose(midpoint_curve(q, dt, t, 1), fd, atol=1e-6)


def test_sample_limits_hold_at_every_instant_where_a_cubic_spline_overshoots():
    # a carriage at rest, then at full acceleration 19 m/s^2 (a stand limit of 20 kept at
    # 95 %), then coasting: every sample, first and second difference within the limits
    dt = 0.01
    acc = np.r_[np.zeros(10), 19.0 * np.ones(8), np.zeros(12)]
    v = np.r_[0.0, np.cumsum(acc[:-1]) * dt]
    q = np.r_[0.0, np.cumsum(v) * dt]
    t = np.linspace(0, (len(q) - 1) * dt, 6001)
    a_samples = np.diff(q, 2) / dt**2
    v_samples = np.diff(q) / dt
    x, xv, xa = (midpoint_curve(q, dt, t, d) for d in (0, 1, 2))
    assert x.min() >= q.min() - 1e-12 and x.max() <= q.max() + 1e-12
    assert xv.min() >= v_samples.min() - 1e-9 and xv.max() <= v_samples.max() + 1e-9
    assert xa.min() >= a_samples.min() - 1e-9 and xa.max() <= a_samples.max() + 1e-9
    # resampled at another rate, finite differences stay within the samples' too
    h = 1 / 250
    r = midpoint_curve(q, dt, np.arange(0, (len(q) - 1) * dt + 1e-12, h))
    assert np.abs(np.diff(r, 2) / h**2).max() <= a_samples.max() + 1e-6
    # the interpolating cubic through the same samples overshoots the acceleration (the
    # check above can fail)
    cubic = CubicSpline(np.arange(len(q)) * dt, q)(t, 2)
    assert cubic.max() > 1.1 * a_samples.max() and cubic.min() < -1.0


def test_short_sequences_and_bad_arguments():
    assert np.all(midpoint_curve([[2.0, 3.0]], 0.1, [0.0, 0.0]) == [[2.0, 3.0], [2.0, 3.0]])
    assert np.all(midpoint_curve([1.0], 0.1, [0.0], derivative=2) == 0.0)
    np.testing.assert_allclose(midpoint_curve([0.0, 1.0], 0.5, [0.0, 0.25, 0.5]), [0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match="span"):
        midpoint_curve([0.0, 1.0], 0.5, [0.6])
    with pytest.raises(ValueError, match="dt"):
        midpoint_curve([0.0, 1.0], 0.0, [0.0])
    with pytest.raises(ValueError, match="derivative"):
        midpoint_curve([0.0, 1.0], 0.5, [0.0], derivative=3)
