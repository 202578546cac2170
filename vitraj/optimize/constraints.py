"""Inequality constraints of discrete trajectories: strings only pull, stands and joints
have limits.

Every constraint kind here describes rows ``c_ki(X_k, U_k) >= 0`` of the stage variables
(``k < N``; layouts of :mod:`vitraj.dynamics.discrete`), each with a scale ``s_i`` in the
row's own units, and gives what the barrier method (:mod:`vitraj.optimize.barrier`,
docs/constraints.md) needs: values, first derivatives and the second derivatives
contracted with a weight ``w_ki`` per row. They are

* :class:`TensionLimit` — ``T_ks - T_min >= 0`` for the tension of string ``s``
  (:mod:`vitraj.dynamics.strings`: ``T_k = 2 L_k lam_k / dt``, positive when it pulls),
  on every step, step 0 with the impulse the initial momentum already holds
  (``lam_0 + lam_s``, docs/constraints.md eq. 1.1a). ``lam_k`` is a
  function of ``(X_k, U_k)`` through the VI step: its first derivatives come from the
  step's linearization, its second derivatives from
  :meth:`~vitraj.dynamics.discrete.DiscreteSystem.second_derivatives` (``Zlam``), so
  Newton stays exact;
* :class:`LinearLimits` — ``lower <= CX X_k + CU U_k <= upper`` (two rows per bounded
  side), e.g. the stand's axes (:func:`stand_limits`: position ``rho_k``, velocity
  ``(rho_k - q_k^K)/dt`` and acceleration ``(rho_k - q_k^K - dt v_k)/dt^2`` of each
  axis, the finite differences the playback preflight checks);
* :class:`ReachLimit` — every string input within reach: ``d_k - R <= L_{k+1} <= d_k + R``
  with ``d_k`` the distance of the string's origin (placed by ``rho_k``) from the fixed
  anchor of its hook's chain and ``R`` the chain's reach (docs/constraints.md §1,
  eq. 1.3); outside it the VI step has no solution, and on its boundary the string is
  singular (the chain straight along the string);
* :class:`ConfigurationLimits` — ``lower <= q_{k+1}[j] <= upper`` on dynamic
  configurations (joint limits declared in a model file), on the output of the step
  (so ``q_1 .. q_N`` are all constrained; ``q_0`` is given); its curvature is that of
  ``f`` contracted with a weight on ``q_{k+1}[j]``.

The curvature protocol: ``curvature(eta, lin, W)`` returns a dict with any of ``Zf``
(N, nx: weights on ``f(X_k, U_k)``), ``Zlam`` (N, nc: weights on ``lam_k``) and explicit
blocks ``HXX, HXU, HUU``; the caller adds ``Zf`` and ``Zlam`` to the one contraction of
the second derivatives it computes for Newton anyway.
"""

from __future__ import annotations

import numpy as np

from ..dynamics.strings import string_rows

__all__ = ["DEFAULT_MIN_TENSION", "TensionLimit", "LinearLimits", "ReachLimit", "ConfigurationLimits",
           "axis_limits", "stand_limits", "configuration_limits", "chain_reach", "reach_limits", "unreachable_start",
           "FULL_STRETCH_FRACTION", "full_stretch_intervals", "step_runs"]

#: default floor on every string's tension [N]: strings only pull. The floor bounds the
#: tension averaged over each step; 0.5 N leaves room for its variation within a 10 ms step,
#: so that the string also pulls at every instant of the played motion (measured on the
#: finer replay of the bundled wave and twelve gestures keyed at random: 0.1 N lets 10 of
#: 12 go slack by up to 0.48 N, 0.3 N 5 of 12, 0.5 N none; docs/constraints.md §5)
DEFAULT_MIN_TENSION = 0.5


class TensionLimit:
    """Strings only pull: ``T_ks >= min_tension`` [N] on every step (module docstring).

    Step 0's tension is ``2 L_0 (lam_0 + lam_s) / dt``, with ``lam_s`` the impulse the
    initial momentum already holds (:meth:`~vitraj.dynamics.vi.MidpointVI.start_multipliers`
    of ``X_0``; docs/constraints.md eq. 1.1a): without it a run could start by making the
    string push, unseen (the hard waves' optima pushed with up to 181 N over their first
    10 ms). ``lam_s`` is a function of the initial state alone, which the problem fixes
    (every trajectory the optimizer makes starts at ``X_0``), so it is a constant of the
    rows and their derivatives are those of ``lam_0``.

    Parameters
    ----------
    system : DiscreteSystem
    min_tension : float
        ``T_min`` [N], >= 0.
    strings : sequence of str, optional
        Names of the distance constraints that are strings (default: every distance
        constraint with a kinematic length, i.e. every string; fixed-length distance
        constraints are rods, which may push).
    scale : float
        ``s`` [N]: the tension the barrier measures against (default 1 N).
    """

    kind = "tension"

    def __init__(self, system, min_tension=DEFAULT_MIN_TENSION, strings=None, scale=1.0):
        self.system = system
        self.min_tension = float(min_tension)
        if not (np.isfinite(self.min_tension) and self.min_tension >= 0):
            raise ValueError(f"min_tension must be a non-negative number of newtons; got {min_tension}")
        m = system.model
        rows = string_rows(m)
        if strings is None:
            wanted = [s for s, (c, _) in rows.items() if c.length_config is not None]
        else:
            wanted = list(strings)
        unknown = [s for s in wanted if s not in rows]
        if unknown:
            raise ValueError(f"{m.name}: no distance constraint named {unknown} (strings: {list(rows)})")
        if not wanted:
            raise ValueError(f"{m.name} has no strings (distance constraints with a kinematic length)")
        self.names = tuple(f"{s} tension >= {self.min_tension:g}" for s in wanted)
        self.strings = tuple(wanted)
        self.rows = np.array([rows[s][1] for s in wanted])
        self.length_col = np.array([m.config_index(rows[s][0].length_config) if rows[s][0].length_config
                                    else -1 for s in wanted])
        self.length_fixed = np.array([rows[s][0].length for s in wanted], dtype=float)
        self.scale = np.full(len(wanted), float(scale))
        self.bound = np.full(len(wanted), self.min_tension)
        self._start = None  # (X_0 bytes, lam_s) of start_multipliers

    @property
    def m(self) -> int:
        return len(self.names)

    def mask(self, N) -> np.ndarray:
        """Which (step, row) entries are constrained: every step."""
        return np.ones((N, self.m), dtype=bool)

    def start_multipliers(self, X0) -> np.ndarray:
        """``lam_s`` (m,) of this constraint's strings for the initial state ``X0``
        (class docstring); remembered for the last ``X0``."""
        X0 = np.asarray(X0, dtype=float)
        key = X0.tobytes()
        if self._start is None or self._start[0] != key:
            sysd = self.system
            q0, p0, v0 = sysd.split_state(X0)
            self._start = (key, sysd.vi.start_multipliers(q0, p0, v0)[self.rows])
        return self._start[1]

    def _lengths(self, X):
        L = np.broadcast_to(self.length_fixed, (len(X), self.m)).copy()
        var = self.length_col >= 0
        L[:, var] = X[:, self.length_col[var]]
        return L

    def _multipliers(self, eta) -> np.ndarray:
        """The strings' multipliers (N, m), step 0's with its start impulse."""
        lam = np.array(np.atleast_2d(eta.lam)[:, self.rows], dtype=float)
        if len(lam):
            lam[0] += self.start_multipliers(eta.X[0])
        return lam

    def tensions(self, eta) -> np.ndarray:
        """``T`` (N, n_strings) [N] along ``eta``."""
        return 2.0 * self._lengths(eta.X[:-1]) * self._multipliers(eta) / self.system.dt

    def values(self, eta) -> np.ndarray:
        return self.tensions(eta) - self.min_tension

    def jacobians(self, eta, lin):
        """``dc/dX_k`` (N, m, nx) and ``dc/dU_k`` (N, m, nU)."""
        sysd, dt = self.system, self.system.dt
        nq, nd = sysd.nq, sysd.nd
        X, lam = eta.X[:-1], self._multipliers(eta)  # dT/dL = 2 lam / dt
        L = self._lengths(X)
        dlam = lin.dy[:, nd + self.rows, :]          # (N, m, nq + nd + nu + nk)
        cX = np.zeros((len(X), self.m, sysd.nx))
        cX[:, :, :nq + nd] = 2.0 * L[:, :, None] * dlam[:, :, :nq + nd] / dt
        for j, col in enumerate(self.length_col):
            if col >= 0:
                cX[:, j, col] += 2.0 * lam[:, j] / dt
        cU = 2.0 * L[:, :, None] * dlam[:, :, nq + nd:] / dt
        return cX, cU

    def curvature(self, eta, lin, W) -> dict:
        """``sum_i W_ki d2 c_ki`` as ``Zlam`` (the multipliers' second derivatives,
        ``T = 2 L lam / dt``) plus the explicit product terms of a variable length."""
        sysd, dt = self.system, self.system.dt
        nq, nd = sysd.nq, sysd.nd
        N = len(eta.U)
        X = eta.X[:-1]
        L = self._lengths(X)
        Zlam = np.zeros((N, sysd.nc))
        np.add.at(Zlam.T, self.rows, (W * 2.0 * L / dt).T)  # columns may repeat
        HXX = np.zeros((N, sysd.nx, sysd.nx))
        HXU = np.zeros((N, sysd.nx, sysd.nU))
        dlam = lin.dy[:, nd + self.rows, :]
        for j, col in enumerate(self.length_col):
            if col < 0:
                continue
            a = W[:, j] * 2.0 / dt
            dX = np.zeros((N, sysd.nx))
            dX[:, :nq + nd] = dlam[:, j, :nq + nd]
            HXX[:, :, col] += a[:, None] * dX
            HXX[:, col, :] += a[:, None] * dX
            HXU[:, col, :] += a[:, None] * dlam[:, j, nq + nd:]
        return {"Zlam": Zlam, "HXX": HXX, "HXU": HXU}


class LinearLimits:
    """``lower <= CX X_k + CU U_k <= upper`` for ``k < N`` (module docstring).

    Parameters
    ----------
    CX : (p, nx)
    CU : (p, nU)
    lower, upper : (p,)
        Bounds, ``-inf`` / ``inf`` for a missing side.
    scale : (p,) or float
        Units of each row (its range or maximum), > 0.
    names : p labels
    kind : str
        A label for reports (e.g. ``"stand"``).
    steps : {"all", "after_first"}
        Constrain every stage, or stages ``1..N-1`` (rows on the given ``X_0``).
    """

    def __init__(self, CX, CU, lower, upper, scale, names=(), kind="limits", steps="all"):
        CX = np.atleast_2d(np.asarray(CX, dtype=float))
        CU = np.atleast_2d(np.asarray(CU, dtype=float))
        p = CX.shape[0]
        if CU.shape[0] != p:
            raise ValueError(f"CX and CU must have the same number of rows; got {p} and {CU.shape[0]}")
        lower = np.broadcast_to(np.asarray(lower, dtype=float), (p,))
        upper = np.broadcast_to(np.asarray(upper, dtype=float), (p,))
        scale = np.broadcast_to(np.asarray(scale, dtype=float), (p,))
        if np.any(lower > upper):
            raise ValueError("each lower bound must be <= its upper bound")
        if np.any(~(scale > 0)) or not np.all(np.isfinite(scale)):
            raise ValueError("limit scales must be positive and finite")
        names = tuple(names) if names else tuple(f"row {i}" for i in range(p))
        # one constraint row c >= 0 per finite side: upper - r and r - lower
        sel_u, sel_l = np.isfinite(upper), np.isfinite(lower)
        self.CX = np.concatenate([-CX[sel_u], CX[sel_l]])
        self.CU = np.concatenate([-CU[sel_u], CU[sel_l]])
        self.offset = np.concatenate([upper[sel_u], -lower[sel_l]])
        self.scale = np.concatenate([scale[sel_u], scale[sel_l]])
        self.names = tuple([f"{n} <= {u:g}" for n, u in zip(np.array(names)[sel_u], upper[sel_u])]
                           + [f"{n} >= {lo:g}" for n, lo in zip(np.array(names)[sel_l], lower[sel_l])])
        self.bound = np.concatenate([upper[sel_u], lower[sel_l]])
        self.kind = kind
        if steps not in ("all", "after_first"):
            raise ValueError(f"steps must be 'all' or 'after_first'; got {steps!r}")
        self.steps = steps

    @property
    def m(self) -> int:
        return len(self.names)

    def mask(self, N) -> np.ndarray:
        out = np.ones((N, self.m), dtype=bool)
        if self.steps == "after_first":
            out[:1] = False
        return out

    def values(self, eta) -> np.ndarray:
        return eta.X[:-1] @ self.CX.T + eta.U @ self.CU.T + self.offset

    def jacobians(self, eta, lin):
        N = len(eta.U)
        return (np.broadcast_to(self.CX, (N,) + self.CX.shape), np.broadcast_to(self.CU, (N,) + self.CU.shape))

    def curvature(self, eta, lin, W) -> dict:
        return {}


def chain_reach(model, point):
    """The fixed anchor of the chain that carries ``point`` and the chain's reach.

    Walking from ``point``'s frame toward the world, the chain ends at the first frame
    that no dynamic configuration moves; its origin is the *anchor* ``A``. Below it,
    rotations (driven or constant) leave distances unchanged and each constant
    translation adds its length, so ``|p - A| <= R`` with ``R`` the sum of the
    constant translations' lengths and ``|point.xyz|`` (the triangle inequality; exact
    when the chain can straighten, as a planar chain of revolute joints can;
    docs/constraints.md eq. 1.3).

    Parameters
    ----------
    model : Model
    point : Point

    Returns
    -------
    (A, R) : (ndarray (3,), float), or None
        None when a dynamic configuration drives a translation on the chain (no bound
        without joint limits), when a configuration moves the anchor, or when no dynamic
        configuration moves ``point``.
    """
    dynamic = {model.config_names[i] for i in model.dynamic_indices}
    R = float(np.linalg.norm(point.xyz))
    name, moved = point.frame, False
    while name != "world":
        f = model.frame(name)
        if not any(model.configs[j].name in dynamic for j in model.path(name)):
            break                                  # nothing dynamic above: the anchor
        if f.config is not None and f.config in dynamic:
            if f.is_translation:
                return None
            moved = True
        elif f.kind == "const":
            R += float(np.linalg.norm(f.xyz))
        elif f.is_translation:
            R += abs(float(f.value))
        name = f.parent
    if not moved or (name != "world" and model.path(name)):
        return None
    from ..dynamics.strings import world_points
    from ..model.elements import Point

    A = world_points(model, np.zeros(model.nq), [Point(name)])[0] if name != "world" else np.zeros(3)
    return A, R


class ReachLimit:
    """Every string input within reach (module docstring; docs/constraints.md eq. 1.3).

    For a string whose hook is carried by a chain with anchor ``A`` and reach ``R``
    (:func:`chain_reach`) and whose origin moves by translations of its kinematic
    configurations, ``o(rho) = b0 + B rho_o``: the rows

        ``d_k + R - L_{k+1} >= margin``  and  ``L_{k+1} - d_k + R >= 0``,   ``d_k = |o(rho_k) - A|``,

    on every step (``rho_k = q^K_{k+1}``, the step's string input; ``L_{k+1}`` its
    length entry). No configuration satisfies the string's constraint outside them (the
    VI step has no solution), and on the first one's boundary the chain lies straight
    along the string, where the step is singular, so the rows only make the barrier see
    a boundary the projection has anyway. Each row's value is a function of ``U_k``
    alone: first derivatives ``dd/drho_o = n^T B`` with ``n = (o - A) / d``, second
    ``B^T (I - n n^T) B / d``.

    Parameters
    ----------
    system : DiscreteSystem
    strings : sequence of StringGeometry
        (:func:`vitraj.dynamics.holding.string_geometry`) with their anchors and
        reaches, as built by :func:`reach_limits`.
    anchors : (n, 3), reaches : (n,)
    origins : list of (b0 (3,), B (3, n_o), columns of U)
    scale : (n,)
        ``s`` [m] of each string's rows.
    margin : float
        How far short of full stretch [m] each string must stay (default 0: the rows
        only make the barrier see the projection's own boundary). On that boundary the
        string runs along the straight chain, where it has no leverage (``Dh`` vanishes
        on the dynamic configurations): it fixes the chain's configuration without a
        generalized force, which a real string cannot; docs/constraints.md §4.
    """

    kind = "reach"

    def __init__(self, system, strings, anchors, reaches, origins, scale, margin=0.0):
        self.system = system
        nu, K = system.nu, list(system.K)
        self.strings = tuple(strings)
        self.anchor = np.asarray(anchors, float).reshape(-1, 3)
        self.reach = np.asarray(reaches, float)
        self.origins = list(origins)
        self.length_u = np.array([nu + K.index(s.length) for s in strings], dtype=int)
        self.margin = float(margin)
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"the reach margin must be a non-negative length in metres; got {margin}")
        short = f" - {self.margin:g} m" if self.margin else ""
        names, sc = [], []
        for s, _r, si in zip(strings, self.reach, np.broadcast_to(scale, (len(strings),))):
            names += [f"{s.name} length <= reach{short}", f"{s.name} length >= inner reach"]
            sc += [si, si]
        self.names = tuple(names)
        self.scale = np.array(sc, dtype=float)
        self.bound = np.zeros(len(names))
        self.bound[0::2] = self.margin

    @property
    def m(self) -> int:
        return len(self.names)

    def mask(self, N) -> np.ndarray:
        return np.ones((N, self.m), dtype=bool)

    def _distance(self, U):
        """Per string: ``d`` (N,), the unit vector ``n`` (N, 3) and ``B``, columns."""
        out = []
        for (b0, B, cols), A in zip(self.origins, self.anchor):
            r = b0 + U[:, cols] @ B.T - A
            d = np.linalg.norm(r, axis=1)
            out.append((d, r / d[:, None], B, cols))
        return out

    def values(self, eta) -> np.ndarray:
        U = eta.U
        c = np.empty((len(U), self.m))
        for i, (d, _, _, _) in enumerate(self._distance(U)):
            L = U[:, self.length_u[i]]
            c[:, 2 * i] = d + self.reach[i] - L - self.margin
            c[:, 2 * i + 1] = L - d + self.reach[i]
        return c

    def jacobians(self, eta, lin):
        U = eta.U
        N = len(U)
        cX = np.zeros((N, self.m, eta.X.shape[1]))
        cU = np.zeros((N, self.m, U.shape[1]))
        for i, (_d, n, B, cols) in enumerate(self._distance(U)):
            g = n @ B                                          # (N, n_o)
            cU[:, 2 * i, cols] = g
            cU[:, 2 * i + 1, cols] = -g
            cU[:, 2 * i, self.length_u[i]] = -1.0
            cU[:, 2 * i + 1, self.length_u[i]] = 1.0
        return cX, cU

    def curvature(self, eta, lin, W) -> dict:
        U = eta.U
        H = np.zeros((len(U), U.shape[1], U.shape[1]))
        for i, (d, n, B, cols) in enumerate(self._distance(U)):
            P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
            Hd = np.einsum("ai,kab,bj->kij", B, P, B) / d[:, None, None]
            w = W[:, 2 * i] - W[:, 2 * i + 1]
            H[:, cols[:, None], cols[None, :]] += w[:, None, None] * Hd
        return {"HUU": H}


def reach_limits(system, scale_fraction=0.2, margin=0.0) -> ReachLimit | None:
    """:class:`ReachLimit` for every string of ``system``'s model whose hook's chain has
    a reach (:func:`chain_reach`) and whose origin moves by translations; the rows'
    scale is ``scale_fraction`` times the reach, ``margin`` [m] how far short of full
    stretch each string stays. None when no string qualifies."""
    from ..dynamics.holding import _affine_origin, string_geometry

    model = system.model
    K = list(system.K)
    q = np.zeros(model.nq)
    found = []
    for s in string_geometry(model):
        ar = chain_reach(model, s.hook)
        affine = _affine_origin(model, s, q)
        if ar is None or affine is None:
            continue
        b0, B = affine
        cols = np.array([system.nu + K.index(j) for j in s.origin_configs], dtype=int)
        found.append((s, ar[0], ar[1], (b0, B, cols)))
    if not found:
        return None
    s, A, R, o = zip(*found)
    return ReachLimit(system, s, A, R, o, scale_fraction * np.array(R), margin)


#: how close to full stretch, as a fraction of its chain's reach, a string counts as at
#: full stretch in :func:`full_stretch_intervals` (1 %: 5 mm on the arm; the converged
#: optima of the bundled wave, straight_arm and overhead stay 90-200 mm away, bent_back's
#: last iterate comes within 0.5 mm; docs/constraints.md §5)
FULL_STRETCH_FRACTION = 0.01


def step_runs(hit) -> list:
    """The runs of consecutive steps where the boolean (N,) ``hit`` is true, as arrays of
    step indices (``[]`` when none is)."""
    steps = np.flatnonzero(hit)
    return np.split(steps, np.flatnonzero(np.diff(steps) > 1) + 1) if steps.size else []


def full_stretch_intervals(system, eta, fraction=FULL_STRETCH_FRACTION) -> list:
    """Where a string of ``eta`` is within ``fraction`` of its chain's reach of full
    stretch (the first row of :class:`ReachLimit`: the chain almost straight along the
    string, the model's singular configuration, where the string fixes the pose without
    leverage and the optimizer's steps become short; docs/constraints.md §5).

    Returns one dict per interval of consecutive steps: ``string``, ``t_start`` and
    ``t_end`` [s] (the steps' string inputs, as :meth:`Barrier.report` counts them),
    ``min_slack_m`` (the smallest ``d + R - L`` there, m) and ``reach_m`` (``R``); ``[]``
    when the model has no string with a reach."""
    rows = reach_limits(system)
    if rows is None:
        return []
    slack = rows.values(eta)[:, 0::2]
    out = []
    for j, s in enumerate(rows.strings):
        for run in step_runs(slack[:, j] < fraction * rows.reach[j]):
            out.append({"string": s.name, "t_start": float(run[0] * system.dt), "t_end": float((run[-1] + 1) * system.dt),
                        "min_slack_m": float(slack[run, j].min()), "reach_m": float(rows.reach[j])})
    return sorted(out, key=lambda r: (r["t_start"], r["string"]))


class ConfigurationLimits:
    """``lower_j <= q_{k+1}[j] <= upper_j`` for dynamic configurations ``j`` (module
    docstring). ``limits``: configuration name -> (lower, upper) [rad or m];
    ``scale`` per configuration (default: its range, or 1 for a one-sided limit)."""

    kind = "joint"

    def __init__(self, system, limits: dict, scale=None):
        self.system = system
        m = system.model
        cols, lo, hi, names = [], [], [], []
        for name, (a, b) in limits.items():
            if name not in m.config_names:
                raise ValueError(f"{m.name}: no configuration named {name!r}")
            j = m.config_index(name)
            if j not in set(system.D.tolist()):
                raise ValueError(f"{m.name}: {name!r} is kinematic; limit it through the stand's axes")
            a, b = float(a), float(b)
            if not a < b:
                raise ValueError(f"{name}: lower limit {a} must be below the upper {b}")
            for side, bound in (("<=", b), (">=", a)):
                if np.isfinite(bound):
                    cols.append(j)
                    names.append(f"{name} {side} {bound:g}")
                    lo.append(side == ">=")
                    hi.append(bound)
        self.cols = np.array(cols, dtype=int)
        self.sign = np.where(np.array(lo, dtype=bool), 1.0, -1.0)  # c = sign * (q - bound)
        self.bound = np.array(hi, dtype=float)
        rng = {n: (float(b) - float(a)) for n, (a, b) in limits.items()}
        self.scale = np.array([scale if scale is not None else
                               (rng[n.split(" ")[0]] if np.isfinite(rng[n.split(" ")[0]]) else 1.0)
                               for n in names], dtype=float)
        self.names = tuple(names)

    @property
    def m(self) -> int:
        return len(self.names)

    def mask(self, N) -> np.ndarray:
        return np.ones((N, self.m), dtype=bool)

    def values(self, eta) -> np.ndarray:
        return self.sign * (eta.X[1:, self.cols] - self.bound)

    def jacobians(self, eta, lin):
        """Rows of ``A_k`` and ``B_k`` (``q_{k+1} = f(X_k, U_k)``)."""
        return self.sign[None, :, None] * lin.A[:, self.cols, :], self.sign[None, :, None] * lin.B[:, self.cols, :]

    def curvature(self, eta, lin, W) -> dict:
        Zf = np.zeros((len(eta.U), self.system.nx))
        np.add.at(Zf.T, self.cols, (W * self.sign).T)
        return {"Zf": Zf}


def axis_limits(ax, margin=0.95) -> tuple:
    """``(low, high, v_max, a_max)`` of a stand axis as the optimizer keeps it: its
    position range shrunk about its centre to ``margin`` of its width, and ``margin`` of
    its speed and acceleration maxima (the room the playback preflight's resampling
    needs; m, m/s, m/s^2)."""
    centre, half = 0.5 * (ax.position_min + ax.position_max), 0.5 * (ax.position_max - ax.position_min)
    return centre - margin * half, centre + margin * half, margin * ax.velocity_max, margin * ax.acceleration_max


def stand_limits(system, stand, margin=0.95) -> LinearLimits:
    """The limits of a stand's axes (:class:`vitraj.playback.stand.Stand`) on the
    kinematic configurations they drive, as :class:`LinearLimits`: for axis ``j``
    driving configuration ``K[j]``, its position ``rho_k[j] = q_{k+1}[K[j]]`` within
    the axis range shrunk about its centre to ``margin`` of its width, its velocity
    ``(rho_k[j] - q_k[K[j]]) / dt`` and acceleration ``(rho_k[j] - q_k[K[j]] - dt v_k[j]) / dt^2``
    within ``margin`` of the axis maxima: the finite differences the playback preflight
    checks (the margin leaves room for its resampling). Scales: the range, the maxima."""
    if not 0 < margin <= 1:
        raise ValueError(f"margin must lie in (0, 1]; got {margin}")
    nq, nd, nu, dt = system.nq, system.nd, system.nu, system.dt
    kin = [system.model.config_names[i] for i in system.K]
    CX, CU, lo, hi, scale, names = [], [], [], [], [], []

    def row(j, x_q, x_v, u_rho, low, high, s, name):
        cx, cu = np.zeros(system.nx), np.zeros(system.nU)
        cx[system.K[j]] = x_q
        cx[nq + nd + j] = x_v
        cu[nu + j] = u_rho
        CX.append(cx), CU.append(cu), lo.append(low), hi.append(high), scale.append(s), names.append(name)

    for ax in stand.axes:
        if ax.drives not in kin:
            raise ValueError(f"stand {stand.name!r}: axis {ax.name!r} drives {ax.drives!r}, which is not a "
                             f"kinematic configuration of {system.model.name!r} ({', '.join(kin)})")
        j = kin.index(ax.drives)
        low, high, vmax, amax = axis_limits(ax, margin)
        row(j, 0.0, 0.0, 1.0, low, high, ax.position_max - ax.position_min, f"{ax.drives} position")
        row(j, -1.0 / dt, 0.0, 1.0 / dt, -vmax, vmax, ax.velocity_max, f"{ax.drives} velocity")
        row(j, -1.0 / dt ** 2, -1.0 / dt, 1.0 / dt ** 2, -amax, amax, ax.acceleration_max,
            f"{ax.drives} acceleration")
    return LinearLimits(np.array(CX), np.array(CU), lo, hi, scale, names, kind="stand")


def unreachable_start(model, stand, q0, v0=None, dt=None, joint_limits=True, margin=0.95) -> list:
    """Why no trajectory from the initial state can keep the constraints that fix its
    start (empty when one can): a kinematic configuration whose first step cannot reach
    its axis's travel within the axis's speed and acceleration (``dt``: the discrete
    step, rows as :func:`stand_limits`; None: continuous time, where the rows hold at
    the start itself), or a dynamic configuration outside its joint limits (the rows on
    ``q_1 .. q_N`` cannot hold a step after a start beyond them). ``q0`` (nq,) and ``v0``
    (the kinematic velocities, default 0) are the start. Returns one-line reasons naming
    the file and key."""
    out = []
    q0 = np.asarray(q0, float)
    names = list(model.config_names)
    kin = list(model.kinematic_names)
    v0 = np.zeros(len(kin)) if v0 is None else np.asarray(v0, float)
    if stand is not None:
        src = stand.path or stand.name
        for i, ax in enumerate(stand.axes):
            if ax.drives not in kin:
                continue
            j = kin.index(ax.drives)
            q, v = float(q0[names.index(ax.drives)]), float(v0[j])
            lo, hi, vmax, amax = axis_limits(ax, margin)
            if dt is None:
                reach_lo, reach_hi, moving = q, q, abs(v) > vmax
            else:  # the first step's rho within the speed and acceleration rows
                reach_lo = max(q - vmax * dt, q + dt * v - amax * dt * dt)
                reach_hi = min(q + vmax * dt, q + dt * v + amax * dt * dt)
                moving = reach_lo > reach_hi
            if moving or max(lo, reach_lo) > min(hi, reach_hi):
                out.append(f"{src}: axis[{i}] ({ax.name}): the start places {ax.drives} at {q:.4g} m"
                           + (f" moving at {v:.3g} m/s" if v else "")
                           + f", where no first step stays within the travel {lo:.4g}..{hi:.4g} m "
                           f"({margin:.0%} of position_min..position_max) at most {vmax:g} m/s and {amax:g} m/s^2")
    if joint_limits:
        for name, (lo, hi) in getattr(model, "config_limits", {}).items():
            if name in kin or name not in names:
                continue
            q = float(q0[names.index(name)])
            if not lo <= q <= hi:
                out.append(f"{getattr(model, 'source', model.name)}: {name}.limits: the start places {name} at "
                           f"{q:.4g}, outside its limits {lo:g}..{hi:g}")
    return out


def configuration_limits(system) -> ConfigurationLimits | None:
    """The joint limits declared in the model (``limits`` of its dynamic
    configurations), or None when it declares none."""
    limits = {n: lim for n, lim in system.model.config_limits.items()
              if system.model.config_index(n) in set(system.D.tolist())}
    return ConfigurationLimits(system, limits) if limits else None
