"""From animation to marionette: the seed paper's main job, end to end.

``run_tracking(model, desired, dt)`` builds the tracking cost (mapped configurations
heavy, free ones light, as the seed paper §III), makes the desired initial pose
consistent with the strings, simulates constant inputs for the initial trajectory
(paper §IV), and optimizes with every string pulling, within the stand's and the
joints' limits (:mod:`vitraj.optimize.constraints`, :mod:`vitraj.optimize.barrier`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dynamics.discrete import DiscreteSystem
from .dynamics.strings import has_strings, string_rows, trajectory_tensions, world_points
from .dynamics.vi import ConvergenceError, MidpointVI, SingularPoseError, project_configuration, singular_constraints
from .model.elements import DistanceConstraint
from .optimize.constraints import (
    DEFAULT_MIN_TENSION,
    TensionLimit,
    axis_limits,
    configuration_limits,
    reach_limits,
    stand_limits,
    unreachable_start,
)
from .optimize.cost import TrackingCost, kinematic_acceleration_weights
from .optimize.discrete import DiscreteProblem, desired_states, initial_trajectory
from .optimize.free_paths import smooth_free_path


def models_dir() -> Path:
    """The shipped ``models/`` folder (see :func:`vitraj.model.files.models_dir`)."""
    from .model.files import models_dir as _models_dir

    found = _models_dir()
    if not (found / "marionette_arm.toml").is_file():
        raise FileNotFoundError("cannot find the shipped models/ folder; set $VITRAJ_MODELS")
    return found


def consistent_pose(model, q):
    """Make a desired pose consistent with the strings: every string whose length is
    kinematic gets the length it has in this pose; then the dynamic configurations are
    projected onto the remaining constraints."""
    q = np.array(q, dtype=float)
    for c in model.constraints:
        if isinstance(c, DistanceConstraint) and c.length_config is not None:
            a, b = world_points(model, q, [c.a, c.b])
            q[model.config_index(c.length_config)] = np.linalg.norm(a - b)
    return project_configuration(model, q)


def check_pose(model, q, what="the pose"):
    """Raise :class:`~vitraj.dynamics.vi.SingularPoseError` when the strings (or other
    constraints) cannot act independently on the dynamic configurations at ``q``, as the
    VI's step needs; the message names the pose, the constraints and what to change."""
    names = singular_constraints(model, q)
    if names:
        pose = ", ".join(f"{n} = {v:.4g}" for n, v in zip(model.config_names, q))
        raise SingularPoseError(
            f"{what} ({pose}) is singular for {', '.join(repr(n) for n in names)}: there the constraint "
            "cannot move or hold the dynamic configurations independently (a string aligned with the link it "
            "holds, e.g. the arm hanging straight below its string's origin); start from another pose, or move "
            "the string's origin (the mapping's free nominal of its kinematic configurations)", names)


@dataclass
class Weights:
    """Cost weights per second of the tracking integral (½ convention; docs/units.md).

    The running cost is ``½ e^T W e`` per second for every weighted quantity ``e``
    (its deviation from the desired value); the discrete optimizer sums it over the
    steps times ``dt`` (a quadrature of the integral), the continuous one integrates
    it. Values in SI units: a weight on an angle is per rad^2 and second, on a length
    per m^2 and second, and so on. Defaults: the seed paper's waving arm at
    ``dt = 0.01 s``, with the numbers the discrete optimizer used per step before
    (docs/units.md, section 3). Each parameter is kept as the attribute of the same
    name.

    Parameters
    ----------
    tracking_rate : float, default 100
        [1/s] A configuration's weight is ``tracking_rate`` times its relative weight
        in the desired trajectory (``desired.weights``: the mapping or retarget file's).
    configurations : dict, default {}
        Configuration name -> weight [1/s per unit^2], overriding the above.
    dynamic_rate : float or dict, default 0.1
        Dynamic configurations' momenta (discrete) or velocities (continuous)
        [1/s per (unit/s)^2]; a number, or a table by dynamic configuration name.
    kinematic_velocity : float or dict, default 1
        Kinematic velocities (desired: the desired motion's) [1/s per (m/s)^2];
        number or per kinematic configuration.
    input : float or dict, default 0.1
        Inputs toward the desired ones: force inputs toward 0 and the string inputs
        ``rho_k = q^K_{k+1}`` toward the desired string values (in continuous time,
        an added weight on the kinematic configurations) [1/s per unit^2: per N^2
        for a force input, per m^2 for a string input]; number or per input /
        kinematic configuration name.
    kinematic_acceleration : float or dict, default 0.1
        Kinematic accelerations (string motion kept smooth; the continuous
        formulation's input) [1/s per (m/s^2)^2]; number or per kinematic
        configuration.
    terminal : float, default 0.01
        [s] The terminal weight is ``terminal`` times the state weight.
    """

    tracking_rate: float = 100.0
    configurations: dict = field(default_factory=dict)
    dynamic_rate: object = 0.1
    kinematic_velocity: object = 1.0
    input: object = 0.1
    kinematic_acceleration: object = 0.1
    terminal: float = 0.01

    @classmethod
    def from_dict(cls, d: dict | None) -> Weights:
        """From a problem's ``weights`` table.

        Parameters
        ----------
        d : dict or None
            Weight name -> value (the parameters above); missing ones keep their
            defaults.

        Returns
        -------
        Weights

        Raises
        ------
        ValueError
            An unknown weight name.
        """
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown weight(s) {sorted(unknown)}; expected {sorted(cls.__dataclass_fields__)}")
        return cls(**d)

    def as_dict(self) -> dict:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}

    @staticmethod
    def _per_name(value, names, what):
        """A weight for each of ``names`` from a number or a name -> number table
        (names left out get 0)."""
        if isinstance(value, dict):
            unknown = [k for k in value if k not in names]
            if unknown:
                raise WeightError(what, unknown[0], f"no such name (expected one of: {', '.join(names) or '-'})")
            return np.array([float(value.get(n, 0.0)) for n in names])
        return np.full(len(names), float(value))

    def configuration_weights(self, model, desired) -> np.ndarray:
        """(nq,) weights [1/s per unit^2] of the configurations' tracking errors:
        ``tracking_rate * desired.weights``, with ``configurations`` overriding.

        Parameters
        ----------
        model : Model
        desired : DesiredTrajectory
            Its ``weights`` are the relative ones.

        Raises
        ------
        WeightError
            ``configurations`` names a configuration the model does not have.
        """
        w = self.tracking_rate * np.asarray(desired.weights, dtype=float)
        for name, value in self.configurations.items():
            if name not in model.config_names:
                raise WeightError("configurations", name,
                                  f"no such configuration (expected one of: {', '.join(model.config_names)})")
            w[model.config_index(name)] = float(value)
        return w

    def resolved(self, model, desired) -> dict:
        """Every weight per name, as the run uses them (for ``result.json``), and the
        desired trajectory's relative configuration weights (``relative``).

        Parameters
        ----------
        model : Model
        desired : DesiredTrajectory

        Returns
        -------
        dict
            ``configurations``, ``relative``, ``dynamic_rate``, ``kinematic_velocity``,
            ``input``, ``kinematic_acceleration`` (each name -> weight),
            ``terminal_s`` and ``units``.

        Raises
        ------
        WeightError
            A weight table names something the model does not have.
        """
        D, K = list(model.dynamic_names), list(model.kinematic_names)
        inputs = list(model.input_names) + K
        return {"configurations": dict(zip(model.config_names, self.configuration_weights(model, desired).tolist())),
                "relative": dict(zip(model.config_names, np.asarray(desired.weights, dtype=float).tolist())),
                "dynamic_rate": dict(zip(D, self._per_name(self.dynamic_rate, D, "dynamic_rate").tolist())),
                "kinematic_velocity": dict(zip(K, self._per_name(self.kinematic_velocity, K,
                                                                 "kinematic_velocity").tolist())),
                "input": dict(zip(inputs, self._per_name(self.input, inputs, "input").tolist())),
                "kinematic_acceleration": dict(zip(K, self._per_name(self.kinematic_acceleration, K,
                                                                     "kinematic_acceleration").tolist())),
                "terminal_s": float(self.terminal), "units": "per second (docs/units.md)"}


class InfeasibleStartError(ValueError):
    """The initial state fixes a start that the constraints cannot hold: a string input
    beyond what its stand axis reaches in the first step, or a joint beyond its limits
    (:func:`~vitraj.optimize.constraints.unreachable_start`). Raised before optimizing;
    the message names the file, the key and the reason."""


def check_start(model, stand, q0, v0, dt, joint_limits):
    """Raise :class:`InfeasibleStartError` when no trajectory from the start ``q0``
    (kinematic velocities ``v0``) keeps ``stand``'s limits and the joint limits (``dt``:
    the discrete step; None: continuous time)."""
    reasons = unreachable_start(model, stand, q0, v0, dt, joint_limits)
    if reasons:
        fixes = ["a first pose of the animation inside them"]
        if any(".limits:" in r for r in reasons):
            fixes.append("joint limits that hold the start")
        if any(": axis[" in r for r in reasons):
            fixes.append("a stand whose travel holds the start, or no stand (--stand none)")
        raise InfeasibleStartError("; ".join(reasons) + ": no trajectory from this start keeps the constraints "
                                   f"(use {', or '.join(fixes)})")


class WeightError(ValueError):
    """A weight table naming something the model does not have; ``key`` is its
    dotted key below ``weights`` (e.g. ``configurations.wrist``)."""

    def __init__(self, table, name, reason):
        self.key = f"{table}.{name}"
        self.reason = reason
        super().__init__(f"weights.{self.key}: {reason}")


@dataclass
class TrackingRun:
    """What :func:`run_tracking` made: the model, its discrete system (or, for the
    continuous method, its problem), the desired trajectory, the tracking cost, the
    initial trajectory, the :class:`~vitraj.optimize.pronto.OptimizationResult`, the
    weights as a dict, the optimizer problem (its ``barrier`` holds the constraints)
    and, for the discrete method, which start :func:`tracking_problem` took
    (``start``: ``"start"`` one of "desired" (the desired first pose at rest), "given"
    (the ``q0`` passed, e.g. a string-held start), "held" (the held pose of a desired
    pose, chosen among candidates), "quasi-static", and the tracking costs of the
    ``"candidates"`` it compared)."""

    model: object
    system: DiscreteSystem
    desired: object
    cost: TrackingCost
    eta0: object
    result: object
    weights: dict
    problem: object = None
    start: dict = None


def tracking_cost(system, desired, weights=None, smooth_free=True) -> TrackingCost:
    """The discrete tracking cost of :func:`tracking_problem`: the quadrature
    (:meth:`~vitraj.optimize.cost.TrackingCost.quadrature`) of the running cost with
    the per-second :class:`Weights` ``weights`` on ``system``'s step.

    With ``smooth_free`` (default) the desired paths of the *free* kinematic
    configurations (``~desired.mapped``: values the method chose, e.g. string origins
    following their hooks) are replaced by the minimizer of the cost's own terms for
    each alone (:func:`vitraj.optimize.free_paths.smooth_free_path`,
    docs/constraints.md §6): the kinematic-acceleration weight then smooths the strings
    instead of asking them to reproduce the capture's jitter. Constant paths (every
    mapping's free nominal) are left exactly as they are."""
    weights = Weights() if weights is None else weights
    model = system.model
    wq = weights.configuration_weights(model, desired)
    D, K = list(model.dynamic_names), list(model.kinematic_names)
    w_rate = Weights._per_name(weights.dynamic_rate, D, "dynamic_rate")
    wv = Weights._per_name(weights.kinematic_velocity, K, "kinematic_velocity")
    wu = Weights._per_name(weights.input, list(model.input_names) + K, "input")
    wa = Weights._per_name(weights.kinematic_acceleration, K, "kinematic_acceleration")
    qd = np.array(desired.q, dtype=float)
    if smooth_free:
        mapped = np.zeros(model.nq, bool) if desired.mapped is None else np.asarray(desired.mapped, bool)
        for i, j in enumerate(system.K):
            if not mapped[j]:
                qd[:, j] = smooth_free_path(qd[:, j], system.dt, wq[j] + wu[model.nu + i], wv[i], wa[i])
    Xd, Ud = desired_states(system, qd)
    Q = np.diag(np.concatenate([wq, w_rate, wv]))
    R = np.diag(wu)
    if np.any(wa != 0):
        Qa, Sa, Ra = kinematic_acceleration_weights(system, wa)
        return TrackingCost.quadrature(Xd, Ud, system.dt, Q=Q + Qa, R=R + Ra, S=Sa, P1=weights.terminal * Q)
    return TrackingCost.quadrature(Xd, Ud, system.dt, Q=Q, R=R, P1=weights.terminal * Q)


#: the weights tracking_problem took per *step* before they were per second
_PER_STEP = {"momentum_weight": "dynamic_rate", "kinematic_velocity_weight": "kinematic_velocity",
             "input_weight": "input", "kinematic_acceleration_weight": "kinematic_acceleration"}


#: desired poses tried as held starts by :func:`tracking_problem` (``initial="auto"``)
HELD_CANDIDATES = 9

#: seconds between the held poses of the quasi-static start (:func:`quasi_static_start`)
QUASI_STATIC_SPACING = 0.2


def quasi_static_start(system, desired, X0, stand=None, margin=0.1):
    """The initial trajectory of the quasi-static string inputs: the inputs that hold the
    desired poses at rest (:func:`vitraj.dynamics.holding.quasi_static_inputs`, every
    :data:`QUASI_STATIC_SPACING` s), played open loop from the state ``X0`` (force
    inputs 0). With a ``stand`` each axis's path is scaled about its start, by the largest
    factor up to 1 that keeps it 3 % inside the axis's position, speed and acceleration
    limits as the optimizer keeps them (unscaled when none binds), so that the stand's
    rows hold: the path's shape with less travel. ``X0`` is at rest (the acceleration rows
    of the first step are taken from zero kinematic velocity). Returns the
    :class:`~vitraj.dynamics.discrete.DiscreteTrajectory`, or None when the open-loop
    simulation fails (a fast motion's inputs played at rest)."""
    from .dynamics.holding import quasi_static_inputs

    model, dt = system.model, system.dt
    start = np.asarray(X0, dtype=float)[list(system.K)]
    path = quasi_static_inputs(model, desired, dt, start, spacing=QUASI_STATIC_SPACING, margin=margin)
    if stand is not None:
        names = [model.config_names[i] for i in system.K]
        for ax in stand.axes:
            if ax.drives not in names:
                continue
            j = names.index(ax.drives)
            low, high, v_max, a_max = axis_limits(ax)
            d = path[:, j] - start[j]
            v = np.diff(path[:, j]) / dt
            a = np.diff(np.r_[0.0, v]) / dt               # from rest
            room = [np.inf]                               # the largest factor each limit allows
            if d.max() > 0:
                room.append((high - start[j]) / d.max())
            if d.min() < 0:
                room.append((low - start[j]) / d.min())
            if np.abs(v).max() > 0:
                room.append(v_max / np.abs(v).max())
            if np.abs(a).max() > 0:
                room.append(a_max / np.abs(a).max())
            path[:, j] = start[j] + min(1.0, 0.97 * max(0.0, min(room))) * d  # 3 % inside a limit that binds
    U = np.zeros((len(path) - 1, system.nU))
    U[:, system.nu:] = path[1:]
    try:
        return system.simulate(X0, U)
    except (ConvergenceError, SingularPoseError, np.linalg.LinAlgError):
        return None


def _quasi_static_candidate(system, desired, X0, stand, margin):
    """:func:`quasi_static_start`, or None when the model's strings cannot be placed that
    way (e.g. a string whose two ends both move with kinematic configurations)."""
    try:
        return quasi_static_start(system, desired, X0, stand, margin=margin)
    except ValueError:
        return None


def tracking_problem(model, desired, dt, weights=None, tol=1e-11, min_tension=None, q0=None, initial="auto",
                     stand=None, start_info=None, **per_step):
    """Discrete system, tracking cost and initial trajectory for a desired trajectory.

    The cost (:mod:`vitraj.optimize.cost`, ½ convention) is the quadrature
    ``sum_k dt l(X_k, U_k) + ½ e_N^T P1 e_N`` of the running cost with the
    per-second :class:`Weights` ``weights`` (default :class:`Weights()`):
    configurations :meth:`Weights.configuration_weights`; dynamic momenta
    ``dynamic_rate`` (their desired values are derived from the desired motion);
    kinematic velocities ``kinematic_velocity`` (desired: the desired motion's: it keeps
    string motion smooth); inputs ``input`` (force inputs toward 0, ``rho`` toward the
    desired string values); kinematic accelerations ``kinematic_acceleration``
    (:func:`~vitraj.optimize.cost.kinematic_acceleration_weights`: smooth string
    motion, as the continuous formulation's input weight gives); terminal weight
    ``P1 = terminal * Q`` (the state weight without the acceleration terms).

    The default acceleration weight (0.1 per second, 1e-3 per step of 0.01 s) was
    chosen on the bundled waving run, where 1e-5 / 1e-4 / 1e-3 / 1e-2 per step take
    >100 / 26 / 12 / 17 iterations to rms angle errors of 0.011 / 0.012 / 0.016 /
    0.030 rad. Below it the optimum whips the string (accelerations of 35-290 m/s^2)
    and makes it push (negative tension) for about 0.1 s at a time.

    The initial trajectory starts from rest at ``q0`` (nq,) if given (e.g. a
    string-held start, :func:`vitraj.dynamics.holding.hold_start`), else at the desired
    first pose made consistent with the strings (:func:`consistent_pose`); then, with
    ``initial="auto"``, when ``min_tension`` is given and that start lets a string pull
    less (its initial trajectory violates the floor), from the nearest pose the strings
    hold at rest, each pulling at least twice the floor
    (:func:`vitraj.dynamics.holding.hold_pose`, relative weights ``desired.weights``);
    ``initial="desired"`` keeps the desired first pose. The held pose is that of the
    desired pose at one of ``HELD_CANDIDATES`` evenly spaced steps (the first
    included), the one whose initial trajectory (held at rest) has the lowest tracking
    cost: a pose no string holds has several held neighbours, in different basins of
    the optimization (docs/constraints.md §4, "Held starts"). Only when the desired
    first pose itself has a held neighbour: otherwise the start stays at the desired
    first pose (a static hold far along the motion fixes the initial state far from
    the desired one; measured there). Among the candidates, those within
    ``stand``'s limits (a :class:`vitraj.playback.stand.Stand`, or None) and the
    model's joint limits come first (the initial state is fixed: a start outside them
    cannot become feasible). Then, still with ``initial="auto"`` and a ``min_tension``,
    the quasi-static start (:func:`quasi_static_start` from the chosen start's state,
    within ``stand``) replaces it when it ranks first: every constraint row strictly
    kept before any not, then the lower tracking cost (docs/constraints.md §4, "The
    quasi-static start"). ``start_info`` (a dict, optional) gets ``"start"`` (which:
    "desired", "given" (``q0``), "held" or "quasi-static", as :class:`TrackingRun`
    ``start``) and ``"candidates"`` (the tracking costs compared).

    ``per_step``: the keyword weights of before (``momentum_weight``,
    ``kinematic_velocity_weight``, ``input_weight``, ``kinematic_acceleration_weight``,
    each a number or one per kinematic configuration), weights of one step of ``dt``:
    they become the per-second weights ``value / dt`` (the same step weights; callers
    written before the units changed keep their numbers).

    Returns ``(system, cost, eta0, weights)`` with ``weights`` the resolved weights
    (:meth:`Weights.resolved`)."""
    weights = Weights() if weights is None else weights
    if per_step:
        unknown = set(per_step) - set(_PER_STEP)
        if unknown:
            raise TypeError(f"tracking_problem() got unexpected keyword argument(s) {sorted(unknown)}")
        from dataclasses import replace

        K = list(model.kinematic_names)
        weights = replace(weights, **{
            _PER_STEP[k]: (float(v) / dt if np.ndim(v) == 0 else dict(zip(K, (np.asarray(v, float) / dt).tolist())))
            for k, v in per_step.items()})
    vi = MidpointVI(model, dt, tol=tol)
    system = DiscreteSystem(vi)
    qd = desired.q
    cost = tracking_cost(system, desired, weights)
    given = q0 is not None
    start_info = {} if start_info is None else start_info
    origin = "given" if given else "desired"
    q0 = consistent_pose(model, qd[0] if q0 is None else q0)
    check_pose(model, q0, "the initial pose")
    eta0 = initial_trajectory(system, q0, len(qd) - 1)
    if min_tension is not None and string_rows(model) and not given and initial == "auto":
        T = trajectory_tensions(system, eta0)
        if any(t.min() < min_tension for t in T.values() if len(t)):
            from .dynamics.holding import hold_pose
            from .optimize.barrier import Barrier

            limits = tracking_constraints(system, stand, None, True)
            rows = Barrier(limits, dt) if limits else None
            within = (lambda eta: rows.min_scaled(eta) > 0) if rows else (lambda eta: True)
            best = None
            for k in np.unique(np.linspace(0, len(qd) - 1, HELD_CANDIDATES).round().astype(int)):
                held = hold_pose(model, qd[k], weights=desired.weights, margin=2 * min_tension)
                if k == 0 and not held.held:
                    # no held pose near the desired start: keep that start (the barrier's
                    # feasibility phase moves it) rather than one far along the motion
                    break
                if not held.held:
                    continue
                try:
                    eta = initial_trajectory(system, consistent_pose(model, held.q), len(qd) - 1)
                except ConvergenceError:
                    continue
                key = (not within(eta), cost.value(eta.X, eta.U))
                if best is None or key < best[0]:
                    best = (key, eta)
            if best is not None:
                eta0 = best[1]
                origin = "held"
    if min_tension is not None and has_strings(model) and not given and initial == "auto" and len(system.K):
        # the quasi-static inputs as another candidate (docs/constraints.md §4, "The
        # quasi-static start")
        from .optimize.barrier import Barrier

        rows = Barrier(tracking_constraints(system, stand, min_tension, True), dt)
        candidate = _quasi_static_candidate(system, desired, eta0.X[0], stand, 2 * min_tension)

        def rank(eta):  # a start that keeps every row first, then the lower tracking cost
            return (not rows.min_scaled(eta) > 0, cost.value(eta.X, eta.U))

        if candidate is not None:
            start_info["candidates"] = {"quasi-static": float(cost.value(candidate.X, candidate.U)),
                                        origin: float(cost.value(eta0.X, eta0.U))}
            if rank(candidate) < rank(eta0):
                eta0, origin = candidate, "quasi-static"
    start_info["start"] = origin
    return system, cost, eta0, weights.resolved(model, desired)


def tracking_constraints(system, stand=None, min_tension=DEFAULT_MIN_TENSION, joint_limits=True,
                         reach=False) -> list:
    """The constraints of a marionette run (:mod:`vitraj.optimize.constraints`): every
    string's tension at least ``min_tension`` [N] (None: strings may push), the string
    inputs within ``stand``'s axis limits (a :class:`vitraj.playback.stand.Stand`, or
    None), and the model's joint limits (``joint_limits``); with any of these and
    ``reach``, every string input within its hook's reach
    (:func:`~vitraj.optimize.constraints.reach_limits`, which changes no feasible set:
    outside it the VI step has no solution; off by default: measured to cost the hard
    waves iterations without making ``bent_back`` converge, docs/constraints.md §4)."""
    out = []
    if min_tension is not None and has_strings(system.model):
        out.append(TensionLimit(system, min_tension))
    if stand is not None:
        out.append(stand_limits(system, stand))
    if joint_limits:
        out.append(configuration_limits(system))
    out = [c for c in out if c is not None]
    if out and reach:  # the strings' reach: the boundary of the projection's domain (docs/constraints.md eq. 1.3)
        out += [c for c in [reach_limits(system)] if c is not None]
    return out


def tracking_optimizer(system, cost, constraints=()):
    """The :class:`DiscreteProblem` of :func:`run_tracking`: projection weights the
    cost's own, and the constraints (enforced by the barrier method,
    :mod:`vitraj.optimize.barrier`)."""
    return DiscreteProblem(system, cost, constraints=constraints)


def run_tracking(model, desired, dt, schedule=None, max_iter=100, observers=(), stand=None,
                 min_tension=DEFAULT_MIN_TENSION, joint_limits=True, q0=None, weights=None, tol=1e-11,
                 initial="auto", stand_homotopy=True, **options):
    """Optimize ``model`` to track ``desired`` (a DesiredTrajectory) with every string
    pulling at least ``min_tension`` [N] (None: no floor), within ``stand``'s limits if
    given, and within the model's joint limits (:func:`tracking_constraints`), with the
    per-second :class:`Weights` ``weights``, from the initial pose ``q0`` if given
    (:func:`tracking_problem`, also for ``initial``; ``tol``: the VI's).

    Schedule: without constraints the seed paper's (steepest descent for 4 iterations,
    then Newton); with constraints Newton from the start (steepest descent in the
    identity metric makes tiny steps against a barrier). ``options`` go to
    :meth:`DiscreteProblem.solve` (e.g. the barrier's ``epsilon``).

    With ``stand_homotopy`` (default) a run within ``stand`` that stops before
    converging (a failed line search, not the iteration limit) is followed by a
    homotopy through the stand-free problem (:func:`stand_free_homotopy`, each of its two
    runs with up to ``max_iter`` iterations), and the better feasible result is kept;
    ``start["homotopy"]`` says what each run reached. Returns TrackingRun."""
    start = {}
    system, cost, eta0, resolved = tracking_problem(model, desired, dt, weights, tol=tol, min_tension=min_tension,
                                                    q0=q0, initial=initial, stand=stand, start_info=start)
    nq, nd = system.nq, system.nd
    check_start(model, stand, eta0.X[0, :nq], eta0.X[0, nq + nd:], dt, joint_limits)
    constraints = tracking_constraints(system, stand, min_tension, joint_limits)
    problem = tracking_optimizer(system, cost, constraints)
    if schedule is None:
        schedule = "newton" if constraints else (("steepest", 4), ("newton", None))
    options = _loop_options(options, constraints)
    sched = schedule if isinstance(schedule, str) else list(schedule)
    result = problem.solve(eta0, schedule=sched, max_iter=max_iter, observers=observers, **options)
    if stand_homotopy and homotopy_applies(result, stand, constraints):
        problem, result = stand_free_homotopy(system, cost, eta0, problem, result, stand, min_tension,
                                              joint_limits, start, schedule=sched, max_iter=max_iter,
                                              observers=observers, **options)
    return TrackingRun(model, system, desired, cost, eta0, result, resolved, problem, start)


def homotopy_applies(result, stand, constraints) -> bool:
    """Whether :func:`run_tracking` follows a run with :func:`stand_free_homotopy`: it
    ran within a ``stand`` (with ``constraints``) and stopped before converging for a
    reason of the method (a failed line search), not at the iteration limit."""
    return stand is not None and bool(constraints) and not result.converged and not result.reached_max_iter


#: weight of the violation penalty (docs/constraints.md eq. 2.4) when the stand's rows
#: are added to an optimum without them (:func:`stand_free_homotopy`): measured against the
#: default 1e6 on the five problems of experiments/ipopt_hard_waves.py, 1e3 ended lower
#: on three, equal on one, and both infeasible on bent_back (docs/constraints.md §5)
HOMOTOPY_FEASIBILITY_EPSILON = 1e3


def stand_free_homotopy(system, cost, eta0, problem, result, stand, min_tension, joint_limits, start,
                        observers=(), **options):
    """A homotopy through the stand-free problem after a run within the stand that did
    not converge (docs/constraints.md §5): optimize without the stand's rows from the
    same start, then with them from that result (the violation penalty's weight at most
    :data:`HOMOTOPY_FEASIBILITY_EPSILON`), and keep whichever feasible result tracks
    better.

    Parameters
    ----------
    system, cost : the run's DiscreteSystem and TrackingCost
    eta0 : the run's initial trajectory
    problem, result : the direct run's DiscreteProblem and its result
    stand : Stand
    min_tension, joint_limits : as for :func:`tracking_constraints`
    start : dict
        The run's start record; ``start["homotopy"]`` gets each run's iterations,
        convergence, feasibility, tracking cost, time and message (``direct``,
        ``without_stand``, ``within_stand``), which was ``kept``, and
        ``iterations_total``; when one of the extra runs raises, ``error`` and the
        direct run is kept.
    observers : callables of the loop; the first iteration of each extra run carries a
        note saying which it is
    **options : the loop's and the barrier's options (:meth:`DiscreteProblem.solve`)

    Returns
    -------
    (problem, result)
        Of the kept run; its ``total_time`` is then that of all three runs.
    """
    def summary(prob, res):
        return {"iterations": res.iterations, "converged": bool(res.converged), "time_s": float(res.total_time),
                "feasible": bool(getattr(res, "feasible", True)), "tracking_cost": float(prob.tracking_cost(
                    res.trajectory)), "message": res.message}

    def announce(text):
        said = []

        def observer(record, prob, eta):
            if not said:
                record.fallbacks.insert(0, text)
                said.append(True)
        return observer

    direct = summary(problem, result)
    rows = tracking_constraints(system, None, min_tension, joint_limits)
    free = tracking_optimizer(system, cost, rows)
    t0 = time.perf_counter()
    try:
        res_free = free.solve(eta0, observers=[announce("homotopy: the run within the stand did not converge, "
                                                        "optimizing without the stand first"), *observers],
                              **_loop_options(options, rows))
        full = tracking_optimizer(system, cost, tracking_constraints(system, stand, min_tension, joint_limits))
        opts = dict(options, feasibility_epsilon=min(options.get("feasibility_epsilon", np.inf),
                                                     HOMOTOPY_FEASIBILITY_EPSILON))
        res_full = full.solve(res_free.trajectory, observers=[announce("homotopy: adding the stand's limits"),
                                                              *observers], **opts)
    except Exception as exc:  # noqa: BLE001 - a failed second attempt must not lose the first result
        start["homotopy"] = {"direct": direct, "error": f"{type(exc).__name__}: {exc}", "kept": "direct",
                             "iterations_total": direct["iterations"]}
        result.total_time += time.perf_counter() - t0
        return problem, result
    within = summary(full, res_full)
    keep = within["feasible"] and (not direct["feasible"] or within["tracking_cost"] < direct["tracking_cost"])
    start["homotopy"] = {"direct": direct, "without_stand": summary(free, res_free), "within_stand": within,
                         "kept": "within_stand" if keep else "direct",
                         "iterations_total": result.iterations + res_free.iterations + res_full.iterations}
    kept = (full, res_full) if keep else (problem, result)
    kept[1].total_time = result.total_time + res_free.total_time + res_full.total_time  # all three runs
    return kept


#: options of :func:`vitraj.optimize.barrier.solve_with_barrier` beyond the loop's
_BARRIER_OPTIONS = ("epsilon", "shrink", "delta0", "delta_shrink", "max_infeasible_stages", "stage_tol",
                    "feasibility_epsilon")


def _loop_options(options, constraints):
    """``options`` for a solve with ``constraints``: without any, the barrier's options
    mean nothing and are dropped."""
    return dict(options) if constraints else {k: v for k, v in options.items() if k not in _BARRIER_OPTIONS}


def continuous_tracking_problem(model, desired, weights=None, integration_rtol=1e-7, baumgarte=(5.0, 5.0),
                                stand=None, min_tension=None, joint_limits=True):
    """The :class:`~vitraj.optimize.continuous.ContinuousProblem` of
    :func:`run_tracking_continuous` (its weights, constraints and tolerances there),
    its tracking cost and the initial trajectory (the seed paper's: the dynamics
    simulated from the first desired pose with the desired inputs)."""
    from .dynamics.continuous import ContinuousDynamics
    from .dynamics.continuous_sim import desired_states as c_desired
    from .optimize.continuous import ContinuousProblem, ContinuousTrackingCost
    from .optimize.continuous_constraints import continuous_constraints

    weights = Weights() if weights is None else weights
    dyn = ContinuousDynamics(model, baumgarte=baumgarte)
    xd, xd_dot, ud = c_desired(dyn, desired.t, desired.q, desired.dq, getattr(desired, "ddq", None))
    D, K = list(model.dynamic_names), list(model.kinematic_names)
    wq = weights.configuration_weights(model, desired)
    wu = Weights._per_name(weights.input, list(model.input_names) + K, "input")
    wq[dyn.K] += wu[model.nu:]
    wv = np.zeros(model.nq)
    wv[dyn.D] = Weights._per_name(weights.dynamic_rate, D, "dynamic_rate")
    wv[dyn.K] = Weights._per_name(weights.kinematic_velocity, K, "kinematic_velocity")
    Q = np.diag(np.concatenate([wq, wv]))
    R = np.diag(np.concatenate([wu[:model.nu], Weights._per_name(weights.kinematic_acceleration, K,
                                                                 "kinematic_acceleration")]))
    cost = ContinuousTrackingCost(desired.t, xd, ud, Q, R, P1=weights.terminal * Q, xd_dot=xd_dot)
    constraints = continuous_constraints(dyn, stand, min_tension, joint_limits)
    problem = ContinuousProblem(dyn, cost, rtol=integration_rtol, atol=integration_rtol * 1e-2,
                                constraints=constraints)
    eta0 = problem.initial_trajectory(consistent_pose(model, desired.q[0]))
    return problem, cost, eta0


def run_tracking_continuous(model, desired, schedule=None, max_iter=100, weights=None, integration_rtol=1e-7,
                            baumgarte=(5.0, 5.0), observers=(), stand=None, min_tension=None, joint_limits=True,
                            **options):
    """The seed paper's own (continuous-time) method on the same desired trajectory.

    State ``x = (q, dq)``, input ``u_c = (u, ddq^K)`` (:mod:`vitraj.dynamics.continuous`).
    The same per-second :class:`Weights` as the discrete method (docs/units.md): the
    configurations :meth:`Weights.configuration_weights`, plus ``input`` on the
    kinematic ones (the continuous form of the discrete string inputs
    ``rho_k = q^K_{k+1}``); dynamic velocities ``dynamic_rate``; kinematic velocities
    ``kinematic_velocity``; inputs: force inputs ``input``, string accelerations
    ``kinematic_acceleration``; terminal ``terminal`` (s) x the state weight.
    Constraints, at every instant
    (:func:`vitraj.optimize.continuous_constraints.continuous_constraints`): every string
    pulling at least ``min_tension`` [N] (None: no floor), within ``stand``'s limits if
    given, and within the model's joint limits (``joint_limits``). Schedule (default):
    quasi-Newton for 2 iterations, then Newton, with or without constraints (on the
    default problem, Newton from the first iteration ends in a conjugate point or a
    failed line search; docs/continuous.md, section 9).
    Returns a :class:`TrackingRun` whose ``system`` and ``problem`` are the
    :class:`~vitraj.optimize.continuous.ContinuousProblem` (integrated with relative
    tolerance ``integration_rtol``; ``options`` go to its ``solve``, e.g. the barrier's
    ``epsilon``).
    """
    weights = Weights() if weights is None else weights
    problem, cost, eta0 = continuous_tracking_problem(model, desired, weights, integration_rtol, baumgarte, stand,
                                                      min_tension, joint_limits)
    x0 = np.asarray(eta0.x[0], float)
    check_start(model, stand, x0[:model.nq], x0[model.nq:][list(model.kinematic_indices)], None, joint_limits)
    constraints = problem.barrier is not None
    if schedule is None:
        schedule = (("quasi-newton", 2), ("newton", None))
    options = _loop_options(options, constraints)
    sched = schedule if isinstance(schedule, str) else list(schedule)
    result = problem.solve(eta0, schedule=sched, max_iter=max_iter, observers=observers, **options)
    return TrackingRun(model, problem, desired, cost, eta0, result, weights.resolved(model, desired), problem)
