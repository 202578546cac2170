"""Continuous mixed dynamic-kinematic dynamics ``xdot = f(x, u_c)`` with holonomic
constraints (docs/algorithms.md, eq. 1.2), and its exact first and second derivatives.

Layout and conventions
----------------------
Used by :mod:`vitraj.dynamics.continuous_sim` (the simulation) and
:mod:`vitraj.optimize.continuous` (the optimizer).

* State ``x = (q, dq)`` over *all* configurations (``nq`` each, in
  ``model.config_names`` order): ``nx = 2 nq``. Units: those of the configurations
  (m, rad) and per second.
* Input ``u_c = (u, a)``: the model's force inputs ``u`` (``nu``, N or N m, entering
  as ``F = B u``) followed by the kinematic accelerations ``a = ddq^K`` (``nk``,
  m/s^2 or rad/s^2). ``n_uc = nu + nk``.
* ``f(x, u_c) = (dq, ddq)`` with ``ddq^K = a`` and ``(ddq^D, lam)`` the solution of the
  index-1 KKT system (dynamic rows only)::

      M_DD ddq^D - A_D^T lam = Dv
      A_D ddq^D             = -A_K a - dq^T D2h dq  [- 2 alpha A dq - beta^2 h]

  with ``Dv = dL/dq_D - M_DK a - sum_j Lqdq[j, D] dq_j + F_D``, ``A = Dh(q)``,
  ``M = d2L/d(dq)^2`` (the mass matrix), ``F = -c dq + B u`` (damping and force
  inputs) and constraint forces ``+Dh^T lam`` (the sign of
  :mod:`vitraj.model.elements`). The bracket is the optional Baumgarte
  stabilization ``hddot + 2 alpha hdot + beta^2 h = 0`` (``alpha, beta`` in 1/s); on
  the constraint manifold (``h = 0``, ``hdot = A dq = 0``) it changes nothing.
* The Lagrangian is ``T - V`` with ``T`` quadratic in ``dq``, so ``M`` depends on ``q``
  only (the kernels have no derivative of ``L`` of third order in ``dq``).

Every function accepts one point (``x`` of shape ``(nx,)``) or a batch over a leading
time axis (``(N, nx)``) and returns arrays with the matching leading shape.

Derivatives: ``(ddq^D, lam) = y(p)`` is defined implicitly by ``G(y, p) = 0`` with
``p = (q, dq, u, a)``; ``y_p = -G_y^{-1} G_p`` (needs ``lag3``, ``con3``) and, for a
costate ``z``, ``z . f_pp = -Y^T H Y`` where ``mu`` solves ``G_y^T mu = (z_ddq^D, 0)``,
``H`` is the Hessian of ``mu . G`` over ``(ddq, lam, q, dq)`` and ``Y`` the tangent of
that tuple with respect to ``p`` (needs ``lag4``, ``con4``). A weight ``w`` on the
multipliers (``z . f + w . lam``, for constraints on the string tensions) only changes
the adjoint's right-hand side to ``(z_ddq^D, w)``: ``lam`` is a part of ``y``.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np

from .vi import project_configuration

#: relative pivot (point path) or reciprocal condition number (batched path) below which
#: the KKT matrix counts as singular
_SINGULAR = 1e-12


class KKTSingularError(np.linalg.LinAlgError):
    """The KKT matrix ``[[M_DD, -A_D^T], [A_D, 0]]`` is singular (a degenerate string
    configuration, or more constraints than the dynamic configurations can satisfy)."""


class ContinuousDynamics:
    """Continuous dynamics of ``model`` (see the module docstring for the layout).

    Parameters
    ----------
    model : Model
    baumgarte : tuple (alpha, beta) or None
        Baumgarte stabilization of the index-1 constraint ``hddot = 0``:
        ``hddot + 2 alpha hdot + beta^2 h = 0`` (1/s). ``None`` (default): none.
    backend : {"auto", "c", "numpy"}
        Kernel backend (:meth:`Model.kernels`).

    Attributes
    ----------
    nq, nd, nk, nu, nc : int
    nx : int
        ``2 nq``.
    nuc : int
        ``nu + nk``.
    D, K : ndarray of int
        Dynamic and kinematic configuration indices.
    """

    def __init__(self, model, baumgarte=None, backend="auto"):
        self.model = model
        self.kernels = model.kernels(backend)
        self.nq, self.nd, self.nk, self.nu, self.nc = model.nq, model.nd, model.nk, model.nu, model.nc
        self.nx = 2 * self.nq
        self.nuc = self.nu + self.nk
        self.D, self.K = model.dynamic_indices, model.kinematic_indices
        self.damping = model.damping_vector()
        self.Bmat = model.input_matrix()
        if baumgarte is None:
            self.alpha = self.beta = 0.0
        else:
            self.alpha, self.beta = (float(v) for v in baumgarte)
            if self.alpha < 0 or self.beta < 0:
                raise ValueError("Baumgarte parameters must be non-negative")
        self.baumgarte = None if baumgarte is None else (self.alpha, self.beta)
        self._point = _PointEvaluator(self)

    # ------------------------------------------------------------- layout
    def split_state(self, x):
        x = np.asarray(x)
        return x[..., :self.nq], x[..., self.nq:]

    def split_input(self, uc):
        uc = np.asarray(uc)
        return uc[..., :self.nu], uc[..., self.nu:]

    def state_names(self) -> list:
        names = self.model.config_names
        return list(names) + [f"d_{n}" for n in names]

    def input_names(self) -> list:
        return list(self.model.input_names) + [f"dd_{n}" for n in self.model.kinematic_names]

    # ------------------------------------------------------------ dynamics
    def _terms(self, q, dq, uc, check=True):
        """Batched KKT solve; returns a dict of everything the derivatives reuse.
        ``check``: test every sample's KKT matrix for singularity (an SVD per sample;
        callers whose samples an integrator has already evaluated may skip it)."""
        nq, nd, nc, nu = self.nq, self.nd, self.nc, self.nu
        D, K = self.D, self.K
        kern = self.kernels
        lg = kern.lag2(q, dq)
        c1 = kern.con1(q)
        c2 = kern.con2(q)
        M = lg["Ldqdq"]
        u, a = uc[:, :nu], uc[:, nu:]
        F = -self.damping * dq + u @ self.Bmat.T
        rhs = lg["Lq"] - np.einsum("nji,nj->ni", lg["Lqdq"], dq) + F
        rhsD = rhs[:, D] - np.einsum("nij,nj->ni", M[:, D][:, :, K], a)
        Ah, h, D2h = c1["Dh"], c1["h"], c2["D2h"]
        gam = (-np.einsum("nck,nk->nc", Ah[:, :, K], a)
               - np.einsum("ncjk,nj,nk->nc", D2h, dq, dq))
        if self.alpha or self.beta:
            gam -= 2 * self.alpha * np.einsum("ncj,nj->nc", Ah, dq) + self.beta ** 2 * h
        n = len(q)
        J = np.zeros((n, nd + nc, nd + nc))
        J[:, :nd, :nd] = M[:, D][:, :, D]
        AD = Ah[:, :, D]
        J[:, :nd, nd:] = -np.swapaxes(AD, 1, 2)
        J[:, nd:, :nd] = AD
        try:
            y = np.linalg.solve(J, np.concatenate([rhsD, gam], axis=1)[..., None])[..., 0]
        except np.linalg.LinAlgError:
            raise KKTSingularError("singular KKT matrix of the continuous dynamics") from None
        if check and n and nd + nc:
            sv = np.linalg.svd(J, compute_uv=False)
            bad = sv[:, -1] <= _SINGULAR * sv[:, 0]
            if bad.any():
                raise KKTSingularError(f"singular KKT matrix of the continuous dynamics (sample "
                                       f"{int(np.argmax(bad))}, reciprocal condition "
                                       f"{sv[bad][0, -1] / sv[bad][0, 0]:.1e})")
        ddq = np.empty((n, nq))
        ddq[:, D] = y[:, :nd]
        ddq[:, K] = a
        return dict(lg=lg, M=M, Ah=Ah, h=h, D2h=D2h, J=J, ddq=ddq, lam=y[:, nd:], q=q, dq=dq, u=u, a=a)

    def _prep(self, x, uc):
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        uc = np.asarray(uc, dtype=float).reshape(len(x), self.nuc)
        return x[:, :self.nq], x[:, self.nq:], uc, single

    def f(self, x, uc):
        """``xdot = (dq, ddq)``, shape ``(nx,)`` or ``(N, nx)``.

        Raises
        ------
        KKTSingularError
        """
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            return self._point.f(x, np.asarray(uc, dtype=float))[0]
        q, dq, uc, single = self._prep(x, uc)
        t = self._terms(q, dq, uc)
        return np.concatenate([dq, t["ddq"]], axis=1)

    def solve(self, x, uc, check=True):
        """``(xdot, lam)`` at once (one KKT solve); ``check`` as :meth:`linearize`."""
        q, dq, uc, single = self._prep(x, uc)
        t = self._terms(q, dq, uc, check)
        xd = np.concatenate([dq, t["ddq"]], axis=1)
        return (xd[0], t["lam"][0]) if single else (xd, t["lam"])

    def lam(self, x, uc):
        """Constraint multipliers ``lam`` (force ``+Dh^T lam``), shape ``(nc,)`` or ``(N, nc)``."""
        return self.solve(x, uc)[1]

    # -------------------------------------------------------- derivatives
    def _first(self, t):
        """``dy/dp`` (N, nd+nc, np) with ``p = (q, dq, u, a)``, and the pieces."""
        nq, nd, nc, nu, nk = self.nq, self.nd, self.nc, self.nu, self.nk
        D, K = self.D, self.K
        q, dq = t["q"], t["dq"]
        lg, M, Ah, D2h, ddq, lam = t["lg"], t["M"], t["Ah"], t["D2h"], t["ddq"], t["lam"]
        l3 = self.kernels.lag3(q, dq)
        n = len(q)
        npar = 2 * nq + nu + nk
        Gp = np.zeros((n, nd + nc, npar))
        # Phi_i = sum_j M_ij ddq_j - Lq_i + sum_j Lqdq[j,i] dq_j + c_i dq_i - (B u)_i - sum_c lam_c A[c,i]
        Pq = (np.einsum("nlij,nj->nil", l3["Lqdqdq"], ddq) - lg["Lqq"]
              + np.einsum("nlji,nj->nil", l3["Lqqdq"], dq))
        if nc:
            Pq -= np.einsum("nc,ncil->nil", lam, D2h)
        Lqdq = lg["Lqdq"]
        Pdq = (-Lqdq + np.swapaxes(Lqdq, 1, 2) + np.einsum("njil,nj->nil", l3["Lqdqdq"], dq)
               + np.diag(self.damping))
        Gp[:, :nd, :nq] = Pq[:, D]
        Gp[:, :nd, nq:2 * nq] = Pdq[:, D]
        Gp[:, :nd, 2 * nq:2 * nq + nu] = -self.Bmat[D]
        Gp[:, :nd, 2 * nq + nu:] = M[:, D][:, :, K]
        if nc:
            D3h = self.kernels.con3(q)["D3h"]
            Sq = (np.einsum("ncjl,nj->ncl", D2h, ddq) + np.einsum("ncjkl,nj,nk->ncl", D3h, dq, dq))
            Sdq = 2 * np.einsum("nclk,nk->ncl", D2h, dq)
            if self.alpha or self.beta:
                Sq += 2 * self.alpha * np.einsum("ncjl,nj->ncl", D2h, dq) + self.beta ** 2 * Ah
                Sdq += 2 * self.alpha * Ah
            Gp[:, nd:, :nq] = Sq
            Gp[:, nd:, nq:2 * nq] = Sdq
            Gp[:, nd:, 2 * nq + nu:] = Ah[:, :, K]
            t["D3h"] = D3h
        t["l3"] = l3
        return -np.linalg.solve(t["J"], Gp)

    def _assemble(self, yp, n):
        nq, nd, nx = self.nq, self.nd, self.nx
        D, K = self.D, self.K
        A = np.zeros((n, nx, nx))
        B = np.zeros((n, nx, self.nuc))
        A[:, np.arange(nq), nq + np.arange(nq)] = 1.0
        A[:, nq + D, :] = yp[:, :nd, :nx]
        B[:, nq + D, :] = yp[:, :nd, nx:]
        B[:, nq + K, self.nu + np.arange(self.nk)] = 1.0
        return A, B

    def linearize(self, x, uc, check=True):
        """Exact ``A = df/dx`` (nx, nx) and ``B = df/du_c`` (nx, nuc), batched.
        ``check=False`` skips the singularity test of the KKT matrices (for states an
        integrator has already evaluated, e.g. an admissible trajectory)."""
        q, dq, uc, single = self._prep(x, uc)
        t = self._terms(q, dq, uc, check)
        yp = self._first(t)
        A, B = self._assemble(yp, len(q))
        return (A[0], B[0]) if single else (A, B)

    def derivatives(self, x, uc):
        """``(xdot, lam, A, B)`` at once."""
        q, dq, uc, single = self._prep(x, uc)
        t = self._terms(q, dq, uc)
        yp = self._first(t)
        A, B = self._assemble(yp, len(q))
        xd = np.concatenate([dq, t["ddq"]], axis=1)
        out = (xd, t["lam"], A, B)
        return tuple(o[0] for o in out) if single else out

    def multiplier_derivatives(self, x, uc, check=True):
        """``(lam, lam_x, lam_u)``: the multipliers (nc,) and their exact first
        derivatives ``d lam / dx`` (nc, nx) and ``d lam / du_c`` (nc, nuc), batched
        (the ``lam`` rows of the implicit derivative ``dy/dp`` of the KKT system, module
        docstring). ``check`` as :meth:`linearize`."""
        q, dq, uc, single = self._prep(x, uc)
        t = self._terms(q, dq, uc, check)
        yp = self._first(t)[:, self.nd:, :]
        out = (t["lam"], yp[:, :, :self.nx], yp[:, :, self.nx:])
        return tuple(o[0] for o in out) if single else out

    def second_derivatives(self, x, uc, z, check=True, wlam=None):
        """Second derivatives of ``f`` contracted with a costate ``z`` (nx,), plus those
        of the multipliers contracted with a weight ``wlam`` (nc,) if given:
        ``(S_xx (nx, nx), S_xu (nx, nuc), S_uu (nuc, nuc))`` of
        ``S = z . f + wlam . lam``, batched.

        ``(z . f_xu)[i, j] = sum_k z_k d2 f_k / dx_i du_j``. ``lam`` is a part of the KKT
        unknowns ``y = (ddq^D, lam)``, so its weight enters the adjoint's right-hand side
        beside ``z`` (``G_y^T mu = (z_ddq^D, wlam)``, module docstring). ``f`` and
        ``lam`` are affine in ``u_c``, so ``S_uu = 0``; it is returned for the
        protocol's sake. ``check`` as :meth:`linearize`.
        """
        q, dq, uc, single = self._prep(x, uc)
        z = np.asarray(z, dtype=float).reshape(len(q), self.nx)
        nq, nd, nc, nu, nk, nx = self.nq, self.nd, self.nc, self.nu, self.nk, self.nx
        D, K = self.D, self.K
        n = len(q)
        t = self._terms(q, dq, uc, check)
        yp = self._first(t)
        # adjoint of the KKT system: J^T mu = (w, wlam), w = z over the ddq^D rows
        rhs = np.zeros((n, nd + nc))
        rhs[:, :nd] = z[:, nq + D]
        if wlam is not None:
            rhs[:, nd:] = np.asarray(wlam, dtype=float).reshape(n, nc)
        mu = np.linalg.solve(np.swapaxes(t["J"], 1, 2), rhs[..., None])[..., 0]
        m = np.zeros((n, nq))
        m[:, D] = mu[:, :nd]
        nu_ = mu[:, nd:]
        ddq, lam, D2h = t["ddq"], t["lam"], t["D2h"]
        l3 = t["l3"]
        l4 = self.kernels.lag4(q, dq)
        al, be = self.alpha, self.beta
        # Hessian of mu . G over e = (ddq [nq], lam [nc], q [nq], dq [nq])
        H_aq = np.einsum("ni,nlij->njl", m, l3["Lqdqdq"])
        H_qq = (np.einsum("ni,nj,nlkij->nlk", m, ddq, l4["Lqqdqdq"])
                - np.einsum("ni,nilk->nlk", m, l3["Lqqq"]))
        H_qq += np.einsum("ni,nj,njlki->nlk", m, dq, l4["Lqqqdq"])
        H_qdq = (-np.einsum("ni,nilk->nlk", m, l3["Lqqdq"]) + np.einsum("ni,nlki->nlk", m, l3["Lqqdq"])
                 + np.einsum("ni,nj,nljik->nlk", m, dq, l4["Lqqdqdq"]))
        H_dd = (-np.einsum("ni,nilk->nlk", m, l3["Lqdqdq"]) + np.einsum("ni,nkil->nlk", m, l3["Lqdqdq"])
                + np.einsum("ni,nlik->nlk", m, l3["Lqdqdq"]))
        H_lq = np.zeros((n, nc, nq))
        if nc:
            D3h = t["D3h"]
            D4h = self.kernels.con4(q)["D4h"]
            H_aq += np.einsum("nc,ncjl->njl", nu_, D2h)
            H_lq = -np.einsum("ni,ncil->ncl", m, D2h)
            H_qq -= np.einsum("nc,ni,ncilk->nlk", lam, m, D3h)
            H_qq += np.einsum("nc,nj,ncjlk->nlk", nu_, ddq, D3h)
            H_qq += np.einsum("nc,nj,nk,ncjkls->nls", nu_, dq, dq, D4h)
            H_qdq += 2 * np.einsum("nc,ns,ncksl->nlk", nu_, dq, D3h)
            H_dd += 2 * np.einsum("nc,nclk->nlk", nu_, D2h)
            if al or be:
                H_qq += 2 * al * np.einsum("nc,nj,ncjlk->nlk", nu_, dq, D3h) + be ** 2 * np.einsum(
                    "nc,nclk->nlk", nu_, D2h)
                H_qdq += 2 * al * np.einsum("nc,nckl->nlk", nu_, D2h)
        ne = 3 * nq + nc
        H = np.zeros((n, ne, ne))
        ia, il, iq, idq = (slice(0, nq), slice(nq, nq + nc), slice(nq + nc, 2 * nq + nc),
                           slice(2 * nq + nc, ne))
        H[:, ia, iq] = H_aq
        H[:, iq, ia] = np.swapaxes(H_aq, 1, 2)
        H[:, il, iq] = H_lq
        H[:, iq, il] = np.swapaxes(H_lq, 1, 2)
        H[:, iq, iq] = 0.5 * (H_qq + np.swapaxes(H_qq, 1, 2))
        H[:, iq, idq] = H_qdq
        H[:, idq, iq] = np.swapaxes(H_qdq, 1, 2)
        H[:, idq, idq] = 0.5 * (H_dd + np.swapaxes(H_dd, 1, 2))
        npar = nx + nu + nk
        Y = np.zeros((n, ne, npar))
        Y[:, D, :] = yp[:, :nd, :]
        Y[:, K, nx + nu + np.arange(nk)] = 1.0
        Y[:, il, :] = yp[:, nd:, :]
        Y[:, nq + nc + np.arange(nq), np.arange(nq)] = 1.0
        Y[:, 2 * nq + nc + np.arange(nq), nq + np.arange(nq)] = 1.0
        S = -(np.swapaxes(Y, 1, 2) @ (H @ Y))
        out = (S[:, :nx, :nx], S[:, :nx, nx:], S[:, nx:, nx:])
        return tuple(o[0] for o in out) if single else out

    # --------------------------------------------------------- diagnostics
    def constraint_drift(self, x):
        """``(h, hdot)`` with ``hdot = Dh(q) dq``, shapes ``(nc,)`` or ``(N, nc)``."""
        q, dq = self.split_state(np.asarray(x, dtype=float))
        c = self.kernels.con1(q)
        hdot = np.einsum("...cj,...j->...c", c["Dh"], dq)
        return c["h"], hdot

    def max_constraint_violation(self, x) -> dict:
        """``{"h": max |h|, "hdot": max |Dh dq|}`` over all samples and rows."""
        if self.nc == 0:
            return {"h": 0.0, "hdot": 0.0}
        h, hd = self.constraint_drift(x)
        return {"h": float(np.abs(h).max()), "hdot": float(np.abs(hd).max())}

    def energy(self, x):
        """Total energy ``T + V = dq . dL/ddq - L`` (J), shape ``()`` or ``(N,)``."""
        q, dq = self.split_state(np.asarray(x, dtype=float))
        lg = self.kernels.lag2(q, dq)
        return np.einsum("...i,...i->...", lg["Ldq"], dq) - lg["L"]

    def project_state(self, x, tol=1e-12):
        """The nearest consistent state: ``q`` projected onto ``h = 0`` moving the dynamic
        configurations (:func:`~vitraj.dynamics.vi.project_configuration`), then
        ``dq^D`` corrected by the minimum-norm step that makes ``Dh dq = 0``."""
        x = np.array(x, dtype=float)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        D = self.D
        for i in range(len(x)):
            q = project_configuration(self.model, x[i, :self.nq], tol=tol)
            dq = x[i, self.nq:].copy()
            if self.nc:
                A = self.kernels.con1(q)["Dh"]
                dq[D] -= np.linalg.lstsq(A[:, D], A @ dq, rcond=None)[0]
            x[i] = np.concatenate([q, dq])
        return x[0] if single else x

    def consistent_state(self, q, dq=None):
        """A consistent state from a configuration (and velocity, default zero)."""
        q = np.asarray(q, dtype=float)
        dq = np.zeros(self.nq) if dq is None else np.asarray(dq, dtype=float)
        return self.project_state(np.concatenate([q, dq]))


class _PointEvaluator:
    """Fast one-point ``f`` for integrators: with the C backend it calls the generated
    kernels directly into preallocated buffers (read through fixed views) and solves
    the KKT system with LAPACK ``dgesv``; the general batched path costs several times
    more than the kernels themselves. Otherwise it falls back to the batched path."""

    def __init__(self, dyn):
        self.dyn = dyn
        kern = dyn.kernels
        self.c = kern.backend == "c"
        if not self.c:
            return
        from scipy.linalg.lapack import dgesv

        self.dgesv = dgesv
        lv = kern.level(2)
        lib = lv.lib
        info = lv.info["programs"]
        nq, nc = dyn.nq, dyn.nc
        self.out_l = np.empty(info["lag2"]["size"])
        self.out_c1 = np.empty(info["con1"]["size"])
        self.out_c2 = np.empty(info["con2"]["size"])
        self.q = np.empty(nq)
        self.dq = np.empty(nq)
        dp = ctypes.POINTER(ctypes.c_double)
        self.args_l = (1, self.q.ctypes.data_as(dp), self.dq.ctypes.data_as(dp), self.out_l.ctypes.data_as(dp))
        self.args_c1 = (1, self.args_l[1], self.out_c1.ctypes.data_as(dp))
        self.args_c2 = (1, self.args_l[1], self.out_c2.ctypes.data_as(dp))
        self.fl, self.fc1, self.fc2 = lib.lag2_batch, lib.con1_batch, lib.con2_batch

        def view(buf, meta, name, rows=None):
            off = meta["offsets"][name]
            shape = tuple(meta["outputs"][name])
            v = buf[off:off + int(np.prod(shape))].reshape(shape)
            return v if rows is None else v[:rows]

        ml, m1, m2 = info["lag2"], info["con1"], info["con2"]
        self.Lq, self.Lqdq, self.M = (view(self.out_l, ml, k) for k in ("Lq", "Lqdq", "Ldqdq"))
        self.h = view(self.out_c1, m1, "h", nc)
        self.Ah = view(self.out_c1, m1, "Dh", nc)
        self.D2h = view(self.out_c2, m2, "D2h", nc)
        self.D2h_flat = self.D2h.reshape(nc, nq * nq)
        assert np.shares_memory(self.D2h_flat, self.out_c2) or nc == 0
        self.baum = bool(dyn.alpha or dyn.beta)
        self.two_alpha, self.beta2 = 2 * dyn.alpha, dyn.beta ** 2
        self.DD = np.ix_(dyn.D, dyn.D)
        self.DK = np.ix_(dyn.D, dyn.K)
        self.J = np.zeros((dyn.nd + nc, dyn.nd + nc), order="F")
        self.b = np.zeros(dyn.nd + nc)
        self.iD = nq + dyn.D
        self.iK = nq + dyn.K

    def f(self, x, uc):
        """Returns ``(xdot, lam)`` at one point."""
        d = self.dyn
        if not self.c:
            t = d._terms(x[None, :d.nq], x[None, d.nq:], uc[None])
            return np.concatenate([x[d.nq:], t["ddq"][0]]), t["lam"][0]
        nq, nd, nc, nu = d.nq, d.nd, d.nc, d.nu
        self.q[:] = x[:nq]
        dq = self.dq
        dq[:] = x[nq:]
        self.fl(*self.args_l)
        a = uc[nu:]
        rhs = self.Lq - dq @ self.Lqdq - d.damping * dq
        if nu:
            rhs += d.Bmat @ uc[:nu]
        J, b = self.J, self.b
        M = self.M
        b[:nd] = rhs[d.D] - M[self.DK] @ a
        J[:nd, :nd] = M[self.DD]
        if nc:
            self.fc1(*self.args_c1)
            self.fc2(*self.args_c2)
            Ah = self.Ah
            gam = self.D2h_flat @ np.outer(dq, dq).ravel()
            gam += Ah[:, d.K] @ a
            if self.baum:
                gam += self.two_alpha * (Ah @ dq) + self.beta2 * self.h
            b[nd:] = -gam
            AD = Ah[:, d.D]
            J[:nd, nd:] = -AD.T
            J[nd:, :nd] = AD
        lu, _, y, info = self.dgesv(J, b)
        piv = np.abs(lu.diagonal())
        if info != 0 or piv.min() <= _SINGULAR * piv.max() or not math.isfinite(y @ y):
            raise KKTSingularError("singular KKT matrix of the continuous dynamics")
        out = np.empty(2 * nq)
        out[:nq] = dq
        out[self.iD] = y[:nd]
        out[self.iK] = a
        return out, y[nd:]
