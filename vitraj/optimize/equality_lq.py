"""Discrete LQ problems with stage-wise linear equality constraints, by eliminating
input directions (docs/constraints.md §4, "Active rows as equality constraints").

Problem (cost convention ½, state ``z_k`` (nx), input ``v_k`` (nU), ``z_0 = 0``)::

    min  sum_k ( a_k.z_k + b_k.v_k + ½ [z_k; v_k]^T [[Q_k, S_k], [S_k^T, R_k]] [z_k; v_k] )
         + r_N.z_N + ½ z_N^T P z_N
    s.t. z_{k+1} = A_k z_k + B_k v_k,
         Cx_k z_k + Cu_k v_k = r_k          (on the stages that carry rows)

with ``Q, S, R`` optionally plus ``theta`` times curvature blocks, as in
:func:`vitraj.control.fast.riccati`. On a constrained stage, with ``Cu^+`` the
pseudo-inverse of ``Cu`` (full row rank required), every admissible input is
``v = h - G z + N w`` with ``G = Cu^+ Cx``, ``h = Cu^+ r`` and ``N = I - Cu^+ Cu`` the
orthogonal projector on ``ker Cu``. A particular solution ``(z^p, v^p)`` (``w = 0``) is
simulated forward; the rest ``(z - z^p, w)`` is an unconstrained LQ problem with
``A - B G``, ``B N`` and the blocks transformed by ``T = [[I, 0], [-G, N]]``
(``T^T H T``), with ``I - N`` added to the transformed ``R`` so that ``Gamma_k`` stays
positive definite in the eliminated directions (``w`` there moves nothing, so it is 0).
"""

from __future__ import annotations

import numpy as np

from ..control.fast import riccati

__all__ = ["stage_elimination", "solve_equality_lq"]


def stage_elimination(Cx, Cu, r, rank_tol=1e-9):
    """``(G, h, N)`` of one stage's rows ``Cx z + Cu v = r`` (see the module docstring),
    or None when ``Cu`` is not of full row rank (its smallest singular value below
    ``rank_tol`` times its largest)."""
    Cu = np.atleast_2d(Cu)
    sv = np.linalg.svd(Cu, compute_uv=False)
    if sv.size == 0 or sv[-1] <= rank_tol * sv[0] or len(sv) < Cu.shape[0]:
        return None
    pinv = np.linalg.pinv(Cu)
    return pinv @ np.atleast_2d(Cx), pinv @ np.asarray(r, float), np.eye(Cu.shape[1]) - pinv @ Cu


def _stack(M, N, shape):
    M = np.asarray(M, float)
    if M.ndim == len(shape):
        return np.broadcast_to(M, (N,) + shape).copy()
    return M[:N].copy()


def solve_equality_lq(A, B, Q, R, P_N, S=None, a=None, b=None, r_N=None, curvature=None, theta=1.0,
                      rows=None, solver=riccati):
    """Solve the LQ problem of the module docstring.

    Parameters
    ----------
    A, B, Q, R, P_N, S, a, b, r_N, curvature, theta
        As :func:`vitraj.control.fast.riccati` (``Q, R, S`` one block or a stack).
    rows : dict, optional
        ``{k: (Cx (m, nx), Cu (m, nU), r (m,))}``; stages whose ``Cu`` is rank deficient
        are left unconstrained. None or empty: plain :func:`riccati`.
    solver : callable
        Called as ``riccati`` is (e.g. a wrapper with a Joseph-form fallback).

    Returns
    -------
    dict
        ``dX`` (N+1, nx), ``dU`` (N, nU) and ``constrained`` (the stages eliminated).
    """
    if not rows:
        sol = solver(A, B, Q, R, P_N, S=S, a=a, b=b, r_N=r_N, curvature=curvature, theta=theta)
        return {"dX": sol["dX"], "dU": sol["dU"], "constrained": []}
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    N, nx, nU = A.shape[0], A.shape[1], B.shape[2]
    Q, R = _stack(Q, N, (nx, nx)), _stack(R, N, (nU, nU))
    S = np.zeros((N, nx, nU)) if S is None else _stack(S, N, (nx, nU))
    a = np.zeros((N, nx)) if a is None else np.array(a, float)
    b = np.zeros((N, nU)) if b is None else np.array(b, float)
    r_N = np.zeros(nx) if r_N is None else np.asarray(r_N, float)
    if curvature is not None:
        QX, SX, RX = curvature
        QX, RX = _stack(QX, N, (nx, nx)), _stack(RX, N, (nU, nU))
        SX = np.zeros((N, nx, nU)) if SX is None else _stack(SX, N, (nx, nU))
    elim = {}
    for k, (Cx, Cu, r) in rows.items():
        e = stage_elimination(Cx, Cu, r)
        if e is not None:
            elim[int(k)] = e
    # particular solution: w = 0 on constrained stages, v = 0 elsewhere
    zp, vp = np.zeros((N + 1, nx)), np.zeros((N, nU))
    for k in range(N):
        if k in elim:
            G, h, _ = elim[k]
            vp[k] = h - G @ zp[k]
        zp[k + 1] = A[k] @ zp[k] + B[k] @ vp[k]
    # the remainder's linear terms: gradient plus the Hessian applied to the particular solution
    Hq, Hs, Hr = (Q, S, R) if curvature is None else (Q + theta * QX, S + theta * SX, R + theta * RX)
    a = a + np.einsum("kij,kj->ki", Hq, zp[:-1]) + np.einsum("kij,kj->ki", Hs, vp)
    b = b + np.einsum("kji,kj->ki", Hs, zp[:-1]) + np.einsum("kij,kj->ki", Hr, vp)
    r_N = r_N + np.asarray(P_N, float) @ zp[-1]
    A2, B2 = A.copy(), B.copy()
    blocks = [(Q, S, R, True)] + ([] if curvature is None else [(QX, SX, RX, False)])
    for k, (G, h, Np) in elim.items():
        A2[k] = A[k] - B[k] @ G
        B2[k] = B[k] @ Np
        for Qb, Sb, Rb, ridge in blocks:
            q, s, rr = Qb[k], Sb[k], Rb[k]
            Qb[k] = q - s @ G - G.T @ s.T + G.T @ rr @ G
            Sb[k] = (s - G.T @ rr) @ Np
            Rb[k] = Np @ rr @ Np + (np.eye(nU) - Np if ridge else 0.0)
            Rb[k] = 0.5 * (Rb[k] + Rb[k].T)
            Qb[k] = 0.5 * (Qb[k] + Qb[k].T)
        a[k] = a[k] - G.T @ b[k]
        b[k] = Np @ b[k]
    sol = solver(A2, B2, Q, R, P_N, S=S, a=a, b=b, r_N=r_N,
                 curvature=None if curvature is None else (QX, SX, RX), theta=theta)
    dX, W = sol["dX"], sol["dU"]
    dU = W.copy()
    for k, (G, h, Np) in elim.items():
        dU[k] = Np @ W[k] - G @ dX[k]
    return {"dX": dX + zp, "dU": dU + vp, "constrained": sorted(elim)}
