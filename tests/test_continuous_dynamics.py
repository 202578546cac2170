"""Continuous dynamics f(x, u_c): closed forms, physics, and every derivative against
central finite differences."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tests import builders
from vitraj.dynamics.continuous import ContinuousDynamics, KKTSingularError
from vitraj.dynamics.vi import static_equilibrium

MODELS = {
    "pendulum": lambda: builders.pendulum(damping=0.3),
    "spatial_chain": builders.spatial_chain,
    "string_arm": builders.string_arm,
    "closed3d": builders.closed_chain_3d,
}
EPS = 1e-6


@pytest.fixture(scope="module", params=sorted(MODELS))
def model(request):
    return MODELS[request.param]()


def _point(model, seed):
    """A random state and input (the string arm's string made long enough to be
    reachable, so the KKT matrix is well conditioned)."""
    rng = np.random.default_rng(seed)
    dyn = ContinuousDynamics(model)
    x = rng.uniform(-1, 1, dyn.nx)
    if model.name == "marionette_arm":
        x[3] = 2.3
    return x, rng.uniform(-1, 1, dyn.nuc), rng.normal(size=dyn.nx)


def _fd(fun, x, eps=EPS):
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((fun(x + e) - fun(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


def _close(a, b, rel=1e-6):
    scale = max(1.0, np.abs(b).max())
    assert np.abs(a - b).max() <= rel * scale, (np.abs(a - b).max(), scale)


@pytest.mark.parametrize("baumgarte", [None, (3.0, 2.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_first_derivatives(model, seed, baumgarte):
    dyn = ContinuousDynamics(model, baumgarte=baumgarte)
    x, uc, _ = _point(model, seed)
    A, B = dyn.linearize(x, uc)
    _close(A, _fd(lambda v: dyn.f(v, uc), x))
    if dyn.nuc:
        _close(B, _fd(lambda v: dyn.f(x, v), uc))
    # the multiplier is differentiable too (finite, and f at the point is the same)
    xd, lam, A2, B2 = dyn.derivatives(x, uc)
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_allclose(xd, dyn.f(x, uc), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("baumgarte", [None, (3.0, 2.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_second_derivatives(model, seed, baumgarte):
    dyn = ContinuousDynamics(model, baumgarte=baumgarte)
    x, uc, z = _point(model, seed)
    fxx, fxu, fuu = dyn.second_derivatives(x, uc, z)
    _close(fxx, _fd(lambda v: z @ dyn.linearize(v, uc)[0], x))
    np.testing.assert_allclose(fxx, fxx.T, atol=1e-10 * max(1, np.abs(fxx).max()))
    if dyn.nuc:
        _close(fxu, _fd(lambda v: z @ dyn.linearize(v, uc)[1], x).T)
        _close(fuu, _fd(lambda v: z @ dyn.linearize(x, v)[1], uc))
        # f is affine in the inputs
        assert np.abs(fuu).max() == 0.0


@pytest.mark.parametrize("baumgarte", [None, (3.0, 2.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_multiplier_derivatives(model, seed, baumgarte):
    """lam's first derivatives, and its second contracted with a weight (alone and beside
    a costate), against central differences of lam and of its first derivatives."""
    dyn = ContinuousDynamics(model, baumgarte=baumgarte)
    if not dyn.nc:
        pytest.skip("no constraints")
    x, uc, z = _point(model, seed)
    w = np.random.default_rng(seed + 10).normal(size=dyn.nc)
    lam, lam_x, lam_u = dyn.multiplier_derivatives(x, uc)
    np.testing.assert_array_equal(lam, dyn.lam(x, uc))
    _close(lam_x, _fd(lambda v: dyn.lam(v, uc), x))
    if dyn.nuc:
        _close(lam_u, _fd(lambda v: dyn.lam(x, v), uc))
    Sxx, Sxu, Suu = dyn.second_derivatives(x, uc, np.zeros(dyn.nx), wlam=w)
    _close(Sxx, _fd(lambda v: w @ dyn.multiplier_derivatives(v, uc)[1], x))
    if dyn.nuc:
        _close(Sxu, _fd(lambda v: w @ dyn.multiplier_derivatives(v, uc)[2], x).T)
        assert np.abs(Suu).max() == 0.0  # lam is affine in the inputs
    # linear in the weights: costate and multiplier weight add
    both = dyn.second_derivatives(x, uc, z, wlam=w)
    for a, b, c in zip(both, dyn.second_derivatives(x, uc, z), (Sxx, Sxu, Suu)):
        np.testing.assert_allclose(a, b + c, rtol=1e-10, atol=1e-10 * max(1, np.abs(a).max()))


def test_batched_equals_pointwise(model):
    dyn = ContinuousDynamics(model, baumgarte=(1.0, 2.0))
    pts = [_point(model, s) for s in range(4)]
    X = np.array([p[0] for p in pts])
    U = np.array([p[1] for p in pts])
    Z = np.array([p[2] for p in pts])
    F = dyn.f(X, U)
    A, B = dyn.linearize(X, U)
    S = dyn.second_derivatives(X, U, Z)
    for i in range(len(X)):
        np.testing.assert_allclose(F[i], dyn.f(X[i], U[i]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(A[i], dyn.linearize(X[i], U[i])[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(S[0][i], dyn.second_derivatives(X[i], U[i], Z[i])[0], rtol=1e-12,
                                   atol=1e-12)
    assert F.shape == (4, dyn.nx) and B.shape == (4, dyn.nx, dyn.nuc)
    assert dyn.lam(X, U).shape == (4, dyn.nc)


def test_numpy_backend_agrees():
    model = builders.string_arm()
    x, uc, z = _point(model, 3)
    c = ContinuousDynamics(model, baumgarte=(2.0, 2.0), backend="c")
    n = ContinuousDynamics(model, baumgarte=(2.0, 2.0), backend="numpy")
    np.testing.assert_allclose(c.f(x, uc), n.f(x, uc), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.linearize(x, uc)[0], n.linearize(x, uc)[0], rtol=1e-11, atol=1e-11)


def test_pendulum_closed_form():
    m, l, g, c = 1.3, 0.7, 9.8, 0.4
    dyn = ContinuousDynamics(builders.pendulum(mass=m, length=l, g=g, damping=c))
    for th, w, tau in [(0.3, 0.0, 0.0), (-1.2, 0.5, 0.0), (2.5, -1.0, 0.8)]:
        xd = dyn.f([th, w], [tau])
        expected = -(g / l) * np.sin(th) + (tau - c * w) / (m * l ** 2)
        assert xd[0] == w
        assert np.isclose(xd[1], expected, rtol=1e-13, atol=1e-13)


def test_static_equilibrium_is_at_rest_with_its_multiplier():
    arm = builders.string_arm()
    q, lam = static_equilibrium(arm, [0.4, 0.3, 0.2, 2.45])
    dyn = ContinuousDynamics(arm)
    x = np.concatenate([q, np.zeros(arm.nq)])
    xd, lam_c = dyn.solve(x, np.zeros(dyn.nuc))
    np.testing.assert_allclose(xd, 0, atol=1e-9)
    np.testing.assert_allclose(lam_c, lam, rtol=1e-8)
    assert lam_c[0] < 0  # the string pulls (squared-distance form: tension is negative)


def test_energy_conserved_without_damping_or_inputs():
    """The closed 3-D chain (no damping, kinematic variable held still): T + V constant."""
    model = builders.closed_chain_3d()
    dyn = ContinuousDynamics(model, baumgarte=(5.0, 5.0))
    x0 = dyn.consistent_state([0.2, 0.1, 0.0, 0.0], [0.5, -0.3, 0.4, 0.0])
    assert dyn.max_constraint_violation(x0)["h"] < 1e-12 and dyn.max_constraint_violation(x0)["hdot"] < 1e-12
    sol = solve_ivp(lambda t, x: dyn.f(x, np.zeros(dyn.nuc)), (0, 2.0), x0, rtol=1e-11, atol=1e-12,
                    method="DOP853", t_eval=np.linspace(0, 2, 41))
    E = dyn.energy(sol.y.T)
    assert np.abs(E - E[0]).max() < 1e-8 * max(1, abs(E[0]))
    assert dyn.max_constraint_violation(sol.y.T)["h"] < 1e-9


def _drift(baumgarte, T=4.0):
    arm = builders.string_arm()
    dyn = ContinuousDynamics(arm, baumgarte=baumgarte)
    x0 = dyn.consistent_state([0.9, 0.6, 0.1, 2.0], [0.5, -0.5, 0.2, -0.24])
    sol = solve_ivp(lambda t, x: dyn.f(x, np.array([-0.4 * np.sin(2 * t), 0.72 * np.sin(3 * t)])), (0, T),
                    x0, rtol=1e-5, atol=1e-7, t_eval=np.linspace(0, T, 201))
    assert sol.success
    return dyn.max_constraint_violation(sol.y.T)


def test_baumgarte_controls_constraint_drift():
    free, stab = _drift(None), _drift((10.0, 10.0))
    assert stab["h"] < 0.1 * free["h"], (free, stab)
    assert stab["h"] < 1e-5


def test_project_state_and_drift_helpers():
    arm = builders.string_arm()
    dyn = ContinuousDynamics(arm)
    x = np.array([0.5, 0.2, 0.1, 2.3, 0.3, -0.2, 0.1, 0.05])
    h, hd = dyn.constraint_drift(x)
    assert abs(h[0]) > 1e-3
    xp = dyn.project_state(x)
    v = dyn.max_constraint_violation(xp)
    assert v["h"] < 1e-12 and v["hdot"] < 1e-12
    np.testing.assert_array_equal(xp[[2, 3, 6, 7]], x[[2, 3, 6, 7]])  # kinematic part held
    assert dyn.state_names()[:4] == arm.config_names
    assert dyn.input_names() == ["dd_string_x", "dd_string_length"]


def test_singular_kkt_raises():
    """The string arm stretched straight along its string: A_D = 0."""
    arm = builders.string_arm()
    dyn = ContinuousDynamics(arm)
    # arm straight up (shoulder = pi), string origin directly above the shoulder
    x = np.array([np.pi, 0.0, 0.0, 2.0 - 0.5077, 0, 0, 0, 0])
    with pytest.raises(KKTSingularError):
        dyn.f(x, np.zeros(2))
    with pytest.raises(KKTSingularError):
        dyn.f(x[None], np.zeros((1, 2)))


@pytest.mark.parametrize("baumgarte", [None, (3.0, 2.0)])
def test_compiled_right_hand_side_equals_numpy(model, baumgarte):
    """The compiled f(x, u) of the ODE sweeps (vitraj/dynamics/continuous_ode.c) against the
    batched numpy KKT solve, on every model of this module (with force inputs, springs,
    several constraints, none)."""
    from vitraj.dynamics.continuous_ode import CompiledDynamics

    dyn = ContinuousDynamics(model, baumgarte=baumgarte)
    cd = CompiledDynamics(dyn)
    if not cd.ok:
        pytest.skip("no C compiler / numpy kernels")
    for seed in range(3):
        x, uc, _ = _point(model, seed)
        xd, lam = cd.f(x, uc)
        xd_ref, lam_ref = dyn.solve(x, uc)
        np.testing.assert_allclose(xd, xd_ref, rtol=1e-11, atol=1e-11 * max(1, np.abs(xd_ref).max()))
        assert lam.shape == lam_ref.shape == (dyn.nc,)
        np.testing.assert_allclose(lam, lam_ref, rtol=1e-11, atol=1e-11 * max(1, np.abs(lam_ref).max(initial=0)))


def test_compiled_right_hand_side_detects_the_singular_kkt_matrix():
    from vitraj.dynamics.continuous_ode import SINGULAR, CompiledDynamics, SweepError

    arm = builders.string_arm()
    cd = CompiledDynamics(ContinuousDynamics(arm))
    if not cd.ok:
        pytest.skip("no C compiler / numpy kernels")
    x = np.array([np.pi, 0.0, 0.0, 2.0 - 0.5077, 0, 0, 0, 0])
    with pytest.raises(SweepError) as info:
        cd.f(x, np.zeros(2))
    assert info.value.code == SINGULAR


def test_skipping_the_singularity_test_changes_nothing_else(model):
    dyn = ContinuousDynamics(model, baumgarte=(1.0, 2.0))
    X = np.array([_point(model, s)[0] for s in range(3)])
    U = np.array([_point(model, s)[1] for s in range(3)])
    for a, b in zip(dyn.linearize(X, U), dyn.linearize(X, U, check=False)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(dyn.solve(X, U), dyn.solve(X, U, check=False)):
        np.testing.assert_array_equal(a, b)
