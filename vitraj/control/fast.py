"""Compiled Riccati recursion, affine LQ solve and closed-loop adjoint.

The same mathematics as :func:`~vitraj.control.discrete.tv_dlqr` and
:func:`~vitraj.control.discrete.solve_lq` (conventions there), in a small hand-written
C runtime (``lq_runtime.c``) compiled once into the kernel cache (entry
``lq-<source hash>``, loaded under the cache's checks: :mod:`vitraj.native`), for use inside
optimizer loops where the per-step Python overhead of the numpy versions dominates.
Without a C compiler these functions fall back to the numpy implementations.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from .. import native
from .discrete import NotPositiveDefiniteError, solve_lq, tv_dlqr

_SRC = Path(__file__).with_name("lq_runtime.c")
_LIB = None


def _library():
    """The compiled runtime (built once into the private cache, checked and verified
    on every load: :func:`vitraj.native.runtime_library`), or None without a C compiler."""
    global _LIB
    if _LIB is not None:
        return _LIB or None
    lib = native.runtime_library(_SRC, "lq", "lq.so", cflags=("-O3",))
    if lib is None:
        _LIB = False
        return None
    native.setup_runtime(lib)
    dp, L, I = ctypes.POINTER(ctypes.c_double), ctypes.c_long, ctypes.c_int
    lib.vt_riccati.restype = L
    lib.vt_riccati.argtypes = ([L, I, I, dp, dp, dp, L, dp, L, dp, L, dp, L, dp, L, dp, L, ctypes.c_double]
                               + [dp] * 4 + [I] + [dp] * 6)
    lib.vt_adjoint.restype = None
    lib.vt_adjoint.argtypes = [L, I, I] + [dp] * 7
    _LIB = lib
    return lib


def _c(x, shape):
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))


def _p(a):
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def riccati(A, B, Q, R, P_N, S=None, a=None, b=None, r_N=None, curvature=None, theta=1.0, stabilized=False):
    """Time-varying Riccati recursion; with ``a, b, r_N`` also the affine LQ solution.

    Parameters
    ----------
    A, B, Q, R, P_N, S, a, b, r_N
        As :func:`~vitraj.control.discrete.solve_lq` (constant ``Q``, ``R``, ``S`` may
        be 2-D; they are then used for every step without copies).
    curvature : tuple (QX, SX, RX), optional
        Extra weights used as ``Q + theta QX``, ``S + theta SX``, ``R + theta RX``
        (e.g. Newton's ``z.f_XX``, ``z.f_XU``, ``z.f_UU``); ``SX`` may be None. The sums
        are formed inside the recursion, never as arrays.
    theta : float
        Their factor.
    stabilized : bool
        Solve in Joseph form (:func:`~vitraj.control.discrete.solve_lq`, in numpy):
        for models positive semidefinite by construction whose fast recursion lost
        definiteness to rounding.

    Returns a dict with ``K`` (N, nu, nx), ``P`` (N+1, nx, nx) and, when affine,
    ``C`` (N, nu), ``r`` (N+1, nx), ``dX`` (N+1, nx), ``dU`` (N, nu). Raises
    :class:`NotPositiveDefiniteError` (with the step ``k``) when ``Gamma_k`` is not
    positive definite. The recursion and its structured form: docs/riccati.md.
    """
    A = np.asarray(A, float)
    N, nx, nu = A.shape[0], A.shape[1], np.shape(B)[2]
    affine = a is not None
    lib = None if stabilized else _library()
    if lib is None:
        if curvature is not None:
            QX, SX, RX = curvature
            Q = np.asarray(Q, float)[:N] + theta * np.asarray(QX, float)[:N]
            R = np.asarray(R, float) + theta * np.asarray(RX, float)
            if SX is not None:
                S = theta * np.asarray(SX, float) + (0.0 if S is None else np.asarray(S, float))
        if affine:
            sol = solve_lq(A, B, Q, R, a, b, P_N, r_N, S=S, stabilized=stabilized)
            return {"K": sol.K, "P": sol.P, "C": sol.C, "r": sol.r, "dX": sol.dX, "dU": sol.dU}
        K, P = tv_dlqr(A, B, Q, R, P_N, S=S, stabilized=stabilized)
        return {"K": K, "P": P}
    Qa = np.asarray(Q, float)
    Qa = Qa[:N] if Qa.ndim == 3 and Qa.shape[0] == N + 1 else Qa
    # constant weights are passed once with a time stride of 0 (no per-step copies)
    Qc, sQ = _stepwise(Qa, N, (nx, nx))
    Rc, sR = _stepwise(R, N, (nu, nu))
    Sc, sS = (None, 0) if S is None else _stepwise(S, N, (nx, nu))
    Ac, Bc, PN = _c(A, (N, nx, nx)), _c(B, (N, nx, nu)), _c(P_N, (nx, nx))
    QX = RX = SX = None
    sQX = sRX = sSX = 0
    if curvature is not None:
        QX, SX, RX = curvature
        QX = np.asarray(QX, float)
        QX, sQX = _stepwise(QX[:N] if QX.ndim == 3 and QX.shape[0] == N + 1 else QX, N, (nx, nx))
        RX, sRX = _stepwise(RX, N, (nu, nu))
        SX, sSX = (None, 0) if SX is None else _stepwise(SX, N, (nx, nu))
    if affine:
        aa = _c(np.zeros((N, nx)) if a is None else a, (N, nx))
        bb = _c(np.zeros((N, nu)) if b is None else b, (N, nu))
        rr = _c(np.zeros(nx) if r_N is None else r_N, (nx,))
        K, P, C, r, dX, dU = native.empty_arrays((N, nu, nx), (N + 1, nx, nx), (N, nu), (N + 1, nx), (N + 1, nx),
                                                 (N, nu))
        out = {"K": K, "P": P, "C": C, "r": r, "dX": dX, "dU": dU}
    else:
        K, P = native.empty_arrays((N, nu, nx), (N + 1, nx, nx))
        out = {"K": K, "P": P}
        aa = bb = rr = C = r = dX = dU = None
    fail = lib.vt_riccati(N, nx, nu, _p(Ac), _p(Bc), _p(Qc), sQ, _p(Rc), sR, _p(Sc), sS, _p(QX), sQX, _p(RX), sRX,
                          _p(SX), sSX, float(theta), _p(PN), _p(aa), _p(bb), _p(rr), int(affine), _p(K), _p(P),
                          _p(C), _p(r), _p(dX), _p(dU))
    if fail == -2:
        raise RuntimeError("lq_runtime: BLAS routines were not set")
    if fail >= 0:
        raise NotPositiveDefiniteError(f"Gamma_{fail} = R + B'PB is not positive definite", k=int(fail))
    return out


def _stepwise(x, N, shape):
    """``x`` as a C array of ``N`` blocks of ``shape`` or of one block (constant: given
    as one block, or as a stack that repeats it with a zero time stride, as
    ``np.broadcast_to`` makes), and its time stride in doubles (0 for a constant)."""
    x = np.asarray(x, dtype=float)
    if x.shape == shape:
        return np.ascontiguousarray(x), 0
    if x.ndim == len(shape) + 1 and x.shape[1:] == shape and x.shape[0] >= N and x.strides[0] == 0:
        return np.ascontiguousarray(x[0]), 0
    return _c(x, (N,) + shape), int(np.prod(shape))


def closed_loop_adjoint(A, B, K, a, b, r_N):
    """``z_N = r_N``, ``z_k = a_k - K_k^T b_k + (A_k - B_k K_k)^T z_{k+1}``; (N+1, nx)."""
    A = np.ascontiguousarray(A, float)
    N, nx, nu = A.shape[0], A.shape[1], np.shape(B)[2]
    lib = _library()
    if lib is None:
        z = np.empty((N + 1, nx))
        z[N] = r_N
        for k in range(N - 1, -1, -1):
            z[k] = a[k] - K[k].T @ b[k] + (A[k] - B[k] @ K[k]).T @ z[k + 1]
        return z
    z = np.empty((N + 1, nx))
    Bc, Kc = _c(B, (N, nx, nu)), _c(K, (N, nu, nx))
    ac, bc, rc = _c(a, (N, nx)), _c(b, (N, nu)), _c(r_N, (nx,))
    lib.vt_adjoint(N, nx, nu, _p(A), _p(Bc), _p(Kc), _p(ac), _p(bc), _p(rc), _p(z))
    return z
