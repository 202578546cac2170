"""The stage-wise equality-constrained LQ solve against a dense KKT solve (numpy)."""

import numpy as np
import pytest

from vitraj.optimize.equality_lq import solve_equality_lq, stage_elimination


def _random_problem(rng, N=7, nx=4, nU=3):
    A = rng.normal(size=(N, nx, nx)) * 0.5 + np.eye(nx)
    B = rng.normal(size=(N, nx, nU))
    H = []
    for _ in range(N):
        M = rng.normal(size=(nx + nU, nx + nU))
        H.append(M @ M.T + 0.1 * np.eye(nx + nU))
    H = np.array(H)
    Q, S, R = H[:, :nx, :nx], H[:, :nx, nx:], H[:, nx:, nx:]
    M = rng.normal(size=(nx, nx))
    P = M @ M.T + np.eye(nx)
    a, b, rN = rng.normal(size=(N, nx)), rng.normal(size=(N, nU)), rng.normal(size=nx)
    return A, B, Q, S, R, P, a, b, rN


def _dense_kkt(A, B, Q, S, R, P, a, b, rN, rows, curvature=None, theta=1.0):
    """Variables (z_0..z_N, v_0..v_{N-1}); equality rows: z_0 = 0, dynamics, stage rows."""
    N, nx, nU = A.shape[0], A.shape[1], B.shape[2]
    nz = (N + 1) * nx + N * nU
    zi = lambda k: slice(k * nx, (k + 1) * nx)
    vi = lambda k: slice((N + 1) * nx + k * nU, (N + 1) * nx + (k + 1) * nU)
    H, g = np.zeros((nz, nz)), np.zeros(nz)
    for k in range(N):
        q, s, r = Q[k], S[k], R[k]
        if curvature is not None:
            q, s, r = q + theta * curvature[0][k], s + theta * curvature[1][k], r + theta * curvature[2][k]
        H[zi(k), zi(k)] += q
        H[zi(k), vi(k)] += s
        H[vi(k), zi(k)] += s.T
        H[vi(k), vi(k)] += r
        g[zi(k)] += a[k]
        g[vi(k)] += b[k]
    H[zi(N), zi(N)] += P
    g[zi(N)] += rN
    E, e = [], []
    row = np.zeros((nx, nz)); row[:, zi(0)] = np.eye(nx); E.append(row); e.append(np.zeros(nx))
    for k in range(N):
        row = np.zeros((nx, nz))
        row[:, zi(k + 1)] = np.eye(nx); row[:, zi(k)] = -A[k]; row[:, vi(k)] = -B[k]
        E.append(row); e.append(np.zeros(nx))
    for k, (Cx, Cu, r) in rows.items():
        row = np.zeros((len(r), nz)); row[:, zi(k)] = Cx; row[:, vi(k)] = Cu
        E.append(row); e.append(np.asarray(r, float))
    E, e = np.vstack(E), np.concatenate(e)
    K = np.block([[H, E.T], [E, np.zeros((len(E), len(E)))]])
    sol = np.linalg.solve(K, np.concatenate([-g, e]))[:nz]
    return sol[:(N + 1) * nx].reshape(N + 1, nx), sol[(N + 1) * nx:].reshape(N, nU)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_dense_kkt(seed):
    rng = np.random.default_rng(seed)
    A, B, Q, S, R, P, a, b, rN = _random_problem(rng)
    nx, nU = A.shape[1], B.shape[2]
    rows = {1: (rng.normal(size=(1, nx)), rng.normal(size=(1, nU)), rng.normal(size=1)),
            3: (rng.normal(size=(2, nx)), rng.normal(size=(2, nU)), rng.normal(size=2)),
            4: (rng.normal(size=(1, nx)), rng.normal(size=(1, nU)), np.zeros(1))}
    sol = solve_equality_lq(A, B, Q, R, P, S=S, a=a, b=b, r_N=rN, rows=rows)
    dX, dU = _dense_kkt(A, B, Q, S, R, P, a, b, rN, rows)
    assert sol["constrained"] == [1, 3, 4]
    np.testing.assert_allclose(sol["dX"], dX, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(sol["dU"], dU, rtol=1e-8, atol=1e-9)
    for k, (Cx, Cu, r) in rows.items():
        np.testing.assert_allclose(Cx @ sol["dX"][k] + Cu @ sol["dU"][k], r, atol=1e-9)
    # without rows, the same problem differs (the rows bind)
    free = solve_equality_lq(A, B, Q, R, P, S=S, a=a, b=b, r_N=rN)
    assert np.abs(free["dU"] - sol["dU"]).max() > 1e-3


def test_matches_dense_kkt_with_curvature():
    rng = np.random.default_rng(5)
    A, B, Q, S, R, P, a, b, rN = _random_problem(rng)
    N, nx, nU = A.shape[0], A.shape[1], B.shape[2]
    # an indefinite curvature that the stage rows make harmless on the reduced space
    QX = rng.normal(size=(N, nx, nx)) * 0.1
    QX = QX + np.swapaxes(QX, 1, 2)
    SX = rng.normal(size=(N, nx, nU)) * 0.1
    RX = rng.normal(size=(N, nU, nU)) * 0.1
    RX = RX + np.swapaxes(RX, 1, 2)
    rows = {2: (rng.normal(size=(1, nx)), rng.normal(size=(1, nU)), rng.normal(size=1))}
    sol = solve_equality_lq(A, B, Q, R, P, S=S, a=a, b=b, r_N=rN, curvature=(QX, SX, RX), theta=0.5, rows=rows)
    dX, dU = _dense_kkt(A, B, Q, S, R, P, a, b, rN, rows, curvature=(QX, SX, RX), theta=0.5)
    np.testing.assert_allclose(sol["dX"], dX, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(sol["dU"], dU, rtol=1e-8, atol=1e-9)


def test_rank_deficient_stage_is_left_free():
    assert stage_elimination(np.ones((2, 3)), np.array([[1.0, 2.0], [2.0, 4.0]]), np.zeros(2)) is None
    G, h, Np = stage_elimination(np.ones((1, 3)), np.array([[3.0, 4.0]]), np.array([5.0]))
    np.testing.assert_allclose(np.array([[3.0, 4.0]]) @ Np, 0.0, atol=1e-14)
    np.testing.assert_allclose(np.array([3.0, 4.0]) @ h, 5.0)
