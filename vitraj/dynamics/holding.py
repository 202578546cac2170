"""String-held starts: where to put the strings so that they hold a pose at rest.

A trajectory optimization starts from rest. For a desired first pose, this module
finds the kinematic configurations (string origins and lengths) and, where the pose
cannot be held as it is, the nearest dynamic pose, such that the model is in static
equilibrium with every string pulling at least ``margin``:

    minimise   ½ Σ_{j in D} w_j (q_j - q*_j)² + ½ ε Σ_{j in O} (q_j - r_j)² + ½ γ Σ_i (T_i - margin)²
    subject to Lq_D(q, 0) + Dh_D(q)^T λ = 0       (static equilibrium, dynamic rows)
               h(q) = 0                          (the strings and other constraints)
               T_i = -2 ℓ_i λ_i >= margin        (every string pulls)

over the dynamic pose ``q_D``, the origin configurations ``q_O``, the string lengths
and the multipliers; ``q*`` is the desired pose, ``r`` places each origin straight
above its hook (against gravity), ``ε`` (``placement_weight``) and ``γ``
(``tension_weight``) pick among nearly equally good placements: origins above their
hooks, strings that pull no harder than needed. When the pose has to move, the
balance must also be stable: the potential's Hessian on the constraints' tangent
space positive definite (eq. (12)). See docs/motion-capture.md, section 3 (eq. (9)-(12)).

Conventions: the static form of :func:`vitraj.dynamics.vi.static_equilibrium`
(constraint forces ``+Dh^T λ``, ``Lq`` at zero velocity is ``-dV/dq``) and the
tension of :mod:`vitraj.dynamics.strings`, ``T = -2 |p_a - p_b| λ`` [N], positive when
the string pulls. A string is a distance constraint with a ``length_config``; its
*origin* is the end whose frame a kinematic configuration moves, its *hook* the other.

Why a pose cannot be held: first the desired pose itself is tried (the pose fixed,
only the strings placed). What is left of the equilibrium residual is, per dynamic
configuration, a generalized gravity force [N m or N] that no placement of pulling
strings produces; :class:`HeldPose` names those configurations and why (no string's
hook moves with the configuration; the strings that act on it would have to push; or
too few strings for the torques), and then gives the nearest pose that can be held.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .kinematics import PointKinematics
from .strings import string_rows, world_points
from .vi import ConvergenceError, static_equilibrium

__all__ = ["HeldPose", "Unheld", "StringGeometry", "hold_pose", "hold_start", "quasi_static_inputs", "string_geometry"]


@dataclass(frozen=True)
class StringGeometry:
    """One string of a model: its constraint row, hook, origin and configurations.

    Attributes
    ----------
    name : str
    row : int
        Its row in ``h`` and ``λ``.
    hook, origin : Point
    length : int
        Index of the length configuration.
    origin_configs : tuple of int
        Kinematic configurations that move the origin.
    """

    name: str
    row: int
    hook: object
    origin: object
    length: int
    origin_configs: tuple


def string_geometry(model) -> list:
    """The model's strings as :class:`StringGeometry`, in model order.

    Raises
    ------
    ValueError
        A string whose both ends, or neither end, are moved by kinematic configurations.
    """
    kin = set(int(i) for i in model.kinematic_indices)
    out = []
    for name, (c, row) in string_rows(model).items():
        if c.length_config is None:
            continue                     # a rod of fixed length: a constraint, not a string
        ell = model.config_index(c.length_config)

        def moved(p):
            return set() if p.frame == "world" else (set(model.path(p.frame)) & kin) - {ell}

        ka, kb = moved(c.a), moved(c.b)
        if ka and kb:
            raise ValueError(f"string {name!r}: both ends move with kinematic configurations")
        hook, origin, oc = (c.a, c.b, kb) if not ka else (c.b, c.a, ka)
        out.append(StringGeometry(name, row, hook, origin, ell, tuple(sorted(oc))))
    return out


@dataclass(frozen=True)
class Unheld:
    """A dynamic configuration whose gravity force the strings cannot balance at the
    desired pose.

    Attributes
    ----------
    config : str
    residual : float
        Unbalanced generalized force [N m for a rotation, N for a translation].
    reason : str
    """

    config: str
    residual: float
    reason: str


@dataclass
class HeldPose:
    """A pose held at rest by pulling strings (:func:`hold_pose`).

    Attributes
    ----------
    q : ndarray, shape (nq,)
        The held configuration: dynamic pose, string origins and lengths.
    lam : ndarray, shape (nc,)
        Static multipliers (force ``+Dh^T λ``).
    tensions : dict
        String name -> tension [N] (pulling positive).
    margin : float
        The tension asked for [N].
    held : bool
        Static equilibrium (residual below ``BALANCE_TOL``) with every tension >=
        margin, and stable when ``stable_only``.
    exact : bool
        The desired pose itself is held (only the strings were placed).
    unheld : list of Unheld
        At the desired pose, what the strings could not balance (empty if exact).
    pose_change : dict
        Dynamic configuration -> held minus desired value, where it differs by > 1e-6.
    residual : float
        Largest equilibrium / constraint residual at ``q``.
    stable : bool
        The constrained potential's Hessian is positive definite (a small push
        returns to the pose); ``stiffness`` is its smallest eigenvalue.
    stiffness : float
    message : str
        One paragraph: whether and how the pose is held, and why not.
    """

    q: np.ndarray
    lam: np.ndarray
    tensions: dict
    margin: float
    held: bool
    exact: bool
    unheld: list = field(default_factory=list)
    pose_change: dict = field(default_factory=dict)
    residual: float = 0.0
    stable: bool = True
    stiffness: float = 0.0
    message: str = ""

    def summary(self) -> dict:
        """JSON-ready numbers."""
        return {"held": self.held, "exact": self.exact, "margin_N": self.margin,
                "tensions_N": self.tensions, "min_tension_N": min(self.tensions.values(), default=float("nan")),
                "residual": self.residual, "stable": self.stable, "stiffness": self.stiffness,
                "pose_change": self.pose_change,
                "unheld": [{"config": u.config, "residual": u.residual, "reason": u.reason} for u in self.unheld],
                "message": self.message}


class _Problem:
    """Residuals and exact Jacobians of the held-pose problem (module docstring) over
    ``x = (q[free], T, λ_other)``."""

    def __init__(self, model, q_ref, strings, free, weights, targets, placement, rho):
        self.model, self.k = model, model.kernels()
        self.D = model.dynamic_indices
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.strings = strings
        self.rows = np.array([s.row for s in strings], dtype=int)
        self.ell = np.array([s.length for s in strings], dtype=int)
        self.other = np.array([r for r in range(model.nc) if r not in set(self.rows)], dtype=int)
        self.free = np.asarray(free, dtype=int)
        self.weights = weights            # (len(pose),) over self.pose configs
        self.pose = np.array([j for j in self.free if j in set(self.D)], dtype=int)
        self.targets = targets            # {config index: value} for the placement term
        self.place = np.array(sorted(targets), dtype=int)
        self.place_ref = np.array([targets[j] for j in self.place])
        self.placement, self.rho = placement, rho
        self.nf, self.ns, self.no = len(self.free), len(strings), len(self.other)
        self.stability_weight, self.kappa = 0.0, 0.0
        self.tension_weight, self.tension_ref = 0.0, 0.0
        self.targets_pose: np.ndarray | None = None  # the pose term's target (None: no pose term)

    def stiffness(self, x):
        """Eigenvalues (ascending) of the constrained potential's Hessian on the
        constraints' tangent space at ``x`` (eq. (12))."""
        q, _, lam = self.unpack(x)
        return _tangent_stiffness(self.model, q, lam)

    def unpack(self, x):
        q = self.q_ref.copy()
        q[self.free] = x[:self.nf]
        T = x[self.nf:self.nf + self.ns]
        lam = np.zeros(self.model.nc)
        lam[self.rows] = -T / (2.0 * q[self.ell])
        lam[self.other] = x[self.nf + self.ns:]
        return q, T, lam

    def equilibrium(self, q, lam):
        lg = self.k.lag2(q, np.zeros_like(q))
        c1 = self.k.con1(q)
        E = lg["Lq"][self.D] + c1["Dh"][:, self.D].T @ lam
        return E, c1["h"], lg, c1

    def residual(self, x):
        q, T, lam = self.unpack(x)
        E, h, _, _ = self.equilibrium(q, lam)
        r = [self.rho * E, self.rho * h]
        if len(self.pose):
            r.append(np.sqrt(self.weights) * (q[self.pose] - self.targets_pose))
        if len(self.place):
            r.append(np.sqrt(self.placement) * (q[self.place] - self.place_ref))
        if self.tension_weight:
            r.append(np.sqrt(self.tension_weight) * (T - self.tension_ref))
        if self.stability_weight:
            r.append(np.sqrt(self.stability_weight) * np.minimum(self.stiffness(x) - self.kappa, 0.0))
        return np.concatenate(r)

    def jacobian(self, x):
        q, T, lam = self.unpack(x)
        D = self.D
        lg, c1, c2 = self.k.lag2(q, np.zeros_like(q)), self.k.con1(q), self.k.con2(q)
        Dh = c1["Dh"]
        dE_dq = lg["Lqq"][D, :] + np.einsum("c,cij->ij", lam, c2["D2h"])[D, :]
        # λ_i = -T_i / (2 ℓ_i): its dependence on the length configuration
        dE_dq[:, self.ell] += Dh[self.rows][:, D].T * (T / (2.0 * q[self.ell] ** 2))
        dE_dT = Dh[self.rows][:, D].T * (-1.0 / (2.0 * q[self.ell]))
        dE_do = Dh[self.other][:, D].T
        JE = np.hstack([dE_dq[:, self.free], dE_dT, dE_do])
        Jh = np.hstack([Dh[:, self.free], np.zeros((self.model.nc, self.ns + self.no))])
        blocks = [self.rho * JE, self.rho * Jh]
        col = {j: i for i, j in enumerate(self.free)}
        n = len(x)
        if len(self.pose):
            Jp = np.zeros((len(self.pose), n))
            Jp[np.arange(len(self.pose)), [col[j] for j in self.pose]] = np.sqrt(self.weights)
            blocks.append(Jp)
        if len(self.place):
            Jo = np.zeros((len(self.place), n))
            Jo[np.arange(len(self.place)), [col[j] for j in self.place]] = np.sqrt(self.placement)
            blocks.append(Jo)
        if self.tension_weight:
            Jt = np.zeros((self.ns, n))
            Jt[np.arange(self.ns), self.nf + np.arange(self.ns)] = np.sqrt(self.tension_weight)
            blocks.append(Jt)
        if self.stability_weight:
            # eigenvalues do not depend on the tangent basis: forward differences
            e0 = np.minimum(self.stiffness(x) - self.kappa, 0.0)
            Js = np.zeros((len(e0), n))
            for i in range(n):
                step = 1e-7 * max(1.0, abs(x[i]))
                xp = x.copy()
                xp[i] += step
                Js[:, i] = (np.minimum(self.stiffness(xp) - self.kappa, 0.0) - e0) / step
            blocks.append(np.sqrt(self.stability_weight) * Js)
        return np.vstack(blocks)


def _above_hooks(model, q, strings):
    """``q`` with every string origin moved (its origin configurations, least squares,
    numerically differentiated) to be straight above its hook, against gravity, and
    every length set to the hook-origin distance."""
    q = np.array(q, dtype=float)
    g = model.gravity
    up = -g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
    P = np.eye(3) - np.outer(up, up)          # horizontal part
    for s in strings:
        oc = list(s.origin_configs)
        for _ in range(5):
            hook, origin = world_points(model, q, [s.hook, s.origin])
            r = P @ (origin - hook)
            if not oc or np.linalg.norm(r) < 1e-12:
                break
            J = np.empty((3, len(oc)))
            for i, j in enumerate(oc):
                qp = q.copy()
                qp[j] += 1e-6
                J[:, i] = P @ (world_points(model, qp, [s.origin])[0] - origin) / 1e-6
            q[oc] -= np.linalg.lstsq(J, r, rcond=None)[0]
        hook, origin = world_points(model, q, [s.hook, s.origin])
        q[s.length] = np.linalg.norm(origin - hook)
    return q


def _tensions(model, strings, q, lam):
    out = {}
    for s in strings:
        a, b = world_points(model, q, [s.hook, s.origin])
        out[s.name] = float(-2.0 * np.linalg.norm(a - b) * lam[s.row])
    return out


def _solve(problem, x0, lower):
    from scipy.optimize import least_squares

    lo = np.full(len(x0), -np.inf)
    lo[problem.nf:problem.nf + problem.ns] = lower
    x0 = np.maximum(x0, lo + 1e-9 * np.isfinite(lo))
    sol = least_squares(problem.residual, x0, jac=problem.jacobian, bounds=(lo, np.inf),
                        method="trf", x_scale="jac", xtol=1e-13, ftol=1e-13, gtol=1e-13, max_nfev=200)
    return sol.x


def _initial_x(problem, q, margin):
    """Tensions (and other multipliers) by least squares on the equilibrium at ``q``."""
    k = problem.model.kernels()
    Lq = k.lag2(q, np.zeros_like(q))["Lq"][problem.D]
    Dh = k.con1(q)["Dh"][:, problem.D]
    lam = -np.linalg.lstsq(Dh.T, Lq, rcond=None)[0] if problem.model.nc else np.zeros(0)
    T = np.maximum(-2.0 * q[problem.ell] * lam[problem.rows], margin if np.isfinite(margin) else -np.inf)
    return np.concatenate([q[problem.free], T, lam[problem.other]])


def _tangent_stiffness(model, q, lam, vectors=False):
    """Eigenvalues (ascending) of the constrained potential's Hessian
    ``-(Lqq + Σ λ_c D2h_c)`` over the dynamic configurations, on the tangent space of
    the constraints (kinematic configurations held), eq. (12); with ``vectors`` also
    the modes, as columns over the dynamic configurations."""
    D = model.dynamic_indices
    k = model.kernels()
    H = -(k.lag2(q, np.zeros_like(q))["Lqq"] + (np.einsum("c,cij->ij", lam, k.con2(q)["D2h"]) if model.nc else 0.0))
    H = H[np.ix_(D, D)]
    if model.nc:
        A = k.con1(q)["Dh"][:, D]
        _, s, Vt = np.linalg.svd(A)
        N = Vt[min(model.nc, len(D)):].T      # strings independent: rank nc
    else:
        N = np.eye(len(D))
    if N.shape[1] == 0:
        return (np.zeros(0), np.zeros((len(D), 0))) if vectors else np.zeros(0)
    if vectors:
        ev, V = np.linalg.eigh(N.T @ H @ N)
        return ev, N @ V
    return np.linalg.eigvalsh(N.T @ H @ N)


#: Tangent stiffness [N m/rad] above which an equilibrium counts as stable: a marionette
#: has neutral directions (a head turning about a vertical string through its hook has
#: no stiffness at all). On the 1.5 kg marionette3d, -1e-5 N m/rad against a link inertia
#: of 1e-3 kg m^2 grows a push by a factor 1.35 in 3 s.
NEUTRAL = 1e-5
#: Largest equilibrium residual [N m or N] of a held pose (gravity forces are ~1 N m).
BALANCE_TOL = 1e-6
#: Displacement [rad or m, largest entry] along an unstable balance's unstable mode from
#: which :func:`hold_pose` looks again for a stable one.
UNSTABLE_STEP = 0.2


def _stability(model, q, lam):
    """Whether the equilibrium is stable (no tangent stiffness below ``-NEUTRAL``), and
    its smallest tangent stiffness."""
    ev = _tangent_stiffness(model, q, lam)
    if len(ev) == 0:
        return True, float("inf")
    return bool(ev.min() > -NEUTRAL), float(ev.min())


def _affine_origin(model, s, q):
    """``(b0, B)`` with ``origin(q) = b0 + B q[s.origin_configs]`` when only translations
    (kinematic, the string's own) move the origin; else None."""
    frame = s.origin.frame
    if frame == "world":
        return world_points(model, q, [s.origin])[0], np.zeros((3, 0))
    for j in model.path(frame):
        f = model.frame(model.configs[j].frame)
        if f.is_rotation or j not in s.origin_configs:
            return None
    oc = list(s.origin_configs)
    G = model.kernels().frames(np.asarray(q, dtype=float))["G"]
    index = {f.name: i for i, f in enumerate(model.frames)}
    B = np.column_stack([G[index[model.configs[j].frame]][:, :3] @ np.asarray(model.frame(model.configs[j].frame).axis)
                         for j in oc]) if oc else np.zeros((3, 0))
    b = world_points(model, q, [s.origin])[0]
    return b - B @ q[oc], B


def _cone_balance(model, q, strings, affine, lower):
    """Least-squares static balance at the fixed pose ``q`` with string forces
    ``f_i = α_i (b0_i - a_i) + B_i β_i`` on the hooks ``a_i`` (eq. (11)): linear in
    ``(α, β)`` and the other constraints' multipliers. ``b0_i`` is the origin at ``q``
    (straight above the hook), ``α_i >= lower[i]`` (``-inf``: pushing allowed). A tiny
    Tikhonov term on ``β`` picks, among exact balances, the one with the origins
    nearest above their hooks. Returns the residual ``E`` (nd,), ``α`` and the ``β``
    per string."""
    from scipy.optimize import lsq_linear

    D = model.dynamic_indices
    k = model.kernels()
    Lq = k.lag2(q, np.zeros_like(q))["Lq"][D]
    P, J = PointKinematics(model, [s.hook for s in strings], D).evaluate(q)
    origins = world_points(model, q, [s.origin for s in strings])
    cols, lo, split, is_beta = [], [], [], []
    for i, (_s, (_, B)) in enumerate(zip(strings, affine)):
        cols.append(J[i].T @ (origins[i] - P[i]))
        lo.append(lower[i])
        is_beta.append(False)
        for c in range(B.shape[1]):
            cols.append(J[i].T @ B[:, c])
            lo.append(-np.inf)
            is_beta.append(True)
        split.append(B.shape[1])
    rows = set(s.row for s in strings)
    other = [r for r in range(model.nc) if r not in rows]
    if other:
        cols.extend(k.con1(q)["Dh"][np.ix_(other, D)])
        lo.extend([-np.inf] * len(other))
        is_beta.extend([False] * len(other))
    A = np.column_stack(cols)
    reg = 1e-7 * np.linalg.norm(A, axis=0).max()
    R = np.diag(np.where(is_beta, reg, 0.0))[np.array(is_beta)]
    sol = lsq_linear(np.vstack([A, R]), np.concatenate([-Lq, np.zeros(len(R))]),
                     bounds=(np.array(lo), np.full(len(lo), np.inf)), method="bvls", tol=1e-15)
    z = sol.x
    E = Lq + A @ z
    alpha, beta, pos = [], [], 0
    for n in split:
        alpha.append(z[pos])
        beta.append(z[pos + 1:pos + 1 + n])
        pos += 1 + n
    return E, np.array(alpha), beta


def _cone_placement(model, q, strings, alpha, beta, lam_other_rows=None):
    """The configuration and tensions of a cone balance: origin configurations
    ``q_O + β/α``, lengths ``|origin - hook|``, tensions ``T = α ℓ`` (eq. (11))."""
    q = np.array(q, dtype=float)
    for s, al, be in zip(strings, alpha, beta):
        if al > 1e-12 and len(be):
            q[list(s.origin_configs)] += be / al
        hook, origin = world_points(model, q, [s.hook, s.origin])
        q[s.length] = np.linalg.norm(origin - hook)
    T = np.array([al * q[s.length] for s, al in zip(strings, alpha)])
    return q, T


def _polish(model, q, lam, tol=1e-10):
    """Exact static equilibrium from a near one (kinematic configurations held); a
    balance already within ``tol`` is kept as it is (in a singular pose the multipliers
    are not unique, and a least-squares restart would pick others)."""
    k = model.kernels()
    E = k.lag2(q, np.zeros_like(q))["Lq"][model.dynamic_indices] + k.con1(q)["Dh"][:, model.dynamic_indices].T @ lam
    h = k.con1(q)["h"]
    res = max(np.abs(E).max(), np.abs(h).max() if len(h) else 0.0)
    if res <= tol:
        return q, lam
    try:
        return static_equilibrium(model, q)
    except ConvergenceError:
        pass
    # near-neutral directions can stall the line search there: plain Newton steps on
    # (q_D, λ) from the multipliers we have, kept while they lower the residual
    D = model.dynamic_indices
    best = (res, q, lam)
    q, lam = q.copy(), lam.copy()
    for _ in range(20):
        lg, c1, c2 = k.lag2(q, np.zeros_like(q)), k.con1(q), k.con2(q)
        R = np.concatenate([lg["Lq"][D] + c1["Dh"][:, D].T @ lam, c1["h"]])
        r = np.abs(R).max()
        if r < best[0]:
            best = (r, q.copy(), lam.copy())
        if r <= tol:
            break
        Hq = lg["Lqq"][np.ix_(D, D)] + np.einsum("c,cij->ij", lam, c2["D2h"])[np.ix_(D, D)]
        A = c1["Dh"][:, D]
        KKT = np.block([[Hq, A.T], [A, np.zeros((len(lam), len(lam)))]])
        delta = np.linalg.lstsq(KKT, -R, rcond=None)[0]
        q[D] += delta[:len(D)]
        lam = lam + delta[len(D):]
    return best[1], best[2]


def hold_pose(model, q_desired, *, weights=None, margin: float = 0.1, fix_pose: bool = False,
              placement_weight: float = 1.0, tension_weight: float = 1e-2, exact_tol: float = 1e-8,
              stable_only: bool = True, kappa: float = 1e-4) -> HeldPose:
    """Place the strings to hold a pose at rest with every string pulling (module docstring).

    Parameters
    ----------
    model : Model
    q_desired : array_like, shape (nq,)
        The desired pose (its kinematic entries are only a starting guess).
    weights : array_like, shape (nq,), optional
        Weights ``w`` of the dynamic configurations' distance from the desired pose
        (per rad^2 or m^2; default 1 each): where the pose cannot be held as it is,
        heavy configurations move less.
    margin : float
        Smallest tension asked for [N], >= 0.
    fix_pose : bool
        Only place the strings; do not move the pose (then ``held`` tells whether the
        desired pose itself can be held).
    placement_weight : float
        ``ε`` [per m^2], toward origins straight above their hooks.
    tension_weight : float
        ``γ`` [per N^2], toward tensions at the margin where the pose is moved: among
        nearby balances it prefers the one that pulls least (strings pulling hard
        along a limb compress it, and such balances are unstable).
    exact_tol : float
        Largest unbalanced generalized force [N m] at the desired pose that still
        counts as held as it is.
    stable_only : bool
        When the balance found is unstable (a tangent stiffness below ``-NEUTRAL``:
        a string pulling a straight limb compresses it), look for the nearest one whose
        tangent stiffness is at least ``kappa`` [N m/rad] (eq. (12)); the result says
        whether it is stable.
    kappa : float
        Smallest tangent stiffness asked for by ``stable_only``.

    Returns
    -------
    HeldPose
    """
    q_desired = np.asarray(q_desired, dtype=float)
    if q_desired.shape != (model.nq,):
        raise ValueError(f"q_desired must have shape ({model.nq},), got {q_desired.shape}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    strings = string_geometry(model)
    if not strings:
        raise ValueError(f"model {model.name!r} has no strings (distance constraints with a length_config)")
    names = model.config_names
    D = [int(i) for i in model.dynamic_indices]
    K = [int(i) for i in model.kinematic_indices]
    w = np.ones(model.nq) if weights is None else np.asarray(weights, dtype=float)
    q0 = _above_hooks(model, q_desired, strings)
    targets = {j: q0[j] for s in strings for j in s.origin_configs}

    # 1. the desired pose itself, only the strings placed. Where every origin moves by
    #    translations, the pulling forces form a convex cone and the balance is a
    #    bounded linear least-squares problem (global, eq. (11)); α_i >= margin / d_i
    #    (d_i: the hook's distance to the origin above it) makes every T_i >= margin.
    fixed = _Problem(model, q0, strings, K, None, targets, 1e-12, 1.0)
    fixed.targets_pose = None
    affine = [_affine_origin(model, s, q0) for s in strings]
    cones = None
    if all(a is not None for a in affine):
        hooks = world_points(model, q0, [s.hook for s in strings])
        origins = world_points(model, q0, [s.origin for s in strings])
        dist = np.linalg.norm(origins - hooks, axis=1)
        cones = {}
        for label, lower in (("margin", margin / dist), ("pull", np.zeros(len(strings))),
                             ("push", np.full(len(strings), -np.inf))):
            cones[label] = _cone_balance(model, q0, strings, affine, lower)
            if label == "margin" and np.abs(cones[label][0]).max() <= exact_tol:
                break
        E_fix, alpha, beta = cones["margin"]
        q_fix, T = _cone_placement(model, q0, strings, alpha, beta)
        x = np.concatenate([q_fix[K], T, np.zeros(fixed.no)])
        if fixed.no:                       # other constraints: their multipliers by least squares
            x = _initial_x(fixed, q_fix, -np.inf)
            x[fixed.nf:fixed.nf + fixed.ns] = T
        q_fix, _, lam_fix = fixed.unpack(x)
        E_fix, h_fix, _, c1 = fixed.equilibrium(q_fix, lam_fix)
    else:
        x = _solve(fixed, _initial_x(fixed, q0, margin), margin)
        q_fix, _, lam_fix = fixed.unpack(x)
        E_fix, h_fix, _, c1 = fixed.equilibrium(q_fix, lam_fix)
    exact = bool(np.abs(E_fix).max() <= exact_tol and (not len(h_fix) or np.abs(h_fix).max() <= exact_tol))
    unheld = [] if exact else _diagnose(model, strings, fixed, q0, cones, E_fix, c1["Dh"], margin, exact_tol)

    # 2. the nearest pose the strings hold
    free = sorted(D + K)

    def full_problem(stability):
        P = _Problem(model, q0, strings, free, w[[j for j in free if j in set(D)]], targets, placement_weight,
                     1e4 if stability else 1e3)
        P.targets_pose = q_desired[P.pose]
        P.tension_weight, P.tension_ref = tension_weight, margin
        if stability:
            P.stability_weight, P.kappa = 1e6, kappa
        return P

    if exact or fix_pose:
        q_new, lam = q_fix, lam_fix
    else:
        full = full_problem(False)
        x = _solve(full, np.concatenate([q_fix[full.free], x[fixed.nf:]]), margin)
        q_new, _, lam = full.unpack(x)
    if exact or not fix_pose:
        q_new, lam = _polish(model, q_new, lam)
    unstable_first = None
    if stable_only and not fix_pose and not _stability(model, q_new, lam)[0]:
        unstable_first = (exact, _stability(model, q_new, lam)[1])
        # 3. an unstable balance is no start: ask for a tangent stiffness >= kappa as
        #    well (eq. (12)), from where we are
        full = full_problem(True)
        T = np.array([-2.0 * q_new[s_.length] * lam[s_.row] for s_ in strings])
        saddle = (q_new, lam)
        x = _solve(full, np.concatenate([q_new[full.free], np.maximum(T, margin), lam[full.other]]), margin)
        q_new, _, lam = full.unpack(x)
        q_new, lam = _polish(model, q_new, lam)
        exact = False
        if not _stability(model, q_new, lam)[0]:
            # still a saddle: leave it down its unstable mode, both ways, and keep the
            # stable balance nearest the desired pose (docs/motion-capture.md, "String-held start")
            found = []
            _, modes = _tangent_stiffness(model, *saddle, vectors=True)
            for sign in (1.0, -1.0):
                q_try = saddle[0].copy()
                q_try[D] += sign * UNSTABLE_STEP * modes[:, 0] / np.abs(modes[:, 0]).max()
                x = _solve(full, _initial_x(full, q_try, margin), margin)
                q_t, _, lam_t = full.unpack(x)
                q_t, lam_t = _polish(model, q_t, lam_t)
                if _stability(model, q_t, lam_t)[0]:
                    found.append((float(np.sum(w[D] * (q_t[D] - q_desired[D]) ** 2)), q_t, lam_t))
            if found:
                _, q_new, lam = min(found, key=lambda f: f[0])
    E, h, _, _ = fixed.equilibrium(q_new, lam)
    residual = float(max(np.abs(E).max(), np.abs(h).max() if len(h) else 0.0))
    tensions = _tensions(model, strings, q_new, lam)
    stable, stiffness = _stability(model, q_new, lam)
    held = bool(residual <= BALANCE_TOL and min(tensions.values()) >= margin * (1 - 1e-6) - 1e-12
                and (stable or not stable_only))
    change = {names[j]: float(q_new[j] - q_desired[j]) for j in D if abs(q_new[j] - q_desired[j]) > 1e-6}
    msg = _message(model, exact, held, fix_pose, unheld, change, tensions, margin, residual, stable, unstable_first)
    return HeldPose(q=q_new, lam=lam, tensions=tensions, margin=float(margin), held=held, exact=exact,
                    unheld=unheld, pose_change=change, residual=residual, stable=stable,
                    stiffness=stiffness, message=msg)


def _diagnose(model, strings, fixed, q0, cones, E, Dh, margin, tol) -> list:
    """Why the desired pose is not held: per dynamic configuration with an unbalanced
    generalized force, the reason (module docstring)."""
    names = model.config_names
    D = model.dynamic_indices
    rows = [s.row for s in strings]
    push_names, below_margin, pushing = [], False, False
    if cones is not None:
        below_margin = bool(np.abs(cones["pull"][0]).max() <= tol)
        if not below_margin:
            E = cones["pull"][0]                 # what pulling strings cannot balance
            E_push, alpha_p, _ = cones["push"]
            pushing = bool(np.abs(E_push).max() <= tol)
            push_names = [s.name for s, a in zip(strings, alpha_p) if a < 0]
    else:
        # not convex: start from the strings above their hooks with the least-squares
        # tensions, and with those tensions reversed
        x0 = _initial_x(fixed, q0, -np.inf)
        for sign in (1.0, -1.0):
            start = x0.copy()
            start[fixed.nf:fixed.nf + fixed.ns] *= sign
            qp, Tp, lamp = fixed.unpack(_solve(fixed, start, -np.inf))
            Ep, hp, _, _ = fixed.equilibrium(qp, lamp)
            pushing = bool(np.abs(Ep).max() <= tol and np.abs(hp).max() <= tol)
            if pushing:
                push_names = [s.name for s, t in zip(strings, Tp) if t < 0]
                break
    out = []
    scale = max(np.abs(E).max(), 1e-300)
    for i in np.argsort(-np.abs(E)):
        if abs(E[i]) <= max(tol, 1e-6 * scale):
            break
        j = int(D[i])
        if below_margin:
            reason = f"pulling strings hold it only with a tension below the {margin:g} N margin"
        elif np.all(np.abs(Dh[rows, j]) <= 1e-12):
            reason = "no string's hook moves with it, and gravity turns it"
        elif pushing:
            reason = ("the strings would have to push: " + ", ".join(push_names)) if push_names else \
                "the strings would have to push"
        else:
            reason = "no placement of pulling strings produces it together with the other forces"
        out.append(Unheld(names[j], float(-E[i]), reason))
    return out


def _message(model, exact, held, fix_pose, unheld, change, tensions, margin, residual, stable,
             unstable_first=None) -> str:
    ten = ", ".join(f"{n} {t:.3g} N" for n, t in tensions.items())

    def unit(c):
        f = model.frame(model.configs[model.config_index(c)].frame)
        return "N" if f.is_translation else "N m"

    if exact:
        text = f"the desired pose is held as it is by strings pulling >= {margin:g} N ({ten})"
    else:
        if unheld:
            why = "; ".join(f"{u.config}: {abs(u.residual):.3g} {unit(u.config)} unbalanced ({u.reason})"
                            for u in unheld[:4])
            more = f"; and {len(unheld) - 4} more" if len(unheld) > 4 else ""
            text = f"no placement of strings pulling >= {margin:g} N holds the desired pose: {why}{more}"
        else:
            text = f"strings pulling >= {margin:g} N balance the desired pose"
        if unstable_first is not None:
            text += (f"{'' if unheld else ''}; the balance {'at the desired pose' if unstable_first[0] else 'nearest to it'}"
                     f" is unstable (tangent stiffness {unstable_first[1]:.3g})")
        if fix_pose:
            text += "; the pose was not moved (fix_pose)"
        elif held:
            moved = sorted(change.items(), key=lambda kv: -abs(kv[1]))
            shown = ", ".join(f"{n} {v:+.3g}" for n, v in moved[:5])
            text += (f". The nearest {'stable ' if unstable_first is not None else ''}pose they hold moves "
                     f"{len(moved)} configuration(s) ({shown}{', ...' if len(moved) > 5 else ''}); tensions {ten}")
        else:
            text += (f". No nearby {'stable ' if unstable_first is not None else ''}pose was found that they hold "
                     f"either (residual {residual:.2e}; tensions {ten}" + ("" if stable else "; unstable") + ")")
    if held and not stable:
        text += "; this equilibrium is unstable"
    return text


def hold_start(model, desired, *, margin: float = 0.1, placement_weight: float = 1.0,
               follow: bool = False, **kwargs):
    """A string-held start for a desired trajectory.

    Holds ``desired.q[0]`` (:func:`hold_pose`, the dynamic configurations weighted by
    ``desired.weights``) and returns a desired trajectory whose *free* configurations
    (not mapped or retargeted: string origins, lengths, unobserved joints) are the held
    pose's values at every step; the mapped ones are unchanged. Start the optimization
    from ``held.q`` (e.g. ``vitraj.pipeline.run_tracking(..., q0=held.q)``).

    Parameters
    ----------
    model : Model
    desired : DesiredTrajectory
    margin, placement_weight, **kwargs
        See :func:`hold_pose`.
    follow : bool
        Let the free string origins follow their hooks across the ground (their
        horizontal displacement in the desired motion, from the first step; lengths
        held), as a puppeteer walks a marionette across a stage; the origin
        configurations must move the origin by translations.

    Returns
    -------
    held : HeldPose
    desired : DesiredTrajectory
    """
    from dataclasses import replace

    held = hold_pose(model, desired.q[0], weights=desired.weights, margin=margin,
                     placement_weight=placement_weight, **kwargs)
    q = desired.q.copy()
    free = ~np.asarray(desired.mapped, dtype=bool)
    q[:, free] = held.q[free]
    dq = desired.dq.copy()
    dq[:, free] = 0.0
    ddq = None if desired.ddq is None else desired.ddq.copy()
    if ddq is not None:
        ddq[:, free] = 0.0
    if follow:
        g = model.gravity
        up = -g / np.linalg.norm(g)
        P = np.eye(3) - np.outer(up, up)
        qd = desired.q                            # displacements from the first desired step
        for s in string_geometry(model):
            oc = [j for j in s.origin_configs if free[j]]
            affine = _affine_origin(model, s, held.q)
            if not oc or affine is None:
                continue
            B = affine[1][:, [list(s.origin_configs).index(j) for j in oc]]
            hooks = np.array([world_points(model, qk, [s.hook])[0] for qk in qd])
            shift = np.linalg.lstsq(B, (P @ (hooks - hooks[0]).T), rcond=None)[0].T     # (N+1, len(oc))
            q[:, oc] = held.q[oc] + shift
            if len(q) >= 3:
                from scipy.interpolate import CubicSpline

                spline = CubicSpline(desired.t, q[:, oc], axis=0)
                dq[:, oc] = spline(desired.t, 1)
                if ddq is not None:
                    ddq[:, oc] = spline(desired.t, 2)
    return held, replace(desired, q=q, dq=dq, ddq=ddq)


def quasi_static_inputs(model, desired, dt, start, *, spacing: float = 0.2, margin: float = 0.1):
    """The string inputs that would hold the desired motion at rest: a quasi-static path.

    Every ``spacing`` seconds along ``desired`` (and at its end) the strings are placed
    to hold the desired pose as it is (:func:`hold_pose` with ``fix_pose``, each string
    pulling at least ``margin`` [N] where that holds it); the kinematic configurations
    of those placements, with ``start`` (the initial state's) at the first step, are
    joined by the clamped cubic spline (zero string velocity at both ends) and sampled
    on the steps. The inputs of a slow motion are then those of its poses; a fast one
    swings away from them, so the path is a start for an optimization, not a solution
    (docs/constraints.md §4, "The quasi-static start").

    Parameters
    ----------
    model : Model
    desired : DesiredTrajectory
        ``q`` (N+1, nq) on the step ``dt`` (the poses are not moved, so its weights do
        not matter here).
    dt : float
        Time step [s].
    start : array_like, shape (nk,)
        The kinematic configurations at step 0 (the initial state's).
    spacing : float
        Seconds between held poses.
    margin : float
        Smallest tension asked of each placement [N].

    Returns
    -------
    ndarray, shape (N+1, nk)
        The kinematic configurations (``model.kinematic_indices`` order) at every step;
        the string inputs are rows 1..N (``rho_k = q^K_{k+1}``).
    """
    from scipy.interpolate import CubicSpline

    N = len(desired.q) - 1
    K = list(model.kinematic_indices)
    every = max(1, int(round(spacing / dt)))
    steps = list(range(0, N + 1, every)) + ([N] if N % every else [])
    knots = [np.asarray(start, dtype=float)]
    for k in steps[1:]:
        held = hold_pose(model, desired.q[k], margin=margin, fix_pose=True)
        knots.append(np.asarray(held.q, dtype=float)[K])
    if len(steps) < 2:
        return np.tile(knots[0], (N + 1, 1))
    return CubicSpline(np.asarray(steps) * dt, np.array(knots), bc_type="clamped")(np.arange(N + 1) * dt)
