"""Discrete-time LQR and affine LQ solvers.

Conventions
-----------
These conventions hold for the whole :mod:`vitraj.control` package.

*Time comes first in arrays.*  For a horizon of ``N`` steps:

==========  ======================  ==========================================
name        shape                   meaning
==========  ======================  ==========================================
``A``       ``(N, nx, nx)``         dynamics ``x_{k+1} = A_k x_k + B_k u_k``
``B``       ``(N, nx, nu)``
``Q``       ``(N+1, nx, nx)``,      state weight; ``Q_N`` (if given) is
            ``(N, nx, nx)`` or      ignored, the terminal weight is ``P_N``.
            constant ``(nx, nx)``
``R``       ``(N, nu, nu)`` or      input weight
            constant ``(nu, nu)``
``S``       ``(N, nx, nu)``,        state-input cross weight (``None`` = 0)
            constant ``(nx, nu)``
            or ``None``
``a``       ``(N, nx)``             linear state cost (``None`` = 0)
``b``       ``(N, nu)``             linear input cost (``None`` = 0)
``P_N``     ``(nx, nx)``            terminal weight
``r_N``     ``(nx,)``               linear terminal cost (``None`` = 0)
==========  ======================  ==========================================

*Cost with a ½ factor*::

    J = Σ_{k<N} [ ½ x_kᵀQ_k x_k + x_kᵀS_k u_k + ½ u_kᵀR_k u_k + a_kᵀx_k + b_kᵀu_k ]
        + ½ x_NᵀP_N x_N + r_Nᵀx_N

(the ½ is irrelevant for the gains: ``dlqr`` gives the same ``K, P`` as the
textbook cost without ½ and with ``2 xᵀS u``).

*Feedback convention* ``u = -K x`` (continuous: ``u = -K(t) x``); in the affine
problem ``u_k = -K_k x_k - C_k``.

*Value function* ``V_k(x) = ½ xᵀP_k x + r_kᵀx + c_k`` (cost-to-go from step k).

Continuous-time functions (:mod:`vitraj.control.continuous`) use the same
names with integrals in place of sums, ``P_T, r_T`` as terminal terms, and
callables ``t -> array`` (or constant arrays) instead of stacked arrays.

Positive definiteness
---------------------
The backward Riccati pass needs ``Γ_k = R_k + B_kᵀP_{k+1}B_k`` positive
definite at every step; with ``δx_0 = 0`` this is equivalent to the quadratic
part of ``J`` being positive definite on the space of trajectories satisfying
the linear dynamics (the tangent space).  If a Cholesky factorization of
``Γ_k`` fails, :class:`NotPositiveDefiniteError` is raised, carrying the step
index and the smallest eigenvalue, so that callers (e.g. a Newton method) can
fall back to a lower-order model.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = [
    "NotPositiveDefiniteError",
    "dlqr",
    "tv_dlqr",
    "solve_lq",
    "LQSolution",
]


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """A Riccati step met a matrix that is not positive definite.

    Subclass of :class:`numpy.linalg.LinAlgError` (hence of ``ValueError``).

    Parameters
    ----------
    message : str
        Human readable description.
    k : int or None
        Step index (discrete problems) at which ``Γ_k = R_k + B_kᵀP_{k+1}B_k``
        failed to be positive definite; ``None`` for continuous problems.
    min_eig : float
        Smallest eigenvalue of the offending matrix (``nan`` if it contains
        non-finite entries).
    t : float or None
        Time (continuous problems) at which ``R(t)`` failed; ``None`` for
        discrete problems.

    Attributes
    ----------
    k, min_eig, t
        As above.
    """

    def __init__(self, message, k=None, min_eig=float("nan"), t=None):
        super().__init__(message)
        self.k = k
        self.min_eig = float(min_eig)
        self.t = t


def _min_eig(M):
    M = np.asarray(M, dtype=float)
    if not np.all(np.isfinite(M)):
        return float("nan")
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])


# ---------------------------------------------------------------------------
# input normalisation
# ---------------------------------------------------------------------------

def _f64(x):
    return np.ascontiguousarray(x, dtype=np.float64)


def _stack(X, N, shape, name, allow_extra=False):
    """Return a read-only (N,)+shape view (broadcast if X is constant)."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape == shape:
        return np.broadcast_to(X, (N,) + shape)
    if X.ndim == len(shape) + 1 and X.shape[1:] == shape:
        if X.shape[0] == N or (allow_extra and X.shape[0] == N + 1):
            return X[:N]
    exp = f"{shape} or {(N,) + shape}"
    if allow_extra:
        exp += f" or {(N + 1,) + shape}"
    raise ValueError(f"{name} has shape {X.shape}, expected {exp}")


def _check_AB(A, B):
    A = _f64(A)
    B = _f64(B)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ValueError(f"A must have shape (N, nx, nx), got {A.shape}")
    N, nx, _ = A.shape
    if B.ndim != 3 or B.shape[:2] != (N, nx):
        raise ValueError(f"B must have shape (N, nx, nu) = ({N}, {nx}, nu), got {B.shape}")
    if N < 1:
        raise ValueError("horizon N must be at least 1")
    return A, B, N, nx, B.shape[2]


class _Workspace:
    """Reusable scratch arrays for one problem shape.

    On some hosts freshly mapped memory is expensive (page faults dominate
    the cost of multi-megabyte temporaries), so the stacked blocks built for
    every solve are kept per thread and reused by later solves of the same
    shape (the optimizer calls the solvers repeatedly with one shape).
    Nothing returned to the caller aliases these arrays.
    """

    def __init__(self, N, nx, nu, affine):
        n = nx + 1 if affine else nx
        m = n + nu
        self.n = n
        self.AB = np.zeros((N, n, m))
        if affine:
            self.AB[:, nx, nx] = 1.0
        self.ABt = np.empty((N, m, n))
        self.W = np.zeros((N, m, m))
        self.Acl = np.empty((N, nx, n)) if affine else None


_tls = threading.local()
_WS_KEEP = 4      # workspaces kept per thread (most recently used shapes)


def _workspace(N, nx, nu, affine):
    cache = getattr(_tls, "cache", None)
    if cache is None:
        cache = _tls.cache = OrderedDict()
    key = (N, nx, nu, affine)
    ws = cache.pop(key, None)
    if ws is None:
        ws = _Workspace(N, nx, nu, affine)
    cache[key] = ws
    while len(cache) > _WS_KEEP:
        cache.popitem(last=False)
    return ws


def _build_blocks(A, B, Q, R, S, a=None, b=None, affine=False):
    """Fill a workspace with the stacked blocks of the Riccati sweep.

    With ``n = nx`` (or ``nx + 1`` for the affine problem, state ``[x; 1]``)
    the workspace holds ``AB (N, n, n+nu) = [Ã B̃]``, its transpose ``ABt``
    and the stage weight ``W (N, n+nu, n+nu) = [[Q̃, S̃], [S̃ᵀ, R]]`` where for
    the affine problem ``Q̃ = [[Q, a], [aᵀ, 0]]``, ``S̃ = [S; bᵀ]``.
    Also returns the normalized (broadcast, read-only) Q, R, S, a, b.
    """
    N, nx, nu = B.shape
    ws = _workspace(N, nx, nu, affine)
    n = ws.n
    AB, W = ws.AB, ws.W
    AB[:, :nx, :nx] = A
    AB[:, :nx, n:] = B
    np.copyto(ws.ABt, AB.transpose(0, 2, 1))
    Q_ = _stack(Q, N, (nx, nx), "Q", allow_extra=True)
    R_ = _stack(R, N, (nu, nu), "R")
    W[:, :nx, :nx] = Q_
    W[:, n:, n:] = R_
    S_ = None if S is None else _stack(S, N, (nx, nu), "S")
    W[:, :nx, n:] = 0.0 if S_ is None else S_
    W[:, n:, :nx] = 0.0 if S_ is None else S_.transpose(0, 2, 1)
    a_ = b_ = None
    if affine:
        a_ = None if a is None else _stack(a, N, (nx,), "a")
        b_ = None if b is None else _stack(b, N, (nu,), "b")
        W[:, :nx, nx] = 0.0 if a_ is None else a_
        W[:, nx, :nx] = W[:, :nx, nx]
        W[:, nx, n:] = 0.0 if b_ is None else b_
        W[:, n:, nx] = W[:, nx, n:]
    return ws, (Q_, R_, S_, a_, b_)


def _riccati_sweep(AB, ABt, W, P_end, nu, stabilized=False):
    """Backward Riccati recursion on stacked blocks (the hot loop).

    With ``stabilized``, ``P_k`` is formed in Joseph form (see :func:`solve_lq`).
    Returns ``K (N, nu, n)`` and ``P (N+1, n, n)``.
    """
    if stabilized:
        return _joseph_sweep(AB, W, P_end, nu)
    N, n, m = AB.shape
    P = np.empty((N + 1, n, n))
    P[N] = 0.5 * (P_end + P_end.T)
    K = np.empty((N, nu, n))
    PAB = np.empty((n, m))          # P_{k+1} [Ã B̃]
    M = np.empty((m, m))            # [Ã B̃]ᵀ P_{k+1} [Ã B̃] + W_k
    T = np.empty((n, n))
    Mxx = M[:n, :n]                 # Q + AᵀPA
    Mux = M[n:, :n]                 # BᵀPA + Sᵀ   (= Γ K)
    Muu = M[n:, n:]                 # Γ = R + BᵀPB
    MuxT = Mux.T
    dot, add, sub, mul = np.dot, np.add, np.subtract, np.multiply
    Pl = list(P)
    for k, ABk, ABtk, Wk, Kk in zip(range(N - 1, -1, -1),
                                    AB[::-1], ABt[::-1], W[::-1], K[::-1]):
        dot(Pl[k + 1], ABk, out=PAB)
        dot(ABtk, PAB, out=M)
        add(M, Wk, out=M)
        L, info = dpotrf(Muu, 0, 0)
        if info != 0:
            ev = _min_eig(Muu)
            if ev != ev:
                raise np.linalg.LinAlgError(
                    f"non-finite values in the Riccati recursion at step k={k}")
            raise NotPositiveDefiniteError(
                f"Gamma_k = R_k + B_k^T P_(k+1) B_k is not positive definite at "
                f"step k={k} (smallest eigenvalue {ev:.6g})", k=k, min_eig=ev)
        G, info = dpotrs(L, Mux)    # Γ⁻¹ [BᵀPA + Sᵀ, Bᵀr + b]
        Kk[...] = G
        dot(MuxT, G, out=T)         # Kᵀ Γ K
        sub(Mxx, T, out=T)
        Pk = Pl[k]
        add(T, T.T, out=Pk)         # symmetrize
        mul(Pk, 0.5, out=Pk)
    if not (np.isfinite(P[0]).all() and np.isfinite(K[0]).all()):
        raise np.linalg.LinAlgError("non-finite values in the Riccati recursion")
    return K, P


def _joseph_sweep(AB, W, P_end, nu):
    """The recursion of :func:`_riccati_sweep` with ``P_k`` in Joseph form,
    ``P_k = (Ã - B̃K)ᵀ P_{k+1} (Ã - B̃K) + [I; -K]ᵀ W_k [I; -K]``: a sum of two
    congruences, positive semidefinite whenever ``P_{k+1}`` and ``W_k`` are, where the
    difference ``Q + AᵀPA - KᵀΓK`` of the fast form cancels large terms (docs/riccati.md,
    "Rounding")."""
    N, n, m = AB.shape
    P = np.empty((N + 1, n, n))
    P[N] = 0.5 * (P_end + P_end.T)
    K = np.empty((N, nu, n))
    IK = np.zeros((m, n))
    IK[:n] = np.eye(n)
    for k in range(N - 1, -1, -1):
        ABk, Pn = AB[k], P[k + 1]
        M = ABk.T @ Pn @ ABk + W[k]
        Muu = 0.5 * (M[n:, n:] + M[n:, n:].T)
        L, info = dpotrf(Muu, 1, 0)
        if info != 0:
            ev = _min_eig(Muu)
            if ev != ev:
                raise np.linalg.LinAlgError(f"non-finite values in the Riccati recursion at step k={k}")
            raise NotPositiveDefiniteError(
                f"Gamma_k = R_k + B_k^T P_(k+1) B_k is not positive definite at "
                f"step k={k} (smallest eigenvalue {ev:.6g})", k=k, min_eig=ev)
        Kk, _ = dpotrs(L, M[n:, :n], 1)
        K[k] = Kk
        Acl = ABk[:, :n] - ABk[:, n:] @ Kk
        IK[n:] = -Kk
        Pk = Acl.T @ Pn @ Acl + IK.T @ W[k] @ IK
        P[k] = 0.5 * (Pk + Pk.T)
    if not (np.isfinite(P[0]).all() and np.isfinite(K[0]).all()):
        raise np.linalg.LinAlgError("non-finite values in the Riccati recursion")
    return K, P


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------

def dlqr(A, B, Q, R, S=None):
    """Infinite-horizon discrete-time LQR.

    Minimizes ``Σ_k ½ xᵀQx + xᵀSu + ½ uᵀRu`` subject to
    ``x_{k+1} = A x_k + B u_k`` with ``u = -K x``.

    Parameters
    ----------
    A : ndarray, shape (nx, nx)
    B : ndarray, shape (nx, nu)
    Q : ndarray, shape (nx, nx)
    R : ndarray, shape (nu, nu)
        Must be symmetric positive definite.
    S : ndarray, shape (nx, nu), optional
        Cross weight.

    Returns
    -------
    K : ndarray, shape (nu, nx)
        Gain ``K = (R + BᵀPB)⁻¹ (BᵀPA + Sᵀ)``.
    P : ndarray, shape (nx, nx)
        Stabilizing solution of the discrete algebraic Riccati equation
        (:func:`scipy.linalg.solve_discrete_are`).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    if S is not None:
        S = np.asarray(S, dtype=float)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)
    P = 0.5 * (P + P.T)
    G = R + B.T @ P @ B
    H = B.T @ P @ A
    if S is not None:
        H = H + S.T
    K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(G), H)
    return K, P


def tv_dlqr(A, B, Q, R, P_N, S=None, stabilized=False):
    """Finite-horizon time-varying discrete LQR (backward Riccati recursion).

    ``Γ_k = R_k + B_kᵀP_{k+1}B_k``, ``K_k = Γ_k⁻¹(B_kᵀP_{k+1}A_k + S_kᵀ)``,
    ``P_k = Q_k + A_kᵀP_{k+1}A_k − K_kᵀΓ_kK_k`` (symmetrized every step).

    Parameters
    ----------
    A : ndarray, shape (N, nx, nx)
    B : ndarray, shape (N, nx, nu)
    Q : ndarray, shape (N+1, nx, nx), (N, nx, nx) or (nx, nx)
        ``Q_N`` is ignored (the terminal weight is `P_N`).
    R : ndarray, shape (N, nu, nu) or (nu, nu)
    P_N : ndarray, shape (nx, nx)
        Terminal weight.
    S : ndarray, shape (N, nx, nu) or (nx, nu), optional
        Cross weight.
    stabilized : bool, optional
        Form ``P_k`` in Joseph form, ``(A_k - B_kK_k)ᵀP_{k+1}(A_k - B_kK_k) +
        [I; -K_k]ᵀ[[Q_k, S_k], [S_kᵀ, R_k]][I; -K_k]``, a sum of congruences that
        stays positive semidefinite with weights of very different sizes (such as a
        barrier's near its bound), where the default difference form can lose
        definiteness to rounding; slower (docs/riccati.md).

    Returns
    -------
    K : ndarray, shape (N, nu, nx)
        Feedback gains, ``u_k = -K_k x_k``.
    P : ndarray, shape (N+1, nx, nx)
        Riccati matrices, ``P[N] = P_N`` (symmetrized).

    Raises
    ------
    NotPositiveDefiniteError
        If some ``Γ_k`` is not positive definite (``.k``, ``.min_eig``).
    """
    A, B, N, nx, nu = _check_AB(A, B)
    P_N = _f64(P_N)
    if P_N.shape != (nx, nx):
        raise ValueError(f"P_N must have shape {(nx, nx)}, got {P_N.shape}")
    ws, _ = _build_blocks(A, B, Q, R, S)
    return _riccati_sweep(ws.AB, ws.ABt, ws.W, P_N, nu, stabilized)


@dataclass(eq=False)
class LQSolution:
    """Solution of the discrete affine LQ problem (see :func:`solve_lq`).

    Attributes
    ----------
    dX : ndarray, shape (N+1, nx)
        Optimal state perturbation, ``dX[0] = 0``.
    dU : ndarray, shape (N, nu)
        Optimal input perturbation, ``dU[k] = -K[k] dX[k] - C[k]``.
    K : ndarray, shape (N, nu, nx)
        Feedback gains.
    C : ndarray, shape (N, nu)
        Feedforward terms ``C_k = Γ_k⁻¹(B_kᵀ r_{k+1} + b_k)``.
    P : ndarray, shape (N+1, nx, nx)
        Riccati matrices (quadratic part of the value function).
    r : ndarray, shape (N+1, nx)
        Linear part of the value function, ``r[N] = r_N``.
    value : float
        Optimal cost predicted by the backward pass,
        ``V_0(0) = -½ Σ_k C_kᵀ Γ_k C_k``.
    """

    dX: np.ndarray
    dU: np.ndarray
    K: np.ndarray
    C: np.ndarray
    P: np.ndarray
    r: np.ndarray
    value: float
    _data: dict | None = field(default=None, repr=False, compare=False)

    def linear_cost(self, dX=None, dU=None):
        """Linear part of the model, ``Σ_k (a_kᵀ dX_k + b_kᵀ dU_k) + r_Nᵀ dX_N``.

        For the PRONTO descent direction this is the directional derivative
        ``Dg(η)·ζ``.  At the optimum it equals ``2 * value``.

        Parameters
        ----------
        dX : ndarray, shape (N+1, nx), optional
            Defaults to the solution.
        dU : ndarray, shape (N, nu), optional
            Defaults to the solution.

        Returns
        -------
        float
        """
        d = self._data
        dX = self.dX if dX is None else np.asarray(dX, dtype=float)
        dU = self.dU if dU is None else np.asarray(dU, dtype=float)
        val = float(d["r_N"] @ dX[-1])
        if d["a"] is not None:
            val += float(np.einsum("ki,ki->", d["a"], dX[:-1]))
        if d["b"] is not None:
            val += float(np.einsum("ki,ki->", d["b"], dU))
        return val

    def cost(self, dX=None, dU=None):
        """Value of the LQ model ``J`` (module docstring) at a trajectory.

        Parameters
        ----------
        dX : ndarray, shape (N+1, nx), optional
            Defaults to the solution.
        dU : ndarray, shape (N, nu), optional
            Defaults to the solution.

        Returns
        -------
        float
            ``J(dX, dU)``.  Dynamics are not checked.  At the solution it
            equals ``value``.
        """
        d = self._data
        dX = self.dX if dX is None else np.asarray(dX, dtype=float)
        dU = self.dU if dU is None else np.asarray(dU, dtype=float)
        x, xN = dX[:-1], dX[-1]
        J = 0.5 * np.einsum("ki,kij,kj->", x, d["Q"], x)
        J += 0.5 * np.einsum("ki,kij,kj->", dU, d["R"], dU)
        if d["S"] is not None:
            J += np.einsum("ki,kij,kj->", x, d["S"], dU)
        J += 0.5 * xN @ d["P_N"] @ xN
        return float(J) + self.linear_cost(dX, dU)


def solve_lq(A, B, Q, R, a, b, P_N, r_N, S=None, stabilized=False):
    """Solve the discrete affine LQ problem with ``δx_0 = 0``.

    Minimizes ``J`` (module docstring) over ``δx, δu`` subject to
    ``δx_{k+1} = A_k δx_k + B_k δu_k``, ``δx_0 = 0``, by the backward Riccati
    recursion of :func:`tv_dlqr` together with
    ``r_k = a_k − K_kᵀb_k + (A_k − B_kK_k)ᵀr_{k+1}``,
    ``C_k = Γ_k⁻¹(B_kᵀr_{k+1} + b_k)``, then the forward pass
    ``δu_k = −K_kδx_k − C_k``.  (Internally the state is augmented with a
    constant 1 so that ``P``, ``r`` and the optimal value come from a single
    sweep.)

    Parameters
    ----------
    A : ndarray, shape (N, nx, nx)
    B : ndarray, shape (N, nx, nu)
    Q : ndarray, shape (N+1, nx, nx), (N, nx, nx) or (nx, nx)
        ``Q_N`` is ignored (the terminal weight is `P_N`).
    R : ndarray, shape (N, nu, nu) or (nu, nu)
    a : ndarray, shape (N, nx), or None
        Linear state cost.
    b : ndarray, shape (N, nu), or None
        Linear input cost.
    P_N : ndarray, shape (nx, nx)
        Terminal weight.
    r_N : ndarray, shape (nx,), or None
        Linear terminal cost.
    S : ndarray, shape (N, nx, nu) or (nx, nu), optional
        Cross weight.
    stabilized : bool, optional
        ``P_k`` in Joseph form, as :func:`tv_dlqr`.

    Returns
    -------
    LQSolution
        ``dX, dU, K, C, P, r, value`` and methods ``cost()``,
        ``linear_cost()``.

    Raises
    ------
    NotPositiveDefiniteError
        If some ``Γ_k`` is not positive definite, i.e. the problem is not
        convex on the tangent space.
    """
    A, B, N, nx, nu = _check_AB(A, B)
    P_N = _f64(P_N)
    if P_N.shape != (nx, nx):
        raise ValueError(f"P_N must have shape {(nx, nx)}, got {P_N.shape}")
    r_N = np.zeros(nx) if r_N is None else _f64(r_N)
    if r_N.shape != (nx,):
        raise ValueError(f"r_N must have shape {(nx,)}, got {r_N.shape}")
    ws, (Q_, R_, S_, a_, b_) = _build_blocks(A, B, Q, R, S, a, b, affine=True)
    n = ws.n
    Pt_end = np.zeros((n, n))
    Pt_end[:nx, :nx] = P_N
    Pt_end[:nx, nx] = r_N
    Pt_end[nx, :nx] = r_N
    Kt, Pt = _riccati_sweep(ws.AB, ws.ABt, ws.W, Pt_end, nu, stabilized)

    # forward pass on the augmented closed loop  x_{k+1} = (A - B K̃) [x_k; 1]
    Acl = ws.Acl
    np.matmul(B, Kt, out=Acl)
    np.subtract(ws.AB[:, :nx, :n], Acl, out=Acl)
    Xt = np.empty((N + 1, n))
    Xt[:, nx] = 1.0
    Xt[0, :nx] = 0.0
    dot = np.dot
    for k in range(N):
        dot(Acl[k], Xt[k], out=Xt[k + 1, :nx])
    dU = -np.einsum("kij,kj->ki", Kt, Xt[:-1])

    data = dict(Q=Q_, R=R_, S=S_, a=a_, b=b_, P_N=P_N, r_N=r_N)
    return LQSolution(
        dX=Xt[:, :nx],
        dU=dU,
        K=np.ascontiguousarray(Kt[:, :, :nx]),
        C=Kt[:, :, nx],
        P=Pt[:, :nx, :nx],
        r=Pt[:, :nx, nx],
        value=0.5 * float(Pt[0, nx, nx]),
        _data=data,
    )
