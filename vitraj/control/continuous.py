"""Continuous-time LQR and affine LQ solvers.

Same conventions as :mod:`vitraj.control.discrete` (½ factor in the cost,
``u = -K x``), with integrals in place of sums::

    J = ∫_{t0}^{tf} [ ½ xᵀQx + xᵀSu + ½ uᵀRu + aᵀx + bᵀu ] dt
        + ½ x(tf)ᵀ P_T x(tf) + r_Tᵀ x(tf),        ẋ = A x + B u.

Problem data are given as callables ``t -> ndarray`` taking a scalar time
(constant arrays are accepted too).  Riccati and adjoint equations are
integrated backward in time with :func:`scipy.integrate.solve_ivp` and kept as
dense output; the returned objects evaluate ``P(t)``, ``K(t)``, ... at a
scalar ``t`` (giving an array) or at an array of times (stacked along a new
leading axis).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.linalg.lapack import dpotrf, dpotrs

from .discrete import NotPositiveDefiniteError, _min_eig

__all__ = [
    "clqr",
    "tv_clqr",
    "solve_clq",
    "RiccatiSolution",
    "CLQSolution",
]


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def _as_fn(X, name, shape=None):
    """Callable ``t -> float array`` from a callable or a constant array."""
    if X is None:
        return None
    if callable(X):
        if shape is None:
            return lambda t: np.asarray(X(t), dtype=float)

        def f(t):
            v = np.asarray(X(t), dtype=float)
            if v.shape != shape:
                raise ValueError(f"{name}(t) has shape {v.shape}, expected {shape}")
            return v
        return f
    c = np.array(X, dtype=float)
    if shape is not None and c.shape != shape:
        raise ValueError(f"{name} has shape {c.shape}, expected {shape}")
    c.setflags(write=False)
    return lambda t: c


def _chol(R, t):
    L, info = dpotrf(R, 0, 0)
    if info != 0:
        ev = _min_eig(R)
        raise NotPositiveDefiniteError(
            f"R(t) is not positive definite at t={t:.6g} (smallest eigenvalue {ev:.6g})",
            t=float(t), min_eig=ev)
    return L


def _shapes(A_fn, B_fn, t):
    A = A_fn(t)
    B = B_fn(t)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A(t) must be square, got shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"B(t) must have shape (nx, nu), got {B.shape}")
    return B.shape


class _Dense:
    """Evaluation of an OdeSolution on [t0, tf] with shape handling."""

    def __init__(self, sol, t0, tf):
        self.sol = sol
        self.t0 = float(t0)
        self.tf = float(tf)
        self._tol = 1e-9 * max(1.0, abs(self.tf - self.t0))

    def __call__(self, t):
        tt = np.asarray(t, dtype=float)
        if tt.size and (tt.min() < self.t0 - self._tol or tt.max() > self.tf + self._tol):
            raise ValueError(f"t outside the solved interval [{self.t0}, {self.tf}]")
        y = self.sol(np.clip(tt.ravel(), self.t0, self.tf))  # (ny, m)
        return tt.shape, y


def _riccati_rhs_terms(P, A, B, R, S, t):
    """Return (Pdot, K) for −Ṗ = AᵀP + PA − (PB+S)R⁻¹(BᵀP+Sᵀ) + Q (Q added by caller)."""
    PBS = P @ B
    if S is not None:
        PBS += S
    K, _ = dpotrs(_chol(R, t), PBS.T)     # R⁻¹(BᵀP + Sᵀ)
    AtP = A.T @ P
    X = AtP + AtP.T - PBS @ K
    return X, K


# ---------------------------------------------------------------------------
# infinite horizon
# ---------------------------------------------------------------------------

def clqr(A, B, Q, R, S=None):
    """Infinite-horizon continuous-time LQR.

    Minimizes ``∫ ½ xᵀQx + xᵀSu + ½ uᵀRu dt`` subject to ``ẋ = Ax + Bu``
    with ``u = -K x``.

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
        Gain ``K = R⁻¹(BᵀP + Sᵀ)``.
    P : ndarray, shape (nx, nx)
        Stabilizing solution of the continuous algebraic Riccati equation
        (:func:`scipy.linalg.solve_continuous_are`).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    if S is not None:
        S = np.asarray(S, dtype=float)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R, s=S)
    P = 0.5 * (P + P.T)
    H = B.T @ P
    if S is not None:
        H = H + S.T
    K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(R), H)
    return K, P


# ---------------------------------------------------------------------------
# time-varying Riccati
# ---------------------------------------------------------------------------

class RiccatiSolution:
    """Dense solution of a backward Riccati differential equation.

    Returned by :func:`tv_clqr` (and used inside :class:`CLQSolution`).

    Attributes
    ----------
    t0, tf : float
        Interval on which the solution is defined.
    nx, nu : int
        State and input dimensions.
    ode : scipy.integrate.OdeResult
        The raw :func:`~scipy.integrate.solve_ivp` result (backward in time).
    """

    def __init__(self, ode, t0, tf, nx, nu, B_fn, R_fn, S_fn, offset=0):
        self.ode = ode
        self.t0 = float(t0)
        self.tf = float(tf)
        self.nx = nx
        self.nu = nu
        self._dense = _Dense(ode.sol, t0, tf)
        self._B, self._R, self._S = B_fn, R_fn, S_fn
        self._off = offset

    def P(self, t):
        """Riccati matrix ``P(t)``.

        Parameters
        ----------
        t : float or array_like
            Time(s) in ``[t0, tf]``.

        Returns
        -------
        ndarray
            Shape ``(nx, nx)`` for scalar `t`, else ``t.shape + (nx, nx)``.
        """
        shape, y = self._dense(t)
        nx = self.nx
        P = y[self._off:self._off + nx * nx].T.reshape(shape + (nx, nx))
        return 0.5 * (P + np.swapaxes(P, -1, -2))

    def K(self, t):
        """Feedback gain ``K(t) = R(t)⁻¹(B(t)ᵀP(t) + S(t)ᵀ)`` (``u = -K x``).

        Parameters
        ----------
        t : float or array_like
            Time(s) in ``[t0, tf]``.

        Returns
        -------
        ndarray
            Shape ``(nu, nx)`` for scalar `t`, else ``t.shape + (nu, nx)``.
        """
        tt = np.asarray(t, dtype=float)
        P = self.P(tt).reshape((-1, self.nx, self.nx))
        out = np.empty((P.shape[0], self.nu, self.nx))
        for i, ti in enumerate(tt.ravel()):
            H = self._B(ti).T @ P[i]
            if self._S is not None:
                H += self._S(ti).T
            out[i] = dpotrs(_chol(self._R(ti), ti), H)[0]
        return out.reshape(tt.shape + (self.nu, self.nx))


def _integrate_backward(rhs, y_T, t0, tf, rtol, atol, method, ivp_options):
    ode = solve_ivp(rhs, (tf, t0), y_T, method=method, dense_output=True,
                    rtol=rtol, atol=atol, **ivp_options)
    if not ode.success:
        raise RuntimeError(f"backward Riccati integration failed: {ode.message}")
    if not np.all(np.isfinite(ode.y[:, -1])):
        raise np.linalg.LinAlgError("non-finite values in the Riccati integration")
    return ode


def _lq_functions(A_of_t, B_of_t, Q_of_t, R_of_t, S_of_t, t0, tf):
    """Validated callables ``A, B, Q, R, S`` of an LQ problem on ``[t0, tf]`` and its
    sizes ``(nx, nu)``."""
    if not tf > t0:
        raise ValueError("need t0 < tf")
    nx, nu = _shapes(_as_fn(A_of_t, "A"), _as_fn(B_of_t, "B"), tf)
    return (_as_fn(A_of_t, "A", (nx, nx)), _as_fn(B_of_t, "B", (nx, nu)), _as_fn(Q_of_t, "Q", (nx, nx)),
            _as_fn(R_of_t, "R", (nu, nu)), _as_fn(S_of_t, "S", (nx, nu)), nx, nu)


def tv_clqr(A_of_t, B_of_t, Q_of_t, R_of_t, P_T, t0, tf, S_of_t=None,
            rtol=1e-8, atol=1e-10, method="DOP853", **ivp_options):
    """Finite-horizon time-varying continuous LQR (Riccati ODE).

    Integrates ``−Ṗ = AᵀP + PA − (PB+S)R⁻¹(BᵀP+Sᵀ) + Q``, ``P(tf) = P_T``
    backward from `tf` to `t0`.

    Parameters
    ----------
    A_of_t : callable or ndarray
        ``t -> (nx, nx)`` (a constant array is accepted).
    B_of_t : callable or ndarray
        ``t -> (nx, nu)``.
    Q_of_t : callable or ndarray
        ``t -> (nx, nx)``.
    R_of_t : callable or ndarray
        ``t -> (nu, nu)``, symmetric positive definite.
    P_T : ndarray, shape (nx, nx)
        Terminal weight.
    t0, tf : float
        Interval, ``t0 < tf``.
    S_of_t : callable or ndarray, optional
        ``t -> (nx, nu)`` cross weight.
    rtol, atol : float, optional
        Tolerances of :func:`scipy.integrate.solve_ivp`.
    method : str, optional
        Integration method of :func:`~scipy.integrate.solve_ivp`
        (default ``"DOP853"``; use ``"Radau"`` for stiff problems, e.g. very
        small `R`).
    **ivp_options
        Passed on to :func:`~scipy.integrate.solve_ivp`, e.g. ``max_step``.
        Only the step end points are error controlled: where ``P`` is nearly
        constant (long horizons of time-invariant problems) the explicit
        methods take very long steps and the dense interpolant in between can
        be off by far more than `rtol` (≈5e-7 for the double-integrator
        example with the defaults); bound ``max_step`` if ``P(t)`` between
        steps must be accurate.

    Returns
    -------
    RiccatiSolution
        With vectorized methods ``P(t)`` and ``K(t)``.

    Raises
    ------
    NotPositiveDefiniteError
        If ``R(t)`` is not positive definite at some evaluated time (``.t``).
    """
    A_fn, B_fn, Q_fn, R_fn, S_fn, nx, nu = _lq_functions(A_of_t, B_of_t, Q_of_t, R_of_t, S_of_t, t0, tf)
    P_T = np.asarray(P_T, dtype=float)
    if P_T.shape != (nx, nx):
        raise ValueError(f"P_T must have shape {(nx, nx)}, got {P_T.shape}")

    def rhs(t, y):
        P = y.reshape(nx, nx)
        P = 0.5 * (P + P.T)
        X, _ = _riccati_rhs_terms(P, A_fn(t), B_fn(t), R_fn(t),
                                  None if S_fn is None else S_fn(t), t)
        X += Q_fn(t)
        X += X.T
        X *= -0.5
        return X.ravel()

    y_T = (0.5 * (P_T + P_T.T)).ravel()
    ode = _integrate_backward(rhs, y_T, t0, tf, rtol, atol, method, ivp_options)
    return RiccatiSolution(ode, t0, tf, nx, nu, B_fn, R_fn, S_fn)


# ---------------------------------------------------------------------------
# affine LQ
# ---------------------------------------------------------------------------

class CLQSolution(RiccatiSolution):
    """Solution of the continuous affine LQ problem (see :func:`solve_clq`).

    Inherits ``P(t)`` and ``K(t)`` from :class:`RiccatiSolution`.

    Attributes
    ----------
    value : float
        Optimal cost predicted by the backward pass,
        ``c(t0) = −∫ ½ gᵀR⁻¹g dt`` with ``g = Bᵀr + b``.
    cost : float
        Cost ``J`` of the computed ``(z, v)``, integrated along the forward
        pass (equals `value` up to integration error).
    linear_cost : float
        ``∫ aᵀz + bᵀv dt + r_Tᵀz(tf)`` (the directional derivative ``Dg·ζ``
        in PRONTO); equals ``2 * value`` at the optimum.
    ode_forward : scipy.integrate.OdeResult
        The raw forward integration result (state ``z``, then the two cost
        accumulators).
    """

    def __init__(self, ode, t0, tf, nx, nu, fns, ode_fwd, value, cost, lin):
        super().__init__(ode, t0, tf, nx, nu, fns["B"], fns["R"], fns["S"])
        self._fns = fns
        self.ode_forward = ode_fwd
        self._zdense = _Dense(ode_fwd.sol, t0, tf)
        self.value = float(value)
        self.cost = float(cost)
        self.linear_cost = float(lin)

    def r(self, t):
        """Linear part ``r(t)`` of the value function ``½xᵀPx + rᵀx + c``.

        Parameters
        ----------
        t : float or array_like
            Time(s) in ``[t0, tf]``.

        Returns
        -------
        ndarray
            Shape ``(nx,)`` for scalar `t`, else ``t.shape + (nx,)``.
        """
        shape, y = self._dense(t)
        nx = self.nx
        return y[nx * nx:nx * nx + nx].T.reshape(shape + (nx,))

    def z(self, t):
        """Optimal state perturbation ``z(t)`` (``z(t0) = 0``).

        Parameters
        ----------
        t : float or array_like
            Time(s) in ``[t0, tf]``.

        Returns
        -------
        ndarray
            Shape ``(nx,)`` for scalar `t`, else ``t.shape + (nx,)``.
        """
        shape, y = self._zdense(t)
        return y[:self.nx].T.reshape(shape + (self.nx,))

    def v(self, t):
        """Optimal input perturbation ``v(t) = −K(t)z(t) − R⁻¹(Bᵀr + b)``.

        Parameters
        ----------
        t : float or array_like
            Time(s) in ``[t0, tf]``.

        Returns
        -------
        ndarray
            Shape ``(nu,)`` for scalar `t`, else ``t.shape + (nu,)``.
        """
        tt = np.asarray(t, dtype=float)
        flat = tt.ravel()
        Z = self.z(flat)
        P = self.P(flat)
        r = self.r(flat)
        out = np.empty((flat.size, self.nu))
        for i, ti in enumerate(flat):
            out[i] = self._fns["v"](ti, Z[i], P[i], r[i])
        return out.reshape(tt.shape + (self.nu,))


def solve_clq(A_of_t, B_of_t, Q_of_t, R_of_t, a_of_t, b_of_t, P_T, r_T, t0, tf,
              S_of_t=None, rtol=1e-8, atol=1e-10, method="DOP853", **ivp_options):
    """Solve the continuous affine LQ problem with ``z(t0) = 0``.

    Minimizes ``J`` (module docstring) subject to ``ż = Az + Bv``,
    ``z(t0) = 0``.  Backward, together:
    ``−Ṗ = AᵀP + PA − (PB+S)R⁻¹(BᵀP+Sᵀ) + Q``, ``P(tf) = P_T``;
    ``−ṙ = (A − BK)ᵀr + a − Kᵀb``, ``r(tf) = r_T``, with
    ``K = R⁻¹(BᵀP + Sᵀ)``; and the value constant ``ċ = ½ gᵀR⁻¹g``,
    ``g = Bᵀr + b``, ``c(tf) = 0``.  Forward:
    ``v = −Kz − R⁻¹(Bᵀr + b)``, ``ż = Az + Bv``.

    Parameters
    ----------
    A_of_t, B_of_t, Q_of_t, R_of_t : callable or ndarray
        As in :func:`tv_clqr`.
    a_of_t : callable or ndarray or None
        ``t -> (nx,)`` linear state cost.
    b_of_t : callable or ndarray or None
        ``t -> (nu,)`` linear input cost.
    P_T : ndarray, shape (nx, nx)
        Terminal weight.
    r_T : ndarray, shape (nx,), or None
        Linear terminal cost.
    t0, tf : float
        Interval, ``t0 < tf``.
    S_of_t : callable or ndarray, optional
        ``t -> (nx, nu)`` cross weight.
    rtol, atol : float, optional
        Tolerances of :func:`scipy.integrate.solve_ivp` (both passes).
    method : str, optional
        Integration method (default ``"DOP853"``).
    **ivp_options
        Passed on to :func:`~scipy.integrate.solve_ivp` (both passes), e.g.
        ``max_step``; see :func:`tv_clqr` on interpolation accuracy.

    Returns
    -------
    CLQSolution
        Dense callables ``z(t)``, ``v(t)``, ``P(t)``, ``r(t)``, ``K(t)`` and
        the numbers ``value``, ``cost``, ``linear_cost``.

    Raises
    ------
    NotPositiveDefiniteError
        If ``R(t)`` is not positive definite at some evaluated time (``.t``).
    """
    A_fn, B_fn, Q_fn, R_fn, S_fn, nx, nu = _lq_functions(A_of_t, B_of_t, Q_of_t, R_of_t, S_of_t, t0, tf)
    a_fn = _as_fn(a_of_t, "a", (nx,))
    b_fn = _as_fn(b_of_t, "b", (nu,))
    P_T = np.asarray(P_T, dtype=float)
    if P_T.shape != (nx, nx):
        raise ValueError(f"P_T must have shape {(nx, nx)}, got {P_T.shape}")
    r_T = np.zeros(nx) if r_T is None else np.asarray(r_T, dtype=float)
    if r_T.shape != (nx,):
        raise ValueError(f"r_T must have shape {(nx,)}, got {r_T.shape}")
    zeros_x, zeros_u = np.zeros(nx), np.zeros(nu)
    if a_fn is None:
        a_fn = lambda t: zeros_x          # noqa: E731
    if b_fn is None:
        b_fn = lambda t: zeros_u          # noqa: E731
    nP = nx * nx

    def rhs_back(t, y):
        P = y[:nP].reshape(nx, nx)
        P = 0.5 * (P + P.T)
        r = y[nP:nP + nx]
        A, B, R = A_fn(t), B_fn(t), R_fn(t)
        PBS = P @ B
        if S_fn is not None:
            PBS += S_fn(t)
        L = _chol(R, t)
        g = B.T @ r + b_fn(t)
        KC, _ = dpotrs(L, np.column_stack((PBS.T, g)))   # R⁻¹[BᵀP+Sᵀ, g]
        K, Rg = KC[:, :nx], KC[:, nx]
        AtP = A.T @ P
        X = AtP + AtP.T - PBS @ K + Q_fn(t)
        X += X.T
        X *= -0.5
        dr = -(A.T @ r + a_fn(t) - K.T @ g)          # (A − BK)ᵀr + a − Kᵀb
        dc = 0.5 * g @ Rg
        return np.concatenate((X.ravel(), dr, [dc]))

    y_T = np.concatenate(((0.5 * (P_T + P_T.T)).ravel(), r_T, [0.0]))
    ode_b = _integrate_backward(rhs_back, y_T, t0, tf, rtol, atol, method, ivp_options)
    back = ode_b.sol

    def v_of(t, z, P, r):
        B, R = B_fn(t), R_fn(t)
        H = B.T @ P
        if S_fn is not None:
            H += S_fn(t).T
        rhs = np.column_stack((H @ z + B.T @ r + b_fn(t),))
        return -dpotrs(_chol(R, t), rhs)[0][:, 0]

    def rhs_fwd(t, y):
        yb = back(t)
        P = yb[:nP].reshape(nx, nx)
        P = 0.5 * (P + P.T)
        r = yb[nP:nP + nx]
        z = y[:nx]
        v = v_of(t, z, P, r)
        a, b = a_fn(t), b_fn(t)
        lin = a @ z + b @ v
        quad = 0.5 * (z @ Q_fn(t) @ z + v @ R_fn(t) @ v)
        if S_fn is not None:
            quad += z @ S_fn(t) @ v
        dz = A_fn(t) @ z + B_fn(t) @ v
        return np.concatenate((dz, [quad + lin, lin]))

    ode_f = solve_ivp(rhs_fwd, (t0, tf), np.zeros(nx + 2), method=method,
                      dense_output=True, rtol=rtol, atol=atol, **ivp_options)
    if not ode_f.success:
        raise RuntimeError(f"forward integration failed: {ode_f.message}")
    zT = ode_f.y[:nx, -1]
    cost = ode_f.y[nx, -1] + 0.5 * zT @ P_T @ zT + r_T @ zT
    lin = ode_f.y[nx + 1, -1] + r_T @ zT
    value = ode_b.y[-1, -1]           # V(t0, 0) = c(t0) = -∫ ½ gᵀR⁻¹g dt
    fns = dict(B=B_fn, R=R_fn, S=S_fn, v=v_of)
    return CLQSolution(ode_b, t0, tf, nx, nu, fns, ode_f, value, cost, lin)
