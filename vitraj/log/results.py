"""The result layout (one place for it) and writing results, atomically.

This module owns what a result directory holds: the keys of ``result.npz`` and of
``result.json`` (below), how an optimization run becomes them
(:meth:`Result.from_run`), and reading them back (:func:`load_result`,
:func:`read_run`). The command line, the Python API (:mod:`vitraj.api`), the
experiments, the figures and rerun writers (:mod:`vitraj.log`) and sweeps go through it;
playback's defensive loader (:mod:`vitraj.playback.result`) checks the same keys
(``tests/test_api_results.py`` keeps the two in agreement).

A run's output directory is written into a temporary sibling directory and renamed
into place only when complete, so an interrupted run never leaves a half-written
result that looks complete. An existing output directory is replaced only then.

``result.npz`` keys (:data:`ARRAYS`): ``t``, ``dt``, ``q`` (N+1, nq), ``p`` (N+1, nd),
``v`` (N+1, nk), ``u`` (N, nu), ``rho`` (N, nk), ``X``, ``U``, ``K`` (final projection
gains, with ``U = mu + K (alpha - X)``), ``lam``, ``Xd``, ``Ud``, ``qd`` (desired
configurations), ``config_names``, ``kinematic_names``, ``state_names``,
``input_names``, the string tensions ``tension`` (N, n_strings) [N] with
``tension_names`` (:mod:`vitraj.dynamics.strings`; :func:`tension_arrays`) and the
per-iteration history as ``history_<field>``. A continuous-time result has ``q``,
``dq``, ``u``, ``rho`` on the grid and its own layout under ``x_c``, ``u_c``, ``K_c``.
``result.json`` (:data:`META`) holds the run's settings and outcome, including
``strings`` (per string its smallest and largest tension and how long it pushes) and
``problem``: the full resolved problem (:mod:`vitraj.problem`) the run can be repeated
from; ``problem.toml`` beside it is the same problem as a problem file.

Nothing of the user's is ever deleted. A result directory carries a marker,
``vitraj-result.json``, listing the files vitraj wrote there; an existing ``out_dir`` is
replaced only when it is such a result (or an empty directory) and holds nothing else.
A directory holding anything vitraj did not write, or a file in the way, is refused
with :class:`OutputError` before anything is computed (:func:`check_output_dir`), and
again at write time. The swap is one atomic ``renameat2(RENAME_EXCHANGE)`` on Linux (a
killed run leaves either the old or the new result at ``out_dir``, never neither);
elsewhere two renames. Partial directories of killed runs (``.NAME.partial-PID-*``,
marked as ours) are removed by the next run into the same place.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

MARKER = "vitraj-result.json"
#: files a vitraj result written before the marker existed may hold (accepted as ours)
_LEGACY_NAMES = re.compile(r"^(result\.npz|result\.json|recording\.rrd|fig\d+_[a-z_]+\.png)$")

__all__ = ["MARKER", "ARRAYS", "META", "OutputError", "Result", "ResultReadError", "check_output_dir", "load_result",
           "read_run", "tension_arrays", "tensions_of", "write_run"]

#: ``result.npz`` keys of an optimization result and what they hold (SI units)
ARRAYS = {
    "t": "(N+1,) sample times [s], t[k] = k dt",
    "dt": "() time step [s]",
    "q": "(N+1, nq) configurations, columns config_names",
    "qd": "(N+1, nq) desired configurations",
    "config_names": "(nq,) configuration names",
    "kinematic_names": "(nk,) kinematic configurations (the string inputs a stand plays)",
    "p": "(N+1, nd) discrete momenta of the dynamic configurations (discrete)",
    "v": "(N+1, nk) kinematic velocities (discrete)",
    "u": "(N, nu) force inputs",
    "rho": "(N, nk) string inputs rho_k = q^K_{k+1}",
    "X": "(N+1, nx) discrete states (q, p, v) (discrete)",
    "U": "(N, nU) discrete inputs (u, rho) (discrete)",
    "K": "(N, nU, nx) projection gains, U = mu + K (alpha - X) (discrete)",
    "lam": "(N, nc) the VI's constraint multipliers (discrete)",
    "Xd": "(N+1, nx) desired states (discrete)",
    "Ud": "(N, nU) desired inputs (discrete)",
    "state_names": "(nx,) names of the columns of X (discrete)",
    "input_names": "(nU,) names of the columns of U (discrete)",
    "dq": "(N+1, nq) velocities (continuous)",
    "x_c": "(N+1, 2 nq) continuous states (q, dq) on the grid (continuous)",
    "u_c": "(N+1, nu + nk) continuous inputs (u, ddq^K) on the grid (continuous)",
    "K_c": "continuous projection gains at the knots (continuous)",
    "tension": "(N or N+1, n_strings) string tensions [N], columns tension_names",
    "tension_names": "(n_strings,) string (distance constraint) names",
    "history_<field>": "per-iteration history: iteration, cost, dgz, method, step, backtracks, time, fallbacks",
}

#: ``result.json`` keys of an optimization result
META = {
    "command": "what wrote it (optimize, simulate)",
    "model": "model file", "model_hash": "SHA-256 of the model file",
    "animation": "animation file", "mapping": "mapping or retarget file",
    "dt": "time step [s]", "method": "discrete or continuous", "start_s": "animation time at t = 0 [s]",
    "weights": "every cost weight per name, per second (docs/units.md)",
    "schedule": "descent method of each iteration",
    "iterations": "number of iterations (of the kept run after a homotopy; initial.homotopy has each run's)",
    "converged": "bool", "message": "why the optimizer stopped",
    "final_cost": "tracking cost of the result (without the barrier)",
    "final_objective": "the optimizer's cost (tracking + barrier)", "barrier_cost": "their difference",
    "initial_cost": "tracking cost of the initial trajectory",
    "initial": "which start the run took (start: desired, string-held, given, held or quasi-static; "
               "vitraj.pipeline.TrackingRun), the tracking costs of the candidates compared (candidates), and "
               "after a run within a stand that did not converge the homotopy through the stand-free problem "
               "(homotopy: direct, without_stand, within_stand, kept)",
    "optimizer_time_s": "optimizer wall time [s] (after a homotopy, of its three runs)",
    "strings": "per string: min_tension_N, max_tension_N, pushing_s",
    "stand": "the stand file the inputs are kept within, or null",
    "stand_hash": "SHA-256 of that stand file, or null",
    "constraints": "what was imposed, feasible, worst_violation, barrier stages, active intervals, "
                   "full_stretch (where a string is at full stretch; null for continuous runs)",
    "discretization": "the replay on a finer step (vitraj.dynamics.replay), discrete only",
    "retarget": "retargeting summary or null", "hold": "string-held start summary or null",
    "problem": "the full resolved problem (vitraj.problem), or null for runs not made from one",
    "problem_hash": "SHA-256 of the problem and of its input files",
    "backend": "kernel backend", "version": "vitraj version",
}


class OutputError(OSError):
    """An output directory that cannot be written without losing something (or at all)."""


def _written_by_vitraj(meta_path: Path) -> bool:
    """Whether ``meta_path`` is a result.json vitraj wrote: a JSON object naming the
    vitraj command that wrote it (any other file of that name is the user's, and is
    never replaced)."""
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("command") in ("optimize", "simulate")


def _is_vitraj_result(path: Path) -> tuple[bool, str]:
    """Whether ``path`` (an existing directory) is a vitraj result holding only the files
    vitraj wrote there; else the reason, naming the first foreign entry."""
    entries = sorted(os.listdir(path))
    if not entries:
        return True, ""
    if MARKER in entries:
        try:
            info = json.loads((path / MARKER).read_text())
            ours = set(info["files"]) | {MARKER}
        except (OSError, ValueError, KeyError, TypeError):
            return False, f"its {MARKER} is unreadable"
    else:  # written before the marker existed: its result.json must be vitraj's own
        ours = {e for e in entries if _LEGACY_NAMES.match(e)}
        if "result.json" not in ours or not _written_by_vitraj(path / "result.json"):
            return False, f"it is not a vitraj result (no {MARKER}) and holds {entries[0]!r}"
    foreign = [e for e in entries if e not in ours]
    if foreign:
        return False, f"it holds {foreign[0]!r}, which vitraj did not write there"
    return True, ""


def check_output_dir(out_dir) -> Path:
    """Check that a result can be written to ``out_dir`` without losing anything.

    Returns the absolute path. Raises :class:`OutputError` (one line: the path and why)
    when ``out_dir`` is empty, is or contains the current directory, is a file, is a
    directory holding anything vitraj did not write, or its parent cannot be created or
    written."""
    if out_dir is None or str(out_dir).strip() == "":
        raise OutputError("the output directory must not be empty")
    out = Path(os.path.abspath(os.path.expanduser(str(out_dir))))
    cwd = Path.cwd().resolve()
    if out == cwd or out in cwd.parents or out.parent == out:
        raise OutputError(f"{out}: the output directory must not be the current directory or one of its parents")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise OutputError(f"{out}: exists and is not a directory; choose another output directory")
    if out.is_dir():
        ok, why = _is_vitraj_result(out)
        if not ok:
            raise OutputError(f"{out}: refusing to replace this directory: {why}; "
                              "choose another output directory or empty it")
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{parent}: cannot create the output directory's parent: {exc.strerror or exc}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{parent}: not writable; choose another output directory")
    return out


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths (Linux ``renameat2(RENAME_EXCHANGE)``);
    False when the platform cannot."""
    libc = _libc()
    fn = getattr(libc, "renameat2", None) if libc is not None else None
    if fn is None:
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (38, 22, 95):  # ENOSYS, EINVAL, EOPNOTSUPP: not supported here
        return False
    raise OSError(err, os.strerror(err), str(b))


_LIBC = []


def _libc():
    if not _LIBC:
        name = ctypes.util.find_library("c")
        try:
            _LIBC.append(ctypes.CDLL(name, use_errno=True) if name else None)
        except OSError:
            _LIBC.append(None)
    return _LIBC[0]


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, killed but not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # Linux: the state field of /proc/PID/stat, after the parenthesized name
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in ("Z", "X")


def _remove_stale_partials(out: Path) -> None:
    """Remove partial directories of dead runs into ``out`` (only ours: marked)."""
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.partial-(\d+)-")
    for entry in out.parent.iterdir():
        m = pattern.match(entry.name)
        if m and entry.is_dir() and not entry.is_symlink() and not _pid_alive(int(m.group(1))):
            # ours: still being written (.vitraj-partial), or a complete result (the old
            # one, swapped out by an exchange just before the run was killed)
            if (entry / ".vitraj-partial").is_file() or _is_vitraj_result(entry)[0]:
                shutil.rmtree(entry, ignore_errors=True)


def write_run(out_dir, arrays: dict, meta: dict, extra_files=None):
    """Write ``result.npz`` and ``result.json`` (plus ``extra_files``: name -> callable(path))
    into ``out_dir`` atomically, with the marker :data:`MARKER` (module docstring).

    Returns the output path. Raises :class:`OutputError` when ``out_dir`` holds
    anything vitraj did not write (nothing is then touched) and ``ValueError`` when
    ``meta`` holds a non-finite number (JSON has none)."""
    out = check_output_dir(out_dir)
    meta_text = json.dumps(_finite_or_none(meta), indent=2, default=_json_default, allow_nan=False)
    _remove_stale_partials(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        (tmp / ".vitraj-partial").touch()
        np.savez(tmp / "result.npz", **arrays)
        (tmp / "result.json").write_text(meta_text)
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)
        os.unlink(tmp / ".vitraj-partial")
        files = sorted(os.listdir(tmp))
        (tmp / MARKER).write_text(json.dumps({"format": "vitraj-result", "version": 1, "files": files}, indent=1))
        check_output_dir(out)  # again: something may have appeared there meanwhile
        if out.exists():
            if _exchange(tmp, out):
                shutil.rmtree(tmp, ignore_errors=True)  # now the old result
            else:
                old = out.with_name(f".{out.name}.old-{os.getpid()}")
                os.replace(out, old)
                os.replace(tmp, out)
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _finite_or_none(o):
    """Non-finite floats become None (JSON has no NaN or infinity)."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite_or_none(o.tolist())
    if isinstance(o, np.floating):
        return _finite_or_none(float(o))
    return o


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


# -------------------------------------------------------------------- the layout
def tension_arrays(tensions: dict) -> dict:
    """``result.npz``'s string tensions from ``{name: (N,) tensions}``
    (:func:`vitraj.dynamics.strings.string_tensions`): ``tension`` (N, n_strings) [N]
    and ``tension_names``; empty for a model without strings."""
    if not tensions:
        return {}
    return {"tension": np.column_stack([np.asarray(v, float) for v in tensions.values()]),
            "tension_names": np.array(list(tensions))}


def tensions_of(arrays) -> dict:
    """``{name: tensions}`` of a result's arrays (the inverse of :func:`tension_arrays`)."""
    if "tension" not in arrays:
        return {}
    T = np.asarray(arrays["tension"], float)
    return {str(n): T[:, j] for j, n in enumerate(np.asarray(arrays["tension_names"]).tolist())}


class ResultReadError(ValueError):
    """A result file that cannot be read (damaged, truncated, not what vitraj writes);
    the message names the file and the reason."""


def read_run(run_dir) -> tuple[dict, dict]:
    """``(arrays, meta)`` of a result directory: every ``result.npz`` array (loaded,
    never pickled) and ``result.json`` (empty when missing). A missing ``result.npz`` is
    FileNotFoundError; a damaged one, or a ``result.json`` that is not a JSON object,
    :class:`ResultReadError`."""
    import zipfile

    d = Path(run_dir)
    npz = d / "result.npz"
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError) as exc:
        raise ResultReadError(f"{npz}: cannot read the result's arrays ({type(exc).__name__}: {exc}); "
                              "the file is damaged or not one vitraj wrote") from None
    meta_path = d / "result.json"
    if not meta_path.is_file():
        return arrays, {}
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (ValueError, OSError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ResultReadError(f"{meta_path}: cannot read it ({exc})") from None
    if not isinstance(meta, dict):
        raise ResultReadError(f"{meta_path}: expected a JSON object, got a {type(meta).__name__}")
    for key, kinds, what in _META_TYPES:  # the fields Result reads: an edited one is named, not misread
        if key in meta and meta[key] is not None and (not isinstance(meta[key], kinds)
                                                      or (bool not in kinds and isinstance(meta[key], bool))):
            raise ResultReadError(f"{meta_path}: {key}: expected {what}, got {meta[key]!r}")
    return arrays, meta


#: result.json fields :class:`Result` reads, with their JSON types (null allowed: a
#: non-finite number is written as null)
_META_TYPES = (("converged", (bool,), "true or false"), ("iterations", (int,), "a whole number"),
               ("final_cost", (int, float), "a number"), ("initial_cost", (int, float), "a number"),
               ("dt", (int, float), "a number"), ("model", (str,), "the model file's path"))


def constraints_meta(run, min_tension, stand) -> dict:
    """``result.json``'s ``constraints``: what was imposed, whether it holds, the barrier
    stages and where the constraints shape the motion (what the animation asks for that
    the marionette cannot do), and where a string is at full stretch."""
    from ..dynamics.discrete import DiscreteSystem
    from ..optimize.constraints import full_stretch_intervals

    problem = getattr(run, "problem", None)
    barrier = None if problem is None else getattr(problem, "barrier", None)
    meta = {"min_tension_N": min_tension, "stand": None if stand is None else stand.name,
            "joint_limits": {k: list(v) for k, v in run.model.config_limits.items()},
            "rows": [] if barrier is None else [n for c in barrier.constraints for n in c.names],
            "feasible": True, "worst_violation": {}, "stages": [], "active": []}
    eta = run.result.trajectory
    system = getattr(run, "system", None)
    # the singular configuration (docs/constraints.md §5); null where not computed
    meta["full_stretch"] = full_stretch_intervals(system, eta) if isinstance(system, DiscreteSystem) else None
    if barrier is None:
        return meta
    worst = barrier.worst(eta)
    meta["feasible"] = bool(barrier.min_scaled(eta) > 0)
    meta["worst_violation"] = dict(sorted(((k, v) for k, v in worst.items() if v > 0), key=lambda kv: -kv[1]))
    meta["stages"] = [st.as_dict() for st in getattr(run.result, "stages", [])]
    meta["active"] = barrier.report(eta)
    sampled = getattr(run.result, "worst_sampled", None)  # continuous: between the quadrature nodes
    if sampled is not None:
        meta["worst_violation_between_nodes"] = {k: v for k, v in sampled.items() if v > 0}
    return meta


class Result:
    """An optimization result: its ``result.npz`` arrays and ``result.json`` metadata
    (module docstring), made from a run (:meth:`from_run`) or read from a directory
    (:func:`load_result`). An array is also an attribute: ``result.q`` is
    ``result.arrays["q"]``. Each parameter is kept as the attribute of the same name.

    Parameters
    ----------
    arrays : dict of ndarray
        The ``result.npz`` arrays by key (:data:`ARRAYS`: shapes and units).
    meta : dict
        The ``result.json`` metadata (:data:`META`).
    run : vitraj.pipeline.TrackingRun, optional
        The run's objects (model, system, cost, optimizer result) when made from one.
    model : Model, optional
        The run's model; default ``run.model`` (None without a run).
    path : Path, optional
        The directory it was read from or last saved to.
    """

    def __init__(self, arrays: dict, meta: dict, run=None, model=None, path=None):
        self.arrays, self.meta, self.run, self.path = arrays, meta, run, path
        self.model = model if model is not None else (run.model if run is not None else None)

    # ---------------------------------------------------------------- building
    @classmethod
    def from_run(cls, run, *, method="discrete", stand=None, stand_path=None, min_tension=None,
                 model_path=None, replay=True, extra_meta=None) -> Result:
        """The arrays and metadata of a :class:`~vitraj.pipeline.TrackingRun`.

        Parameters
        ----------
        run : TrackingRun
        method : {"discrete", "continuous"}
        stand, stand_path : the stand (``vitraj.playback.stand.Stand``) the inputs were
            kept within and its file, or None
        min_tension : float or None
            The tension floor imposed [N].
        model_path : path, optional
            The model file (for ``model`` and ``model_hash``).
        replay : bool
            Replay a discrete result on a ten times finer step
            (:func:`vitraj.dynamics.replay.replay_finer`; ``discretization``).
        extra_meta : dict, optional
            Added to ``result.json``.
        """
        from .. import __version__
        from ..dynamics.strings import continuous_string_tensions, tension_summary, trajectory_tensions

        m, res, desired = run.model, run.result, run.desired
        dt = float(desired.t[1] - desired.t[0])
        hist = {f"history_{k}": val for k, val in res.history_arrays().items()}
        common = {"t": desired.t, "dt": dt, "qd": desired.q, "config_names": np.array(m.config_names),
                  "kinematic_names": np.array(m.kinematic_names), **hist}
        if method == "discrete":
            sysd = run.system
            X, U = res.trajectory.X, res.trajectory.U
            q, p, v = sysd.split_state(X)
            u, rho = sysd.split_input(U)
            arrays = {"q": q, "p": p, "v": v, "u": u, "rho": rho, "X": X, "U": U, "K": res.gains,
                      "lam": res.trajectory.lam, "Xd": run.cost.Xd, "Ud": run.cost.Ud,
                      "state_names": np.array(sysd.state_names()), "input_names": np.array(sysd.input_names()),
                      **common}
            tensions = trajectory_tensions(sysd, res.trajectory)
        else:
            # continuous trajectory sampled on the grid; its own layout x = (q, dq),
            # u_c = (u, ddq^K) is kept under *_c keys (the discrete keys X, U, K follow the
            # discrete layout that playback's closed loop expects)
            x, uc = res.trajectory.sample(desired.t)
            q = x[:, :m.nq]
            arrays = {"q": q, "dq": x[:, m.nq:], "u": uc[:-1, :m.nu], "rho": q[1:, m.kinematic_indices],
                      "x_c": x, "u_c": uc, "K_c": res.gains.K, **common}
            tensions = continuous_string_tensions(m, q, run.system.dyn.lam(x, uc))
        arrays.update(tension_arrays(tensions))
        strings = tension_summary(tensions, dt, skip_first=False) if len(desired.t) > 1 else {}
        # the tracking cost alone: with constraints the optimizer's own includes the barrier
        final_cost = run.problem.tracking_cost(res.trajectory) if getattr(run, "problem", None) else res.cost
        check = None
        if method == "discrete" and replay:
            from ..dynamics.replay import replay_finer

            check = replay_finer(run.system, res.trajectory)
        import hashlib

        model_hash = None if model_path is None else hashlib.sha256(Path(model_path).read_bytes()).hexdigest()
        kept_within = stand is not None and stand_path is not None
        stand_hash = None
        if kept_within:
            try:  # only for playback's provenance note: an unreadable file must not lose the result
                stand_hash = hashlib.sha256(Path(stand_path).read_bytes()).hexdigest()
            except OSError:
                pass
        meta = {"command": "optimize", "model": None if model_path is None else str(model_path),
                "model_hash": model_hash, "animation": None, "mapping": None, "dt": dt, "method": method,
                "weights": run.weights, "schedule": [h.method for h in res.history],
                "iterations": res.iterations, "converged": res.converged, "message": res.message,
                "final_cost": final_cost, "final_objective": res.cost, "barrier_cost": res.cost - final_cost,
                "initial_cost": float(run.cost.value(run.eta0.X, run.eta0.U) if method == "discrete"
                                      else run.system.tracking_cost(run.eta0)),
                "initial": getattr(run, "start", None) or None,
                "optimizer_time_s": res.total_time, "strings": strings,
                "stand": str(stand_path) if kept_within else None, "stand_hash": stand_hash,
                "constraints": constraints_meta(run, min_tension, stand),
                "discretization": None if check is None else check.as_dict(),
                "backend": m.kernels().backend, "version": __version__, "start_s": 0.0,
                "retarget": None, "hold": None, "problem": None, "problem_hash": None}
        if method == "continuous" and getattr(res, "accuracy", None) is not None:
            meta["accuracy"] = res.accuracy  # integration tolerances and the estimated error of the cost
        meta.update(extra_meta or {})
        out = cls(arrays, meta, run=run)
        out.replay = check
        return out

    # ---------------------------------------------------------------- access
    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(f"{type(self).__name__} has no attribute or array {name!r}")

    @property
    def converged(self) -> bool:
        return bool(self.meta.get("converged"))

    @property
    def cost(self) -> float:
        """The tracking cost of the result (``final_cost``; per-second weights)."""
        return self.meta.get("final_cost")

    @property
    def tensions(self) -> dict:
        """``{string: tensions [N]}``: (N,) of a discrete result (the step-averaged
        tension of each step), (N+1,) of a continuous one (at its sample times)."""
        return tensions_of(self.arrays)

    @property
    def problem(self):
        """The :class:`vitraj.problem.Problem` the run was made from (re-run it with
        :func:`vitraj.api.run`), or None."""
        if not self.meta.get("problem"):
            return None
        from ..problem import Problem

        return Problem.from_dict(self.meta["problem"], source=f"{self.path or '<result>'} (problem)")

    def __repr__(self):
        where = f" at {self.path}" if self.path else ""
        return (f"Result({self.meta.get('method')}, {len(self.arrays.get('t', []))} samples, "
                f"cost {self.meta.get('final_cost')}, converged={self.meta.get('converged')}{where})")

    # ---------------------------------------------------------------- writing
    def save(self, out_dir, *, figures=True, recording=True, history=None, model=None) -> Path:
        """Write the result directory atomically (:func:`write_run`): ``result.npz``,
        ``result.json``, ``problem.toml`` (when made from a problem), the figures
        (:mod:`vitraj.log.figures`) and ``recording.rrd`` (:mod:`vitraj.log.rerun_log`).

        Parameters
        ----------
        out_dir : str or Path
            The result directory; an existing one is replaced only when it is a vitraj
            result (module docstring).
        figures : bool
            Write the figures.
        recording : bool
            Write ``recording.rrd``.
        history : IterationLog, Mapping or list, optional
            An iteration log for the recording (default: the arrays' history).
        model : Model, optional
            The model the figures and the recording draw; default :attr:`model`, else
            the model file ``meta["model"]`` names.

        Returns
        -------
        Path
            The directory.

        Raises
        ------
        OutputError
            ``out_dir`` holds something vitraj did not write (nothing is touched).
        TypeError
            ``out_dir`` is not a path.
        """
        if not isinstance(out_dir, (str, os.PathLike)):
            raise TypeError(f"out_dir must be a path (str or os.PathLike), got {type(out_dir).__name__} {out_dir!r}")
        mdl = model if model is not None else self.model
        if mdl is None and (figures or recording):
            from .geometry import run_model

            mdl = self.model = run_model(self.meta)
        extra = {}
        if self.meta.get("problem"):
            problem = self.problem
            extra["problem.toml"] = lambda p: p.write_text(problem.to_toml())
        if figures:
            from .figures import figure_writers

            extra.update(figure_writers(self.arrays, mdl, self.meta))
        if recording:
            from .rerun_log import write_recording

            arrays, meta = self.arrays, self.meta
            extra["recording.rrd"] = lambda p: write_recording(p, arrays, mdl, history=history, meta=meta)
        self.path = write_run(out_dir, self.arrays, self.meta, extra_files=extra)
        return self.path


def load_result(path) -> Result:
    """Read a result directory (``result.npz`` and ``result.json``) into a
    :class:`Result`.

    Parameters
    ----------
    path : str or Path
        The directory, or a file in it (e.g. its ``result.json``).

    Returns
    -------
    Result
        Without ``run``; ``path`` is the directory.

    Raises
    ------
    FileNotFoundError
        The directory has no ``result.npz``.
    ResultReadError
        ``result.npz`` or ``result.json`` is damaged (naming the file).
    """
    d = Path(path)
    if d.is_file():
        d = d.parent
    arrays, meta = read_run(d)
    return Result(arrays, meta, path=d)
