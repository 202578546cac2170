"""Tests of vitraj.control.continuous against independent references."""

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from vitraj.control import (
    CLQSolution,
    NotPositiveDefiniteError,
    clqr,
    solve_clq,
    solve_lq,
    tv_clqr,
)

# double integrator (seed paper's analytic check)
A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])
Q_DI = np.diag([1.0, 0.0])
R_DI = np.array([[0.04]])
P_DI = np.array([[0.632456, 0.2], [0.2, 0.126491]])
K_DI = np.array([[5.0, 3.162278]])


def test_clqr_double_integrator():
    K, P = clqr(A_DI, B_DI, Q_DI, R_DI)
    np.testing.assert_allclose(P, P_DI, atol=1e-6)
    np.testing.assert_allclose(K, K_DI, atol=1e-6)
    # exact values: P11 = sqrt(0.4), P12 = 0.2, P22 = sqrt(0.016)
    np.testing.assert_allclose(P, [[np.sqrt(0.4), 0.2], [0.2, np.sqrt(0.016)]], atol=1e-12)


def test_tv_clqr_stays_at_care_solution():
    K_inf, P_inf = clqr(A_DI, B_DI, Q_DI, R_DI)
    sol = tv_clqr(lambda t: A_DI, lambda t: B_DI, lambda t: Q_DI, lambda t: R_DI,
                  P_inf, 0.0, 10.0)
    ts = np.linspace(0.0, 10.0, 21)
    Ps = sol.P(ts)
    Ks = sol.K(ts)
    assert Ps.shape == (21, 2, 2) and Ks.shape == (21, 1, 2)
    # default steps are huge here (P is constant); the dense interpolant is then accurate
    # to a few 1e-6 only, depending on the steps the platform's rounding selects (5e-7 on
    # one machine, 4.1e-6 on another), the step end points to the tolerance
    np.testing.assert_allclose(Ps, np.broadcast_to(P_inf, Ps.shape), atol=1e-5)
    np.testing.assert_allclose(Ks, np.broadcast_to(K_inf, Ks.shape), rtol=1e-5)  # K = P/0.04
    np.testing.assert_allclose(sol.ode.y.T, np.broadcast_to(P_inf.ravel(), sol.ode.y.T.shape),
                               atol=1e-9)
    assert sol.P(3.0).shape == (2, 2) and sol.K(3.0).shape == (1, 2)
    fine = tv_clqr(A_DI, B_DI, Q_DI, R_DI, P_inf, 0.0, 10.0, max_step=1.0)
    np.testing.assert_allclose(fine.P(ts), np.broadcast_to(P_inf, Ps.shape), atol=1e-10)
    np.testing.assert_allclose(fine.P(ts), np.broadcast_to(P_DI, Ps.shape), atol=1e-6)
    np.testing.assert_allclose(fine.K(ts), np.broadcast_to(K_inf, Ks.shape), atol=1e-9)


def test_tv_clqr_converges_from_zero_terminal_weight():
    sol = tv_clqr(A_DI, B_DI, Q_DI, R_DI, np.zeros((2, 2)), 0.0, 10.0)
    np.testing.assert_allclose(sol.P(0.0), P_DI, atol=1e-6)
    np.testing.assert_allclose(sol.K(0.0), K_DI, atol=1e-6)
    np.testing.assert_allclose(sol.P(10.0), 0.0, atol=1e-12)
    with pytest.raises(ValueError):
        sol.P(10.5)


@pytest.mark.parametrize("with_S", [False, True])
def test_tv_clqr_random_system_matches_care(with_S):
    rng = np.random.default_rng(11)
    nx, nu = 4, 2
    A = rng.standard_normal((nx, nx)) + 0.3 * np.eye(nx)
    B = rng.standard_normal((nx, nu))
    X = rng.standard_normal((nx + nu, nx + nu))
    W = X @ X.T / (nx + nu) + 0.5 * np.eye(nx + nu)
    Q, R = W[:nx, :nx], W[nx:, nx:]
    S = W[:nx, nx:] if with_S else None
    assert np.max(np.linalg.eigvals(A).real) > 0          # open-loop unstable
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R, s=S)
    K_ref = np.linalg.solve(R, B.T @ P_ref + (0 if S is None else S.T))
    decay = -np.max(np.linalg.eigvals(A - B @ K_ref).real)
    T = 14.0 / decay                                      # e^{-2 decay T} ~ 1e-12
    sol = tv_clqr(A, B, Q, R, np.zeros((nx, nx)), 0.0, T, S_of_t=S)
    np.testing.assert_allclose(sol.P(0.0), P_ref, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(sol.K(0.0), K_ref, rtol=1e-6, atol=1e-7)
    K2, P2 = clqr(A, B, Q, R, S)
    np.testing.assert_allclose(P2, P_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(K2, K_ref, rtol=1e-10, atol=1e-12)


def test_tv_clqr_not_positive_definite():
    with pytest.raises(NotPositiveDefiniteError) as exc:
        tv_clqr(A_DI, B_DI, Q_DI, lambda t: np.array([[1.0 if t > 0.5 else -2.0]]),
                np.eye(2), 0.0, 1.0)
    assert exc.value.k is None and exc.value.t <= 0.5
    assert exc.value.min_eig == -2.0


# ---------------------------------------------------------------------------
# affine LQ on a time-varying system with cross weight
# ---------------------------------------------------------------------------

NX, NU, T0, TF = 3, 2, 0.0, 2.0
_rng = np.random.default_rng(7)
_A0, _A1 = _rng.standard_normal((NX, NX)), 0.5 * _rng.standard_normal((NX, NX))
_B0, _B1 = _rng.standard_normal((NX, NU)), 0.5 * _rng.standard_normal((NX, NU))
_S = 0.2 * _rng.standard_normal((NX, NU))
_P_T = np.diag([2.0, 1.0, 0.5])
_r_T = _rng.standard_normal(NX)


def A_t(t):
    return _A0 + np.sin(2 * t) * _A1


def B_t(t):
    return _B0 + np.cos(3 * t) * _B1


def Q_t(t):
    return np.diag([1.0 + 0.5 * np.sin(t), 2.0, 0.5])


def R_t(t):
    return np.array([[1.0 + 0.3 * t, 0.2], [0.2, 0.8]])


def S_t(t):
    return (1.0 - 0.3 * t) * _S


def a_t(t):
    return np.array([np.cos(t), 1.0, -0.5 * t])


def b_t(t):
    return np.array([0.5, np.sin(4 * t)])


def _cost(u_of_t):
    """Independent quadrature of J for an input signal (x(t0) = 0)."""
    def rhs(t, y):
        x, u = y[:NX], u_of_t(t)
        l = 0.5 * x @ Q_t(t) @ x + x @ S_t(t) @ u + 0.5 * u @ R_t(t) @ u \
            + a_t(t) @ x + b_t(t) @ u
        return np.concatenate((A_t(t) @ x + B_t(t) @ u, [l]))
    y = solve_ivp(rhs, (T0, TF), np.zeros(NX + 1), method="DOP853",
                  rtol=1e-11, atol=1e-12).y[:, -1]
    xT = y[:NX]
    return y[NX] + 0.5 * xT @ _P_T @ xT + _r_T @ xT


@pytest.fixture(scope="module")
def clq():
    return solve_clq(A_t, B_t, Q_t, R_t, a_t, b_t, _P_T, _r_T, T0, TF, S_of_t=S_t)


def test_solve_clq_shapes_and_self_consistency(clq):
    assert isinstance(clq, CLQSolution)
    ts = np.linspace(T0, TF, 7)
    assert clq.z(ts).shape == (7, NX) and clq.v(ts).shape == (7, NU)
    assert clq.P(ts).shape == (7, NX, NX) and clq.r(ts).shape == (7, NX)
    assert clq.z(1.0).shape == (NX,) and clq.v(1.0).shape == (NU,)
    np.testing.assert_allclose(clq.z(T0), 0.0, atol=1e-14)
    np.testing.assert_allclose(clq.P(TF), _P_T, atol=1e-14)
    np.testing.assert_allclose(clq.r(TF), _r_T, atol=1e-14)
    # optimal value (backward pass) = cost of (z, v) = half the linear part
    assert clq.value < 0
    assert clq.cost == pytest.approx(clq.value, rel=1e-7)
    assert clq.linear_cost == pytest.approx(2 * clq.value, rel=1e-7)
    # v is the affine feedback law
    for t in ts:
        ff = np.linalg.solve(R_t(t), B_t(t).T @ clq.r(t) + b_t(t))
        np.testing.assert_allclose(clq.v(t), -clq.K(t) @ clq.z(t) - ff, atol=1e-12)


def test_solve_clq_first_order_optimality(clq):
    """Independent costate: -lam' = A^T lam + Q z + S v + a, lam(T) = P_T z(T) + r_T;
    optimality requires R v + S^T z + b + B^T lam = 0, and lam = P z + r."""
    # z solves the dynamics driven by v (independent forward simulation)
    zs = solve_ivp(lambda t, x: A_t(t) @ x + B_t(t) @ clq.v(t), (T0, TF), np.zeros(NX),
                   method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True)
    ts = np.linspace(T0, TF, 11)
    np.testing.assert_allclose(zs.sol(ts).T, clq.z(ts), atol=1e-7)

    zT = clq.z(TF)
    lam = solve_ivp(lambda t, l: -(A_t(t).T @ l + Q_t(t) @ clq.z(t) + S_t(t) @ clq.v(t)
                                   + a_t(t)),
                    (TF, T0), _P_T @ zT + _r_T, method="DOP853", rtol=1e-10, atol=1e-12,
                    dense_output=True)
    scale = np.abs(clq.v(ts)).max()
    assert scale > 0.1
    for t in ts:
        l = lam.sol(t)
        resid = R_t(t) @ clq.v(t) + S_t(t).T @ clq.z(t) + b_t(t) + B_t(t).T @ l
        assert np.abs(resid).max() < 1e-6 * scale
        np.testing.assert_allclose(l, clq.P(t) @ clq.z(t) + clq.r(t), atol=1e-6)


def test_solve_clq_is_minimal_under_perturbations(clq):
    J0 = _cost(clq.v)
    assert J0 == pytest.approx(clq.value, rel=1e-7, abs=1e-9)
    eps = 1e-2
    for w in (lambda t: np.array([1.0, 0.0]),
              lambda t: np.array([np.sin(3 * t), np.cos(t) - 0.5])):
        Jp = _cost(lambda t: clq.v(t) + eps * w(t))
        Jm = _cost(lambda t: clq.v(t) - eps * w(t))
        first = (Jp - Jm) / (2 * eps)                 # first variation: 0
        second = (Jp - 2 * J0 + Jm) / eps ** 2        # second variation: > 0
        # compare with the size of the gradient the linear terms alone would give
        lin_scale = abs(_cost(lambda t: w(t)) - _cost(lambda t: 0 * w(t)))
        assert abs(first) < 1e-6 * max(1.0, lin_scale)
        assert second > 1e-2
        assert Jp > J0 and Jm > J0


def test_solve_clq_matches_fine_discretization(clq):
    """Forward-Euler discretization solved with solve_lq: O(h) convergence."""
    errs = []
    for N in (500, 1000):
        h = (TF - T0) / N
        ts = T0 + h * np.arange(N)
        A = np.array([np.eye(NX) + h * A_t(t) for t in ts])
        B = np.array([h * B_t(t) for t in ts])
        d = solve_lq(A, B, np.array([h * Q_t(t) for t in ts]),
                     np.array([h * R_t(t) for t in ts]),
                     np.array([h * a_t(t) for t in ts]), np.array([h * b_t(t) for t in ts]),
                     _P_T, _r_T, S=np.array([h * S_t(t) for t in ts]))
        errs.append(max(np.abs(d.dU - clq.v(ts)).max(),
                        np.abs(d.dX - clq.z(np.append(ts, TF))).max()))
        assert d.value == pytest.approx(clq.value, rel=20 * h)
    assert errs[1] < 0.02
    assert 1.7 < errs[0] / errs[1] < 2.3             # first-order convergence


def test_solve_clq_constant_data_and_defaults():
    # double integrator, steer the terminal state through r_T only
    sol = solve_clq(A_DI, B_DI, Q_DI, R_DI, None, None, P_DI, np.array([1.0, 0.0]),
                    0.0, 3.0)
    assert sol.cost == pytest.approx(sol.value, rel=1e-7)
    assert sol.value < 0
    np.testing.assert_allclose(sol.P(0.0), P_DI, atol=1e-6)     # P_T = CARE solution


# ---------------------------------------------------------------------------
# the compiled ODE sweeps of continuous PRONTO against scipy
# ---------------------------------------------------------------------------

from scipy.integrate import solve_ivp as _ivp  # noqa: E402

from vitraj.dynamics import continuous_ode  # noqa: E402
from vitraj.dynamics.piecewise import Piecewise  # noqa: E402

_TK = np.linspace(T0, TF, 201)


def _pp(fn):
    return Piecewise.spline(_TK, np.array([np.ravel(fn(t)) for t in _TK]))


@pytest.fixture(params=["compiled", "scipy"])
def sweeps(request, monkeypatch):
    """The sweeps, compiled and in their scipy fallback (no C library)."""
    if request.param == "compiled":
        if continuous_ode._library() is None:
            pytest.skip("no C compiler")
    else:
        monkeypatch.setattr(continuous_ode, "_LIB", False)
    return continuous_ode


def _sweep_data():
    """The module's time-varying LQ problem on the knots: its A, B, a, b as the splines
    of their knot values (the reference solves the same interpolated problem)."""
    return dict(A=_pp(A_t), B=_pp(B_t), a=_pp(a_t), b=_pp(b_t), Q=_pp(Q_t), R=_pp(R_t), S=_pp(S_t))


def test_backward_and_forward_sweeps_solve_the_lq_problem(sweeps):
    d = _sweep_data()
    Y, DY, info = sweeps.backward(_TK, d["A"], d["B"], d["a"], d["b"], _r_T, 1e-10, 1e-12, Q=d["Q"], R=d["R"],
                                  S=d["S"], P_T=_P_T)
    ref = solve_clq(lambda t: d["A"].at(t).reshape(NX, NX), lambda t: d["B"].at(t).reshape(NX, NU),
                    lambda t: d["Q"].at(t).reshape(NX, NX), lambda t: d["R"].at(t).reshape(NU, NU), d["a"].at,
                    d["b"].at, _P_T, _r_T, T0, TF, S_of_t=lambda t: d["S"].at(t).reshape(NX, NU), rtol=1e-12,
                    atol=1e-13, max_step=0.01)
    nP = NX * NX
    np.testing.assert_allclose(Y[:, :nP].reshape(-1, NX, NX), ref.P(_TK), atol=1e-8)
    np.testing.assert_allclose(Y[:, nP:nP + NX], ref.r(_TK), atol=1e-8)
    assert Y[0, -1] == pytest.approx(ref.value, rel=1e-8)
    # the slopes are the right-hand side at the knots: Hermite interpolants match between knots
    mid = 0.5 * (_TK[1:] + _TK[:-1])
    P_pp = Piecewise.hermite(_TK, Y[:, :nP], DY[:, :nP])
    r_pp = Piecewise.hermite(_TK, Y[:, nP:nP + NX], DY[:, nP:nP + NX])
    err_hermite = np.abs(P_pp(mid).reshape(-1, NX, NX) - ref.P(mid)).max()
    err_linear = np.abs(Piecewise.linear(_TK, Y[:, :nP])(mid).reshape(-1, NX, NX) - ref.P(mid)).max()
    assert err_hermite < 1e-4 and err_hermite < 1e-2 * err_linear, (err_hermite, err_linear)
    Z, V, _ = sweeps.forward(_TK, d["A"], d["B"], d["R"], d["b"], P_pp, r_pp, 1e-10, 1e-12, S=d["S"])
    np.testing.assert_allclose(Z, ref.z(_TK), atol=1e-6)
    np.testing.assert_allclose(V, ref.v(_TK), atol=1e-5)
    if info.compiled:
        assert 0 < info.max_err <= 1.0 and info.steps >= len(_TK) - 1  # error control, every knot a step end


def test_costate_and_tangent_sweeps_against_solve_ivp(sweeps):
    d = _sweep_data()
    K = _pp(lambda t: np.linalg.solve(R_t(t), B_t(t).T))
    Y, _, _ = sweeps.backward(_TK, d["A"], d["B"], d["a"], d["b"], _r_T, 1e-10, 1e-12, K=K)

    def costate(t, lam):
        At, Bt, Kt = d["A"].at(t).reshape(NX, NX), d["B"].at(t).reshape(NX, NU), K.at(t).reshape(NU, NX)
        return -((At - Bt @ Kt).T @ lam + d["a"].at(t) - Kt.T @ d["b"].at(t))
    ref = _ivp(costate, (TF, T0), _r_T, t_eval=_TK[::-1], rtol=1e-12, atol=1e-13, method="DOP853")
    np.testing.assert_allclose(Y, ref.y.T[::-1], atol=1e-8)
    beta, nu = _pp(lambda t: np.array([np.sin(t), t, 1.0 + t])), _pp(lambda t: np.array([np.cos(2 * t), 0.3]))
    Z, _ = sweeps.tangent(_TK, d["A"], d["B"], K, beta, nu, 1e-10, 1e-13)

    def tangent(t, z):
        At, Bt, Kt = d["A"].at(t).reshape(NX, NX), d["B"].at(t).reshape(NX, NU), K.at(t).reshape(NU, NX)
        return At @ z + Bt @ (nu.at(t) + Kt @ (beta.at(t) - z))
    ref = _ivp(tangent, (T0, TF), beta.at(T0), t_eval=_TK, rtol=1e-12, atol=1e-13, method="DOP853")
    np.testing.assert_allclose(Z, ref.y.T, atol=1e-8)


def test_backward_sweep_stops_at_the_finite_escape(sweeps):
    """x' = u, Q = -1, R = 1, P(T) = 0: P(t) = -tan(T - t) escapes at T - pi/2."""
    t = np.linspace(0.0, 3.0, 61)
    one, zero = Piecewise.constant(t, [1.0]), Piecewise.constant(t, [0.0])
    with pytest.raises(continuous_ode.SweepError) as info:
        sweeps.backward(t, zero, one, zero, zero, [0.0], 1e-10, 1e-12, Q=Piecewise.constant(t, [-1.0]), R=one,
                        P_T=[[0.0]], bound=1e6)
    assert info.value.code == continuous_ode.ESCAPE
    assert info.value.t == pytest.approx(3.0 - np.pi / 2, abs=1e-3)
    # with Q = +1 the same sweep exists: P(t) = tanh(T - t)
    Y, _, _ = sweeps.backward(t, zero, one, zero, zero, [0.0], 1e-10, 1e-12, Q=one, R=one, P_T=[[0.0]], bound=1e6)
    np.testing.assert_allclose(Y[:, 0], np.tanh(3.0 - t), atol=1e-8)
