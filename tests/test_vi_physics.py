"""The midpoint VI against closed-form physics and conservation laws."""

import numpy as np
import pytest
from scipy.special import ellipk

from tests import builders
from vitraj.dynamics.vi import ConvergenceError, MidpointVI, project_configuration
from vitraj.model.model import ModelBuilder


def oscillator(omega):
    b = ModelBuilder("oscillator", gravity=(0, 0, 0))
    b.add_frame("x", "world", "tx", config="x")
    b.add_body("m", "x", 1.0)
    b.add_config_spring("k", "x", omega ** 2)
    return b.build()


def free_body():
    b = ModelBuilder("free_body", gravity=(0, 0, 0))
    for name, kind in [("x", "tx"), ("y", "ty"), ("z", "tz"), ("yaw", "rz"), ("pitch", "ry"), ("roll", "rx")]:
        b.add_frame(name, {"x": "world", "y": "x", "z": "y", "yaw": "z", "pitch": "yaw", "roll": "pitch"}[name],
                    kind, config=name)
    b.add_body("body", "roll", 2.0, com=(0.1, -0.05, 0.2), inertia=[[0.3, 0.01, 0], [0.01, 0.2, 0.02], [0, 0.02, 0.1]])
    return b.build()


@pytest.mark.parametrize("dt", [0.05, 0.2])
def test_harmonic_oscillator_discrete_frequency(dt):
    omega = 3.0
    vi = MidpointVI(oscillator(omega), dt)
    # the one-step map is linear: build it column by column from simulations
    cols = []
    for q0, p0 in [(1.0, 0.0), (0.0, 1.0)]:
        tr = vi.simulate([q0], 1, p0=[p0])
        cols.append([tr.q[1, 0], tr.p[1, 0]])
    Mstep = np.array(cols).T
    angle = np.abs(np.angle(np.linalg.eigvals(Mstep))).max()
    assert np.isclose(angle / dt, (2 / dt) * np.arctan(omega * dt / 2), rtol=1e-10)
    assert np.allclose(np.abs(np.linalg.eigvals(Mstep)), 1.0, atol=1e-12)  # symplectic: no damping


def _period(vi, theta0, steps):
    tr = vi.simulate([theta0], steps)
    q = tr.q[:, 0]
    # downward zero crossings of theta, linearly interpolated
    idx = np.where((q[:-1] > 0) & (q[1:] <= 0))[0]
    tc = tr.t[idx] + vi.dt * q[idx] / (q[idx] - q[idx + 1])
    return np.diff(tc).mean()


def test_pendulum_period_error_is_second_order():
    model = builders.pendulum()
    theta0 = 1.0
    exact = 4 * ellipk(np.sin(theta0 / 2) ** 2) / np.sqrt(9.8)
    errs = []
    for dt in [0.02, 0.01]:
        vi = MidpointVI(model, dt)
        errs.append(abs(_period(vi, theta0, int(round(20 / dt))) - exact))
    ratio = errs[0] / errs[1]
    assert 3.6 < ratio < 4.4, ratio


def test_pendulum_energy_bounded_no_drift_second_order():
    model = builders.pendulum()
    errs = []
    for dt in [0.02, 0.01]:
        vi = MidpointVI(model, dt, tol=1e-13)
        tr = vi.simulate([1.2], 10_000)
        E = vi.energy(tr)
        exact = -9.8 * np.cos(1.2)
        dev = np.abs(E - exact)
        half = len(dev) // 2
        # bounded, no drift: the second half oscillates within the first half's band
        assert dev[half:].max() < 1.2 * dev[:half].max()
        errs.append(dev.max())
    assert 3.5 < errs[0] / errs[1] < 4.5, errs


def test_free_body_conserves_momentum():
    model = free_body()
    vi = MidpointVI(model, 0.01, tol=1e-13)
    dq0 = np.array([0.3, -0.2, 0.5, 1.0, -0.7, 2.0])
    tr = vi.simulate(np.array([0, 0, 0, 0.1, 0.2, 0.3]), 2000, dq0=dq0)
    # linear momentum: the translation coordinates' conjugate momenta (world axes)
    # conserved up to the Newton tolerance per step (round-off accumulates as a walk)
    P = tr.p[:, :3]
    assert np.abs(np.diff(P, axis=0)).max() < 10 * vi.tol
    assert np.abs(P - P[0]).max() < len(P) * vi.tol
    # rotation about the world z axis is a symmetry: its discrete momentum map
    # J = p_yaw + x p_y - y p_x (the yaw axis moves with the body) is conserved too
    x, y = tr.q[:, 0], tr.q[:, 1]
    Jz = tr.p[:, 3] + x * tr.p[:, 1] - y * tr.p[:, 0]
    assert np.abs(np.diff(Jz)).max() < 10 * vi.tol * (1 + np.abs(tr.q[:, :2]).max())
    assert np.abs(np.diff(tr.p[:, 3])).max() > 1e-4  # while p_yaw alone is not


def test_constraints_hold_every_step():
    arm = builders.string_arm()
    vi = MidpointVI(arm, 0.01, tol=1e-12)
    q0 = project_configuration(arm, [0.9, 0.6, 0.1, 2.0])
    n = 500
    t = np.arange(1, n + 1) * 0.01
    rho = np.column_stack([0.1 + 0.05 * np.sin(t), 2.0 - 0.05 * np.sin(2 * t)])
    tr = vi.simulate(q0, n, rho=rho)
    assert vi.constraint_residual(tr).max() <= 1e-12
    closed = builders.closed_chain_3d()
    vi = MidpointVI(closed, 0.01, tol=1e-12)
    q0 = project_configuration(closed, [0.1, 0.2, 0.3, 0.1])
    tr = vi.simulate(q0, 300, rho=np.full((300, 1), 0.1) + 0.02 * np.sin(np.arange(300) * 0.02)[:, None])
    assert vi.constraint_residual(tr).max() <= 1e-12


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_unreachable_string_raises_with_context(backend):
    arm = builders.string_arm()
    vi = MidpointVI(arm, 0.01, backend=backend)
    q0 = project_configuration(arm, [0.9, 0.6, 0.1, 2.0])
    n = 40
    length = np.linspace(2.0, 0.5, n)  # the hand cannot come closer than 2 - 0.5077 m
    rho = np.column_stack([np.full(n, 0.1), length])
    with pytest.raises(ConvergenceError) as info:
        vi.simulate(q0, n, rho=rho)
    err = info.value
    assert 0 < err.step < n
    reachable = np.nonzero(length >= 2 - 0.5077)[0].max()
    assert err.step >= reachable - 2  # it fails where the string becomes too short, not before
    assert err.residual > vi.tol and err.iterations > 0
