"""The free kinematic configurations' desired paths, made consistent with the cost
(vitraj/optimize/free_paths.py, docs/constraints.md §6), against independent references."""

import numpy as np
import pytest

from vitraj.optimize.free_paths import smooth_free_path


def _reference(f, dt, wq, wv, wa):
    """Eq. (6.1) as a stacked least-squares problem over o_1..o_N (o_0 = f_0), solved by
    LAPACK's SVD least squares (numpy.linalg.lstsq, dense): each term sqrt(dt w) * residual."""
    n = len(f)
    rows, rhs = [], []
    for k in range(n):                       # positions
        r = np.zeros(n); r[k] = 1.0
        rows.append(np.sqrt(dt * wq) * r); rhs.append(np.sqrt(dt * wq) * f[k])
    for k in range(n - 1):                   # velocities toward the path's
        r = np.zeros(n); r[k], r[k + 1] = -1 / dt, 1 / dt
        rows.append(np.sqrt(dt * wv) * r); rhs.append(np.sqrt(dt * wv) * (f[k + 1] - f[k]) / dt)
    for k in range(n - 2):                   # accelerations toward 0
        r = np.zeros(n); r[k], r[k + 1], r[k + 2] = 1 / dt ** 2, -2 / dt ** 2, 1 / dt ** 2
        rows.append(np.sqrt(dt * wa) * r); rhs.append(0.0)
    A, b = np.array(rows), np.array(rhs)
    b = b - A[:, 0] * f[0]
    sol = np.linalg.lstsq(A[:, 1:], b, rcond=None)[0]
    return np.concatenate([[f[0]], sol])


def test_matches_dense_least_squares():
    rng = np.random.default_rng(3)
    dt = 0.01
    t = np.arange(61) * dt
    f = 0.8 * t + 0.02 * np.sin(9 * t) + 1e-3 * rng.standard_normal(len(t))
    for wq, wv, wa in [(1.0, 1.0, 100.0), (1.1, 0.0, 1.0), (5.0, 0.5, 1e-3)]:
        got = smooth_free_path(f, dt, wq, wv, wa)
        ref = _reference(f, dt, wq, wv, wa)
        # w_a / dt^4 up to 1e10 against w_q = 1: both solves lose ~1e-8 of the path's
        # 0.5 to conditioning (the difference between them, not an error of either)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7)
        assert got[0] == f[0]


def test_jitter_removed_travel_kept():
    """A path of constant velocity has no acceleration: it is its own minimizer (all
    three terms vanish), exactly; noise on it loses most of its second differences."""
    dt = 0.01
    line = 0.75 * np.arange(285) * dt + 0.1
    np.testing.assert_allclose(smooth_free_path(line, dt, 1.0, 1.0, 100.0), line, atol=1e-10)
    noisy = line + 1e-3 * np.random.default_rng(0).standard_normal(len(line))
    noisy[0] = line[0]
    out = smooth_free_path(noisy, dt, 1.0, 1.0, 100.0)
    acc_in = np.sqrt(np.mean((np.diff(noisy, 2) / dt ** 2) ** 2))
    acc_out = np.sqrt(np.mean((np.diff(out, 2) / dt ** 2) ** 2))
    assert acc_in > 20 and acc_out < 0.05 * acc_in
    assert np.abs(out - line).max() < 5e-3          # still the same travel


def test_unchanged_cases():
    f = np.full(50, 0.13)                           # a constant nominal: bit for bit
    assert np.array_equal(smooth_free_path(f, 0.01, 1.0, 1.0, 100.0), f)
    g = np.sin(np.linspace(0, 3, 50))
    assert np.array_equal(smooth_free_path(g, 0.01, 1.0, 1.0, 0.0), g)   # no acceleration weight
    assert np.array_equal(smooth_free_path(g, 0.01, 0.0, 0.0, 1.0), g)   # nothing to trade against
    with pytest.raises(ValueError):
        smooth_free_path(g, 0.01, -1.0, 0.0, 1.0)


def test_tracking_cost_smooths_only_free_kinematic_paths():
    """pipeline.tracking_cost: a jittery free string path is replaced by eq. (6.1)'s
    minimizer in the cost's desired states; mapped configurations and constant free
    ones are left as they are; smooth_free=False keeps the path."""
    from dataclasses import replace

    import vitraj
    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.dynamics.discrete import DiscreteSystem
    from vitraj.dynamics.vi import MidpointVI
    from vitraj.pipeline import Weights, models_dir, tracking_cost

    M = models_dir()
    model = vitraj.load_model(M / "marionette_arm.toml")
    d = desired_trajectory(read_animation(M / "waving_arm.anim.toml"), load_mapping(M / "waving_arm.map.toml"),
                           model, 0.01)
    d = replace(d, q=d.q[:80].copy(), t=d.t[:80], dq=d.dq[:80], ddq=None if d.ddq is None else d.ddq[:80])
    system = DiscreteSystem(MidpointVI(model, 0.01))
    free_k = [j for j in system.K if not d.mapped[j]]
    assert free_k, "the bundled map leaves a string configuration free"
    base = tracking_cost(system, d)
    plain = tracking_cost(system, d, smooth_free=False)
    np.testing.assert_array_equal(base.Xd, plain.Xd)           # constant free paths: unchanged
    j = free_k[0]
    q = d.q.copy()
    q[1:, j] += 2e-3 * np.random.default_rng(1).standard_normal(len(q) - 1)
    jittery = replace(d, q=q)
    w = Weights()
    c = tracking_cost(system, jittery, w)
    i = list(system.K).index(j)
    wq = w.configuration_weights(model, jittery)[j] + w.input
    expect = smooth_free_path(q[:, j], 0.01, wq, w.kinematic_velocity, w.kinematic_acceleration)
    assert np.abs(expect - q[:, j]).max() > 5e-4           # the jitter is gone from the target
    np.testing.assert_allclose(c.Xd[:, j], expect, atol=1e-12)
    np.testing.assert_allclose(c.Ud[:, system.nu + i], expect[1:], atol=1e-12)
    mapped = [k for k in range(model.nq) if d.mapped[k]]
    np.testing.assert_array_equal(c.Xd[:, mapped], plain.Xd[:, mapped])
    np.testing.assert_array_equal(tracking_cost(system, jittery, w, smooth_free=False).Xd[:, j], q[:, j])
