"""Knot-aligned ODE integration of the continuous-time layer, compiled: the closed-loop
projection / open-loop simulation of ``xdot = f(x, u)``, the backward Riccati / costate
sweep and the forward LQ and tangent sweeps (docs/continuous.md, sections 2-4). One
concept: integrating ODEs whose data are piecewise cubics on a grid of knots. The
simulation (:mod:`vitraj.dynamics.continuous_sim`) and the continuous optimizer
(:mod:`vitraj.optimize.continuous`) call it; it knows nothing of either.

Each sweep integrates its ODE knot by knot with an embedded Dormand-Prince 5(4) pair
under error control (relative and absolute tolerances ``rtol``, ``atol``, per component,
RMS norm): every step lands on the knots, where the piecewise-cubic data change piece,
and the solution is returned at the knots. The right-hand sides are C
(``continuous_ode.c``, compiled once into the kernel cache, as
:mod:`vitraj.control.fast`); the dynamics ``f(x, u)`` call the model's generated kernels
(``lag2``, ``con1``, ``con2``) through their function pointers. Without a C compiler, or
with the numpy kernel backend, the same sweeps run through
:func:`scipy.integrate.solve_ivp` (DOP853) with Python right-hand sides: the same
equations, slower, without the error report.

All data are :class:`~vitraj.dynamics.piecewise.Piecewise` on the knots ``t``. Matrices
are flattened row-major. Failures raise :class:`SweepError` with the code and the time.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import cho_factor, cho_solve

from .. import native
from .continuous import KKTSingularError
from .piecewise import Piecewise

__all__ = ["SweepError", "SweepInfo", "compiled", "project", "backward", "forward", "tangent", "lq_input",
           "solve_knots", "CompiledDynamics"]

_SRC = Path(__file__).with_name("continuous_ode.c")
_LIB = None

#: failure codes of the sweeps (continuous_ode.c)
CODES = {1: "singular KKT matrix", 2: "non-finite values", 3: "R(t) not positive definite",
         4: "the Riccati solution escapes (conjugate point)", 5: "too many evaluations",
         6: "step size collapse"}
SINGULAR, NONFINITE, NOT_PD, ESCAPE, MAX_FEV, STEPSIZE = 1, 2, 3, 4, 5, 6


class SweepError(ArithmeticError):
    """An ODE sweep failed: ``code`` (see ``CODES``) at time ``t``."""

    def __init__(self, code, t, what):
        super().__init__(f"{what}: {CODES.get(code, f'code {code}')} at t = {t:.6g} s")
        self.code, self.t = int(code), float(t)


@dataclass
class SweepInfo:
    """How a sweep went: evaluations of the right-hand side, accepted and rejected steps,
    the largest accepted error norm (<= 1 means within ``rtol``/``atol``), tolerances,
    and whether it ran compiled."""

    nfev: int
    steps: int
    rejected: int
    max_err: float
    rtol: float
    atol: float
    compiled: bool

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _library():
    """The compiled sweeps (built once into the private kernel cache, checked and
    verified on every load: :func:`vitraj.native.runtime_library`), or None without a C
    compiler."""
    global _LIB
    if _LIB is not None:
        return _LIB or None
    lib = native.runtime_library(_SRC, "contode", "contode.so")
    if lib is None:
        _LIB = False
        return None
    dp, ip, L, I, D, vp = (ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int), ctypes.c_long,
                           ctypes.c_int, ctypes.c_double, ctypes.c_void_p)
    lib.vc_dyn_new.restype = vp
    lib.vc_dyn_new.argtypes = [I] * 5 + [ip, ip, dp, dp, D, D, vp, vp, vp, ip]
    lib.vc_dyn_free.restype = None
    lib.vc_dyn_free.argtypes = [vp]
    lib.vc_f.restype = I
    lib.vc_f.argtypes = [vp, dp, dp, dp, dp]
    lib.vc_project.restype = None
    lib.vc_project.argtypes = [vp, L, dp, dp, dp, dp, dp, D, D, L, dp, dp]
    lib.vc_backward.restype = None
    lib.vc_backward.argtypes = [L, dp, I, I, I] + [dp] * 9 + [D, D, D, L, dp, dp, dp]
    lib.vc_forward.restype = None
    lib.vc_forward.argtypes = [L, dp, I, I] + [dp] * 7 + [D, D, L, dp, dp]
    lib.vc_tangent.restype = None
    lib.vc_tangent.argtypes = [L, dp, I, I] + [dp] * 5 + [D, D, L, dp, dp]
    _LIB = lib
    return lib


def _p(a):
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _c(pp):
    return None if pp is None else np.ascontiguousarray(pp.c, dtype=float)


def _info(raw, rtol, atol, compiled=True) -> SweepInfo:
    return SweepInfo(int(raw[0]), int(raw[1]), int(raw[2]), float(raw[5]), float(rtol), float(atol), compiled)


class CompiledDynamics:
    """``f(x, u)`` of a :class:`~vitraj.dynamics.continuous.ContinuousDynamics` in C (the
    same index-1 KKT solve, on the model's generated kernels); ``None``-like (``ok`` False)
    when there is no C library or the kernels are numpy."""

    def __init__(self, dyn):
        self.dyn = dyn
        self.handle = None
        lib = _library()
        kern = dyn.kernels
        if lib is None or kern.backend != "c":
            return
        lv = kern.level(2)
        info = lv.info["programs"]
        l2, c1, c2 = info["lag2"], info["con1"], info["con2"]
        layout = np.array([l2["size"], l2["offsets"]["Lq"], l2["offsets"]["Lqdq"], l2["offsets"]["Ldqdq"],
                           c1["size"], c1["offsets"]["h"], c1["offsets"]["Dh"], c2["size"], c2["offsets"]["D2h"]],
                          dtype=np.intc)
        ptr = lambda name: ctypes.cast(getattr(lv.lib, name), ctypes.c_void_p)  # noqa: E731
        self._keep = (np.ascontiguousarray(dyn.D, dtype=np.intc), np.ascontiguousarray(dyn.K, dtype=np.intc),
                      np.ascontiguousarray(dyn.Bmat, dtype=float).reshape(dyn.nq, dyn.nu),
                      np.ascontiguousarray(dyn.damping, dtype=float), layout, lv.lib)
        Di, Ki, Bm, damp = (a.ctypes.data_as(ctypes.POINTER(ctypes.c_int if a.dtype == np.intc else ctypes.c_double))
                            for a in self._keep[:4])
        self.handle = lib.vc_dyn_new(dyn.nq, dyn.nd, dyn.nk, dyn.nu, dyn.nc, Di, Ki, Bm, damp, dyn.alpha, dyn.beta,
                                     ptr("lag2_batch"), ptr("con1_batch"), ptr("con2_batch"),
                                     layout.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        self.lib = lib

    @property
    def ok(self) -> bool:
        return self.handle is not None

    def f(self, x, uc):
        """``(xdot, lam)`` at one point; raises :class:`SweepError` (singular KKT matrix)."""
        d = self.dyn
        x = np.ascontiguousarray(x, dtype=float)
        uc = np.ascontiguousarray(uc, dtype=float)
        xd, lam = np.empty(d.nx), np.empty(max(d.nc, 1))
        code = self.lib.vc_f(self.handle, _p(x), _p(uc), _p(xd), _p(lam))
        if code:
            raise SweepError(code, float("nan"), "continuous dynamics")
        return xd, lam[:d.nc]

    def __del__(self):
        if getattr(self, "handle", None) is not None:
            self.lib.vc_dyn_free(self.handle)
            self.handle = None


def compiled(dyn) -> bool:
    """Whether the sweeps for ``dyn`` run compiled."""
    return _compiled_dynamics(dyn).ok


def _compiled_dynamics(dyn) -> CompiledDynamics:
    cd = getattr(dyn, "_compiled", None)
    if cd is None:
        cd = CompiledDynamics(dyn)
        dyn._compiled = cd
    return cd


def solve_knots(fun, t, y0, rtol, atol, what, max_fev=10_000_000, method="DOP853", escape=None):
    """The scipy path of the sweeps: ``y' = fun(t, y)`` with ``y(t[0]) = y0`` by
    :func:`scipy.integrate.solve_ivp` (``method``), values at the knots ``t`` (increasing, or
    decreasing for a backward sweep). ``fun`` may raise :class:`SweepError`; a
    :class:`~vitraj.dynamics.continuous.KKTSingularError` becomes one. ``escape(y) > 0``
    while the solution is bounded: where it crosses zero the sweep stops with ``ESCAPE``.
    Returns ``(Y, SweepInfo)``."""
    count, last = [0], [float(t[0])]

    def counted(s, y):
        count[0] += 1
        last[0] = s
        if count[0] > max_fev:
            raise SweepError(MAX_FEV, s, what)
        dy = fun(s, y)
        if not np.all(np.isfinite(dy)):
            raise SweepError(NONFINITE, s, what)
        return dy

    events = None
    if escape is not None:
        events = lambda s, y: escape(y)  # noqa: E731
        events.terminal = True
    try:
        sol = solve_ivp(counted, (t[0], t[-1]), np.asarray(y0, float), method=method, t_eval=t, rtol=rtol,
                        atol=atol, events=events)
    except KKTSingularError:
        raise SweepError(SINGULAR, last[0], what) from None
    if sol.status == 1:
        raise SweepError(ESCAPE, sol.t_events[0][0], what)
    if not sol.success or sol.y.shape[1] != len(t) or not np.all(np.isfinite(sol.y)):
        raise SweepError(STEPSIZE, last[0], what)
    return sol.y.T.copy(), SweepInfo(count[0], len(sol.t), 0, float("nan"), rtol, atol, False)


# ------------------------------------------------------------------ projection
def project(dyn, t, alpha, mu, K, x0, rtol, atol, max_fev):
    """Knot values ``X`` (n+1, nx) of ``xdot = f(x, mu + K (alpha - x))``, ``x(0) = x0``
    (docs/continuous.md, eq. (3)).

    ``alpha`` (nx), ``mu`` (nuc), ``K`` (nuc*nx) are Piecewise on ``t``. Returns
    ``(X, SweepInfo)``; raises :class:`SweepError` when the integration fails (singular
    KKT matrix where no shorter step avoids it, step size collapse, more than
    ``max_fev`` evaluations)."""
    cd = _compiled_dynamics(dyn)
    t = np.ascontiguousarray(t, dtype=float)
    n = len(t) - 1
    if cd.ok:
        X = np.empty((n + 1, dyn.nx))
        raw = np.zeros(6)
        x0 = np.ascontiguousarray(x0, dtype=float)
        cd.lib.vc_project(cd.handle, n, _p(t), _p(_c(alpha)), _p(_c(mu)), _p(_c(K)), _p(x0), rtol, atol,
                          int(max_fev), _p(X), _p(raw))
        if raw[4]:
            raise SweepError(raw[4], raw[3], "projection")
        return X, _info(raw, rtol, atol)
    nx, nuc = dyn.nx, dyn.nuc
    pp = Piecewise.stack([alpha, mu, K])
    pf = dyn._point.f

    def rhs(s, x):
        w = pp.at(s)
        return pf(x, w[nx:nx + nuc] + w[nx + nuc:].reshape(nuc, nx) @ (w[:nx] - x))[0]
    return solve_knots(rhs, t, x0, rtol, atol, "projection", max_fev)


# --------------------------------------------------------------- backward sweep
def backward(t, A, B, a, b, r_T, rtol, atol, Q=None, R=None, S=None, P_T=None, K=None, bound=np.inf,
             max_fev=10_000_000):
    """The backward sweep from ``T`` to ``0`` (docs/continuous.md, eqs. (8)-(10)).

    Riccati mode (``K`` None): ``y = (P, r, c)`` with
    ``-P' = A'P + PA - (PB + S) R^-1 (B'P + S') + Q``, ``P(T) = P_T``;
    ``-r' = (A - BK)'r + a - K'b`` with ``K = R^-1 (B'P + S')``, ``r(T) = r_T``;
    ``c' = ½ g'R^-1 g``, ``g = B'r + b``, ``c(T) = 0``.
    Costate mode (``K`` given, Piecewise nu*nx): ``y = r`` with that gain (eq. (6)).

    ``A`` (nx*nx), ``B`` (nx*nu), ``Q`` (nx*nx), ``R`` (nu*nu), ``S`` (nx*nu, optional),
    ``a`` (nx), ``b`` (nu), ``K`` are Piecewise on ``t``. Returns ``(Y, DY, SweepInfo)``:
    values and slopes at the knots (rows), ``Y[:, :nx*nx]`` = P (row-major), then r,
    then c. Raises :class:`SweepError`: ``ESCAPE`` when some ``|P_ij|`` exceeds
    ``bound`` (a finite escape: the quadratic model is not positive definite on the
    tangent space), ``NOT_PD`` when ``R(t)`` is not positive definite.
    """
    t = np.ascontiguousarray(t, dtype=float)
    n = len(t) - 1
    nx = a.m
    nu = b.m
    mode = 0 if K is None else 1
    yT = (np.concatenate([np.asarray(P_T, float).ravel(), np.asarray(r_T, float), [0.0]]) if mode == 0
          else np.asarray(r_T, float).copy())
    lib = _library()
    if lib is not None:
        ny = yT.size
        Y, DY, raw = np.empty((n + 1, ny)), np.empty((n + 1, ny)), np.zeros(6)
        yT = np.ascontiguousarray(yT)
        lib.vc_backward(n, _p(t), nx, nu, mode, _p(_c(A)), _p(_c(B)), _p(_c(Q)), _p(_c(S)), _p(_c(R)),
                        _p(_c(a)), _p(_c(b)), _p(_c(K)), _p(yT), float(bound), rtol, atol, int(max_fev), _p(Y),
                        _p(DY), _p(raw))
        if raw[4]:
            raise SweepError(raw[4], raw[3], "backward sweep")
        return Y, DY, _info(raw, rtol, atol)
    rhs = _back_rhs_py(nx, nu, A, B, a, b, Q, R, S, K)
    escape = None if mode else (lambda y: bound - np.abs(y[:nx * nx]).max())
    Yr, info = solve_knots(rhs, t[::-1], yT, rtol, atol, "backward sweep", max_fev, escape=escape)
    Y = Yr[::-1].copy()
    return Y, np.array([rhs(s, y) for s, y in zip(t, Y)]), info


def _back_rhs_py(nx, nu, A, B, a, b, Q, R, S, K):
    nP = nx * nx

    def rhs(s, y):
        At, Bt = A.at(s).reshape(nx, nx), B.at(s).reshape(nx, nu)
        at, bt = a.at(s), b.at(s)
        if K is not None:
            Kt = K.at(s).reshape(nu, nx)
            r = y
            g = Bt.T @ r + bt
            return -(At.T @ r + at - Kt.T @ g)
        P = y[:nP].reshape(nx, nx)
        P = 0.5 * (P + P.T)
        r = y[nP:nP + nx]
        PBS = P @ Bt + (0.0 if S is None else S.at(s).reshape(nx, nu))
        try:
            cf = cho_factor(R.at(s).reshape(nu, nu))
        except np.linalg.LinAlgError:
            raise SweepError(NOT_PD, s, "backward sweep") from None
        g = Bt.T @ r + bt
        Kt = cho_solve(cf, PBS.T)
        X = At.T @ P + P @ At - PBS @ Kt + Q.at(s).reshape(nx, nx)
        dP = -0.5 * (X + X.T)
        dr = -(At.T @ r + at - Kt.T @ g)
        return np.concatenate([dP.ravel(), dr, [0.5 * g @ cho_solve(cf, g)]])
    return rhs


# ---------------------------------------------------------------- forward sweep
def lq_input(t, B, R, b, P, r, Z, S=None):
    """``v = -R^-1 ((B'P + S') z + B'r + b)`` at the knots ``t`` for knot states ``Z``
    (docs/continuous.md, eq. (11)); all data Piecewise on ``t``."""
    n, nx, nu = len(t), r.m, b.m
    Bk = B(t).reshape(n, nx, nu)
    Pk = P(t).reshape(n, nx, nx)
    H = np.swapaxes(Bk, 1, 2) @ (0.5 * (Pk + np.swapaxes(Pk, 1, 2)))
    if S is not None:
        H = H + np.swapaxes(S(t).reshape(n, nx, nu), 1, 2)
    w = np.einsum("nij,nj->ni", H, Z) + np.einsum("nji,nj->ni", Bk, r(t)) + b(t)
    return -np.linalg.solve(R(t).reshape(n, nu, nu), w[..., None])[..., 0]


def forward(t, A, B, R, b, P, r, rtol, atol, S=None, max_fev=10_000_000):
    """The forward sweep (docs/continuous.md, eq. (11)): ``z(0) = 0``,
    ``z' = A z + B v`` with ``v = -R^-1 ((B'P + S') z + B'r + b)``, where ``P``
    (nx*nx) and ``r`` (nx) are Piecewise (the backward sweep's Hermite interpolants).
    Returns ``(Z, V, SweepInfo)`` at the knots."""
    t = np.ascontiguousarray(t, dtype=float)
    n = len(t) - 1
    nx, nu = r.m, b.m
    lib = _library()
    if lib is not None:
        Z, raw = np.empty((n + 1, nx)), np.zeros(6)
        lib.vc_forward(n, _p(t), nx, nu, _p(_c(A)), _p(_c(B)), _p(_c(S)), _p(_c(R)), _p(_c(b)), _p(_c(P)),
                       _p(_c(r)), rtol, atol, int(max_fev), _p(Z), _p(raw))
        if raw[4]:
            raise SweepError(raw[4], raw[3], "forward sweep")
        info = _info(raw, rtol, atol)
    else:
        def rhs(s, z):
            v = lq_input(np.array([s]), B, R, b, P, r, z[None], S)[0]
            return A.at(s).reshape(nx, nx) @ z + B.at(s).reshape(nx, nu) @ v
        Z, info = solve_knots(rhs, t, np.zeros(nx), rtol, atol, "forward sweep", max_fev)
    return Z, lq_input(t, B, R, b, P, r, Z, S), info


# ------------------------------------------------------ tangent of the projection
def tangent(t, A, B, K, beta, nu, rtol, atol, max_fev=10_000_000):
    """Knot values of ``z`` with ``z(0) = beta(0)``, ``z' = A z + B (nu + K (beta - z))``:
    the projection's derivative ``DP(eta) . (beta, nu)`` (docs eq. (12)); ``A``, ``B``,
    ``K`` (nu*nx), ``beta`` (nx), ``nu`` (nu) Piecewise on ``t``. Returns ``(Z, SweepInfo)``."""
    t = np.ascontiguousarray(t, dtype=float)
    n = len(t) - 1
    nx, nuc = beta.m, nu.m
    lib = _library()
    if lib is not None:
        Z, raw = np.empty((n + 1, nx)), np.zeros(6)
        lib.vc_tangent(n, _p(t), nx, nuc, _p(_c(A)), _p(_c(B)), _p(_c(K)), _p(_c(beta)), _p(_c(nu)), rtol, atol,
                       int(max_fev), _p(Z), _p(raw))
        if raw[4]:
            raise SweepError(raw[4], raw[3], "tangent sweep")
        return Z, _info(raw, rtol, atol)

    def rhs(s, z):
        Kt = K.at(s).reshape(nuc, nx)
        return A.at(s).reshape(nx, nx) @ z + B.at(s).reshape(nx, nuc) @ (nu.at(s) + Kt @ (beta.at(s) - z))
    return solve_knots(rhs, t, beta.at(t[0]), rtol, atol, "tangent sweep", max_fev)
