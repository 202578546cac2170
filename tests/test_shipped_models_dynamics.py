"""Exact discrete linearization and contracted second derivatives on every shipped
model (closed chains and the 3-D marionette included), and constraints held along
simulations of the closed chains."""

import numpy as np
import pytest

from vitraj.dynamics.discrete import DiscreteSystem
from vitraj.dynamics.vi import MidpointVI, static_equilibrium
from vitraj.model.files import load_model
from vitraj.pipeline import consistent_pose

# the standing pose with bent limbs: straight limbs under vertical strings are collinear
# with them, a singular pose for the string constraints
STANDING_3D = {"torso_z": 0.4, "l_elbow": -0.3, "r_elbow": -0.3, "l_knee": 0.2, "r_knee": 0.2,
               "l_shoulder_roll": 0.1, "r_shoulder_roll": -0.1, "neck_pitch": 0.1, "l_hand_string_y": 0.13, "r_hand_string_y": -0.13, "l_knee_string_x": 0.03,
               "l_knee_string_y": 0.06, "r_knee_string_x": 0.03, "r_knee_string_y": -0.06, "back_string_x": -0.05}
POSES = {
    "pendulum": {"theta": 0.4},
    "double_pendulum": {},
    "cart_pole": {"theta": 0.5},
    "four_bar": {},
    "marionette_arm": {"shoulder": 0.4, "elbow": 0.3, "string_x": 0.5},
    "hung_arm": {"y": 1.0, "shoulder": 1.4, "elbow": 0.2, "hand_string_x": 0.5},
    "marionette3d": STANDING_3D,
}


def _pose(model, name):
    q = np.zeros(model.nq)
    if name == "double_pendulum" or name == "four_bar":
        q[:] = 0.3
    for k, v in POSES[name].items():
        q[model.config_names.index(k)] = v
    return consistent_pose(model, q)


def _trajectory(name, steps=4):
    model = load_model(f"models/{name}.toml")
    vi = MidpointVI(model, 0.01, tol=1e-13)
    sysd = DiscreteSystem(vi)
    q0 = _pose(model, name)
    rng = np.random.default_rng(7)
    dq0 = np.zeros(model.nq)
    dq0[model.kinematic_indices] = rng.uniform(-0.1, 0.1, model.nk)
    rho = q0[model.kinematic_indices] + 0.01 * np.arange(1, steps + 1)[:, None] * dq0[model.kinematic_indices]
    u = rng.uniform(-0.5, 0.5, (steps, model.nu))
    return sysd, sysd.from_trajectory(vi.simulate(q0, steps, rho=rho, u=u, dq0=dq0))


def _step(sysd, X, U):
    return sysd.project(np.stack([X, X]), U[None], np.zeros((1, sysd.nU, sysd.nx))).X[1]


def _AB(sysd, X, U):
    one = sysd.project(np.stack([X, X]), U[None], np.zeros((1, sysd.nU, sysd.nx)))
    A, B = sysd.linearize(one)
    return A[0], B[0]


@pytest.mark.parametrize("name", sorted(POSES))
def test_exact_linearization_and_second_derivatives(name):
    sysd, traj = _trajectory(name)
    k, eps = 1, 1e-6
    X, U = traj.X[k], traj.U[k]
    lin = sysd.linearize_full(traj)
    A, B = lin.A[k], lin.B[k]
    rng = np.random.default_rng(3)
    cols = range(sysd.nx) if sysd.nx <= 20 else rng.choice(sysd.nx, 12, replace=False)
    for j in cols:
        e = np.zeros(sysd.nx)
        e[j] = eps
        fd = (_step(sysd, X + e, U) - _step(sysd, X - e, U)) / (2 * eps)
        assert np.abs(fd - A[:, j]).max() <= 2e-6 * max(1.0, np.abs(A).max()), (name, j)
    for j in range(sysd.nU):
        e = np.zeros(sysd.nU)
        e[j] = eps
        fd = (_step(sysd, X, U + e) - _step(sysd, X, U - e)) / (2 * eps)
        assert np.abs(fd - B[:, j]).max() <= 2e-6 * max(1.0, np.abs(B).max()), (name, j)
    # second derivatives contracted with a random adjoint, against differences of A, B
    Z = rng.normal(size=(traj.N, sysd.nx))
    fXX, fXU, fUU = sysd.second_derivatives(lin, Z)
    z, eps2 = Z[k], 1e-5
    for j in list(cols)[:6]:
        e = np.zeros(sysd.nx)
        e[j] = eps2
        (Ap, Bp), (Am, Bm) = _AB(sysd, X + e, U), _AB(sysd, X - e, U)
        assert np.abs(z @ (Ap - Am) / (2 * eps2) - fXX[k][j]).max() <= 2e-5 * max(1, np.abs(fXX[k]).max())
        assert np.abs(z @ (Bp - Bm) / (2 * eps2) - fXU[k][j]).max() <= 2e-5 * max(1, np.abs(fXU[k]).max())
    for j in range(min(sysd.nU, 6)):
        e = np.zeros(sysd.nU)
        e[j] = eps2
        (Ap, Bp), (Am, Bm) = _AB(sysd, X, U + e), _AB(sysd, X, U - e)
        assert np.abs(z @ (Bp - Bm) / (2 * eps2) - fUU[k][j]).max() <= 2e-5 * max(1, np.abs(fUU[k]).max())


@pytest.mark.parametrize("name", ["four_bar", "hung_arm", "marionette_arm"])
def test_closed_chains_hold_their_constraints(name):
    model = load_model(f"models/{name}.toml")
    vi = MidpointVI(model, 0.01, tol=1e-12)
    q0 = _pose(model, name)
    q0, _ = static_equilibrium(model, q0)
    n = 500
    t = np.arange(1, n + 1) * 0.01
    K = model.kinematic_indices
    rho = q0[K] + 0.02 * np.sin(2 * t)[:, None]
    dq0 = np.zeros(model.nq)
    if name == "four_bar":
        dq0[model.dynamic_indices[0]] = 0.5  # a free closed chain: start it moving
    tr = vi.simulate(q0, n, rho=rho, dq0=dq0 if name == "four_bar" else None)
    assert vi.constraint_residual(tr).max() <= vi.tol
