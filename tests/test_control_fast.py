"""The compiled Riccati/LQ runtime against the numpy reference implementations."""

import numpy as np
import pytest

from vitraj.control import NotPositiveDefiniteError, solve_lq, tv_dlqr
from vitraj.control.fast import closed_loop_adjoint, riccati


def _problem(N=30, nx=5, nu=2, seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.normal(size=(N, nx, nx))
    B = rng.normal(size=(N, nx, nu))
    M = rng.normal(size=(N, nx + nu, nx + nu))
    W = np.einsum("nij,nkj->nik", M, M) + 0.1 * np.eye(nx + nu)
    Q, S, R = W[:, :nx, :nx], W[:, :nx, nx:], W[:, nx:, nx:]
    return A, B, Q, R, S, np.eye(nx), rng.normal(size=(N, nx)), rng.normal(size=(N, nu)), rng.normal(size=nx)


def test_riccati_and_affine_lq_match_numpy():
    A, B, Q, R, S, PN, a, b, rN = _problem()
    ref = solve_lq(A, B, Q, R, a, b, PN, rN, S=S)
    out = riccati(A, B, Q, R, PN, S=S, a=a, b=b, r_N=rN)
    for key in ("K", "P", "C", "r", "dX", "dU"):
        np.testing.assert_allclose(out[key], getattr(ref, key), rtol=1e-9, atol=1e-10)
    K, P = tv_dlqr(A, B, Q, R, PN, S=S)
    np.testing.assert_allclose(riccati(A, B, Q, R, PN, S=S)["K"], K, rtol=1e-9, atol=1e-10)


def test_not_positive_definite_step():
    A, B, Q, R, S, PN, a, b, rN = _problem(N=10, nx=3, nu=1)
    B = np.zeros_like(B)
    R = np.ones((10, 1, 1))
    R[6] = -0.5
    with pytest.raises(NotPositiveDefiniteError) as info:
        riccati(A, B, Q, R, PN, a=a, b=b, r_N=rN)
    assert info.value.k == 6


def test_closed_loop_adjoint():
    A, B, Q, R, S, PN, a, b, rN = _problem(N=12)
    K = np.random.default_rng(1).normal(size=(12, B.shape[2], A.shape[1]))
    z = closed_loop_adjoint(A, B, K, a, b, rN)
    ref = np.empty_like(z)
    ref[-1] = rN
    for k in range(11, -1, -1):
        ref[k] = a[k] - K[k].T @ b[k] + (A[k] - B[k] @ K[k]).T @ ref[k + 1]
    np.testing.assert_allclose(z, ref, rtol=1e-12, atol=1e-12)
