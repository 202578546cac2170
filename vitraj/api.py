"""The researcher's API: one way from a notebook to a saved, playable result.

::

    import vitraj

    model = vitraj.load_model("models/marionette_arm.toml")
    desired = vitraj.Desired.from_animation("models/waving_arm.anim.toml", "models/waving_arm.map.toml",
                                            model, dt=0.01, duration=2.0)
    result = vitraj.track(model, desired, weights={"input": 0.2})
    result.save("out/wave")                       # result.npz, result.json, figures, recording.rrd
    again = vitraj.load_result("out/wave")

or from a problem file (:mod:`vitraj.problem`), as ``vitraj optimize --problem FILE``
does: ``vitraj.run("models/waving_arm.problem.toml")``.

* :class:`Desired` -- the desired trajectory (:class:`~vitraj.animation.DesiredTrajectory`)
  from arrays or from an animation and a mapping or retarget file;
* :func:`track` -- optimize a model to track it: weights per second
  (:class:`~vitraj.pipeline.Weights`, docs/units.md), constraints (string tension
  floor, stand, joint limits), schedule, tolerances, barrier options, discrete or
  continuous time; returns a :class:`~vitraj.log.results.Result`;
* :func:`run` -- the same from a :class:`~vitraj.problem.Problem` (its result records
  the full resolved problem, so that it can be re-run);
* :func:`load_result` -- read a result directory back.

The result layout (``result.npz`` keys, ``result.json``) is owned by
:mod:`vitraj.log.results`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .animation.mapping import DEFAULT_FREE_WEIGHT, DEFAULT_WEIGHT, DesiredTrajectory
from .log.results import Result, load_result
from .pipeline import WeightError, Weights
from .problem import Problem, ProblemFileError, _Origins, _validate, load_problem

__all__ = ["Desired", "Weights", "track", "run", "load_result", "prepare_kernels", "kernel_levels",
           "NoHeldStartError", "Result", "Problem", "load_problem"]


class NoHeldStartError(RuntimeError):
    """No string-held start exists near the first desired pose (the message says which
    joints no pulling string can hold)."""


class Desired(DesiredTrajectory):
    """A desired trajectory (:class:`~vitraj.animation.mapping.DesiredTrajectory`) with
    constructors from arrays and from animations.

    ``weights`` are *relative* tracking weights of the configurations (as a mapping
    file's); :class:`~vitraj.pipeline.Weights` ``tracking_rate`` [1/s] turns them into
    cost weights per second (docs/units.md).

    Parameters
    ----------
    t, q, dq, weights, mapped, config_names, ddq, channels
        As the :class:`~vitraj.animation.mapping.DesiredTrajectory` attributes of the
        same names (shapes and units there); usually made by :meth:`from_arrays` or
        :meth:`from_animation`.
    """

    @classmethod
    def from_arrays(cls, t, q, weights=None, *, model=None, names=None, dq=None, ddq=None, mapped=None) -> Desired:
        """A desired trajectory from sampled configurations.

        Parameters
        ----------
        t : (N+1,) array
            Uniformly spaced times [s], starting at 0.
        q : (N+1, nq) array
            Desired configurations, columns in the model's order (``model.config_names``).
        weights : (nq,) array or dict, optional
            Relative tracking weights (a dict: configuration name -> weight, others 0);
            default a mapping file's defaults, 100 for the ``mapped`` configurations and
            0.01 for the others, so that a motion given as arrays is tracked as the same
            motion mapped from a file is.
        model : Model, optional
            Gives the configuration names (or ``names``).
        names : sequence of str, optional
        dq, ddq : (N+1, nq) arrays, optional
            Velocities and accelerations; default: derivatives of the cubic spline
            through ``q``.
        mapped : (nq,) bool array, optional
            Configurations that follow the animation (default: the dynamic ones).
        """
        from scipy.interpolate import CubicSpline

        if names is None:
            if model is None:
                raise ValueError("give the model (or names) the columns of q belong to")
            names = model.config_names
        names = tuple(names)
        if len(set(names)) != len(names):
            raise ValueError(f"names: {names} names a configuration twice")
        if model is not None and tuple(names) != tuple(model.config_names):
            if sorted(names) != sorted(model.config_names):
                raise ValueError(f"names: {list(names)} are not the configurations of model {model.name!r} "
                                 f"({', '.join(model.config_names)})")
            order = [names.index(n) for n in model.config_names]  # the model's order of the same columns
            q = np.asarray(q)[:, order] if np.ndim(q) == 2 and np.shape(q)[1] == len(names) else q
            dq = None if dq is None else (np.asarray(dq)[:, order] if np.ndim(dq) == 2 else dq)
            ddq = None if ddq is None else (np.asarray(ddq)[:, order] if np.ndim(ddq) == 2 else ddq)
            if mapped is not None and np.ndim(mapped) == 1 and len(mapped) == len(names):
                mapped = np.asarray(mapped)[order]
            if weights is not None and not isinstance(weights, dict) and np.ndim(weights) == 1 \
                    and len(weights) == len(names):
                weights = np.asarray(weights)[order]
            names = tuple(model.config_names)
        t = np.asarray(t, dtype=float)
        if np.iscomplexobj(q):
            raise ValueError("q must be real")
        q = np.asarray(q, dtype=float)
        if t.ndim != 1 or len(t) < 3:
            raise ValueError(f"t must be a 1-D array of at least 3 times, got shape {t.shape}")
        steps = np.diff(t)
        if not (np.all(steps > 0) and np.ptp(steps) <= 1e-9 * max(steps.max(), 1.0)) or abs(t[0]) > 1e-12:
            raise ValueError("t must start at 0 and be uniformly spaced")
        if q.shape != (len(t), len(names)):
            raise ValueError(f"q must have shape ({len(t)}, {len(names)}), got {q.shape}")
        _finite_rows("q", q, names)
        spline = CubicSpline(t, q, axis=0)
        dq = spline(t, 1) if dq is None else np.asarray(dq, dtype=float)
        ddq = spline(t, 2) if ddq is None else np.asarray(ddq, dtype=float)
        for label, a in (("dq", dq), ("ddq", ddq)):
            if a.shape != q.shape:
                raise ValueError(f"{label} must have shape {q.shape}, got {a.shape}")
            _finite_rows(label, a, names)
        kinematic = set(getattr(model, "kinematic_names", ()) or ())
        if mapped is None:
            mapped = np.array([n not in kinematic for n in names])
        if np.shape(mapped) != (len(names),):
            raise ValueError(f"mapped must have one entry per configuration ({len(names)}), got shape "
                             f"{np.shape(mapped)}")
        if weights is None:
            w = np.where(np.asarray(mapped, bool), DEFAULT_WEIGHT, DEFAULT_FREE_WEIGHT)
        elif isinstance(weights, dict):
            unknown = [k for k in weights if k not in names]
            if unknown:
                raise ValueError(f"weights: no configuration {unknown[0]!r} (expected one of: {', '.join(names)})")
            w = np.array([_weight(weights[n], f"weights[{n!r}]") if n in weights else 0.0 for n in names])
        else:
            if np.shape(weights) != (len(names),):
                raise ValueError(f"weights must have one entry per configuration ({len(names)}), got shape "
                                 f"{np.shape(weights)}")
            w = np.array([_weight(x, f"weights[{i}] ({n})") for i, (x, n) in enumerate(zip(weights, names))])
        return cls(t=t, q=q, dq=dq, weights=w, mapped=np.asarray(mapped, bool), config_names=names, ddq=ddq)

    @classmethod
    def from_animation(cls, animation, mapping, model, dt, *, duration=None, start=None) -> Desired:
        """A desired trajectory from an animation file and a mapping or retarget file.

        Parameters
        ----------
        animation : path
            A keyframe animation (``*.anim.toml``) or a BVH clip (``*.bvh``).
        mapping : path
            A mapping file (``*.map.toml``) or, for a BVH clip, a retarget file
            (``*.retarget.toml``: :mod:`vitraj.animation.retarget`).
        model : Model
        dt : float
            Time step [s].
        duration : float, optional
            Length [s], a whole number of steps; default: the rest of the animation.
        start : float, optional
            Seconds into the animation (from its first key) at ``t = 0``; default: its
            start.

        Returns
        -------
        Desired

        Raises
        ------
        AnimationFileError
            A bad animation, mapping or retarget file (naming it and the key), or a
            ``duration`` or ``start`` the animation does not cover; a mapping or
            retarget file naming configurations the model does not have.
        """
        desired, _ = _desired_from_files(model, Path(animation), Path(mapping), float(dt), duration, start)
        return cls._of(desired)

    @classmethod
    def _of(cls, d: DesiredTrajectory) -> Desired:
        if isinstance(d, cls):
            return d
        return cls(t=d.t, q=d.q, dq=d.dq, weights=d.weights, mapped=d.mapped, config_names=d.config_names,
                   ddq=d.ddq, channels=d.channels)


def _finite_rows(label, a, names):
    """Raise ValueError naming the first non-finite entry of ``a`` (rows: steps)."""
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        k, j = bad[0]
        raise ValueError(f"{label} must be finite: {a[k, j]} at row {k}, column {names[j]!r}")


def _weight(x, where) -> float:
    """A tracking weight: a finite number >= 0."""
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: expected a number, got {x!r}")
    x = float(x)
    if not (np.isfinite(x) and x >= 0):
        raise ValueError(f"{where}: must be a finite number >= 0, got {x!r}")
    return x


def check_desired(model, desired, dt=None):
    """Check that ``desired`` is a desired trajectory of ``model`` that a run can use:
    its configuration names are the model's (in its order), its times are ``k dt`` from
    0, and its configurations, rates and weights are finite (weights >= 0). Raises
    TypeError or ValueError naming what is wrong."""
    if not isinstance(desired, DesiredTrajectory):
        raise TypeError(f"desired must be a vitraj.Desired (Desired.from_arrays or Desired.from_animation), got "
                        f"{type(desired).__name__}")
    names = tuple(getattr(desired, "config_names", ()) or ())
    if names and names != tuple(model.config_names):
        raise ValueError(f"desired.config_names {list(names)} are not model {model.name!r}'s configurations in its "
                         f"order ({', '.join(model.config_names)}); make it with Desired.from_arrays(..., model=model)")
    if np.shape(desired.q)[1:] != (model.nq,):
        raise ValueError(f"desired.q has {np.shape(desired.q)[1:]} columns; model {model.name!r} has {model.nq} "
                         "configurations")
    t = np.asarray(desired.t, float)
    step = float(t[1] - t[0]) if len(t) > 1 else float("nan")
    h = step if dt is None else float(dt)
    if not (np.all(np.isfinite(t)) and abs(t[0]) <= 1e-12 and np.allclose(t, np.arange(len(t)) * h, rtol=0,
                                                                          atol=1e-9 * max(1.0, abs(t[-1])))):
        raise ValueError(f"desired.t must be k * {h:g} s from 0 (uniform, starting at 0); got {t[0]:g} .. {t[-1]:g} s")
    for label in ("q", "dq"):
        _finite_rows(f"desired.{label}", np.asarray(getattr(desired, label), float), model.config_names)
    w = np.asarray(desired.weights, float)
    if not np.all(np.isfinite(w) & (w >= 0)):
        raise ValueError(f"desired.weights must be finite and >= 0, got {w.tolist()}")


def _is_retarget(path: Path) -> bool:
    return path.name.lower().endswith(".retarget.toml")


def _desired_from_files(model, anim_path: Path, map_path: Path, dt, duration=None, start=None, say=None,
                        is_retarget=None):
    """``(desired, retargeted)``: the desired trajectory of ``model`` from an animation
    and a mapping or retarget file (``is_retarget``: which one, as the problem's key
    says; None: by the file name), ``start`` seconds into the animation (from its first
    key; None or 0: its start). ``retargeted``: the
    :class:`~vitraj.animation.retarget.RetargetResult`, or None."""
    from .animation import load_mapping, read_animation, read_bvh
    from .animation.errors import AnimationFileError
    from .animation.mapping import desired_trajectory
    from .animation.retarget import load_retarget, retarget
    from .model.model import ModelError

    try:
        if _is_retarget(map_path) if is_retarget is None else is_retarget:
            if anim_path.suffix.lower() != ".bvh":
                raise AnimationFileError(map_path, "retargeting needs a BVH clip as the animation")
            spec = load_retarget(map_path)
            model.kernels().level(2)  # retargeting uses the model's kinematics
            out = retarget(read_bvh(anim_path, translation=spec.translation), spec, model, dt,
                           duration=duration, start=start or 0.0)
            if say:
                say(f"retargeted {out.desired.N} steps in {out.time_s:.2f} s: segment directions within "
                    f"{out.rms_error_deg:.2f} deg rms ({out.errors_deg.max():.1f} at worst)")
            return out.desired, out
        mapping = load_mapping(map_path)
        anim = read_animation(anim_path, translation=mapping.translation)
        keyframed = anim_path.suffix.lower() != ".bvh"  # a clip has channels nobody maps; a keyframe file's count
        unused = [c for c in getattr(anim, "channel_names", ()) if c not in mapping.channels] if keyframed else []
        if say and unused:
            say(f"note: {map_path.name} maps no channel {', '.join(map(repr, unused))} of {anim_path.name} (it maps "
                f"{', '.join(mapping.channels)}); a channel name misspelt in either file would look like this")
        at = None if not start else float(anim.start_time) + float(start)  # seconds into it: from its first key
        return desired_trajectory(anim, mapping, model, dt, duration=duration, start=at), None
    except (AnimationFileError, ModelError):
        raise
    except ValueError as exc:  # e.g. a duration that is not a whole number of steps
        raise AnimationFileError(anim_path, str(exc)) from None


def kernel_levels(method: str) -> tuple:
    """The kernel levels a run of ``method`` uses (Newton: the third-order terms;
    continuous Newton also the fourth)."""
    return (2, 3) if method == "discrete" else (2, 3, 4)


def prepare_kernels(model, method="discrete", say=None) -> float:
    """Generate (or load from the cache) every kernel level a run of ``method`` uses, so
    that nothing is generated mid-iteration.

    Parameters
    ----------
    model : Model
    method : {"discrete", "continuous"}, default "discrete"
    say : callable, optional
        Gets progress lines.

    Returns
    -------
    float
        The time taken [s].
    """
    t0 = time.perf_counter()
    for level in kernel_levels(method):
        model.kernels().level(level, progress=(lambda msg: say(f"  {model.name} kernels, {msg}")) if say else None)
    took = time.perf_counter() - t0
    if say:
        say(f"model {model.name}: kernels ready ({model.kernels().backend} backend) in {took:.2f} s")
    return took


def _settings(method, dt, weights, constraints, schedule, initial, hold, max_iter, atol, rtol, integrator_tol,
              barrier, continuous, follow=None, stand_homotopy=None):
    """The problem tables of :func:`track`'s arguments (None: the problem default)."""
    raw = {"method": method, "dt": dt}
    if isinstance(weights, Weights):
        weights = weights.as_dict()
    for name, value in (("weights", weights), ("constraints", constraints), ("barrier", barrier),
                        ("continuous", continuous)):
        if value is not None and not isinstance(value, dict):
            raise TypeError(f"{name} must be a dict (docs/problem-files.md, [{name}])"
                            + (" or a vitraj.Weights" if name == "weights" else "")
                            + f", got {type(value).__name__} {value!r}")
    raw["weights"] = dict(weights or {})
    cons = {}
    for k, v in (constraints or {}).items():
        cons[k] = "none" if v is None else (str(v) if isinstance(v, Path) else v)
    raw["constraints"] = cons
    raw["initial"] = {"pose": initial, "hold": hold, "follow": follow}
    opt = {"schedule": _schedule_value(schedule), "max_iter": max_iter, "atol": atol, "rtol": rtol,
           "integrator_tol": integrator_tol, "stand_homotopy": stand_homotopy}
    raw["optimizer"] = {k: v for k, v in opt.items() if v is not None}
    raw["barrier"] = dict(barrier or {})
    raw["continuous"] = dict(continuous or {})
    raw["initial"] = {k: v for k, v in raw["initial"].items() if v is not None}
    return raw


def _schedule_value(schedule):
    """A schedule in the problem file's form: a method name, or a list of ``method`` or
    ``(method, count)`` entries (a count of None: for the rest of the run)."""
    if schedule is None or isinstance(schedule, str):
        return schedule
    if not isinstance(schedule, (list, tuple)):
        raise TypeError(f"schedule must be a method name or a list of (method, count) entries, got "
                        f"{type(schedule).__name__} {schedule!r}")
    out = []
    for i, entry in enumerate(schedule):
        if isinstance(entry, str):
            entry = (entry,)
        if not isinstance(entry, (list, tuple)) or not 1 <= len(entry) <= 2:
            raise TypeError(f"schedule[{i}]: expected a method name or (method, count), got {entry!r}")
        m, c = entry[0], (entry[1] if len(entry) == 2 else None)
        out.append([m] if c is None else [m, int(c) if isinstance(c, np.integer) else c])
    return out


def _validate_settings(raw: dict, source: str) -> dict:
    """Check :func:`track`'s settings as a problem's (same rules, same defaults)."""
    stand = raw["constraints"].get("stand")
    placeholder = not (stand is None or isinstance(stand, (str, Path)))
    if placeholder:
        from .playback.stand import Stand

        if not isinstance(stand, Stand):
            raise TypeError(f"constraints['stand'] must be a stand file's path, a vitraj Stand, 'model' or 'none'; "
                            f"got {type(stand).__name__} {stand!r}")
    if placeholder:  # a Stand object: checked as a stand file would be
        raw["constraints"]["stand"] = "<stand>"
    full = {**raw, "model": "<model>", "animation": {"file": "<animation>", "mapping": "<mapping>"}}
    resolved = _validate(full, _Origins(source), Path.cwd())
    if placeholder:
        resolved["constraints"]["stand"] = stand
    return resolved


def track(model, desired, dt=None, *, weights=None, constraints=None, schedule="auto", method="discrete",
          initial="auto", hold=None, follow=None, max_iter=100, atol=None, rtol=None, integrator_tol=None,
          stand_homotopy=None, barrier=None, continuous=None, observers=(), say=None) -> Result:
    """Optimize ``model`` to track ``desired``.

    Parameters
    ----------
    model : Model or path
    desired : DesiredTrajectory (e.g. :class:`Desired`)
    dt : float, optional
        Time step [s]; default (and it must agree): the spacing of ``desired.t``.
    weights : Weights or dict, optional
        Cost weights per second (:class:`~vitraj.pipeline.Weights`; docs/units.md).
    constraints : dict, optional
        ``min_tension`` [N] (None: strings may push; default 0.5 N),
        ``stand`` (``"model"``: the stand the model file names, the default; a stand
        file or :class:`~vitraj.playback.stand.Stand`; None), ``joint_limits`` (bool).
    schedule : "auto", a method, or a list of (method, count)
        Descent methods (count None: to the end); default ``"auto"``: Newton with
        constraints, else steepest descent for 4 iterations then Newton (discrete), or
        quasi-Newton for 2 then Newton (continuous).
    method : {"discrete", "continuous"}, default "discrete"
        The time base (docs/continuous.md for the continuous one).
    initial : {"auto", "desired", "hold"}
        The initial trajectory's start (docs/problem-files.md); ``"hold"``: a
        string-held start whose strings pull at least ``hold`` [N].
    hold : float, optional
        That tension floor [N] (default 0.1 N, the problem default ``initial.hold``).
    follow : bool, optional
        With ``initial="hold"``, the free string origins' desired paths travel with
        their hooks across the ground (:func:`~vitraj.dynamics.holding.hold_start`
        ``follow``; default False, the problem default ``initial.follow``).
    max_iter : int, default 100
        Iteration limit of the PRONTO loop (:func:`~vitraj.optimize.pronto.optimize`).
    atol, rtol : float, optional
        The loop's stop test, ``-Dg.zeta <= max(atol, rtol * g)`` (None: 1e-9 and 1e-8).
    integrator_tol : float, optional
        The midpoint VI's Newton tolerance (None: 1e-11).
    stand_homotopy : bool, optional
        When a discrete run within a stand stops before converging (not at the
        iteration limit), try again through the stand-free problem and keep the better
        feasible result
        (:func:`~vitraj.pipeline.run_tracking`; None: True, the problem default
        ``optimizer.stand_homotopy``).
    barrier : dict, optional
        Options of :func:`~vitraj.optimize.barrier.solve_with_barrier` (``epsilon``,
        ``shrink``, ...).
    continuous : dict, optional
        ``rtol`` and ``baumgarte`` of the continuous time base.
    observers : callables ``observer(record, problem, eta)`` called every iteration
    say : callable, optional
        Gets progress lines (kernel generation, held start).

    Returns
    -------
    Result
        ``result.save(dir)`` writes the result directory.

    Raises
    ------
    ProblemFileError
        A bad setting (named by its problem key).
    TypeError, ValueError
        ``desired`` is not a desired trajectory of ``model`` a run can use
        (:func:`check_desired`), or ``dt`` differs from its step.
    StandFileError
        The stand cannot play results of ``model``.
    InfeasibleStartError
        No trajectory from the start keeps the constraints
        (:class:`vitraj.pipeline.InfeasibleStartError`).
    NoHeldStartError
        ``initial="hold"`` and no string-held start near the first pose.
    """
    if isinstance(model, (str, Path)):
        from .model.files import load_model

        model = load_model(model)
    check_desired(model, desired)
    step = float(desired.t[1] - desired.t[0])
    if dt is None:
        dt = step
    elif abs(float(dt) - step) > 1e-9 * step:
        raise ValueError(f"dt = {dt} s differs from the desired trajectory's step {step:g} s")
    raw = _settings(method, float(dt), weights, constraints, schedule, initial, hold, max_iter, atol, rtol,
                    integrator_tol, barrier, continuous, follow, stand_homotopy)
    settings = _validate_settings(raw, "vitraj.track")
    return _execute(model, Desired._of(desired), settings, observers=observers, say=say)


#: bytes a discrete run holds at its peak per step and per squared state dimension
#: (experiments/bench_scale.py: 240-366 on the marionette arm, 800-12,800 steps of 8
#: states; 166-226 on the 3-D marionette, 400-3,200 steps of 76; this keeps a margin)
BYTES_PER_STEP_AND_STATE2 = 640


def run_memory(model, steps: int) -> float:
    """An estimate of the memory [bytes] an optimization of ``steps`` steps of ``model``
    holds at its peak (:data:`BYTES_PER_STEP_AND_STATE2` times the squared discrete
    state dimension ``nq + nd + nk``, per step)."""
    nx = model.nq + len(model.dynamic_names) + len(model.kinematic_names)
    return float(steps) * nx * nx * BYTES_PER_STEP_AND_STATE2


def physical_memory() -> float | None:
    """This machine's physical memory [bytes] (None where the system does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE")) * float(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _stand_of(model, value):
    """``(Stand or None, path or None)`` of a resolved ``constraints.stand``."""
    if value in (None, "none"):
        return None, None
    if not isinstance(value, (str, Path)):
        from .playback.stand import check_for_model

        check_for_model(value, model.name, model.kinematic_names)
        return value, getattr(value, "path", None)
    from .playback.stand import StandFileError, check_for_model, load_stand

    path = model.stand_path() if value == "model" else Path(value)
    if path is None:
        return None, None
    try:
        stand = load_stand(path)
        check_for_model(stand, model.name, model.kinematic_names)
    except StandFileError as exc:
        if value != "model":
            raise
        # say which file pointed at it: the model file's stand key
        raise StandFileError(f"{exc} (the stand that {getattr(model, 'source', None) or model.name} names: "
                             "model.stand)") from None
    return stand, path


def _execute(model, desired, settings, *, observers=(), say=None, model_path=None, q0=None, problem=None):
    """Run resolved ``settings`` (a problem's tables) on ``model`` and ``desired``;
    returns the :class:`Result`."""
    import warnings

    from .pipeline import run_tracking, run_tracking_continuous

    method, dt = settings["method"], settings["dt"]
    err = (problem.error if problem is not None else
           (lambda key, reason: ProblemFileError("vitraj.track", reason, key=key)))
    weights = Weights.from_dict(settings["weights"])
    try:
        weights.resolved(model, desired)
    except WeightError as exc:
        raise err(f"weights.{exc.key}", exc.reason) from None
    cons = settings["constraints"]
    stand, stand_path = _stand_of(model, cons["stand"])
    min_tension = None if cons["min_tension"] == "none" else float(cons["min_tension"])
    if desired.N < 2:
        raise err("animation.duration", f"the desired trajectory has {desired.N} step(s) of {dt} s; at least 2 are "
                  "needed (a longer duration or a smaller dt)")
    need, have = run_memory(model, desired.N), physical_memory()
    if have and need > 0.8 * have:
        raise err("animation.duration", f"{desired.N} steps of {dt:g} s of {model.name} would need about "
                  f"{need / 2**30:.0f} GiB, more than this machine's {have / 2**30:.0f} GiB: a shorter duration "
                  "or a larger dt")
    prepare_kernels(model, method, say)
    held = None
    if settings["initial"]["pose"] == "hold" and q0 is None:
        from .dynamics.holding import hold_start

        held, desired = hold_start(model, desired, margin=settings["initial"]["hold"],
                                   follow=settings["initial"]["follow"])
        desired = Desired._of(desired)
        if say:
            say(f"string-held start: {held.message}")
        if not held.held:
            raise NoHeldStartError(f"no string-held start near the first pose: {held.message}")
        q0 = held.q
        if say and min_tension is not None:
            slack = _below_floor(held.tensions, min_tension)
            if slack:
                hold = settings["initial"]["hold"]
                say(f"note: {slack}, below the {min_tension:g} N floor (the hold asks for {hold:g} N): the "
                    f"run starts infeasible and must first raise the tension, which may fail; a floor of at "
                    f"most the hold (constraints.min_tension, --min-tension: {hold:g} N or less) starts "
                    f"within it")
    opt = settings["optimizer"]
    schedule = [(s[0], s[1] if len(s) > 1 else None) for s in opt["schedule"]]
    loop = {"atol": opt["atol"], "rtol": opt["rtol"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if method == "discrete":
            run_ = run_tracking(model, desired, dt, schedule=schedule, max_iter=opt["max_iter"], observers=observers,
                                stand=stand, min_tension=min_tension, joint_limits=cons["joint_limits"], q0=q0,
                                weights=weights, tol=opt["integrator_tol"], stand_homotopy=opt["stand_homotopy"],
                                initial="desired" if settings["initial"]["pose"] == "desired" else "auto",
                                **loop, **settings["barrier"])
        else:
            c = settings["continuous"]
            run_ = run_tracking_continuous(model, desired, schedule=schedule, max_iter=opt["max_iter"],
                                           weights=weights, integration_rtol=c["rtol"],
                                           baumgarte=tuple(c["baumgarte"]), observers=observers, stand=stand,
                                           min_tension=min_tension, joint_limits=cons["joint_limits"], **loop,
                                           **settings["barrier"])
    start = getattr(run_, "start", None) or {}
    if held is not None and start.get("start") == "given":  # the problem's string-held start
        start["start"] = "string-held"
    if say and start.get("start") == "quasi-static":
        names = {"desired": "the desired first pose", "held": "the held pose", "given": "the given pose"}
        other = ", ".join(f"{v:.6g} from {names.get(k, k)}" for k, v in start["candidates"].items()
                          if k != "quasi-static")
        say("initial trajectory: the quasi-static string inputs, tracking cost "
            f"{start['candidates']['quasi-static']:.6g} ({other} at rest; result.json: initial)")
    extra = {"hold": held.summary() if held is not None else None}
    result = Result.from_run(run_, method=method, stand=stand, stand_path=stand_path, min_tension=min_tension,
                             model_path=model_path or _model_file(model), extra_meta=extra)
    result.settings = settings
    return result


def _below_floor(tensions: dict, floor: float) -> str:
    """``"the start's l_hand_string pulls 0.31 N, r_hand_string 0.224 N"`` for the strings
    of ``tensions`` [N] below ``floor`` [N] (with the tolerance a held start is accepted
    with, :func:`~vitraj.dynamics.holding.hold_pose`); ``""`` when none is."""
    low = [(n, t) for n, t in tensions.items() if t < floor * (1 - 1e-6) - 1e-12]
    if not low:
        return ""
    first, rest = low[0], low[1:]
    return ", ".join([f"the start's {first[0]} pulls {first[1]:.3g} N"] + [f"{n} {t:.3g} N" for n, t in rest])


def _model_file(model):
    src = getattr(model, "source", None)
    return Path(src) if src and src != "<builder>" and Path(src).is_file() else None


def _check_files(problem):
    """Every file the problem names exists and is a file: else the error names the key
    (and the problem file, or the flag, that set it), not only the missing path."""
    d = problem.data
    named = [("model", d["model"]), ("animation.file", d["animation"]["file"]),
             ("animation.mapping", d["animation"]["mapping"]), ("animation.retarget", d["animation"]["retarget"]),
             ("constraints.stand", d["constraints"]["stand"])]
    for key, value in named:
        if not value or (key == "constraints.stand" and value in ("none", "model", "auto")):
            continue
        if key == "animation.mapping" and d["animation"]["retarget"]:
            continue  # the retarget file is the one read
        path = Path(value)
        if path.is_dir():
            raise problem.error(key, f"{path}: is a directory, not a file")
        if not path.exists():
            raise problem.error(key, f"{path}: not found")


def run(problem, *, observers=(), say=None) -> Result:
    """Carry out a problem (:class:`~vitraj.problem.Problem` or a problem file's path).

    The result's ``result.json`` holds the full resolved problem (``problem``) and its
    hash (``problem_hash``); ``run(load_result(dir).problem)`` repeats the run.

    Parameters
    ----------
    problem : Problem or path
        The problem, or a problem file (:func:`~vitraj.problem.load_problem`).
    observers : sequence of callables
        ``observer(record, problem, eta)``, called every iteration (as :func:`track`'s).
    say : callable, optional
        Gets progress lines (kernel generation, retargeting, desired trajectory).

    Returns
    -------
    Result
        ``result.save(dir)`` writes the result directory.

    Raises
    ------
    ProblemFileError, ModelError, AnimationFileError, StandFileError
        Bad input, naming the file (or flag) and key.
    NoHeldStartError
    """
    from .model.files import load_model

    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    d = problem.data
    _check_files(problem)
    model_path = Path(d["model"])
    model = load_model(model_path)
    a = d["animation"]
    anim_path = Path(a["file"])
    map_path = Path(a["retarget"] or a["mapping"])
    if a["retarget"]:
        model.kernels().level(2, progress=(lambda msg: say(f"  {model.name} kernels, {msg}")) if say else None)
    duration = None if a["duration"] == "all" else a["duration"]
    from .animation.errors import SpanError

    try:
        desired, retargeted = _desired_from_files(model, anim_path, map_path, d["dt"], duration, a["start"] or None,
                                                  say=say, is_retarget=bool(a["retarget"]))
    except SpanError as exc:  # the span asked of the animation: name what asked it (a key, a flag)
        raise problem.error(exc.problem_key, f"{exc.reason} ({anim_path.name})") from None
    desired = Desired._of(desired)
    if desired.N < 2 and duration is None:  # what is left of the animation holds one step: name what asked
        at_fault = "animation.start" if a["start"] else "dt"
        raise problem.error(at_fault, f"the animation gives {desired.N} step(s) of {d['dt']:g} s from "
                            f"{float(a['start'] or 0):g} s; a run needs at least 2 (an earlier start, a smaller dt "
                            f"or a longer animation) ({anim_path.name})")
    if say:
        say(f"desired trajectory: {desired.N} steps of {d['dt']} s from {anim_path.name} via {map_path.name}")
    result = _execute(model, desired, d, observers=observers, say=say, model_path=model_path, problem=problem)
    result.meta.update({"animation": str(anim_path), "mapping": str(map_path), "start_s": float(a["start"]),
                        "retarget": retargeted.summary() if retargeted is not None else None,
                        "problem": problem.resolved(), "problem_hash": problem.hash()})
    return result


def replay_cost(result, factor: int = 10) -> dict:
    """How far a discrete result's tracking cost is from the cost of the motion its
    inputs make: the cost discretization error, measured.

    The inputs are replayed on the step ``dt / factor``
    (:func:`vitraj.dynamics.replay.replay_finer`) and the same per-second cost
    (:func:`vitraj.pipeline.tracking_cost`) is evaluated on the replay against the
    desired trajectory sampled on the fine step (from the problem's files when the
    result has a problem, else the cubic spline through the desired samples).

    Parameters
    ----------
    result : Result
        A discrete result (:func:`track`, :func:`run` or :func:`load_result`).
    factor : int, default 10
        The replay's step is ``dt / factor``.

    Returns
    -------
    dict
        ``cost`` (the result's), ``replay_cost``, ``error`` (their difference, the
        estimate of the cost's discretization error), ``replay_dt`` and ``failed``.
    """
    from scipy.interpolate import CubicSpline

    from .dynamics.discrete import DiscreteSystem
    from .dynamics.replay import replay_finer
    from .dynamics.vi import MidpointVI
    from .pipeline import tracking_cost

    run_ = result.run
    if run_ is None or result.meta.get("method") != "discrete":
        raise ValueError("replay_cost needs a discrete result made in this session (result.run)")
    model, system, desired = run_.model, run_.system, run_.desired
    dt = system.dt
    check = getattr(result, "replay", None)
    if check is None or check.trajectory is None or abs(check.replay_dt - dt / factor) > 1e-15:
        check = replay_finer(system, run_.result.trajectory, factor=factor)
    out = {"cost": float(result.meta["final_cost"]), "replay_dt": dt / factor, "failed": check.failed}
    if check.failed:
        out.update(replay_cost=float("nan"), error=float("nan"))
        return out
    fine_dt = dt / factor
    problem = result.problem
    if problem is not None:
        a = problem["animation"]
        fine, _ = _desired_from_files(model, Path(a["file"]), Path(a["retarget"] or a["mapping"]), fine_dt,
                                      desired.N * dt, a["start"] or None, is_retarget=bool(a["retarget"]))
        if result.meta.get("hold"):  # the held start replaced the free configurations
            fine = Desired._of(fine)
            keep = ~np.asarray(desired.mapped)
            q = fine.q.copy()
            q[:, keep] = desired.q[0, keep]
            fine = type(fine)(t=fine.t, q=q, dq=np.where(keep, 0.0, fine.dq), weights=fine.weights,
                              mapped=fine.mapped, config_names=fine.config_names, ddq=None, channels=fine.channels)
    else:
        t = np.arange(desired.N * factor + 1) * fine_dt
        sp = CubicSpline(desired.t, desired.q, axis=0)
        fine = Desired.from_arrays(t, sp(t), desired.weights, names=desired.config_names, mapped=desired.mapped)
    fsys = DiscreteSystem(MidpointVI(model, fine_dt, tol=system.vi.tol))
    weights = Weights.from_dict(result.settings["weights"]) if hasattr(result, "settings") else Weights()
    cost = tracking_cost(fsys, fine, weights)
    tr = check.trajectory
    X = np.concatenate([tr.q, tr.p, tr.v], axis=1)
    U = np.concatenate([tr.u, tr.rho], axis=1)
    out["replay_cost"] = float(cost.value(X, U))
    out["error"] = out["cost"] - out["replay_cost"]
    return out
