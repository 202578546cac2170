"""Problem files: everything that defines one optimization run, in one TOML file.

A problem names the model, the animation and how it maps onto the model (a mapping
file or a retarget file), the time step and span, the cost weights (per second:
docs/units.md), the constraints (string tension floor, stand, joint limits), the
initial trajectory, the descent schedule, the tolerances and the barrier options. The
schema, key by key, is in docs/problem-files.md; :data:`DEFAULTS` holds every default.

:func:`load_problem` reads a ``*.problem.toml`` file (or the ``problem`` a result
directory's ``result.json`` holds) into a :class:`Problem`: every value checked, every
default filled in, every path made absolute (relative paths are relative to the file's
folder), so that :meth:`Problem.resolved` is the full problem a result records and can
be re-run from. :meth:`Problem.with_overrides` applies changes (command-line flags,
the axes of a sweep) and checks the result again; an error names where the offending
value came from (``FILE: key: reason``, or the flag). Errors are
:class:`ProblemFileError` (a ``ValueError``), one line each.

The problem only describes a run; :func:`vitraj.api.run` carries it out.
"""

from __future__ import annotations

import copy
import hashlib
import inspect
import json
import math
import re
from pathlib import Path

from .animation._toml import Checker, describe
from .tomlfile import TomlFileError, format_string, read_toml
from .tomlfile import format_key as _toml_key

__all__ = ["ProblemFileError", "Problem", "load_problem", "default_problem_path", "DEFAULTS", "METHODS",
           "PATH_KEYS", "problem_keys", "to_toml"]

#: time bases of the optimizer
METHODS = ("discrete", "continuous")
#: values of ``initial.pose``
INITIAL_POSES = ("auto", "desired", "hold")
#: descent methods of a schedule (vitraj.optimize.pronto.METHOD_ORDER)
DESCENT_METHODS = ("steepest", "quasi-newton", "newton")
#: keys whose values are file paths (made absolute against the file that gives them)
PATH_KEYS = ("model", "animation.file", "animation.mapping", "animation.retarget", "constraints.stand")
#: words that are not paths where a path key takes them
_PATH_WORDS = {"constraints.stand": ("model", "none", "auto")}


def _solver_defaults():
    """The barrier continuation's and the PRONTO loop's defaults, read from their
    signatures so that a problem records the values the optimizer really uses."""
    from .optimize.barrier import solve_with_barrier
    from .optimize.pronto import optimize

    def defaults(fn, names):
        sig = inspect.signature(fn).parameters
        return {n: sig[n].default for n in names if n in sig}

    barrier = defaults(solve_with_barrier, ("epsilon", "shrink", "delta0", "delta_shrink", "max_infeasible_stages",
                                            "stage_tol", "feasibility_epsilon"))
    barrier["epsilon"] = [float(e) for e in (barrier["epsilon"] if not isinstance(barrier["epsilon"], (int, float))
                                             else (barrier["epsilon"], barrier["epsilon"]))]
    return barrier, defaults(optimize, ("atol", "rtol"))


_BARRIER_DEFAULTS, _LOOP_DEFAULTS = _solver_defaults()

#: Every key of a problem with its default. ``"auto"`` values are resolved from the
#: method (docs/problem-files.md); a missing ``model`` or ``animation.file`` is an error.
DEFAULTS = {
    "version": 1,
    "name": "",
    "description": "",
    "model": None,
    "method": "discrete",
    "dt": 0.01,
    "animation": {"file": None, "mapping": None, "retarget": None, "start": 0.0, "duration": "all"},
    "weights": {"tracking_rate": 100.0, "configurations": {}, "dynamic_rate": 0.1, "kinematic_velocity": 1.0,
                "input": 0.1, "kinematic_acceleration": 0.1, "terminal": 0.01},
    "constraints": {"min_tension": "auto", "stand": "auto", "joint_limits": True},
    "initial": {"pose": "auto", "hold": 0.1, "follow": False},
    "optimizer": {"schedule": "auto", "max_iter": 100, "atol": float(_LOOP_DEFAULTS.get("atol", 1e-9)),
                  "rtol": float(_LOOP_DEFAULTS.get("rtol", 1e-8)), "integrator_tol": 1e-11, "stand_homotopy": True},
    "barrier": dict(_BARRIER_DEFAULTS),
    "continuous": {"rtol": 1e-7, "baumgarte": [5.0, 5.0]},
}

#: weights that take a number or a table (configuration name -> number)
_NAMED_WEIGHTS = ("dynamic_rate", "kinematic_velocity", "input", "kinematic_acceleration")


def problem_keys() -> list:
    """Every dotted key of the schema (``dt``, ``weights.input``, ...): the keys a sweep
    axis may vary. ``weights.configurations.<name>`` keys are accepted too."""
    out = []
    for k, v in DEFAULTS.items():
        if isinstance(v, dict):
            out.extend(f"{k}.{kk}" for kk in v)
        else:
            out.append(k)
    return out


def default_problem_path() -> Path:
    """The shipped default problem, ``models/waving_arm.problem.toml`` (the seed paper's
    waving arm: what ``vitraj optimize`` runs without arguments)."""
    from .pipeline import models_dir

    return models_dir() / "waving_arm.problem.toml"


class ProblemFileError(ValueError):
    """A problem (file, command-line value or sweep value) that cannot be run.

    The message is one line: where the value came from (the file, or a flag), the
    dotted key when known, and the reason, e.g.
    ``arm.problem.toml: weights.input: must be >= 0, got -1``. Each parameter is kept
    as the attribute of the same name.

    Parameters
    ----------
    source : str or Path or None
        The file, or the flag, the value came from (kept as a str).
    reason : str
        What is wrong with it.
    key : str, optional
        The dotted key, e.g. ``"weights.input"``.
    line : int, optional
        The line of the file (a TOML syntax error).
    """

    def __init__(self, source, reason: str, *, key: str | None = None, line: int | None = None):
        self.source = None if source is None else str(source)
        self.key, self.reason, self.line = key, reason, line
        parts = []
        if self.source:
            parts.append(self.source if line is None else f"{self.source}:{line}")
        if key:
            parts.append(key)
        super().__init__(": ".join(parts + [reason]))


class _Origins:
    """Where each value of a merged problem came from: ``(source, label)`` per dotted
    key prefix, so that an error names the file or the flag that gave the value."""

    def __init__(self, source):
        self.source = source
        self.labels = {}  # dotted key -> (source, label)

    def locate(self, key: str | None):
        """``(source, label)`` of the value at the dotted ``key`` (e.g.
        ``optimizer.schedule[0][0]``): the source and label of its longest prefix that
        has one (list indices and dotted parts stripped from the end, one at a time),
        followed by the rest of the key; else the problem's own source and ``key``."""
        k = key or ""
        while True:
            if k in self.labels:
                src, label = self.labels[k]
                return src, label + (key[len(k):] if key and len(key) > len(k) else "")
            shorter = re.sub(r"\[\d+\]$", "", k)
            if shorter == k:
                if "." not in k:
                    break
                shorter = k.rsplit(".", 1)[0]
            k = shorter
        return self.source, key


class _ProblemChecker(Checker):
    """:class:`~vitraj.animation._toml.Checker` whose errors are ProblemFileError,
    located through :class:`_Origins`."""

    def __init__(self, origins: _Origins):
        super().__init__(origins.source)
        self.origins = origins

    def error(self, key, reason):
        source, where = self.origins.locate(key)
        return ProblemFileError(source, reason, key=where)

    def positive(self, table, name, key, default):
        v = self.number(table, name, key, default)
        if not v > 0:
            raise self.error(f"{key}.{name}" if key else name, f"must be > 0, got {describe(table.get(name))}")
        return v

    def fraction(self, table, name, key, default):
        v = self.number(table, name, key, default)
        if not 0 < v < 1:
            raise self.error(f"{key}.{name}", f"must lie in (0, 1), got {describe(table.get(name))}")
        return v

    def path(self, table, name, key, base: Path, required=False):
        where = f"{key}.{name}" if key else name
        if name not in table or table[name] is None:
            if required:
                raise self.error(where, "missing required value (a file)")
            return None
        value = self.string(table, name, key)
        if not value.strip():
            raise self.error(where, "must name a file, got an empty string")
        if value in _PATH_WORDS.get(where, ()):
            return value
        p = Path(value).expanduser()
        return str(p if p.is_absolute() else base / p)

    def weight_or_table(self, table, name, key):
        where = f"{key}.{name}"
        value = table[name]
        if isinstance(value, dict):
            return {str(k): self.as_number(v, f"{where}.{k}", nonneg=True) for k, v in value.items()}
        return self.as_number(value, where, nonneg=True)


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "configurations":
            out[k] = _merge(out[k], v)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):  # configurations: per name
            out[k] = {**out[k], **copy.deepcopy(v)}
        else:
            out[k] = copy.deepcopy(v)
    return out


def _nest(flat: dict) -> dict:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}``."""
    out = {}
    for key, value in flat.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = value
    return out


def _validate(data: dict, origins: _Origins, base: Path) -> dict:
    """The resolved problem of raw ``data`` (module docstring), or ProblemFileError."""
    c = _ProblemChecker(origins)
    c.table(data, "")
    c.known_keys(data, DEFAULTS, "")
    if "version" in data and (isinstance(data["version"], bool) or data["version"] != 1):
        raise c.error("version", f"unsupported version {describe(data['version'])} (expected 1)")
    out = {"version": 1, "name": c.string(data, "name", "", default=""),
           "description": c.string(data, "description", "", default="")}
    out["model"] = c.path(data, "model", "", base, required=True)
    method = out["method"] = c.string(data, "method", "", default="discrete", choices=METHODS)
    out["dt"] = c.positive(data, "dt", "", DEFAULTS["dt"])

    tables = {}
    for name in ("animation", "weights", "constraints", "initial", "optimizer", "barrier", "continuous"):
        t = c.table(data.get(name, {}), name)
        c.known_keys(t, DEFAULTS[name], name)
        tables[name] = t

    a = tables["animation"]
    anim = out["animation"] = {"file": c.path(a, "file", "animation", base, required=True)}
    anim["mapping"] = c.path(a, "mapping", "animation", base)
    anim["retarget"] = c.path(a, "retarget", "animation", base)
    if anim["mapping"] and anim["retarget"]:
        raise c.error("animation.retarget", "a retarget file replaces the mapping: give one of them")
    if not (anim["mapping"] or anim["retarget"]):
        raise c.error("animation.mapping", "missing: give a mapping file or a retarget file (animation.retarget)")
    if anim["retarget"] and Path(anim["file"]).suffix.lower() != ".bvh":
        raise c.error("animation.retarget", "retargeting needs a BVH clip (animation.file = \"CLIP.bvh\")")
    anim["start"] = c.number(a, "start", "animation", 0.0, nonneg=True)
    if a.get("duration", "all") == "all":
        anim["duration"] = "all"
    else:
        anim["duration"] = c.positive(a, "duration", "animation", None)

    w = tables["weights"]
    dw = DEFAULTS["weights"]
    weights = out["weights"] = {"tracking_rate": c.number(w, "tracking_rate", "weights", dw["tracking_rate"],
                                                          nonneg=True)}
    conf = c.table(w.get("configurations", {}), "weights.configurations")
    weights["configurations"] = {str(k): c.as_number(v, f"weights.configurations.{k}", nonneg=True)
                                 for k, v in conf.items()}
    for name in _NAMED_WEIGHTS:
        weights[name] = c.weight_or_table(w, name, "weights") if name in w else dw[name]
    weights["terminal"] = c.number(w, "terminal", "weights", dw["terminal"], nonneg=True)

    k = tables["constraints"]
    cons = out["constraints"] = {}
    mt = k.get("min_tension", "auto")
    if isinstance(mt, str) and mt in ("auto", "none"):
        cons["min_tension"] = "none" if mt == "none" else _default_min_tension()
    else:
        cons["min_tension"] = c.number(k, "min_tension", "constraints", None, nonneg=True)
    stand = k.get("stand", "auto")
    if stand == "auto":
        cons["stand"] = "model"
    else:
        cons["stand"] = c.path(k, "stand", "constraints", base)
    cons["joint_limits"] = c.boolean(k, "joint_limits", "constraints", default=True)

    i = tables["initial"]
    init = out["initial"] = {"pose": c.string(i, "pose", "initial", default="auto", choices=INITIAL_POSES),
                             "hold": c.number(i, "hold", "initial", DEFAULTS["initial"]["hold"], nonneg=True),
                             "follow": c.boolean(i, "follow", "initial", default=False)}
    if init["follow"] and init["pose"] != "hold":
        raise c.error("initial.follow", "string origins follow their hooks from a string-held start: "
                                        "set pose = \"hold\"")
    if init["pose"] == "hold" and method != "discrete":
        raise c.error("initial.pose", "a string-held start (\"hold\") works with method = \"discrete\"")

    o = tables["optimizer"]
    opt = out["optimizer"] = {"schedule": _schedule(c, o.get("schedule", "auto"), method,
                                                    has_constraints=_has_constraints(cons))}
    if "max_iter" in o:
        opt["max_iter"] = c.integer(o["max_iter"], "optimizer.max_iter", nonneg=True)
    else:
        opt["max_iter"] = DEFAULTS["optimizer"]["max_iter"]
    for name in ("atol", "rtol"):
        opt[name] = c.number(o, name, "optimizer", DEFAULTS["optimizer"][name], nonneg=True)
    opt["integrator_tol"] = c.positive(o, "integrator_tol", "optimizer", DEFAULTS["optimizer"]["integrator_tol"])
    opt["stand_homotopy"] = c.boolean(o, "stand_homotopy", "optimizer", default=True)

    b = tables["barrier"]
    db = DEFAULTS["barrier"]
    bar = out["barrier"] = {}
    eps = b.get("epsilon", db["epsilon"])
    if isinstance(eps, list):
        eps = c.vector(eps, "barrier.epsilon", 2)
    else:
        eps = [c.as_number(eps, "barrier.epsilon")] * 2
    if not (eps[0] >= eps[1] > 0):
        raise c.error("barrier.epsilon", f"expected [initial, final] with initial >= final > 0, got "
                      f"{describe(b.get('epsilon'))}")
    bar["epsilon"] = eps
    bar["shrink"] = c.fraction(b, "shrink", "barrier", db["shrink"])
    bar["delta0"] = c.fraction(b, "delta0", "barrier", db["delta0"])  # beta_delta needs delta < 1
    bar["delta_shrink"] = c.fraction(b, "delta_shrink", "barrier", db["delta_shrink"])
    bar["max_infeasible_stages"] = c.integer(b.get("max_infeasible_stages", db["max_infeasible_stages"]),
                                             "barrier.max_infeasible_stages", nonneg=True)
    bar["stage_tol"] = c.positive(b, "stage_tol", "barrier", db["stage_tol"])
    bar["feasibility_epsilon"] = c.number(b, "feasibility_epsilon", "barrier", db["feasibility_epsilon"])
    if not bar["feasibility_epsilon"] >= eps[0]:
        raise c.error("barrier.feasibility_epsilon", f"must be at least the initial epsilon {eps[0]:g}")

    cc = tables["continuous"]
    out["continuous"] = {"rtol": c.positive(cc, "rtol", "continuous", DEFAULTS["continuous"]["rtol"]),
                         "baumgarte": c.vector(cc.get("baumgarte", DEFAULTS["continuous"]["baumgarte"]),
                                               "continuous.baumgarte", 2)}
    if min(out["continuous"]["baumgarte"]) < 0:
        raise c.error("continuous.baumgarte", "the two gains must be >= 0")
    return out


def _default_min_tension():
    from .optimize.constraints import DEFAULT_MIN_TENSION

    return float(DEFAULT_MIN_TENSION)


def _has_constraints(cons) -> bool:
    return cons["min_tension"] != "none" or cons["stand"] != "none" or cons["joint_limits"]


def _schedule(c, value, method, has_constraints):
    """A schedule as a list of ``[method, count]`` with the last entry ``[method]``
    (run to the end). ``"auto"``: the seed paper's steepest descent for 4 iterations,
    then Newton (discrete, unconstrained); Newton throughout with constraints (steepest
    descent makes tiny steps against a barrier); continuous: quasi-Newton for 2, then
    Newton."""
    if value == "auto":
        if method == "continuous":
            return [["quasi-newton", 2], ["newton"]]
        return [["newton"]] if has_constraints else [["steepest", 4], ["newton"]]
    if isinstance(value, str):
        if value not in DESCENT_METHODS:
            raise c.error("optimizer.schedule", f"{describe(value)} is not one of: auto, " + ", ".join(DESCENT_METHODS))
        return [[value]]
    if not isinstance(value, list) or not value:
        raise c.error("optimizer.schedule", f"expected \"auto\", a method or a list of [method, count], got "
                      f"{describe(value)}")
    out = []
    for j, item in enumerate(value):
        where = f"optimizer.schedule[{j}]"
        last = j == len(value) - 1
        if isinstance(item, str):
            item = [item]
        if not isinstance(item, list) or not 1 <= len(item) <= 2:
            raise c.error(where, f"expected [method, count] (the last may be [method]), got {describe(item)}")
        if item[0] not in DESCENT_METHODS:
            raise c.error(f"{where}[0]", f"{describe(item[0])} is not one of: " + ", ".join(DESCENT_METHODS))
        if len(item) == 1:
            if not last:
                raise c.error(where, "only the last entry may leave out its iteration count")
            out.append([item[0]])
        else:
            n = c.integer(item[1], f"{where}[1]", nonneg=True)
            out.append([item[0], n])
    return out


class Problem:
    """A checked, fully resolved problem (module docstring).

    Use :func:`load_problem` or :meth:`from_dict`, which check and resolve the problem;
    the constructor takes one already resolved. :meth:`resolved` gives the plain dict
    (JSON and TOML ready), :meth:`with_overrides` a changed copy.

    Parameters
    ----------
    data : dict
        The resolved problem, kept as ``data`` (do not modify; see :meth:`resolved`).
    source : str or Path, optional
        The file it was read from, kept as ``source`` (a str).
    raw : dict, optional
        The tables as given, before defaults were filled in (default: a copy of
        ``data``); :meth:`with_overrides` changes these and resolves them again.
    origins : optional
        Where each value came from, for error messages (internal; default: all from
        ``source``).
    base : str or Path, optional
        Folder that relative paths of ``raw`` are relative to (default: the current
        directory).
    """

    def __init__(self, data: dict, source=None, raw=None, origins=None, base=None):
        self.data = data
        self.source = None if source is None else str(source)
        self._raw = raw if raw is not None else copy.deepcopy(data)
        self._origins = origins or _Origins(self.source)
        self._base = Path(base).absolute() if base is not None else Path.cwd()

    # ---------------------------------------------------------------- building
    @classmethod
    def from_dict(cls, data: dict, source=None, base=None) -> Problem:
        """Check and resolve a problem given as a dict (the TOML file's tables).

        Parameters
        ----------
        data : dict
            The tables of a problem file (docs/problem-files.md).
        source : str, optional
            Where they come from, named in error messages.
        base : str or Path, optional
            Folder that relative paths are relative to (default: the current
            directory).

        Returns
        -------
        Problem

        Raises
        ------
        ProblemFileError
            An unknown key or a bad value (with the dotted key).
        """
        base = Path(base).absolute() if base is not None else Path.cwd()  # resolved paths are absolute
        origins = _Origins(source)
        return cls(_validate(data, origins, base), source, copy.deepcopy(data), origins, base)

    def with_overrides(self, values: dict, source=None, labels=None, base=None) -> Problem:
        """A copy with ``values`` (dotted key -> value, e.g. ``{"dt": 0.02,
        "animation.duration": 1.0}``) replacing this problem's, checked again.

        Parameters
        ----------
        values : dict
            Dotted keys of the schema (:func:`problem_keys`). Setting
            ``animation.mapping`` drops a retarget file and the other way round.
        source : str, optional
            Where the values come from, for error messages (default: the problem's
            own source).
        labels : dict, optional
            Dotted key -> the name of the value at ``source`` (e.g. ``"--dt"`` or
            ``"axis[0].values[2]"``): errors in that value name it.
        base : path, optional
            Folder that relative paths among ``values`` are relative to (default:
            the current directory).
        """
        raw = copy.deepcopy(self._raw)
        keys = set(values)
        anim = raw.setdefault("animation", {}) if isinstance(raw.get("animation", {}), dict) else raw["animation"]
        if "animation.mapping" in keys and "animation.retarget" not in keys and isinstance(anim, dict):
            anim.pop("retarget", None)
        if "animation.retarget" in keys and "animation.mapping" not in keys and isinstance(anim, dict):
            anim.pop("mapping", None)
        over = {}
        for k, v in values.items():
            if k in PATH_KEYS and isinstance(v, (str, Path)) and str(v) not in _PATH_WORDS.get(k, ()):
                p = Path(v).expanduser()
                v = str(p if p.is_absolute() else (Path(base).absolute() if base is not None else Path.cwd()) / p)
            over[k] = v
        raw = _merge(raw, _nest(over))
        origins = _Origins(self._origins.source)
        origins.labels = dict(self._origins.labels)
        for k in values:
            origins.labels[k] = (source if source is not None else self.source,
                                 (labels or {}).get(k, k))
        return Problem(_validate(raw, origins, self._base), self.source, raw, origins, self._base)

    # ---------------------------------------------------------------- access
    def __getitem__(self, key: str):
        """A resolved value by dotted key, e.g. ``problem["weights.input"]``."""
        d = self.data
        for part in key.split("."):
            d = d[part]
        return d

    def resolved(self) -> dict:
        """The full resolved problem as a plain dict (a deep copy)."""
        return copy.deepcopy(self.data)

    def canonical_json(self) -> str:
        return json.dumps(self.data, sort_keys=True, separators=(",", ":"), allow_nan=False)

    def hash(self) -> str:
        """SHA-256 of the resolved problem and of the content of every file it names
        (model, animation, mapping or retarget, stand; see :meth:`input_files`): two
        problems with the same hash define the same run."""
        h = hashlib.sha256(self.canonical_json().encode())
        for role, path in sorted(self.input_files().items()):
            h.update(f"\0{role}\0".encode())
            try:
                h.update(hashlib.sha256(Path(path).read_bytes()).digest())
            except OSError:
                h.update(b"<unreadable>")
        return h.hexdigest()

    def input_files(self) -> dict:
        """Role -> path of every file the problem reads (the stand the model names,
        when ``constraints.stand = "model"``, included when the model names one)."""
        a = self.data["animation"]
        out = {"model": self.data["model"], "animation": a["file"]}
        if a["mapping"]:
            out["mapping"] = a["mapping"]
        if a["retarget"]:
            out["retarget"] = a["retarget"]
        stand = self.data["constraints"]["stand"]
        if stand not in ("none", "model"):
            out["stand"] = stand
        elif stand == "model":
            named = _model_stand(self.data["model"])
            if named is not None:
                out["stand"] = named
        return out

    def error(self, key: str, reason: str) -> ProblemFileError:
        """A located error for the value at ``key`` (for checks made when the problem
        is run, e.g. a configuration name the model does not have).

        Parameters
        ----------
        key : str
            The dotted key of the value, e.g. ``"weights.configurations.wrist"``.
        reason : str

        Returns
        -------
        ProblemFileError
            Naming the file or flag that gave the value (not raised: the caller
            raises it).
        """
        source, where = self._origins.locate(key)
        return ProblemFileError(source, reason, key=where)

    def to_toml(self) -> str:
        """The resolved problem as a problem file (:func:`to_toml`)."""
        head = "# a resolved vitraj problem (every default filled in); schema: docs/problem-files.md\n"
        return head + to_toml(self.data)

    def __repr__(self):
        return f"Problem({self.data['name'] or self.source or '<dict>'}, model={Path(self.data['model']).name}, " \
               f"method={self.data['method']}, dt={self.data['dt']})"


def _model_stand(model_path):
    """The stand file a model file names (``[model] stand``), resolved, or None; read
    without building the model."""
    try:
        _, data = read_toml(model_path)
    except TomlFileError:
        return None
    stand = data.get("model", {}).get("stand") if isinstance(data.get("model"), dict) else None
    if not isinstance(stand, str):
        return None
    p = Path(stand)
    return str(p if p.is_absolute() else Path(model_path).parent / p)


def load_problem(path) -> Problem:
    """Read a problem.

    Parameters
    ----------
    path : str or Path
        A ``*.problem.toml`` file, or a result: its directory or its ``result.json``
        (whose ``problem`` is the resolved problem of the run).

    Returns
    -------
    Problem

    Raises
    ------
    ProblemFileError
        The file is unreadable, not TOML (with the line), holds an unknown key or a
        bad value (with the dotted key), or is a result without a problem.
    """
    p = Path(path)
    if p.is_dir() or p.suffix.lower() == ".json":
        meta = p / "result.json" if p.is_dir() else p
        try:
            data = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ProblemFileError(meta, f"not a readable result.json ({exc})") from None
        if not isinstance(data, dict) or not isinstance(data.get("problem"), dict):
            raise ProblemFileError(meta, "holds no problem (a result written before problem files existed?)",
                                   key="problem")
        return Problem.from_dict(data["problem"], source=f"{meta} (problem)", base=meta.parent)
    try:
        _, data = read_toml(p)
    except TomlFileError as exc:
        raise ProblemFileError(exc.path, exc.reason, line=exc.line) from None
    return Problem.from_dict(data, source=str(p), base=p.parent)


# -------------------------------------------------------------------- writing TOML
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(ch in r for ch in ".en") else r + ".0"
    if isinstance(v, str):
        return format_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    if v is None:
        raise ValueError("TOML has no null value")
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(data: dict) -> str:
    """A problem dict as TOML text: top-level values first, then one table per
    section; nested tables inline. Floats are written with ``repr`` (they read back
    exactly)."""
    lines = []
    for k, v in data.items():
        if not isinstance(v, dict) and v is not None:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{_toml_key(k)}]")
            for kk, vv in v.items():
                if vv is not None:
                    lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"
