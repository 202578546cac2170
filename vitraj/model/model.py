"""The immutable :class:`Model` and the :class:`ModelBuilder` that assembles one.

See :mod:`vitraj.model.elements` for the conventions (units, primitives, constraint
form and sign of constraint forces).

Configuration ordering: ``config_names`` lists the configuration variables in the
order their frames appear in the tree (depth-first, children in declaration order).
Every numeric array over configurations (``q``, ``dq``, mass matrix rows, ...) uses this
order. ``dynamic_names`` and ``kinematic_names`` are the two sub-lists, in the same
relative order; ``dynamic_indices`` / ``kinematic_indices`` index into ``q``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict

import numpy as np

from .elements import (
    PRIMITIVES,
    WORLD,
    Body,
    Config,
    ConfigSpring,
    Damping,
    DistanceConstraint,
    ForceInput,
    Frame,
    PlaneConstraint,
    Point,
    PointConstraint,
    PointSpring,
    as_tuple3,
    as_tuple33,
)


class ModelError(ValueError):
    """A model (file or builder call) is malformed.

    The message names the source (file or ``"<builder>"``), the key and the reason.
    Each parameter is kept as the attribute of the same name.

    Parameters
    ----------
    reason : str
        What is wrong, e.g. ``"must be non-negative, got -1.0"``.
    key : str
        The dotted key of the value (``"bodies.bob.mass"``), or ``""``.
    source : str
        The model file, or ``"<builder>"``.
    """

    def __init__(self, reason: str, key: str = "", source: str = "<builder>"):
        self.source, self.key, self.reason = source, key, reason
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + reason)


#: largest magnitude of a model number: SI values of a marionette are far below it, and
#: products of a few such values in the generated kernels stay finite in doubles
MAX_MAGNITUDE = 1e12


def _finite(x, key, source, nonneg=False, positive=False):
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ModelError(f"expected a number, got {x!r}", key, source) from None
    if not math.isfinite(v):
        raise ModelError(f"expected a finite number, got {x!r}", key, source)
    if abs(v) > MAX_MAGNITUDE:
        raise ModelError(f"{v:g} is out of range (|value| <= {MAX_MAGNITUDE:g} in SI units)", key, source)
    if nonneg and v < 0:
        raise ModelError(f"must be non-negative, got {v}", key, source)
    if positive and not v > 0:
        raise ModelError(f"must be positive, got {v}", key, source)
    return v


class ConstraintList(tuple):
    """The model's constraint elements (a tuple), also callable: ``model.constraints(q)``
    evaluates ``h(q)`` (shape ``(nc,)`` or ``(N, nc)``)."""

    def __new__(cls, items, model=None):
        obj = super().__new__(cls, items)
        obj._model = model
        return obj

    def __call__(self, q) -> np.ndarray:
        return self._model.kernels().con1(np.asarray(q, float))["h"]


class Model:
    """An immutable mechanism: a frame tree with bodies, forces and constraints.

    Build one with :class:`ModelBuilder` or :func:`vitraj.load_model`. Numeric
    methods (``mass_matrix``, ``lagrangian``, ``constraints(q)``) evaluate generated
    kernels, which are created on first use (see :attr:`kernels`).

    Each parameter is kept as the attribute of the same name (sequences as tuples;
    ``gravity`` as an array). The element types are those of :mod:`vitraj.model.elements`.

    Parameters
    ----------
    name : str
    gravity : sequence of 3 float
        Uniform gravitational acceleration (m/s^2), e.g. ``(0, -9.8, 0)``.
    frames : sequence of Frame
        The frame tree, parents before children.
    configs : sequence of Config
        The configuration variables; their order is the order of ``q`` (module
        docstring).
    bodies : sequence of Body
    dampings : sequence of Damping
    force_inputs : sequence of ForceInput
        Their order is the order of the input vector ``u``.
    config_springs : sequence of ConfigSpring
    point_springs : sequence of PointSpring
    constraints : sequence of DistanceConstraint, PlaneConstraint or PointConstraint
        Their rows, in this order, make ``h(q)`` (:attr:`constraint_names`).
    source : str
        The model file, or ``"<builder>"``.
    config_limits : dict, optional
        Joint limits of dynamic configurations: name -> (lower, upper) [rad or m]
        (for the optimizer's constraints; not part of the mechanics, so not hashed).
    stand : str, optional
        The stand this model is played on (a stand file path as the model file gives
        it, relative to the model file); see :meth:`stand_path`.
    """

    def __init__(self, name, gravity, frames, configs, bodies, dampings, force_inputs,
                 config_springs, point_springs, constraints, source="<builder>", config_limits=None,
                 stand=None):
        self.name = name
        self.source = source
        self.config_limits = dict(config_limits or {})
        self.stand = stand
        self._gravity = tuple(float(g) for g in gravity)
        self.frames = tuple(frames)
        self.configs = tuple(configs)
        self.bodies = tuple(bodies)
        self.dampings = tuple(dampings)
        self.force_inputs = tuple(force_inputs)
        self.config_springs = tuple(config_springs)
        self.point_springs = tuple(point_springs)
        self.constraints = ConstraintList(constraints, self)
        self._frame_index = {f.name: i for i, f in enumerate(self.frames)}
        self._config_index = {c.name: i for i, c in enumerate(self.configs)}
        self._kernels = {}

    # ------------------------------------------------------------------ names
    @property
    def gravity(self) -> np.ndarray:
        return np.array(self._gravity)

    @property
    def config_names(self) -> list:
        return [c.name for c in self.configs]

    @property
    def dynamic_names(self) -> list:
        return [c.name for c in self.configs if c.kind == "dynamic"]

    @property
    def kinematic_names(self) -> list:
        return [c.name for c in self.configs if c.kind == "kinematic"]

    @property
    def input_names(self) -> list:
        return [f.name for f in self.force_inputs]

    @property
    def constraint_names(self) -> list:
        """One name per scalar constraint row (``name`` or ``name.x`` for multi-row)."""
        out = []
        for c in self.constraints:
            if c.size == 1:
                out.append(c.name)
            else:
                out.extend(f"{c.name}.{a}" for a in c.axes)
        return out

    @property
    def nq(self) -> int:
        return len(self.configs)

    @property
    def nd(self) -> int:
        return len(self.dynamic_names)

    @property
    def nk(self) -> int:
        return len(self.kinematic_names)

    @property
    def nu(self) -> int:
        return len(self.force_inputs)

    @property
    def nc(self) -> int:
        return sum(c.size for c in self.constraints)

    @property
    def dynamic_indices(self) -> np.ndarray:
        return np.array([i for i, c in enumerate(self.configs) if c.kind == "dynamic"], dtype=int)

    @property
    def kinematic_indices(self) -> np.ndarray:
        return np.array([i for i, c in enumerate(self.configs) if c.kind == "kinematic"], dtype=int)

    def config_index(self, name: str) -> int:
        """Index in ``q`` of a configuration.

        Parameters
        ----------
        name : str
            A configuration name (:attr:`config_names`).

        Returns
        -------
        int

        Raises
        ------
        KeyError
            The model has no such configuration (the message lists those it has).
        """
        try:
            return self._config_index[name]
        except KeyError:
            raise KeyError(f"model {self.name!r} has no configuration {name!r}; "
                           f"it has {self.config_names}") from None

    def frame(self, name: str) -> Frame:
        """The frame called ``name``.

        Parameters
        ----------
        name : str
            A frame name (not ``"world"``).

        Returns
        -------
        Frame

        Raises
        ------
        KeyError
            The model has no such frame.
        """
        return self.frames[self._frame_index[name]]

    # -------------------------------------------------------------- structure
    def path(self, frame_name: str) -> list:
        """Configuration indices on the path from the world to ``frame_name``, root first.

        Parameters
        ----------
        frame_name : str

        Returns
        -------
        list of int
            Indices into ``q`` of the configurations that move the frame.
        """
        out = []
        name = frame_name
        while name != WORLD:
            f = self.frames[self._frame_index[name]]
            if f.config is not None:
                out.append(self._config_index[f.config])
            name = f.parent
        return out[::-1]

    def damping_vector(self) -> np.ndarray:
        """Damping coefficient per configuration, shape (nq,)."""
        c = np.zeros(self.nq)
        for d in self.dampings:
            c[self._config_index[d.config]] += d.coefficient
        return c

    def input_matrix(self) -> np.ndarray:
        """Generalized force per unit input, shape (nq, nu): ``F = B u``."""
        B = np.zeros((self.nq, self.nu))
        for j, f in enumerate(self.force_inputs):
            B[self._config_index[f.config], j] = 1.0
        return B

    def symbolic(self):
        """The Lagrangian, constraints and generalized forces as sympy expressions in this
        model's configuration symbols (:func:`vitraj.symbolic.expressions.symbolic_model`),
        for transcribing the mechanics into another tool."""
        from ..symbolic.expressions import symbolic_model  # local import: model/ stays below symbolic/

        return symbolic_model(self)

    def stand_path(self):
        """The default stand file (:attr:`stand` resolved against the model file's
        folder), or None."""
        if self.stand is None:
            return None
        from pathlib import Path

        p = Path(self.stand)
        if not p.is_absolute() and self.source not in ("<builder>", None):
            p = Path(self.source).parent / p
        return p

    def description(self) -> dict:
        """A canonical, JSON-serializable description (used for hashing and caching)."""
        return {
            "name": self.name,
            "gravity": list(self._gravity),
            "frames": [asdict(f) for f in self.frames],
            "configs": [asdict(c) for c in self.configs],
            "bodies": [asdict(b) for b in self.bodies],
            "dampings": [asdict(d) for d in self.dampings],
            "force_inputs": [asdict(f) for f in self.force_inputs],
            "config_springs": [asdict(s) for s in self.config_springs],
            "point_springs": [asdict(s) for s in self.point_springs],
            "constraints": [dict(type=type(c).__name__, **asdict(c)) for c in self.constraints],
        }

    def hash(self) -> str:
        """SHA-256 of the canonical description: equal models hash equal."""
        text = json.dumps(self.description(), sort_keys=True, default=float)
        return hashlib.sha256(text.encode()).hexdigest()

    # ---------------------------------------------------------------- kernels
    def kernels(self, backend: str = "auto"):
        """The generated numeric kernels of this model (created, or loaded from the
        on-disk cache, on first use).

        Parameters
        ----------
        backend : {"auto", "c", "numpy"}
            ``"auto"``: C when a compiler works, else numpy; the chosen one is
            ``kernels().backend``.

        Returns
        -------
        vitraj.symbolic.kernels.Kernels
        """
        from ..symbolic.kernels import get_kernels  # local import: model/ stays below symbolic/

        key = backend
        if key not in self._kernels:
            k = get_kernels(self, backend)
            self._kernels[key] = k
            self._kernels[k.backend] = k
        return self._kernels[key]

    def mass_matrix(self, q) -> np.ndarray:
        """Mass matrix over all configurations, shape (nq, nq) (or (N, nq, nq)).

        Parameters
        ----------
        q : array (nq,) or (N, nq)
            Configuration(s).
        """
        q = np.asarray(q, dtype=float)
        return self.kernels().lag2(q, np.zeros_like(q))["Ldqdq"]

    def lagrangian(self, q, dq) -> float:
        """``L = T - V`` (kinetic minus gravitational and spring potential), J.

        Parameters
        ----------
        q, dq : array (nq,) or (N, nq)
            Configuration(s) and velocities.

        Returns
        -------
        float or ndarray (N,)
        """
        return self.kernels().lag2(np.asarray(q, float), np.asarray(dq, float))["L"]

    def constraint_values(self, q) -> np.ndarray:
        """``h(q)``, shape (nc,) or (N, nc) (the same as calling ``model.constraints(q)``).

        Parameters
        ----------
        q : array (nq,) or (N, nq)
            Configuration(s).
        """
        return self.constraints(q)

    def to_pinocchio(self):
        """The equivalent ``pinocchio.Model`` (see :func:`vitraj.model.pinocchio_io.to_pinocchio`)."""
        from .pinocchio_io import to_pinocchio

        return to_pinocchio(self)

    def __repr__(self):
        return (f"Model({self.name!r}: {self.nd} dynamic, {self.nk} kinematic, "
                f"{self.nu} inputs, {self.nc} constraints)")


class ModelBuilder:
    """Assemble a :class:`Model` step by step; every call validates its arguments.

    Every ``add_*`` call returns the builder, so that calls chain, and raises
    :class:`ModelError` (naming the key and the reason) for a bad argument. Points,
    where strings, springs and constraints attach, are given as a frame name (its
    origin), as ``(frame, [x, y, z])`` (m, frame coordinates) or as a
    :class:`~vitraj.model.elements.Point`. Conventions: :mod:`vitraj.model.elements`.

    Parameters
    ----------
    name : str
        The model's name.
    gravity : sequence of 3 float
        Uniform gravitational acceleration (m/s^2).
    source : str
        The model file being read, named in error messages (default ``"<builder>"``).
    stand : str or path, optional
        The stand file the model is played on (:attr:`Model.stand`).

    Raises
    ------
    ModelError
        ``gravity`` is not 3 finite numbers.

    Examples
    --------
    A point mass of 1 kg on a 1 m rod (every call returns the builder):

    >>> model = (ModelBuilder("pendulum", gravity=(0, -9.8, 0))
    ...          .add_frame("theta", "world", "rz", config="theta")
    ...          .add_frame("bob", "theta", "ty", value=-1.0)
    ...          .add_body("bob", "bob", mass=1.0)
    ...          .build())
    >>> model.config_names
    ['theta']
    >>> model.mass_matrix([0.3])  # m l^2
    array([[1.]])
    """

    def __init__(self, name: str, gravity=(0.0, 0.0, -9.81), source: str = "<builder>", stand=None):
        self.name = str(name)
        self.source = source
        self.stand = None if stand is None else str(stand)
        self._limits: dict[str, tuple[float, float]] = {}
        try:
            gravity = tuple(gravity)
        except TypeError:
            raise ModelError(f"gravity must be 3 numbers (m/s^2), got {gravity!r}", "gravity", source) from None
        if len(gravity) != 3:
            raise ModelError(f"gravity must have 3 components, got {len(gravity)}", "gravity", source)
        self.gravity = tuple(_finite(g, f"gravity[{i}]", source) for i, g in enumerate(gravity))
        self._frames: list[Frame] = []
        self._frame_names = {WORLD}
        self._configs: list[tuple[str, str]] = []  # (name, kind) in declaration order
        self._config_kind: dict[str, str] = {}
        self._config_frame: dict[str, str] = {}
        self.bodies: list[Body] = []
        self.dampings: list[Damping] = []
        self.force_inputs: list[ForceInput] = []
        self.config_springs: list[ConfigSpring] = []
        self.point_springs: list[PointSpring] = []
        self.constraints: list = []
        self._names: set = set()

    def _err(self, key, reason):
        raise ModelError(reason, key, self.source)

    def _new_name(self, key, name):
        """Names are unique within their kind (frames, configurations, bodies, ...)."""
        if not isinstance(name, str) or not name:
            self._err(key, f"a name must be a non-empty string, got {name!r}")
        ns = key.split(".")[0] + (".config" if key.endswith(".config") else "")
        if (ns, name) in self._names:
            self._err(key, f"duplicate name {name!r}")
        self._names.add((ns, name))

    def _point(self, key, p) -> Point:
        if isinstance(p, Point):
            frame, xyz = p.frame, p.xyz
        elif isinstance(p, str):
            frame, xyz = p, (0.0, 0.0, 0.0)
        else:
            try:
                frame, xyz = p
            except (TypeError, ValueError):
                self._err(key, f"a point is a frame name or (frame, [x, y, z]), got {p!r}")
        if frame not in self._frame_names:
            self._err(key, f"unknown frame {frame!r}")
        xyz = self._vec3(key, xyz)
        return Point(frame, xyz)

    def _vec3(self, key, v):
        try:
            items = list(v)
        except TypeError:
            self._err(key, f"expected 3 numbers, got {v!r}")
        if len(items) != 3:
            self._err(key, f"expected 3 numbers, got {len(items)}")
        return tuple(_finite(x, f"{key}[{i}]", self.source) for i, x in enumerate(items))

    # ------------------------------------------------------------------ tree
    def add_frame(self, name, parent, kind, value=0.0, config=None, kinematic=False,
                  xyz=(0.0, 0.0, 0.0), R=None, rpy=None, limits=None):
        """Add a frame with one primitive transform.

        Parameters
        ----------
        name, parent : str
            Frame name (unique) and parent frame (``"world"`` or an earlier frame).
        kind : {"tx", "ty", "tz", "rx", "ry", "rz", "const"}
        value : float
            Constant value of a ``t*``/``r*`` frame without ``config``.
        config : str, optional
            Name of a new configuration variable driving this frame.
        kinematic : bool
            Whether that configuration is kinematic (perfectly controlled).
        limits : (float, float), optional
            ``(lower, upper)`` of a dynamic configuration (rad or m; ``-inf`` / ``inf``
            for an open side): a joint limit the optimizer keeps
            (:class:`~vitraj.optimize.constraints.ConfigurationLimits`). Kinematic
            configurations are limited by their stand instead.
        xyz, R, rpy
            Translation and rotation (3x3 ``R`` or URDF roll-pitch-yaw) of a
            ``"const"`` frame: ``g = Trans(xyz) Rot(R)``.
        """
        key = f"frames.{name}"
        if name == WORLD:
            self._err(key, "'world' is the root frame's reserved name")
        self._new_name(key, name)
        if parent not in self._frame_names:
            self._err(f"{key}.parent", f"unknown parent frame {parent!r} (frames must be "
                      "declared after their parent)")
        if kind not in PRIMITIVES:
            self._err(f"{key}.kind", f"unknown primitive {kind!r}; expected one of {PRIMITIVES}")
        if kind == "const":
            if config is not None:
                self._err(f"{key}.config", "a 'const' frame cannot have a configuration")
            from .elements import rpy_matrix
            Rm = np.eye(3)
            if R is not None and rpy is not None:
                self._err(f"{key}", "give R or rpy, not both")
            if rpy is not None:
                Rm = rpy_matrix(self._vec3(f"{key}.rpy", rpy))
            elif R is not None:
                try:
                    Rm = np.asarray(R, dtype=float).reshape(3, 3)
                except (TypeError, ValueError):
                    self._err(f"{key}.R", "expected a 3x3 matrix of numbers")
                if not np.all(np.isfinite(Rm)) or np.abs(Rm.T @ Rm - np.eye(3)).max() > 1e-9 \
                        or np.linalg.det(Rm) < 0:
                    self._err(f"{key}.R", "not a rotation matrix (orthonormal, det +1)")
            frame = Frame(name, parent, kind, xyz=self._vec3(f"{key}.xyz", xyz), R=as_tuple33(Rm))
        else:
            if config is not None:
                self._new_name(f"{key}.config", config)
                self._configs.append((config, "kinematic" if kinematic else "dynamic"))
                self._config_kind[config] = "kinematic" if kinematic else "dynamic"
                self._config_frame[config] = name
            if limits is not None:
                if config is None or kinematic:
                    self._err(f"{key}.limits", "limits apply to a dynamic configuration (a kinematic one is "
                                               "limited by its stand)")
                try:
                    lo, hi = (float(v) for v in limits)
                except (TypeError, ValueError):
                    self._err(f"{key}.limits", f"expected [lower, upper], got {limits!r}")
                if np.isnan(lo) or np.isnan(hi) or not lo < hi:
                    self._err(f"{key}.limits", f"lower must be below upper, got {limits!r}")
                self._limits[config] = (lo, hi)
            # a driven frame's value is its configuration: store 0 so equal models hash equal
            frame = Frame(name, parent, kind, value=0.0 if config is not None else
                          _finite(value, f"{key}.value", self.source), config=config)
        self._frames.append(frame)
        self._frame_names.add(name)
        return self

    # --------------------------------------------------------------- content
    def add_body(self, name, frame, mass, com=(0.0, 0.0, 0.0), inertia=None):
        """Attach a rigid body to a frame.

        Parameters
        ----------
        name : str
            Unique body name.
        frame : str
            The frame it moves with (not ``"world"``).
        mass : float
            Mass (kg), >= 0.
        com : sequence of 3 float
            Centre of mass (m, frame coordinates).
        inertia : array (3, 3) or (3,), optional
            Inertia about the centre of mass in frame axes (kg m^2): a symmetric
            positive semi-definite matrix, or its 3 principal values; None for a point
            mass.

        Returns
        -------
        ModelBuilder
        """
        key = f"bodies.{name}"
        self._new_name(key, name)
        if frame == WORLD:
            self._err(f"{key}.frame", "a body cannot be attached to the fixed world frame")
        if frame not in self._frame_names:
            self._err(f"{key}.frame", f"unknown frame {frame!r}")
        m = _finite(mass, f"{key}.mass", self.source, nonneg=True)
        if inertia is None:
            I = np.zeros((3, 3))
        else:
            try:
                arr = np.asarray(inertia, dtype=float)
            except (TypeError, ValueError):
                self._err(f"{key}.inertia", f"expected numbers, got {inertia!r}")
            if arr.shape == (3,):
                arr = np.diag(arr)
            if arr.shape != (3, 3):
                self._err(f"{key}.inertia", f"expected 3 principal values or a 3x3 matrix, got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                self._err(f"{key}.inertia", "non-finite value")
            if np.abs(arr - arr.T).max() > 1e-12 * max(1.0, np.abs(arr).max()):
                self._err(f"{key}.inertia", "inertia matrix must be symmetric")
            ev = np.linalg.eigvalsh(arr)
            tol = 1e-12 * max(1.0, ev.max())
            if ev.min() < -tol:
                self._err(f"{key}.inertia", f"inertia must be positive semi-definite (eigenvalues {ev})")
            # planar models often give only the relevant moment (e.g. diag(0, 0, Izz)),
            # which breaks the triangle inequality; the kinetic energy formula used by
            # the generated kernels is exact for any symmetric inertia, so accept it.
            I = arr
        self.bodies.append(Body(name, frame, m, self._vec3(f"{key}.com", com), as_tuple33(I)))
        return self

    def _config(self, key, name, kind=None):
        if name not in self._config_kind:
            self._err(key, f"unknown configuration {name!r}")
        if kind is not None and self._config_kind[name] != kind:
            self._err(key, f"configuration {name!r} must be {kind}")
        return name

    def add_damping(self, config, coefficient):
        """Viscous damping ``F = -c dq`` on a configuration.

        Parameters
        ----------
        config : str
            The configuration.
        coefficient : float
            ``c`` >= 0 (N s/m or N m s/rad).

        Returns
        -------
        ModelBuilder
        """
        self._config(f"damping.{config}", config)
        self.dampings.append(Damping(config, _finite(coefficient, f"damping.{config}", self.source, nonneg=True)))
        return self

    def add_force_input(self, name, config):
        """An actuated generalized force ``F = u`` (named input) on a dynamic configuration.

        Parameters
        ----------
        name : str
            Unique input name; inputs take the columns of ``u`` in declaration order.
        config : str
            A dynamic configuration (``u`` in N on a translation, N m on a rotation).

        Returns
        -------
        ModelBuilder
        """
        self._new_name(f"inputs.{name}", name)
        self._config(f"inputs.{name}.config", config, "dynamic")
        self.force_inputs.append(ForceInput(name, config))
        return self

    def add_config_spring(self, name, config, stiffness, neutral=0.0):
        """A linear spring ``V = k/2 (q - q0)^2`` on a configuration.

        Parameters
        ----------
        name : str
            Unique spring name.
        config : str
            The configuration ``q``.
        stiffness : float
            ``k`` >= 0 (N/m or N m/rad).
        neutral : float
            ``q0`` (m or rad).

        Returns
        -------
        ModelBuilder
        """
        key = f"springs.{name}"
        self._new_name(key, name)
        self._config(f"{key}.config", config)
        self.config_springs.append(ConfigSpring(name, config,
                                                _finite(stiffness, f"{key}.stiffness", self.source, nonneg=True),
                                                _finite(neutral, f"{key}.neutral", self.source)))
        return self

    def add_point_spring(self, name, a, b, stiffness, neutral=0.0):
        """A linear spring ``V = k/2 (|p_a - p_b| - L0)^2`` between two points.

        Parameters
        ----------
        name : str
            Unique spring name.
        a, b : point
            The end points (class docstring).
        stiffness : float
            ``k`` >= 0 (N/m).
        neutral : float
            Rest length ``L0`` (m); it must be positive, which keeps ``V`` smooth.

        Returns
        -------
        ModelBuilder
        """
        key = f"springs.{name}"
        self._new_name(key, name)
        L0 = _finite(neutral, f"{key}.neutral", self.source, nonneg=True)
        if L0 == 0:
            self._err(f"{key}.neutral", "a point spring needs a positive rest length "
                      "(|p_a - p_b| is not differentiable at zero); use a distance of 0 via a constraint instead")
        self.point_springs.append(PointSpring(name, self._point(f"{key}.a", a), self._point(f"{key}.b", b),
                                              _finite(stiffness, f"{key}.stiffness", self.source, nonneg=True), L0))
        return self

    def add_distance_constraint(self, name, a, b, length=None, length_config=None):
        """``|p_a - p_b|^2 = L^2``: a rod of fixed ``length`` or a string whose length is
        the kinematic configuration ``length_config``.

        The squared form gives the multiplier units of N/m (:mod:`vitraj.model.elements`).

        Parameters
        ----------
        name : str
            Unique constraint name.
        a, b : point
            The end points (class docstring).
        length : float, optional
            ``L`` (m), > 0.
        length_config : str, optional
            A kinematic configuration that is ``L``. Give exactly one of ``length`` and
            ``length_config``.

        Returns
        -------
        ModelBuilder
        """
        key = f"constraints.{name}"
        self._new_name(key, name)
        if (length is None) == (length_config is None):
            self._err(key, "give exactly one of length or length_config")
        if length_config is not None:
            self._config(f"{key}.length_config", length_config, "kinematic")
            c = DistanceConstraint(name, self._point(f"{key}.a", a), self._point(f"{key}.b", b),
                                   length_config=length_config)
        else:
            c = DistanceConstraint(name, self._point(f"{key}.a", a), self._point(f"{key}.b", b),
                                   length=_finite(length, f"{key}.length", self.source, positive=True))
        self.constraints.append(c)
        return self

    def add_plane_constraint(self, name, point, origin, normal=(0.0, 0.0, 1.0)):
        """Point on the plane through ``origin`` with ``normal``: ``n . (p - o) = 0``.

        Parameters
        ----------
        name : str
            Unique constraint name.
        point : point
            The constrained point (class docstring).
        origin : point
            A point of the plane; the plane moves with its frame.
        normal : sequence of 3 float
            The plane's normal in the coordinates of ``origin``'s frame (non-zero;
            normalized).

        Returns
        -------
        ModelBuilder
        """
        key = f"constraints.{name}"
        self._new_name(key, name)
        n = np.array(self._vec3(f"{key}.normal", normal))
        if np.linalg.norm(n) == 0:
            self._err(f"{key}.normal", "normal must be non-zero")
        self.constraints.append(PlaneConstraint(name, self._point(f"{key}.point", point),
                                                self._point(f"{key}.origin", origin),
                                                as_tuple3(n / np.linalg.norm(n))))
        return self

    def add_point_constraint(self, name, a, b, axes="xyz"):
        """Two points coincide along the given world axes: ``e_i . (p_a - p_b) = 0``.

        Parameters
        ----------
        name : str
            Unique constraint name.
        a, b : point
            The two points (class docstring).
        axes : str
            Distinct letters of ``"xyz"``, one constraint row each (e.g. ``"xy"`` in a
            plane).

        Returns
        -------
        ModelBuilder
        """
        key = f"constraints.{name}"
        self._new_name(key, name)
        if not isinstance(axes, str) or not axes or any(a_ not in "xyz" for a_ in axes) \
                or len(set(axes)) != len(axes):
            self._err(f"{key}.axes", f"axes must be distinct letters from 'xyz', got {axes!r}")
        self.constraints.append(PointConstraint(name, self._point(f"{key}.a", a),
                                                self._point(f"{key}.b", b), axes))
        return self

    # ----------------------------------------------------------------- build
    def build(self) -> Model:
        """Validate the whole tree and return the immutable :class:`Model`."""
        if not self._configs:
            self._err("frames", "the model has no configuration variables")
        # depth-first order of frames (children in declaration order)
        children: dict[str, list[Frame]] = {}
        for f in self._frames:
            children.setdefault(f.parent, []).append(f)
        ordered: list[Frame] = []
        stack = list(reversed(children.get(WORLD, [])))
        while stack:
            f = stack.pop()
            ordered.append(f)
            stack.extend(reversed(children.get(f.name, [])))
        configs = [Config(f.config, self._config_kind[f.config], f.name) for f in ordered if f.config]
        # every dynamic configuration must carry inertia somewhere below it
        model = Model(self.name, self.gravity, ordered, configs, self.bodies, self.dampings,
                      self.force_inputs, self.config_springs, self.point_springs, self.constraints,
                      self.source, config_limits=self._limits, stand=self.stand)
        M_ok = _massive_configs(model)
        for c in configs:
            if c.kind == "dynamic" and c.name not in M_ok:
                self._err(f"frames.{c.frame}.config",
                          f"dynamic configuration {c.name!r} moves no mass (its mass matrix row is zero); "
                          "add a body below it or make it kinematic")
        return model


def _massive_configs(model: Model) -> set:
    """Names of configurations that have a body with mass or inertia below them."""
    out = set()
    for b in model.bodies:
        if b.mass > 0 or np.abs(np.asarray(b.inertia)).max() > 0:
            for i in model.path(b.frame):
                out.add(model.configs[i].name)
    return out
