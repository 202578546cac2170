"""Tests of vitraj.control.discrete against independent references."""

import numpy as np
import pytest
import scipy.linalg

from vitraj.control import (
    LQSolution,
    NotPositiveDefiniteError,
    dlqr,
    solve_lq,
    tv_dlqr,
)


def _random_system(rng, nx, nu, scale=0.6):
    A = scale * rng.standard_normal((nx, nx))
    A += np.diag(np.linspace(0.9, 1.3, nx))      # some unstable modes
    B = rng.standard_normal((nx, nu))
    return A, B


def _spd(rng, n, shift=0.5):
    X = rng.standard_normal((n, n))
    return X @ X.T / n + shift * np.eye(n)


def _tv_problem(rng, N, nx, nu):
    """Random time-varying problem with S != 0 and a jointly PD stage weight."""
    A = np.eye(nx) + 0.3 * rng.standard_normal((N, nx, nx))
    B = rng.standard_normal((N, nx, nu))
    Q = np.empty((N + 1, nx, nx))
    R = np.empty((N, nu, nu))
    S = np.empty((N, nx, nu))
    for k in range(N):
        W = _spd(rng, nx + nu, shift=0.3)       # [[Q, S], [S^T, R]] > 0
        Q[k], S[k], R[k] = W[:nx, :nx], W[:nx, nx:], W[nx:, nx:]
    Q[N] = np.nan                               # Q_N must be ignored
    a = rng.standard_normal((N, nx))
    b = rng.standard_normal((N, nu))
    P_N = _spd(rng, nx)
    r_N = rng.standard_normal(nx)
    return A, B, Q, R, S, a, b, P_N, r_N


def _kkt_reference(A, B, Q, R, S, a, b, P_N, r_N):
    """Dense KKT solve of the LQ problem over all (x_0..x_N, u_0..u_{N-1})."""
    N, nx, nu = B.shape
    nX, nU = (N + 1) * nx, N * nu
    nv = nX + nU
    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    xi = lambda k: slice(k * nx, (k + 1) * nx)              # noqa: E731
    ui = lambda k: slice(nX + k * nu, nX + (k + 1) * nu)    # noqa: E731
    for k in range(N):
        H[xi(k), xi(k)] = Q[k]
        H[ui(k), ui(k)] = R[k]
        H[xi(k), ui(k)] = S[k]
        H[ui(k), xi(k)] = S[k].T
        g[xi(k)] = a[k]
        g[ui(k)] = b[k]
    H[xi(N), xi(N)] = P_N
    g[xi(N)] = r_N
    nc = (N + 1) * nx
    C = np.zeros((nc, nv))
    C[0:nx, xi(0)] = np.eye(nx)                              # x_0 = 0
    for k in range(N):
        rows = slice((k + 1) * nx, (k + 2) * nx)             # x_{k+1} - A x_k - B u_k = 0
        C[rows, xi(k + 1)] = np.eye(nx)
        C[rows, xi(k)] = -A[k]
        C[rows, ui(k)] = -B[k]
    KKT = np.block([[H, C.T], [C, np.zeros((nc, nc))]])
    sol = np.linalg.solve(KKT, np.concatenate([-g, np.zeros(nc)]))
    w, mu = sol[:nv], sol[nv:]
    X = w[:nX].reshape(N + 1, nx)
    U = w[nX:].reshape(N, nu)
    lam = -mu.reshape(N + 1, nx)        # lam_k = dV_k/dx at x_k (k >= 1)
    J = 0.5 * w @ H @ w + g @ w
    return X, U, lam, J


def test_dlqr_matches_scipy_with_cross_term():
    rng = np.random.default_rng(1)
    nx, nu = 4, 2
    A, B = _random_system(rng, nx, nu)
    W = _spd(rng, nx + nu)
    Q, S, R = W[:nx, :nx], W[:nx, nx:], W[nx:, nx:]
    K, P = dlqr(A, B, Q, R, S)
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)
    K_ref = np.linalg.solve(R + B.T @ P_ref @ B, B.T @ P_ref @ A + S.T)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(K, K_ref, rtol=1e-10, atol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0   # stabilizing


@pytest.mark.parametrize("with_S", [False, True])
def test_tv_dlqr_long_horizon_converges_to_dare(with_S):
    rng = np.random.default_rng(2)
    nx, nu, N = 4, 2, 400
    A, B = _random_system(rng, nx, nu)
    if with_S:
        W = _spd(rng, nx + nu)
        Q, S, R = W[:nx, :nx], W[:nx, nx:], W[nx:, nx:]
    else:
        Q, S, R = np.diag([1.0, 2.0, 0.5, 1.0]), None, np.diag([0.3, 1.0])
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)
    H = B.T @ P_ref @ A + (0 if S is None else S.T)
    K_ref = np.linalg.solve(R + B.T @ P_ref @ B, H)

    As = np.broadcast_to(A, (N, nx, nx))
    Bs = np.broadcast_to(B, (N, nx, nu))
    Ss = None if S is None else np.broadcast_to(S, (N, nx, nu))
    K, P = tv_dlqr(As, Bs, Q, R, np.zeros((nx, nx)), S=Ss)
    assert K.shape == (N, nu, nx) and P.shape == (N + 1, nx, nx)
    np.testing.assert_allclose(K[0], K_ref, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(P[0], P_ref, rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(P[0], P[0].T)      # symmetrized exactly
    np.testing.assert_array_equal(P[N], 0.0)


def test_tv_dlqr_single_step_by_hand():
    rng = np.random.default_rng(3)
    nx, nu = 3, 2
    A, B = _random_system(rng, nx, nu)
    Q, R, P_N = _spd(rng, nx), _spd(rng, nu), _spd(rng, nx)
    S = 0.1 * rng.standard_normal((nx, nu))
    K, P = tv_dlqr(A[None], B[None], Q, R, P_N, S=S[None])
    G = R + B.T @ P_N @ B
    K_ref = np.linalg.solve(G, B.T @ P_N @ A + S.T)
    P_ref = Q + A.T @ P_N @ A - K_ref.T @ G @ K_ref
    np.testing.assert_allclose(K[0], K_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P[0], 0.5 * (P_ref + P_ref.T), rtol=1e-12, atol=1e-12)


def test_solve_lq_matches_dense_kkt():
    rng = np.random.default_rng(4)
    N, nx, nu = 12, 4, 2
    A, B, Q, R, S, a, b, P_N, r_N = _tv_problem(rng, N, nx, nu)
    sol = solve_lq(A, B, Q, R, a, b, P_N, r_N, S=S)
    assert isinstance(sol, LQSolution)
    X_ref, U_ref, lam_ref, J_ref = _kkt_reference(A, B, Q, R, S, a, b, P_N, r_N)

    scale = np.abs(X_ref).max()
    assert scale > 0.1
    np.testing.assert_allclose(sol.dX, X_ref, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(sol.dU, U_ref, rtol=0, atol=1e-9 * np.abs(U_ref).max())
    assert sol.dX.shape == (N + 1, nx) and sol.dU.shape == (N, nu)
    assert sol.K.shape == (N, nu, nx) and sol.C.shape == (N, nu)
    assert sol.P.shape == (N + 1, nx, nx) and sol.r.shape == (N + 1, nx)
    # the multipliers are the value-function gradients: lam_k = P_k x_k + r_k
    lam = np.einsum("kij,kj->ki", sol.P, sol.dX) + sol.r
    np.testing.assert_allclose(lam[1:], lam_ref[1:], rtol=0,
                               atol=1e-9 * np.abs(lam_ref).max())
    # feedback law and values
    np.testing.assert_allclose(
        sol.dU, -np.einsum("kij,kj->ki", sol.K, sol.dX[:-1]) - sol.C, atol=1e-12)
    assert sol.value == pytest.approx(J_ref, rel=1e-9)
    assert sol.cost() == pytest.approx(J_ref, rel=1e-9)
    assert sol.linear_cost() == pytest.approx(2 * J_ref, rel=1e-9)
    assert J_ref < 0
    # the feedback gains are the plain tv_dlqr gains
    K2, P2 = tv_dlqr(A, B, Q, R, P_N, S=S)
    np.testing.assert_allclose(sol.K, K2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sol.P, P2, rtol=1e-12, atol=1e-12)


def test_solve_lq_optional_terms_and_constant_weights():
    rng = np.random.default_rng(5)
    N, nx, nu = 8, 3, 1
    A = np.eye(nx) + 0.3 * rng.standard_normal((N, nx, nx))
    B = rng.standard_normal((N, nx, nu))
    Q, R, P_N = np.eye(nx), 2.0 * np.eye(nu), np.eye(nx)
    a = rng.standard_normal((N, nx))
    sol = solve_lq(A, B, Q, R, a, None, P_N, None)
    X_ref, U_ref, _, J_ref = _kkt_reference(
        A, B, np.broadcast_to(Q, (N, nx, nx)), np.broadcast_to(R, (N, nu, nu)),
        np.zeros((N, nx, nu)), a, np.zeros((N, nu)), P_N, np.zeros(nx))
    np.testing.assert_allclose(sol.dX, X_ref, atol=1e-10)
    np.testing.assert_allclose(sol.dU, U_ref, atol=1e-10)
    assert sol.value == pytest.approx(J_ref, rel=1e-10)
    # pure quadratic problem: zero solution
    sol0 = solve_lq(A, B, Q, R, None, None, P_N, None)
    assert np.all(sol0.dX == 0) and np.all(sol0.dU == 0) and sol0.value == 0


def test_results_do_not_alias_between_calls():
    rng = np.random.default_rng(6)
    N, nx, nu = 10, 3, 2
    p1 = _tv_problem(rng, N, nx, nu)
    p2 = _tv_problem(rng, N, nx, nu)
    s1 = solve_lq(*p1[:4], *p1[5:], S=p1[4])
    saved = {k: np.copy(getattr(s1, k)) for k in ("dX", "dU", "K", "C", "P", "r")}
    c1 = s1.cost()
    K1, P1 = tv_dlqr(*p1[:4], p1[7], S=p1[4])
    K1c, P1c = K1.copy(), P1.copy()
    solve_lq(*p2[:4], *p2[5:], S=p2[4])
    tv_dlqr(*p2[:4], p2[7], S=p2[4])
    for k, v in saved.items():
        np.testing.assert_array_equal(getattr(s1, k), v)
    assert s1.cost() == c1
    np.testing.assert_array_equal(K1, K1c)
    np.testing.assert_array_equal(P1, P1c)


def test_not_positive_definite_error_step_index():
    N, nx, nu, bad = 10, 3, 2, 6
    A = np.broadcast_to(np.eye(nx), (N, nx, nx))
    B = np.zeros((N, nx, nu))                    # no coupling: Gamma_k = R_k
    R = np.broadcast_to(np.eye(nu), (N, nu, nu)).copy()
    R[bad] = np.diag([1.0, -0.5])
    R[2] = np.diag([-3.0, 1.0])                  # never reached (backward pass)
    with pytest.raises(NotPositiveDefiniteError) as exc:
        tv_dlqr(A, B, np.eye(nx), R, np.eye(nx))
    assert exc.value.k == bad
    assert exc.value.min_eig == pytest.approx(-0.5)
    assert isinstance(exc.value, np.linalg.LinAlgError)
    assert isinstance(exc.value, ValueError)
    with pytest.raises(NotPositiveDefiniteError) as exc2:
        solve_lq(A, B, np.eye(nx), R, np.ones((N, nx)), np.ones((N, nu)),
                 np.eye(nx), np.ones(nx))
    assert exc2.value.k == bad


def test_indefinite_R_is_fine_when_gamma_is_positive_definite():
    # R < 0 but B^T P B dominates: Gamma = -0.1 + 1 * P > 0
    N = 5
    A = np.ones((N, 1, 1))
    B = np.ones((N, 1, 1))
    K, P = tv_dlqr(A, B, np.ones((1, 1)), -0.1 * np.ones((1, 1)), np.ones((1, 1)))
    G = -0.1 + P[1:, 0, 0]
    assert np.all(G > 0)
    np.testing.assert_allclose(K[:, 0, 0], P[1:, 0, 0] / G)


def test_shape_validation():
    A = np.zeros((5, 2, 2))
    B = np.zeros((5, 2, 1))
    with pytest.raises(ValueError):
        tv_dlqr(A, B, np.eye(3), np.eye(1), np.eye(2))
    with pytest.raises(ValueError):
        tv_dlqr(A, np.zeros((4, 2, 1)), np.eye(2), np.eye(1), np.eye(2))
    with pytest.raises(ValueError):
        solve_lq(A, B, np.eye(2), np.eye(1), np.zeros((6, 2)), None, np.eye(2), None)


def _barrier_like_problem(seed, N=60, nx=4, nu=2, weight=1e12, r=1e-3):
    """An LQ problem positive semidefinite by construction whose state weights carry
    rank-one terms ``weight c c^T`` on half of the steps, as a log barrier's curvature
    near its bound does (1e12 against 1e-3), with a small input weight."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.standard_normal((N, nx, nx))
    B = rng.standard_normal((N, nx, nu))
    Q = np.empty((N, nx, nx))
    for k in range(N):
        c = rng.standard_normal(nx)
        Q[k] = 1e-3 * np.eye(nx) + weight * np.outer(c, c) * (rng.random() < 0.5)
    R = np.broadcast_to(r * np.eye(nu), (N, nu, nu)).copy()
    a, b = rng.standard_normal((N, nx)), rng.standard_normal((N, nu))
    return A, B, Q, R, a, b, 1e-3 * np.eye(nx), np.zeros(nx)


def _mp_lq(A, B, Q, R, a, b, P_N, r_N, dps=50):
    """The optimal value of the affine LQ problem by the textbook Riccati recursion and
    its forward pass in 50-digit arithmetic (mpmath): the reference where float64
    cancels."""
    import mpmath as mp

    mp.mp.dps = dps
    M = lambda x: mp.matrix(np.asarray(x).tolist())  # noqa: E731
    N, nx, nu = B.shape
    P, r = M(P_N), M(r_N.reshape(-1, 1))
    Ks, Cs = [None] * N, [None] * N
    for k in range(N - 1, -1, -1):
        Ak, Bk = M(A[k]), M(B[k])
        G = M(R[k]) + Bk.T * P * Bk
        H = Bk.T * P * Ak
        g = Bk.T * r + M(b[k].reshape(-1, 1))
        Gi = mp.inverse(G)
        K, C = Gi * H, Gi * g
        P = M(Q[k]) + Ak.T * P * Ak - H.T * K
        r = M(a[k].reshape(-1, 1)) + Ak.T * r - K.T * g
        Ks[k], Cs[k] = K, C
    x, J = mp.matrix(nx, 1), mp.mpf(0)
    for k in range(N):
        u = -(Ks[k] * x) - Cs[k]
        J += (x.T * M(Q[k]) * x)[0] / 2 + (u.T * M(R[k]) * u)[0] / 2 + (M(a[k]).T * x)[0] + (M(b[k]).T * u)[0]
        x = M(A[k]) * x + M(B[k]) * u
    J += (x.T * M(P_N) * x)[0] / 2 + (M(r_N).T * x)[0]
    return float(J)


def _lq_value(A, B, Q, R, a, b, P_N, r_N, dX, dU):
    """The LQ cost of ``(dX, dU)`` (½ convention), in float64."""
    quad = np.einsum("ki,kij,kj->", dX[:-1], Q, dX[:-1]) + np.einsum("ki,kij,kj->", dU, R, dU)
    return 0.5 * quad + np.einsum("ki,ki->", a, dX[:-1]) + np.einsum("ki,ki->", b, dU) \
        + 0.5 * dX[-1] @ P_N @ dX[-1] + r_N @ dX[-1]


def test_rounding_breaks_the_fast_form_on_barrier_like_problems():
    """Barrier-sized weights: the difference form ``Q + A'PA - K'GK`` cancels 1e12-sized
    terms and reports an indefinite Gamma on some of these problems. Which ones depends
    on the platform's rounding (seeds 5, 8, 14 on one machine; 0, 7, 8, 14, 15 of 30 on
    an AMD EPYC), so this asserts that some fail; the test below solves them all with
    the Joseph form."""
    failing = []
    for seed in range(30):
        try:
            solve_lq(*_barrier_like_problem(seed))
        except NotPositiveDefiniteError:
            failing.append(seed)
    assert len(failing) >= 2, failing


@pytest.mark.parametrize("seed", [5, 8, 14])
def test_stabilized_riccati_where_rounding_breaks_the_fast_form(seed):
    """The Joseph form solves the barrier-like problems (above) with every P_k positive
    semidefinite to rounding, a trajectory of the linear dynamics, and at least 95 % of
    the optimal decrease of the 50-digit recursion (the problem's condition, about 1e15,
    bounds how close a float64 solution can get)."""
    A, B, Q, R, a, b, P_N, r_N = _barrier_like_problem(seed)
    sol = solve_lq(A, B, Q, R, a, b, P_N, r_N, stabilized=True)
    for P in sol.P:
        ev = np.linalg.eigvalsh(P)
        assert ev.min() >= -1e-14 * ev.max()
    step = np.einsum("kij,kj->ki", A, sol.dX[:-1]) + np.einsum("kij,kj->ki", B, sol.dU)
    assert np.abs(sol.dX[1:] - step).max() <= 1e-9 * np.abs(sol.dX).max()
    best = _mp_lq(A, B, Q, R, a, b, P_N, r_N)
    assert best < 0
    assert _lq_value(A, B, Q, R, a, b, P_N, r_N, sol.dX, sol.dU) <= 0.95 * best
    # the compiled solver's stabilized option is this solve
    from vitraj.control.fast import riccati

    out = riccati(A, B, Q, R, P_N, a=a, b=b, r_N=r_N, stabilized=True)
    np.testing.assert_allclose(out["dU"], sol.dU, rtol=0, atol=1e-12 * np.abs(sol.dU).max())


def test_stabilized_riccati_matches_the_default_form():
    """On a well-conditioned problem the Joseph form and the default one agree, and
    both match the dense KKT solve."""
    rng = np.random.default_rng(3)
    A, B, Q, R, S, a, b, P_N, r_N = _tv_problem(rng, 25, 4, 2)
    fast = solve_lq(A, B, Q, R, a, b, P_N, r_N, S=S)
    stab = solve_lq(A, B, Q, R, a, b, P_N, r_N, S=S, stabilized=True)
    X, U, _, J = _kkt_reference(A, B, Q, R, S, a, b, P_N, r_N)
    np.testing.assert_allclose(stab.dU, U, atol=1e-9 * np.abs(U).max())
    np.testing.assert_allclose(stab.dX, fast.dX, atol=1e-10 * np.abs(X).max())
    np.testing.assert_allclose(stab.P, fast.P, atol=1e-10 * np.abs(fast.P).max())
    np.testing.assert_allclose(stab.K, fast.K, atol=1e-10 * np.abs(fast.K).max())
    assert stab.value == pytest.approx(J, rel=1e-9)
