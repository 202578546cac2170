"""Declarative model files (TOML): :func:`load_model` and :func:`save_model`.

A model file describes one :class:`~vitraj.model.model.Model`: a tree of frames, the
bodies on them, forces and constraints. Units are SI (m, rad, kg, s, N); the
conventions (primitives, constraint forms, signs) are those of
:mod:`vitraj.model.elements`. Files are read with :mod:`tomllib` (``tomli`` on
Python 3.10) and built through :class:`~vitraj.model.model.ModelBuilder`, so every
check of the builder applies as well as the file checks below.

Schema
------
Top level: one ``[model]`` table and arrays of tables, each optional except
``[model]`` and ``[[frame]]``. Tables may appear in any order, but within
``[[frame]]`` a frame must come after its parent, and configuration variables are
ordered depth-first over the tree (children in file order; see
:mod:`vitraj.model.model`). Keys not listed here are errors.

``[model]``
    ``name`` (string, required); ``gravity`` (3 numbers, m/s^2, required), e.g.
    ``[0, -9.8, 0]`` for a planar x-y model or ``[0, 0, -9.81]`` with z up;
    ``stand`` (string, optional): the stand file the model is played on, relative to
    the model file (``vitraj optimize`` keeps the strings within its limits by default).

``[[frame]]`` — one primitive transform relative to ``parent``
    ``name`` (string, required, unique among frames); ``parent`` (string, required:
    ``"world"`` or an earlier frame); ``type`` (required): ``"tx"``, ``"ty"``,
    ``"tz"`` (translation along the parent's axis), ``"rx"``, ``"ry"``, ``"rz"``
    (right-handed rotation about it) or ``"const"`` (rigid offset).

    * ``t*``/``r*`` frames take either ``value`` (number, constant m or rad;
      default 0) or ``config`` (string: the name of a new configuration variable,
      unique) with optional ``kinematic`` (boolean, default ``false``: dynamic;
      ``true``: perfectly controlled, e.g. a string length or string-origin
      position), and for a dynamic one optional ``limits = [lower, upper]`` (rad or m;
      a joint limit the optimizer keeps). A configuration variable exists only through its frame; a
      kinematic variable with no geometric role (a string length) is declared by a
      frame that carries nothing, e.g. ``type = "tz"`` under the string origin.
    * ``const`` frames take ``xyz`` (3 numbers, default zeros) and at most one of
      ``R`` (3x3 rotation matrix, rows) or ``rpy`` (URDF roll-pitch-yaw,
      ``R = Rz(yaw) Ry(pitch) Rx(roll)``); the transform is ``Trans(xyz) Rot(R)``.

``[[body]]`` — a rigid body
    ``name`` (string, required, unique among bodies); ``frame`` (required, not
    ``"world"``); ``mass`` (kg, number >= 0, required); ``com`` (3 numbers,
    centre of mass in frame coordinates, default zeros); ``inertia`` (about the
    centre of mass, frame axes: 3 principal values or a symmetric 3x3 matrix;
    default zero, a point mass).

``[[damping]]``
    ``config`` (an existing configuration); ``coefficient`` (N s/m or N m s/rad,
    >= 0). Viscous ``F = -c dq``; several entries on one configuration add up.

``[[input]]`` — an actuated generalized force ``F = u``
    ``name`` (string, unique among inputs); ``config`` (a dynamic configuration).

``[[spring]]`` — linear springs, conservative (enter the potential energy)
    ``name`` (unique among springs); ``type`` = ``"config"`` or ``"point"``;
    ``stiffness`` (>= 0, N/m or N m/rad).

    * ``"config"``: ``config``; ``neutral`` (default 0): ``V = k/2 (q - neutral)^2``.
    * ``"point"``: ``a``, ``b`` (points); ``rest_length`` (m, > 0):
      ``V = k/2 (|p_a - p_b| - rest_length)^2``.

``[[constraint]]`` — holonomic constraints ``h(q) = 0``
    ``name`` (unique among constraints); ``type``:

    * ``"distance"``: ``a``, ``b`` (points) and exactly one of ``length`` (m,
      >= 0: a rod) or ``length_config`` (a kinematic configuration: a string).
      ``h = |p_a - p_b|^2 - L^2``.
    * ``"plane"``: ``point``, ``origin`` (points) and ``normal`` (3 numbers in the
      coordinates of ``origin``'s frame, default ``[0, 0, 1]``; normalized):
      ``h = n . (p - o)``.
    * ``"point"``: ``a``, ``b`` and ``axes`` (string of distinct letters from
      ``"xyz"``, world axes, default ``"xyz"``): one row per axis.

Points
    An inline table ``{ frame = "hand", xyz = [0, -0.2, 0] }`` (``xyz`` in frame
    coordinates, default zeros) or just a frame name ``"hand"`` (its origin).
    ``"world"`` is a valid frame.

Example
-------
.. code-block:: toml

    # simple pendulum: 1 kg point mass on a 1 m massless rod
    [model]
    name = "pendulum"
    gravity = [0.0, -9.8, 0.0]

    [[frame]]
    name = "theta"
    parent = "world"
    type = "rz"
    config = "theta"

    [[frame]]
    name = "bob"
    parent = "theta"
    type = "ty"
    value = -1.0

    [[body]]
    name = "bob"
    frame = "bob"
    mass = 1.0

    [[input]]
    name = "torque"
    config = "theta"

Errors
------
Every problem with a file raises :class:`~vitraj.model.model.ModelError` whose
message reads ``<file>[:<line>]: <key>: <reason>``; ``<key>`` names the entry and its
field, e.g. ``frame[elbow].parent`` or ``body[#2].mass`` (``#n`` counts entries of
that table from 1 when the entry has no usable name). The line is that of the
offending key or of its table header, when it can be located. The exception carries
``source`` (the file), ``key``, ``reason`` and ``line`` (int or None).

Bundled models live in the repository's ``models/`` directory
(:data:`MODELS_DIR`); :func:`model_path` finds one by name and
:data:`DEFAULT_MODEL` is the 2-D marionette arm.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from ..tomlfile import TomlFileError, parse_toml, read_toml
from ..tomlfile import format_key as _toml_key  # the writers' shared quoting
from ..tomlfile import format_string as _toml_str
from .elements import (
    PRIMITIVES,
    WORLD,
    DistanceConstraint,
    PlaneConstraint,
    Point,
    PointConstraint,
)
from .model import Model, ModelBuilder, ModelError

__all__ = ["load_model", "save_model", "model_to_toml", "model_path", "bundled_models", "MODELS_DIR",
           "DEFAULT_MODEL"]

#: The repository's ``models/`` directory (bundled model files).
def models_dir() -> Path:
    """The shipped ``models/`` folder: ``$VITRAJ_MODELS``, ``./models``, the source
    checkout's, or the installed copy under ``<prefix>/share/vitraj/models``."""
    import os
    import sys

    cands = [os.environ.get("VITRAJ_MODELS"), "models", Path(__file__).resolve().parents[2] / "models",
             Path(sys.prefix) / "share" / "vitraj" / "models"]
    for c in cands:
        if c and (Path(c) / "marionette_arm.toml").is_file():
            return Path(c).resolve()
    return Path(__file__).resolve().parents[2] / "models"


MODELS_DIR = models_dir()
#: Name of the default bundled model (the seed paper's 2-D marionette arm).
DEFAULT_MODEL = "marionette_arm"

_ARRAYS = ("frame", "body", "damping", "input", "spring", "constraint")
_TOP = ("model",) + _ARRAYS
# common mistakes that difflib would not catch
_ALIASES = {"frames": "frame", "bodies": "body", "links": "body", "link": "body",
            "joints": "frame", "joint": "frame", "dampings": "damping", "inputs": "input",
            "forces": "input", "force": "input", "springs": "spring",
            "constraints": "constraint", "strings": "constraint"}

_MODEL_KEYS = ("name", "gravity", "stand")
_FRAME_COMMON = ("name", "parent", "type")
_FRAME_KEYS = {"prim": _FRAME_COMMON + ("value", "config", "kinematic", "limits"),
               "const": _FRAME_COMMON + ("xyz", "R", "rpy")}
_BODY_KEYS = ("name", "frame", "mass", "com", "inertia")
_DAMPING_KEYS = ("config", "coefficient")
_INPUT_KEYS = ("name", "config")
_SPRING_KEYS = {"config": ("name", "type", "config", "stiffness", "neutral"),
                "point": ("name", "type", "a", "b", "stiffness", "rest_length")}
_CONSTRAINT_KEYS = {"distance": ("name", "type", "a", "b", "length", "length_config"),
                    "plane": ("name", "type", "point", "origin", "normal"),
                    "point": ("name", "type", "a", "b", "axes")}
_POINT_KEYS = ("frame", "xyz")
# builder key prefixes (see ModelBuilder) -> file table names
_BUILDER_FIELDS = {".kind": ".type"}

_MISSING = object()


# ---------------------------------------------------------------------------- errors
def _did_you_mean(word, candidates) -> str:
    cands = [c for c in candidates if isinstance(c, str)]
    if isinstance(word, str):
        if word in _ALIASES and _ALIASES[word] in cands:
            return f"; did you mean {_ALIASES[word]!r}?"
        m = difflib.get_close_matches(word, cands, n=1, cutoff=0.6)
        if not m:
            low = {c.lower(): c for c in cands}
            m = [low[word.lower()]] if word.lower() in low else []
        if m:
            return f"; did you mean {m[0]!r}?"
    return ""


def _describe(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


class _File:
    """The text of a model file and helpers to raise located errors."""

    def __init__(self, source: str, text: str):
        self.source = source
        self.lines = text.splitlines()
        self.headers = {}  # table -> [line numbers of its [[table]] / [table] headers]
        pat = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_\-\"']+)\s*\]\]?\s*(#.*)?$")
        for n, line in enumerate(self.lines, start=1):
            m = pat.match(line)
            if m:
                self.headers.setdefault(m.group(1).strip("\"'"), []).append(n)

    def item_line(self, table, index=None):
        """Line of the header of ``table`` (entry ``index`` of an array of tables)."""
        hs = self.headers.get(table, [])
        if index is None:
            return hs[0] if hs else None
        return hs[index] if index < len(hs) else None

    def key_line(self, table, index, key):
        """Line of ``key = ...`` inside the given entry, else the entry's header line."""
        start = self.item_line(table, index)
        if start is None:
            return None
        ends = sorted(n for hs in self.headers.values() for n in hs if n > start)
        end = ends[0] if ends else len(self.lines) + 1
        pat = re.compile(r"^\s*[\"']?" + re.escape(key) + r"[\"']?\s*[=.]")
        for n in range(start + 1, end):
            if pat.match(self.lines[n - 1]):
                return n
        return start

    def top_key_line(self, key):
        """Line of a top-level ``key = ...`` (before the first table header)."""
        pat = re.compile(r"^\s*[\"']?" + re.escape(key) + r"[\"']?\s*[=.]")
        for n, line in enumerate(self.lines, start=1):
            if line.lstrip().startswith("["):
                break
            if pat.match(line):
                return n
        return None

    def error(self, key, reason, line=None) -> ModelError:
        src = f"{self.source}:{line}" if line else self.source
        err = ModelError(reason, key, src)
        err.source, err.line = self.source, line
        return err


class _Entry:
    """One table of the file (``[model]`` or an entry of an array of tables)."""

    def __init__(self, f: _File, table: str, index, data: dict):
        self.f, self.table, self.index, self.data = f, table, index, data
        name = data.get("name") if isinstance(data, dict) else None
        if table == "model":
            self.where = "model"
        elif isinstance(name, str) and name and re.fullmatch(r"[^\[\]\s]+", name):
            self.where = f"{table}[{name}]"
        else:
            self.where = f"{table}[#{index + 1}]"

    def line(self, key=None):
        if key is None:
            return self.f.item_line(self.table, self.index)
        return self.f.key_line(self.table, self.index, key.split(".")[0].split("[")[0])

    def error(self, key, reason) -> ModelError:
        full = f"{self.where}.{key}" if key else self.where
        return self.f.error(full, reason, self.line(key))

    # ------------------------------------------------------------ key checks
    def check_keys(self, allowed, context="", other=()):
        for k in self.data:
            if k not in allowed:
                if k in other:
                    reason = f"key {k!r} is not allowed {context} (allowed: {', '.join(allowed)})"
                else:
                    reason = (f"unknown key {k!r}{_did_you_mean(k, allowed)} "
                              f"(allowed{(' ' + context) if context else ''}: {', '.join(allowed)})")
                raise self.error(k, reason)

    def get(self, key, kind, default=_MISSING):
        """The value of ``key`` checked against ``kind``; required when no default."""
        if key not in self.data:
            if default is _MISSING:
                raise self.error(key, f"missing required key {key!r}")
            return default
        v = self.data[key]
        return _CHECKS[kind](self, key, v)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_str(e, key, v):
    if not isinstance(v, str):
        raise e.error(key, f"expected a string, got {_describe(v)}")
    if not v:
        raise e.error(key, "must not be empty")
    return v


def _check_bool(e, key, v):
    if not isinstance(v, bool):
        raise e.error(key, f"expected true or false, got {_describe(v)}")
    return v


def _check_number(e, key, v):
    if not _is_num(v):
        raise e.error(key, f"expected a number, got {_describe(v)}")
    if not math.isfinite(v):
        raise e.error(key, f"expected a finite number, got {v}")
    return float(v)


def _check_nonneg(e, key, v):
    x = _check_number(e, key, v)
    if x < 0:
        raise e.error(key, f"must be non-negative, got {x}")
    return x


def _check_positive(e, key, v):
    x = _check_number(e, key, v)
    if x <= 0:
        raise e.error(key, f"must be positive, got {x}")
    return x


def _numbers(e, key, v, n):
    if not isinstance(v, list) or len(v) != n:
        raise e.error(key, f"expected a list of {n} numbers, got {_describe(v)}")
    for i, x in enumerate(v):
        if not _is_num(x) or not math.isfinite(x):
            raise e.error(key, f"element {i} is not a finite number: {_describe(x)}")
    return tuple(float(x) for x in v)


def _check_vec3(e, key, v):
    return _numbers(e, key, v, 3)


def _check_mat33(e, key, v):
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(r, list) for r in v):
        raise e.error(key, f"expected a 3x3 matrix (3 rows of 3 numbers), got {_describe(v)}")
    rows = []
    for i, r in enumerate(v):
        if len(r) != 3 or not all(_is_num(x) and math.isfinite(x) for x in r):
            raise e.error(key, f"row {i} is not 3 finite numbers: {_describe(r)}")
        rows.append(tuple(float(x) for x in r))
    return tuple(rows)


def _check_inertia(e, key, v):
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        return _check_mat33(e, key, v)
    if isinstance(v, list) and len(v) == 3:
        return _check_vec3(e, key, v)
    raise e.error(key, "expected 3 principal values [Ixx, Iyy, Izz] or a 3x3 matrix, "
                  f"got {_describe(v)}")


def _check_point(e, key, v):
    if isinstance(v, str):
        if not v:
            raise e.error(key, "a point's frame name must not be empty")
        return (v, (0.0, 0.0, 0.0))
    if not isinstance(v, dict):
        raise e.error(key, 'expected a point: { frame = "...", xyz = [x, y, z] } or a frame '
                      f"name, got {_describe(v)}")
    for k in v:
        if k not in _POINT_KEYS:
            raise e.error(f"{key}.{k}", f"unknown key {k!r} in a point{_did_you_mean(k, _POINT_KEYS)}"
                          " (allowed: frame, xyz)")
    if "frame" not in v:
        raise e.error(f"{key}.frame", "missing required key 'frame' in a point")
    frame = _check_str(e, f"{key}.frame", v["frame"])
    xyz = _check_vec3(e, f"{key}.xyz", v["xyz"]) if "xyz" in v else (0.0, 0.0, 0.0)
    return (frame, xyz)


def _check_axes(e, key, v):
    if not isinstance(v, str) or not v or any(a not in "xyz" for a in v) or len(set(v)) != len(v):
        raise e.error(key, f"expected distinct letters from 'xyz' (e.g. \"xy\"), got {_describe(v)}")
    return v


_CHECKS = {"str": _check_str, "bool": _check_bool, "number": _check_number,
           "nonneg": _check_nonneg, "positive": _check_positive, "vec3": _check_vec3,
           "mat33": _check_mat33, "inertia": _check_inertia, "point": _check_point,
           "axes": _check_axes}


# ---------------------------------------------------------------------------- loading
def _read(path: Path) -> tuple[_File, dict]:
    src = str(path)
    try:
        text, data = read_toml(path)
    except TomlFileError as exc:
        if exc.line is None and not exc.reason.startswith("invalid TOML"):
            raise ModelError(exc.reason.replace("the file", "the model file", 1), "", src) from None
        key = "(encoding)" if "UTF-8" in exc.reason else "(syntax)"
        raise _File(src, "").error(key, exc.reason, exc.line) from None
    return _File(src, text), data


class _Loader:
    def __init__(self, f: _File, data: dict):
        self.f, self.data = f, data
        self.frames = {WORLD: None}  # name -> _Entry
        self.configs = {}  # name -> ("dynamic"|"kinematic", _Entry)
        self.later_frames = set()
        self.names = {t: {} for t in _ARRAYS}

    # ------------------------------------------------------------- helpers
    def entries(self, table):
        v = self.data.get(table, [])
        if isinstance(v, dict):
            raise self.f.error(table, f"[{table}] must be an array of tables: write [[{table}]] "
                               "for each entry", self.f.item_line(table))
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise self.f.error(table, f"expected [[{table}]] tables, got {_describe(v)}",
                               self.f.item_line(table))
        return [_Entry(self.f, table, i, d) for i, d in enumerate(v)]

    def unique(self, e: _Entry, name, key="name", ns=None):
        ns = ns or e.table
        seen = self.names.setdefault(ns, {})
        if name in seen:
            first = seen[name].line(key)
            at = f" (first declared at line {first})" if first else ""
            what = "configuration" if ns == "config" else e.table
            raise e.error(key, f"duplicate {what} name {name!r}{at}")
        seen[name] = e

    def frame_ref(self, e: _Entry, key, name, allow_world=True):
        if name == WORLD:
            if not allow_world:
                raise e.error(key, "a body cannot be attached to 'world'")
            return
        if name not in self.frames:
            if name in self.later_frames:
                raise e.error(key, f"frame {name!r} is declared later in the file; "
                              "a frame must come after its parent")
            raise e.error(key, f"unknown frame {name!r}"
                          f"{_did_you_mean(name, list(self.frames) + list(self.later_frames))}")

    def point(self, e: _Entry, key, default=_MISSING):
        p = e.get(key, "point", default)
        if p is None:
            return None
        sub = f"{key}.frame" if isinstance(e.data.get(key), dict) else key
        self.frame_ref(e, sub, p[0])
        return p

    def config_ref(self, e: _Entry, key, kind=None):
        name = e.get(key, "str")
        if name not in self.configs:
            raise e.error(key, f"unknown configuration {name!r} (known: {', '.join(self.configs)})"
                          f"{_did_you_mean(name, self.configs)}")
        have = self.configs[name][0]
        if kind is not None and have != kind:
            raise e.error(key, f"configuration {name!r} is {have}; it must be {kind}")
        return name

    def call(self, e: _Entry, prefix, fn, *args, **kw):
        """Call a builder method, re-keying its ModelError to the file's key names."""
        try:
            return fn(*args, **kw)
        except ModelError as exc:
            bk = exc.key or ""
            if bk.startswith(prefix):
                sub = bk[len(prefix):]
                for a, b in _BUILDER_FIELDS.items():
                    if sub.startswith(a):
                        sub = b + sub[len(a):]
                field = sub.lstrip(".").split(".")[0].split("[")[0]
                raise self.f.error(e.where + sub, exc.reason,
                                   e.line(field) if field else e.line()) from None
            raise self.f.error(f"{e.where} ({bk})" if bk else e.where, exc.reason, e.line()) from None

    # ---------------------------------------------------------------- load
    def load(self) -> Model:
        f, data = self.f, self.data
        for k in data:
            if k not in _TOP:
                hint = _did_you_mean(k, _TOP)
                if not isinstance(data[k], (dict, list)) and k in _MODEL_KEYS:
                    hint = "; it belongs in the [model] table"
                raise f.error(k, f"unknown top-level table or key {k!r}{hint} "
                              f"(allowed: {', '.join('[' + t + ']' if t == 'model' else '[[' + t + ']]' for t in _TOP)})",
                              f.item_line(k) or f.top_key_line(k))
        if "model" not in data:
            raise f.error("model", "missing the [model] table (with name and gravity)")
        if not isinstance(data["model"], dict):
            raise f.error("model", "[model] must be a single table, not an array", f.item_line("model"))
        me = _Entry(f, "model", None, data["model"])
        me.check_keys(_MODEL_KEYS, "in [model]")
        name = me.get("name", "str")
        gravity = me.get("gravity", "vec3")
        stand = me.get("stand", "str", None)
        b = ModelBuilder(name, gravity=gravity, source=f.source, stand=stand)

        frames = self.entries("frame")
        if not frames:
            raise f.error("frame", "the model has no [[frame]] entries")
        for fe in frames:
            n = fe.data.get("name")
            if isinstance(n, str):
                self.later_frames.add(n)
        for fe in frames:
            self.frame(b, fe)
        for be in self.entries("body"):
            self.body(b, be)
        for de in self.entries("damping"):
            de.check_keys(_DAMPING_KEYS, "in [[damping]]")
            c = self.config_ref(de, "config")
            coef = de.get("coefficient", "nonneg")
            self.call(de, f"damping.{c}", b.add_damping, c, coef)
        for ie in self.entries("input"):
            ie.check_keys(_INPUT_KEYS, "in [[input]]")
            n = ie.get("name", "str")
            self.unique(ie, n)
            c = self.config_ref(ie, "config", "dynamic")
            self.call(ie, f"inputs.{n}", b.add_force_input, n, c)
        for se in self.entries("spring"):
            self.spring(b, se)
        for ce in self.entries("constraint"):
            self.constraint(b, ce)
        try:
            return b.build()
        except ModelError as exc:
            m = re.match(r"frames\.(.+)\.config$", exc.key or "")
            fe = self.frames.get(m.group(1)) if m else None
            if fe is not None:
                raise self.f.error(f"{fe.where}.config", exc.reason, fe.line("config")) from None
            raise self.f.error(exc.key or "model", exc.reason) from None

    def typed(self, e: _Entry, types):
        t = e.get("type", "str")
        if t not in types:
            hint = _did_you_mean(t, types)
            m = re.fullmatch(r"(rot|rotation|revolute|r|trans|translation|prismatic|slide|t)[_\- ]?([xyz])",
                             t.lower())
            if m and e.table == "frame":
                hint = f"; did you mean {('t' if m.group(1)[0] in 'pst' else 'r') + m.group(2)!r}?"
            elif t.lower() in ("fixed", "constant", "offset") and e.table == "frame":
                hint = "; did you mean 'const'?"
            raise e.error("type", f"unknown type {t!r} (expected one of "
                          f"{', '.join(repr(x) for x in types)}){hint}")
        return t

    def frame(self, b, e: _Entry):
        if "name" not in e.data:
            raise e.error("name", "missing required key 'name'")
        name = e.get("name", "str")
        if name == WORLD:
            raise e.error("name", "'world' is the root frame and cannot be declared")
        self.unique(e, name)
        kind = self.typed(e, PRIMITIVES)
        group = "const" if kind == "const" else "prim"
        other = set(_FRAME_KEYS["prim"] + _FRAME_KEYS["const"])
        e.check_keys(_FRAME_KEYS[group], f"for a frame of type {kind!r}", other)
        parent = e.get("parent", "str")
        if parent == name:
            raise e.error("parent", "a frame cannot be its own parent")
        self.frame_ref(e, "parent", parent)
        pre = f"frames.{name}"
        if kind == "const":
            xyz = e.get("xyz", "vec3", (0.0, 0.0, 0.0))
            if "R" in e.data and "rpy" in e.data:
                raise e.error("R", "give R or rpy, not both")
            R = e.get("R", "mat33", None)
            rpy = e.get("rpy", "vec3", None)
            self.call(e, pre, b.add_frame, name, parent, "const", xyz=xyz, R=R, rpy=rpy)
        else:
            if "config" in e.data:
                if "value" in e.data:
                    raise e.error("value", "give value (a constant) or config (a variable), not both")
                cfg = e.get("config", "str")
                kin = e.get("kinematic", "bool", False)
                limits = None
                if "limits" in e.data:
                    v = e.data["limits"]
                    if not (isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)):
                        raise e.error("limits", f"expected [lower, upper] (two numbers), got {_describe(v)}")
                    if kin:
                        raise e.error("limits", "limits apply to dynamic configurations; a kinematic one is "
                                                "limited by its stand file")
                    if any(math.isnan(float(x)) for x in v):
                        raise e.error("limits", f"limits must be numbers (-inf and inf for no limit), got "
                                                f"{_describe(v)}")
                    if not v[0] < v[1]:
                        raise e.error("limits", f"lower must be below upper, got {_describe(v)}")
                    limits = tuple(float(x) for x in v)
                self.unique(e, cfg, "config", "config")
                self.call(e, pre, b.add_frame, name, parent, kind, config=cfg, kinematic=kin, limits=limits)
                self.configs[cfg] = ("kinematic" if kin else "dynamic", e)
            else:
                for k in ("kinematic", "limits"):
                    if k in e.data:
                        raise e.error(k, f"{k!r} only applies to a frame with a config")
                val = e.get("value", "number", 0.0)
                self.call(e, pre, b.add_frame, name, parent, kind, value=val)
        self.frames[name] = e

    def body(self, b, e: _Entry):
        e.check_keys(_BODY_KEYS, "in [[body]]")
        name = e.get("name", "str")
        self.unique(e, name)
        fr = e.get("frame", "str")
        self.frame_ref(e, "frame", fr, allow_world=False)
        mass = e.get("mass", "nonneg")
        com = e.get("com", "vec3", (0.0, 0.0, 0.0))
        inertia = e.get("inertia", "inertia", None)
        self.call(e, f"bodies.{name}", b.add_body, name, fr, mass, com=com, inertia=inertia)

    def spring(self, b, e: _Entry):
        if "name" not in e.data:
            raise e.error("name", "missing required key 'name'")
        name = e.get("name", "str")
        self.unique(e, name)
        t = self.typed(e, tuple(_SPRING_KEYS))
        other = {k for ks in _SPRING_KEYS.values() for k in ks}
        e.check_keys(_SPRING_KEYS[t], f"for a spring of type {t!r}", other)
        k = e.get("stiffness", "nonneg")
        pre = f"springs.{name}"
        if t == "config":
            c = self.config_ref(e, "config")
            self.call(e, pre, b.add_config_spring, name, c, k, neutral=e.get("neutral", "number", 0.0))
        else:
            pa, pb = self.point(e, "a"), self.point(e, "b")
            L0 = e.get("rest_length", "positive")
            self.call(e, pre, b.add_point_spring, name, pa, pb, k, neutral=L0)

    def constraint(self, b, e: _Entry):
        if "name" not in e.data:
            raise e.error("name", "missing required key 'name'")
        name = e.get("name", "str")
        self.unique(e, name)
        t = self.typed(e, tuple(_CONSTRAINT_KEYS))
        other = {k for ks in _CONSTRAINT_KEYS.values() for k in ks}
        e.check_keys(_CONSTRAINT_KEYS[t], f"for a constraint of type {t!r}", other)
        pre = f"constraints.{name}"
        if t == "distance":
            pa, pb = self.point(e, "a"), self.point(e, "b")
            if ("length" in e.data) == ("length_config" in e.data):
                raise e.error("length", "give exactly one of length (a rod) or length_config "
                              "(a kinematic string length)")
            if "length" in e.data:
                self.call(e, pre, b.add_distance_constraint, name, pa, pb,
                          length=e.get("length", "nonneg"))
            else:
                c = self.config_ref(e, "length_config", "kinematic")
                self.call(e, pre, b.add_distance_constraint, name, pa, pb, length_config=c)
        elif t == "plane":
            p, o = self.point(e, "point"), self.point(e, "origin")
            n = e.get("normal", "vec3", (0.0, 0.0, 1.0))
            if not any(n):
                raise e.error("normal", "the normal must be non-zero")
            self.call(e, pre, b.add_plane_constraint, name, p, o, normal=n)
        else:
            pa, pb = self.point(e, "a"), self.point(e, "b")
            self.call(e, pre, b.add_point_constraint, name, pa, pb, axes=e.get("axes", "axes", "xyz"))


def load_model(path) -> Model:
    """Read a TOML model file (schema: see :mod:`vitraj.model.files`).

    Parameters
    ----------
    path : str or os.PathLike
        The model file.

    Returns
    -------
    Model
        The built model; its ``source`` is ``str(path)``.

    Raises
    ------
    ModelError
        When the file cannot be read, is not valid TOML, or does not describe a valid
        model. The message names the file (and line, when known), the key and the
        reason.
    """
    path = Path(path)
    f, data = _read(path)
    return _Loader(f, data).load()


# ---------------------------------------------------------------------------- saving
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"cannot write a non-finite number {x} to a model file")
        return repr(x)  # shortest repr that round-trips; valid TOML
    if isinstance(v, Point):
        return f"{{ frame = {_toml_str(v.frame)}, xyz = {_toml_value(v.xyz)} }}"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a model file")


def _table(name: str, items: dict, array=True) -> str:
    head = f"[[{name}]]" if array else f"[{name}]"
    return "\n".join([head] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in items.items()]) + "\n"


def _stable_normal(n) -> tuple:
    """A vector whose normalization (as :class:`ModelBuilder` does it) gives back the unit
    vector ``n`` bit for bit, so that a saved plane constraint reloads identically
    (``n / |n|`` is not idempotent in floating point: about a third of unit vectors
    move by an ulp when normalized again)."""
    n = np.asarray(n, dtype=float)

    def same(c):
        return np.array_equal(c / np.linalg.norm(c), n)

    if same(n):
        return tuple(n.tolist())
    for k in range(1, 64):
        for sgn in (1, -1):
            c = n * (1 + sgn * k * 2.0 ** -53)
            if same(c):
                return tuple(c.tolist())
    for i in range(3):
        for direction in (np.inf, -np.inf):
            c = n.copy()
            for _ in range(4):
                c[i] = np.nextafter(c[i], direction)
                if same(c):
                    return tuple(c.tolist())
    return tuple(n.tolist())  # pragma: no cover - not observed


def model_to_toml(model: Model) -> str:
    """The text of ``model`` in the model-file format (see :func:`save_model`)."""
    I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    kinds = {c.name: c.kind for c in model.configs}
    parts = [f"# vitraj model file (schema: vitraj.model.files), written by save_model\n"
             f"# {model.nd} dynamic, {model.nk} kinematic configurations; "
             f"{model.nu} inputs; {model.nc} constraint rows\n",
             _table("model", {"name": model.name, "gravity": tuple(model.gravity.tolist()),
                              **({"stand": model.stand} if model.stand else {})}, array=False)]
    for fr in model.frames:
        d = {"name": fr.name, "parent": fr.parent, "type": fr.kind}
        if fr.kind == "const":
            d["xyz"] = fr.xyz
            if tuple(map(tuple, fr.R)) != I3:
                d["R"] = fr.R
        elif fr.config is not None:
            d["config"] = fr.config
            d["kinematic"] = kinds[fr.config] == "kinematic"
            if fr.config in model.config_limits:
                d["limits"] = model.config_limits[fr.config]
        else:
            d["value"] = fr.value
        parts.append(_table("frame", d))
    for bd in model.bodies:
        I = np.asarray(bd.inertia, dtype=float)
        d = {"name": bd.name, "frame": bd.frame, "mass": bd.mass, "com": bd.com}
        if np.any(I):
            d["inertia"] = tuple(np.diag(I).tolist()) if not np.any(I - np.diag(np.diag(I))) else bd.inertia
        parts.append(_table("body", d))
    for dm in model.dampings:
        parts.append(_table("damping", {"config": dm.config, "coefficient": dm.coefficient}))
    for fi in model.force_inputs:
        parts.append(_table("input", {"name": fi.name, "config": fi.config}))
    for s in model.config_springs:
        parts.append(_table("spring", {"name": s.name, "type": "config", "config": s.config,
                                       "stiffness": s.stiffness, "neutral": s.neutral}))
    for s in model.point_springs:
        parts.append(_table("spring", {"name": s.name, "type": "point", "a": s.a, "b": s.b,
                                       "stiffness": s.stiffness, "rest_length": s.neutral}))
    for c in model.constraints:
        if isinstance(c, DistanceConstraint):
            d = {"name": c.name, "type": "distance", "a": c.a, "b": c.b}
            if c.length_config is not None:
                d["length_config"] = c.length_config
            else:
                d["length"] = c.length
        elif isinstance(c, PlaneConstraint):
            d = {"name": c.name, "type": "plane", "point": c.point, "origin": c.origin,
                 "normal": _stable_normal(c.normal)}
        elif isinstance(c, PointConstraint):
            d = {"name": c.name, "type": "point", "a": c.a, "b": c.b, "axes": c.axes}
        else:  # pragma: no cover - future constraint types
            raise TypeError(f"cannot write constraint {c!r}")
        parts.append(_table("constraint", d))
    return "\n".join(parts)


def save_model(model: Model, path) -> Path:
    """Write ``model`` as a TOML model file that :func:`load_model` reads back.

    The file is written to a temporary file in the same directory and renamed into
    place (``os.replace``), so a crash never leaves a half-written file. Frames are
    written in the model's depth-first order, so loading the file gives a model with
    the same :meth:`~vitraj.model.model.Model.hash`. Constant frames are written with
    their rotation matrix ``R`` (exact), not ``rpy``.

    Parameters
    ----------
    model : Model
    path : str or os.PathLike

    Returns
    -------
    pathlib.Path
        The written path.
    """
    path = Path(path)
    text = model_to_toml(model)
    parse_toml(text, path)  # never write a file we could not read back
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


# ---------------------------------------------------------------------------- bundled
def bundled_models() -> list:
    """Names of the model files shipped in :data:`MODELS_DIR` (without ``.toml``)."""
    out = []
    for p in sorted(MODELS_DIR.glob("*.toml")):
        n = p.name
        if n.endswith((".anim.toml", ".map.toml")) or n.startswith("stand_"):
            continue
        out.append(p.stem)
    return out


def model_path(name: str = DEFAULT_MODEL) -> Path:
    """Path of the bundled model ``name`` (e.g. ``"pendulum"``), or of ``name`` itself
    when it is an existing file.

    Raises
    ------
    ModelError
        When there is no such model.
    """
    p = Path(name)
    if p.is_file():
        return p
    q = MODELS_DIR / (name if name.endswith(".toml") else name + ".toml")
    if q.is_file():
        return q
    raise ModelError(f"no such model file or bundled model{_did_you_mean(name, bundled_models())} "
                     f"(bundled: {', '.join(bundled_models())})", "", str(name))
