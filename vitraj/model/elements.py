"""The elements a model is made of: frames, configurations, bodies, forces, constraints.

Conventions (once, for the whole package)
-----------------------------------------
* Units: SI throughout — metres, radians, kilograms, seconds, newtons.
* A model is a tree of frames rooted at the world frame ``"world"``. Each frame is one
  *primitive transform* relative to its parent: a translation along the parent's x, y
  or z axis (``"tx"``, ``"ty"``, ``"tz"``), a rotation about it (``"rx"``, ``"ry"``,
  ``"rz"``; right-handed, counter-clockwise positive), or a constant rigid offset
  (``"const"``: translation ``xyz`` followed by the rotation ``R``). The value of a
  primitive is either a constant or a configuration variable.
* A configuration variable is *dynamic* (its motion follows from the dynamics) or
  *kinematic* (perfectly controlled: string lengths, string-origin positions).
* A body is attached to a frame: mass, centre of mass in frame coordinates, and the
  full 3x3 inertia about the centre of mass in frame axes.
* Points (``frame``, local ``xyz``) are where strings, springs and constraints attach.
* Constraints are holonomic, ``h(q) = 0``. A distance constraint is written in squared
  form, ``h = |p_a - p_b|^2 - L^2`` (L a constant or a kinematic string-length
  variable), so its multiplier has units of N/m. Constraint forces enter the equations
  of motion as ``+ Dh(q)^T lambda``.
* Forces: viscous damping ``F_i = -c_i dq_i`` on a configuration; actuated generalized
  forces ``F_i = u_j`` (named inputs) on chosen configurations; linear springs are
  conservative and enter the potential energy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PRIMITIVES = ("tx", "ty", "tz", "rx", "ry", "rz", "const")
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
WORLD = "world"


@dataclass(frozen=True)
class Frame:
    """One primitive transform relative to ``parent``.

    Attributes
    ----------
    name, parent : str
        Frame names; the root parent is ``"world"``.
    kind : str
        One of ``PRIMITIVES``.
    value : float
        Constant value of a ``t*``/``r*`` primitive (ignored when ``config`` is set).
    config : str or None
        Name of the configuration variable that drives this frame.
    xyz : tuple of float
        Translation of a ``"const"`` frame.
    R : tuple of tuple of float
        Rotation matrix (row-major 3x3) of a ``"const"`` frame.
    """

    name: str
    parent: str
    kind: str
    value: float = 0.0
    config: str | None = None
    xyz: tuple = (0.0, 0.0, 0.0)
    R: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    @property
    def is_rotation(self) -> bool:
        return self.kind in ("rx", "ry", "rz")

    @property
    def is_translation(self) -> bool:
        return self.kind in ("tx", "ty", "tz")

    @property
    def axis(self) -> tuple:
        """Unit axis of a ``t*``/``r*`` primitive in parent coordinates."""
        return AXES[self.kind[1]]


@dataclass(frozen=True)
class Config:
    """A configuration variable: ``kind`` is ``"dynamic"`` or ``"kinematic"``."""

    name: str
    kind: str
    frame: str


@dataclass(frozen=True)
class Body:
    """A rigid body on ``frame``: mass (kg), centre of mass (frame coords, m) and
    inertia about the centre of mass in frame axes (kg m^2, symmetric 3x3)."""

    name: str
    frame: str
    mass: float
    com: tuple = (0.0, 0.0, 0.0)
    inertia: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Point:
    """A point fixed in ``frame`` at local coordinates ``xyz``."""

    frame: str
    xyz: tuple = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Damping:
    """Viscous damping ``F = -coefficient * dq`` on configuration ``config``."""

    config: str
    coefficient: float


@dataclass(frozen=True)
class ForceInput:
    """An actuated generalized force ``F = u`` named ``name`` on configuration ``config``."""

    name: str
    config: str


@dataclass(frozen=True)
class ConfigSpring:
    """Linear spring on a configuration: ``V = k/2 (q - q0)^2``."""

    name: str
    config: str
    stiffness: float
    neutral: float = 0.0


@dataclass(frozen=True)
class PointSpring:
    """Linear spring between two points: ``V = k/2 (|p_a - p_b| - L0)^2``."""

    name: str
    a: Point
    b: Point
    stiffness: float
    neutral: float = 0.0


@dataclass(frozen=True)
class DistanceConstraint:
    """``|p_a - p_b|^2 - L^2 = 0``; ``L`` is ``length`` or the kinematic variable
    ``length_config`` (a string)."""

    name: str
    a: Point
    b: Point
    length: float = 0.0
    length_config: str | None = None

    @property
    def size(self) -> int:
        return 1


@dataclass(frozen=True)
class PlaneConstraint:
    """Point ``point`` lies on the plane through ``origin`` with normal ``normal``
    (in the coordinates of ``origin.frame``): ``n . (p - o) = 0``."""

    name: str
    point: Point
    origin: Point
    normal: tuple = (0.0, 0.0, 1.0)

    @property
    def size(self) -> int:
        return 1


@dataclass(frozen=True)
class PointConstraint:
    """Two points coincide along the world axes ``axes`` (e.g. ``"xy"`` in a plane):
    ``e_i . (p_a - p_b) = 0`` for each axis i."""

    name: str
    a: Point
    b: Point
    axes: str = "xyz"

    @property
    def size(self) -> int:
        return len(self.axes)


CONSTRAINT_TYPES = (DistanceConstraint, PlaneConstraint, PointConstraint)


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rpy_matrix(rpy) -> np.ndarray:
    """Rotation matrix of roll-pitch-yaw angles (URDF convention: R = Rz(y) Ry(p) Rx(r))."""
    r, p, y = rpy
    return rotation_about((0, 0, 1), y) @ rotation_about((0, 1, 0), p) @ rotation_about((1, 0, 0), r)


def as_tuple3(v) -> tuple:
    return tuple(float(x) for x in np.asarray(v, dtype=float).reshape(3))


def as_tuple33(m) -> tuple:
    m = np.asarray(m, dtype=float).reshape(3, 3)
    return tuple(tuple(float(x) for x in row) for row in m)
