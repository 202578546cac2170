"""Retargeting by kinematics: a performer's segment directions onto a model's.

A *retarget* names pairs of segments. A performer segment is two joints of a BVH
skeleton (usually a joint and its child, e.g. ``LeftArm -> LeftForeArm``; the
second may be ``"End Site"``, the first joint's End Site); a model segment is two
points on the model's frames (e.g. the shoulder and the elbow of the marionette).
For every time step the model's dynamic configurations are solved so that the
model's segment directions best match the performer's (weighted least squares,
damped Gauss-Newton over the model's kinematics, warm-started from the previous
step and also restarted with the joints at rest, the lower cost kept), optionally
with the root's position and heading (scaled by body height). A retargeted joint
that turns more than :data:`JUMP_RAD` in one step is warned about
(:class:`~vitraj.animation.errors.RetargetWarning`, naming it, the time and the size).
The result is the same :class:`~vitraj.animation.mapping.DesiredTrajectory` a
channel :class:`~vitraj.animation.mapping.Mapping` gives, so the optimizer does
not change; the channel map stays for clips whose joints already are the model's.

The mathematics (residuals, Jacobians, rest-pose calibration, heading) is in
docs/motion-capture.md, section 2; equation numbers below refer to it.

Conventions
-----------
* Performer vectors are in the clip's file axes and units; they are turned into
  the model's world axes by the rotation ``A`` that takes the performer's
  ``forward`` and ``up`` axes onto the model's (eq. (5)), and scaled by
  ``scale`` (model metres per file unit; default model height / performer height).
* Heading: the performer's heading ``H`` is the twist of the root joint's world
  rotation about the performer's up axis (radians, counter-clockwise seen from
  above), unwrapped over time. With ``[root] heading`` the model's heading
  configuration follows ``rest + H(k) - H(0)`` and the directions are turned by
  ``-H(0)`` about the up axis (the performer's facing at the first step counts as
  forward, the turning after it is kept); without it, each step's directions are
  turned by ``-H(k)``, so the model keeps facing forward while the performer
  turns. The root position likewise follows the performer's displacement from
  the first step, turned by ``-H(0)`` and scaled: the model starts at its rest
  position and heading.
* Rest-pose calibration (eq. (7)): per pair the smallest rotation ``C_i`` that
  takes the performer's direction in the calibration pose (a chosen clip frame,
  or the skeleton's zero pose; its own heading removed) onto the model's
  direction in its rest configuration; the target of pair ``i`` at step ``k`` is
  ``C_i A d_i(k)`` (``d_i(k)`` with the heading removed as above).
  Choose a calibration pose in which the performer stands as the marionette
  rests (arms down for a hanging marionette).
* Cost per step (½ convention, eq. (3)): ``½ Σ_i w_i |d_i(q) - t_i|² + ½ w_p Σ_a
  (q_a - p_a)² + ½ w_h (q_h - h)² + ½ w_r |q_M - q_rest,M|²`` over the retargeted
  configurations ``q_M`` (those that move a model segment point, and the root
  configurations); ``|d - t| = 2 sin(θ/2)`` for unit vectors at angle ``θ``.
* Units: radians, metres; errors are reported in degrees.

Retarget file (``*.retarget.toml``)
-----------------------------------
::

    version = 1                   # optional; only 1 is defined
    name = "walk_marionette3d"    # optional
    description = "..."           # optional
    translation = "auto"          # optional: BVH convention, "auto" | "add" | "replace"

    [performer]                   # optional
    up = "+y"                     # the clip's up axis (default "+y", the BVH custom)
    forward = "+z"                # where the zero pose faces (default "+z")
    root = "Hips"                 # joint of the body's position and heading (default: the clip's root)
    height = 170.0                # file units (default: the zero pose's extent along up)

    [model]                       # optional
    up = "+z"                     # default "+z"
    forward = "+x"                # default "+x"
    height = 0.88                 # m (default: extent of the model's points along up at rest)

    [calibration]                 # optional
    frame = 0                     # clip frame (0-based) matching the model's rest pose;
                                  # omitted: the skeleton's zero pose
    [calibration.rest]            # the model's rest configuration; others 0
    torso_z = 0.4

    [root]                        # optional
    position = ["torso_x", "torso_y", "torso_z"]   # translations along the model's x, y, z ("" skips one)
    position_weight = 1.0         # per m^2
    heading = "torso_yaw"         # a rotation about the model's up axis
    heading_weight = 1.0          # per rad^2
    scale = "height"              # or a number: model m per file unit

    [solver]                      # optional; values shown are the defaults
    regularization = 1e-3         # w_r, per rad^2, toward the rest pose
    damping = 1e-3                # Levenberg-Marquardt damping after a step that failed
    tolerance = 1e-5              # on the largest step of a configuration [rad or m]
    max_iterations = 50           # per time step

    [[pair]]                      # at least one
    name = "left upper arm"       # optional (default "pair[i]")
    performer = ["LeftArm", "LeftForeArm"]     # two joints, or a joint and "End Site"
    model = ["l_shoulder", { frame = "l_elbow_pos", xyz = [0, 0, 0] }]   # two points
    weight = 1.0                  # >= 0 (default 1)
    calibrate = true              # default true; false: C_i = identity

    [defaults]                    # optional; as in a mapping file
    weight = 100.0                # tracking weight of a retargeted configuration
    free_weight = 0.01
    free_nominal = 0.0            # (a free configuration's default nominal is its rest value)

    [weights]                     # optional: tracking weight per retargeted configuration
    torso_x = 1.0

    [free.l_hand_string_x]        # optional: free configurations, as in a mapping file
    nominal = 0.13
    weight = 0.01

Malformed files raise :class:`~vitraj.animation.errors.AnimationFileError` naming
the file, the key (e.g. ``pair[2].performer[1]``) and the reason; names unknown to
the clip or the model are reported when the retarget is applied to them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..dynamics.kinematics import PointKinematics
from ..model.elements import Point
from ._toml import Checker, describe, parse_toml_text, read_toml_file
from .bvh import BVH
from .errors import AnimationFileError, RetargetWarning
from .mapping import (
    DEFAULT_FREE_NOMINAL,
    DEFAULT_FREE_WEIGHT,
    DEFAULT_WEIGHT,
    DesiredTrajectory,
    FreeConfig,
    parse_defaults,
    parse_free_tables,
)
from .resample import check_span

__all__ = [
    "END_SITE",
    "SegmentPair",
    "RootSpec",
    "Retarget",
    "RetargetResult",
    "load_retarget",
    "parse_retarget",
    "retarget_from_dict",
    "retarget",
    "axes_rotation",
    "model_height",
    "JUMP_RAD",
    "HALF_TURN_DEG",
]

#: A retargeted joint that turns more than this in one step [rad] is warned about
#: (50 rad/s at dt = 0.01 s; the real clips' largest otherwise is 0.1 rad, an elbow).
JUMP_RAD = 0.5

#: The second joint of a performer segment that means "the first joint's End Site".
END_SITE = "End Site"


@dataclass(frozen=True)
class SegmentPair:
    """One performer segment and the model segment that follows its direction.

    Parameters
    ----------
    name : str
    performer : tuple of str
        ``(joint, joint)`` of the skeleton, or ``(joint, END_SITE)``.
    model : tuple of Point
        Start and end point on the model (:class:`vitraj.model.elements.Point`).
    weight : float
        ``w_i >= 0`` of the pair's direction residual.
    calibrate : bool
        Apply the rest-pose calibration rotation (module docstring).
    key : str
        Key path in its file.
    """

    name: str
    performer: tuple
    model: tuple
    weight: float = 1.0
    calibrate: bool = True
    key: str = ""


@dataclass(frozen=True)
class RootSpec:
    """The root's position and heading on the model.

    Parameters
    ----------
    position : tuple of str
        Three configuration names (``""`` to skip one) that translate the model
        along its world x, y and z axes.
    position_weight : float
        Per m^2.
    heading : str
        A configuration that turns the model about its up axis (``""``: none).
    heading_weight : float
        Per rad^2.
    scale : float or None
        Model metres per performer file unit; ``None``: model height / performer height.
    """

    position: tuple = ("", "", "")
    position_weight: float = 1.0
    heading: str = ""
    heading_weight: float = 1.0
    scale: float | None = None


_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
         "+z": (0, 0, 1), "-z": (0, 0, -1)}


def axes_rotation(performer_forward, performer_up, model_forward, model_up) -> np.ndarray:
    """The rotation ``A`` (3x3) that takes the performer's forward and up axes onto the
    model's (eq. (5)): ``A = [f_m, u_m x f_m, u_m] [f_p, u_p x f_p, u_p]^T``.

    Parameters
    ----------
    performer_forward, performer_up, model_forward, model_up : str or array_like
        Axes like ``"+z"`` or 3-vectors; forward and up must be orthogonal.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    def frame(f, u):
        f = np.asarray(_AXES.get(f, f) if isinstance(f, str) else f, dtype=float)
        u = np.asarray(_AXES.get(u, u) if isinstance(u, str) else u, dtype=float)
        f, u = f / np.linalg.norm(f), u / np.linalg.norm(u)
        if abs(f @ u) > 1e-9:
            raise ValueError("forward and up axes must be orthogonal")
        return np.column_stack([f, np.cross(u, f), u])

    return frame(model_forward, model_up) @ frame(performer_forward, performer_up).T


def _rotation_about(axis, angle) -> np.ndarray:
    """Rotation matrices about a unit ``axis`` by ``angle`` (array), shape angle.shape + (3, 3)."""
    a = np.asarray(angle, dtype=float)
    k = np.asarray(axis, dtype=float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _smallest_rotation(u, v) -> np.ndarray:
    """The rotation by the smallest angle taking unit ``u`` onto unit ``v`` (eq. (7));
    for opposite vectors a half turn about an axis perpendicular to ``u``."""
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    c = float(np.clip(u @ v, -1.0, 1.0))
    axis = np.cross(u, v)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        e = np.eye(3)[int(np.argmin(np.abs(u)))]
        axis = np.cross(u, e)
        return _rotation_about(axis / np.linalg.norm(axis), np.pi)
    return _rotation_about(axis / s, np.arctan2(s, c))


def _twist_angle(R, axis) -> np.ndarray:
    """Swing-twist decomposition: the twist angle of rotation matrices ``R`` (..., 3, 3)
    about a unit ``axis`` (eq. (6)), in (-pi, pi]."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    quat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()      # (x, y, z, w)
    ang = 2.0 * np.arctan2(quat[:, :3] @ np.asarray(axis, float), quat[:, 3])
    return np.angle(np.exp(1j * ang)).reshape(shape)


# ----------------------------------------------------------- model kinematics
def model_height(model, q, up=(0.0, 0.0, 1.0)) -> float:
    """Extent [m] along ``up`` of the model's body: the origins of the frames that a
    dynamic configuration moves, and the model end of every constraint on them
    (string hooks), at the configuration ``q``."""
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    dyn = set(int(i) for i in model.dynamic_indices)
    kin = set(int(i) for i in model.kinematic_indices)
    names = [f.name for f in model.frames
             if set(model.path(f.name)) & dyn and not set(model.path(f.name)) & kin]
    pts = [Point(n) for n in names]
    for c in model.constraints:
        for pt in (getattr(c, "a", None), getattr(c, "b", None), getattr(c, "point", None)):
            if pt is not None and pt.frame in names:
                pts.append(Point(pt.frame, tuple(pt.xyz)))
    if not pts:
        return 0.0
    P, _ = PointKinematics(model, pts, []).evaluate(q, jacobian=False)
    h = P @ up
    return float(h.max() - h.min())


# ------------------------------------------------------------------ the spec
class Retarget:
    """A retarget: segment pairs, root, calibration and weights (module docstring).

    Parameters
    ----------
    pairs : sequence of SegmentPair
    root : RootSpec
    performer_axes, model_axes : tuple of str
        ``(forward, up)``.
    performer_root : str, optional
        Joint of the body's position and heading (default: the clip's first root).
    performer_height, model_height_m : float, optional
        Explicit heights (file units, m).
    calibration_frame : int or None
        Clip frame of the calibration pose; ``None``: the skeleton's zero pose.
    rest : dict
        The model's rest configuration (name -> value; others 0).
    regularization, damping, tolerance, max_iterations
        Solver settings (module docstring).
    weight, free_weight, free_nominal : float
        Tracking-weight defaults (as in a mapping file).
    weights : dict
        Tracking weight per retargeted configuration.
    free : sequence of FreeConfig
    translation : {"auto", "add", "replace"}
        BVH convention of the clips this retarget is meant for.
    name, description, source : str
    """

    def __init__(self, pairs: Sequence[SegmentPair], root: RootSpec = RootSpec(), *,
                 performer_axes=("+z", "+y"), model_axes=("+x", "+z"),
                 performer_root: str | None = None, performer_height: float | None = None,
                 model_height_m: float | None = None, calibration_frame: int | None = None,
                 rest: dict | None = None, regularization: float = 1e-3, damping: float = 1e-3,
                 tolerance: float = 1e-5, max_iterations: int = 50,
                 weight: float = DEFAULT_WEIGHT, free_weight: float = DEFAULT_FREE_WEIGHT,
                 free_nominal: float = DEFAULT_FREE_NOMINAL, weights: dict | None = None,
                 free: Sequence[FreeConfig] = (), translation: str = "auto",
                 name: str = "", description: str = "", source: str | None = None):
        if not pairs:
            raise AnimationFileError(source, "missing: give at least one [[pair]]", key="pair")
        self.pairs = tuple(pairs)
        self.root = root
        self.performer_axes = tuple(performer_axes)
        self.model_axes = tuple(model_axes)
        self.performer_root = performer_root
        self.performer_height = performer_height
        self.model_height = model_height_m
        self.calibration_frame = calibration_frame
        self.rest = dict(rest or {})
        self.regularization = float(regularization)
        self.damping = float(damping)
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.weight = float(weight)
        self.free_weight = float(free_weight)
        self.free_nominal = float(free_nominal)
        self.weights = dict(weights or {})
        self.free = {f.config: f for f in free}
        self.translation = translation
        self.name = name
        self.description = description
        self.source = source
        try:
            self.A = axes_rotation(*self.performer_axes, *self.model_axes)
        except ValueError as exc:
            raise AnimationFileError(source, str(exc), key="performer") from None

    def __repr__(self):
        return f"Retarget({self.name!r}: {len(self.pairs)} pairs)"

    def _err(self, key, reason):
        return AnimationFileError(self.source, reason, key=key)

    # ------------------------------------------------------------ checking
    def check_clip(self, clip: BVH):
        """Raise AnimationFileError (file, key, reason) for joints the clip lacks."""
        names = clip.joint_names
        shown = names if len(names) <= 40 else names[:40] + ["..."]
        for i, p in enumerate(self.pairs):
            key = p.key or f"pair[{i}]"
            for k, j in enumerate(p.performer):
                if k == 1 and j == END_SITE:
                    if clip.joint(p.performer[0]).end_site is None:
                        raise self._err(f"{key}.performer[1]", f"joint {p.performer[0]!r} has no End Site")
                elif j not in names:
                    raise self._err(f"{key}.performer[{k}]", f"unknown joint {j!r}; the clip has {shown}")
            if p.performer[0] == p.performer[1]:
                raise self._err(f"{key}.performer", "the two joints must differ")
        if self.performer_root is not None and self.performer_root not in names:
            raise self._err("performer.root", f"unknown joint {self.performer_root!r}; the clip has {shown}")
        if self.calibration_frame is not None and not (0 <= self.calibration_frame < clip.n_frames):
            raise self._err("calibration.frame", f"frame {self.calibration_frame} is not in the clip "
                                                 f"(frames 0..{clip.n_frames - 1})")

    def check_model(self, model):
        """Raise AnimationFileError for frames or configurations the model lacks, or a
        root configuration that does not move the model along its axis."""
        frames = {f.name for f in model.frames} | {"world"}
        cfg = list(model.config_names)
        dyn = set(model.dynamic_names)
        for i, p in enumerate(self.pairs):
            key = p.key or f"pair[{i}]"
            for k, pt in enumerate(p.model):
                if pt.frame not in frames:
                    raise self._err(f"{key}.model[{k}]", f"unknown frame {pt.frame!r} of model {model.name!r}")
            if p.model[0] == p.model[1]:
                raise self._err(f"{key}.model", "the two points must differ")
        for name in self.rest:
            if name not in cfg:
                raise self._err(f"calibration.rest.{name}", f"unknown configuration {name!r}; the model has {cfg}")
        q = self.rest_configuration(model)
        G = model.kernels().frames(q)["G"]
        index = {f.name: i for i, f in enumerate(model.frames)}
        up = self._model_up()
        for a, name in enumerate(self.root.position):
            if not name:
                continue
            key = f"root.position[{a}]"
            if name not in dyn:
                raise self._err(key, f"{name!r} is not a dynamic configuration of model {model.name!r}")
            f = model.frame(model.configs[model.config_index(name)].frame)
            axis = G[index[f.name]][:, :3] @ np.asarray(f.axis) if f.is_translation else None
            if axis is None or abs(axis[a] - 1.0) > 1e-9:
                raise self._err(key, f"{name!r} must translate the model along world {'xyz'[a]}")
        if self.root.heading:
            name = self.root.heading
            if name not in dyn:
                raise self._err("root.heading", f"{name!r} is not a dynamic configuration of model {model.name!r}")
            f = model.frame(model.configs[model.config_index(name)].frame)
            axis = G[index[f.name]][:, :3] @ np.asarray(f.axis) if f.is_rotation else None
            if axis is None or abs(axis @ up - 1.0) > 1e-9:
                raise self._err("root.heading", f"{name!r} must turn the model about its up axis")
        for name in list(self.weights) + list(self.free):
            if name not in cfg:
                key = f"weights.{name}" if name in self.weights else f"free.{name}"
                raise self._err(key, f"unknown configuration {name!r}; the model has {cfg}")

    def _model_up(self):
        u = np.asarray(_AXES[self.model_axes[1]], dtype=float)
        return u

    def _performer_up(self):
        return np.asarray(_AXES[self.performer_axes[1]], dtype=float)

    def rest_configuration(self, model) -> np.ndarray:
        """The model's rest configuration (``[calibration.rest]``, others 0)."""
        q = np.zeros(model.nq)
        for name, v in self.rest.items():
            q[model.config_index(name)] = v
        return q

    def retargeted_configs(self, model) -> list:
        """Indices of the configurations the retarget solves for: the dynamic ones that
        move a point of a model segment, and the root configurations."""
        dyn = set(int(i) for i in model.dynamic_indices)
        out = set()
        for p in self.pairs:
            for pt in p.model:
                if pt.frame != "world":
                    out |= set(model.path(pt.frame)) & dyn
        for name in list(self.root.position) + [self.root.heading]:
            if name:
                out.add(model.config_index(name))
        return sorted(out)


@dataclass
class RetargetResult:
    """What :func:`retarget` produced.

    Attributes
    ----------
    desired : DesiredTrajectory
    targets, directions : ndarray, shape (N+1, n_pairs, 3)
        Target and achieved unit directions of the model segments (world axes).
    errors_deg : ndarray, shape (N+1, n_pairs)
        Angle between them [deg].
    rms_error_deg : float
        Over all steps and pairs.
    rms_error_by_pair_deg : dict
    calibration_deg : dict
        Angle of each pair's calibration rotation [deg].
    scale, performer_height, model_height : float
        Model m per file unit; heights (file units, m).
    heading : ndarray, shape (N+1,)
        Performer heading ``H`` [rad], unwrapped.
    iterations : int
        Gauss-Newton iterations over all steps.
    time_s : float
        Wall time of the solve (kernels already loaded).
    pair_names : tuple of str
    warnings : list of str
        What :class:`~vitraj.animation.errors.RetargetWarning` said (also warned).
    """

    desired: DesiredTrajectory
    targets: np.ndarray
    directions: np.ndarray
    errors_deg: np.ndarray
    rms_error_deg: float
    rms_error_by_pair_deg: dict
    calibration_deg: dict
    scale: float
    performer_height: float
    model_height: float
    heading: np.ndarray
    iterations: int
    time_s: float
    pair_names: tuple = field(default=())
    warnings: list = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-ready numbers."""
        return {"warnings": list(self.warnings), "rms_error_deg": self.rms_error_deg, "rms_error_by_pair_deg": self.rms_error_by_pair_deg,
                "max_error_deg": float(self.errors_deg.max()), "calibration_deg": self.calibration_deg,
                "scale_m_per_unit": self.scale, "performer_height": self.performer_height,
                "model_height_m": self.model_height, "iterations": self.iterations,
                "time_s": self.time_s, "steps": int(self.desired.N)}


def _performer_points(clip: BVH, pairs, frames_values: np.ndarray):
    """World positions (T, n_pairs, 2, 3) of the performer segments' ends, and the root's
    world transforms, for frame values ``frames_values`` (T, n_channels)."""
    c = BVH(clip.joints, clip.frame_time, frames_values, translation=clip.translation)
    W = c.world_transforms()                                          # (T, nj, 4, 4)
    out = np.empty((len(frames_values), len(pairs), 2, 3))
    for i, p in enumerate(pairs):
        a = clip.joint_index(p.performer[0])
        out[:, i, 0] = W[:, a, :3, 3]
        if p.performer[1] == END_SITE:
            out[:, i, 1] = W[:, a, :3, 3] + np.einsum("tij,j->ti", W[:, a, :3, :3], clip.joints[a].end_site)
        else:
            out[:, i, 1] = W[:, clip.joint_index(p.performer[1]), :3, 3]
    return out, W


def _jumps(model, M, qM, tau, start, time_scale, source) -> list:
    """One line per retargeted rotation that turns more than :data:`JUMP_RAD` in a step:
    the joint, the (first) time, the size and how often."""
    out = []
    of = f"{Path(source).name}: " if source else ""
    for c, j in enumerate(M):
        frame = model.frame(model.configs[j].frame)
        if not frame.is_rotation or len(tau) < 2:
            continue
        step = np.abs(np.diff(qM[:, c]))
        big = np.flatnonzero(step > JUMP_RAD)
        if not big.size:
            continue
        k = int(big[np.argmax(step[big])])
        clip_t = start + tau[k] / time_scale
        more = f" ({big.size} such jumps, the first at {tau[big[0]]:.2f} s)" if big.size > 1 else ""
        out.append(f"{of}retargeted {model.config_names[j]} jumps by {step[k]:.2f} rad ({np.degrees(step[k]):.0f} deg) "
                   f"in one step at {tau[k]:.2f} s of the run (clip time {clip_t:.2f} s){more}: its segment "
                   "directions there fit two poses about equally (e.g. a head tilted sideways on a neck without "
                   "roll), and the desired motion switches between them")
    return out


#: A pair whose calibration turns more than this [deg] is warned about: the performer's
#: segment points away from the model's in the calibration pose, as a wrong forward axis
#: or a pair's joints swapped make it (180 deg); a limb bent a right angle in the
#: calibration pose against a straight one at rest is a legitimate 90 deg.
HALF_TURN_DEG = 135.0


def _half_turns(spec, C, source) -> list:
    """One line per pair whose calibration rotation is over :data:`HALF_TURN_DEG`."""
    out = []
    of = f"{Path(source).name}: " if source else ""
    for i, (p, c) in enumerate(zip(spec.pairs, C)):
        deg = float(np.degrees(np.arccos(np.clip((np.trace(c) - 1) / 2, -1, 1))))
        if deg > HALF_TURN_DEG:
            where = f" ({spec.source})" if spec.source else ""
            out.append(f"{of}pair {p.name!r}{where}: its calibration turns the performer's segment "
                       f"{p.performer[0]} -> {p.performer[1]} by {deg:.0f} deg onto the model's, so in the "
                       "calibration pose they point apart: the performer's forward or up axis "
                       f"(performer.forward = {spec.performer_axes[0]!r}, up = {spec.performer_axes[1]!r}) "
                       f"or the order of the pair's joints ({p.key or f'pair[{i}]'}.performer) is likely wrong")
    return out


def _warn(notes) -> list:
    import warnings

    for note in notes:
        warnings.warn(note, RetargetWarning, stacklevel=3)
    return list(notes)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def retarget(clip: BVH, spec: Retarget, model, dt: float, duration: float | None = None, *,
             start: float = 0.0, time_scale: float = 1.0) -> RetargetResult:
    """Retarget a clip onto a model: the desired trajectory of its configurations.

    Parameters
    ----------
    clip : BVH
    spec : Retarget
    model : Model
    dt : float
        Time step [s].
    duration : float, optional
        ``T`` [s], a whole number of steps; default: the rest of the clip.
    start : float
        Clip time at ``t = 0`` [s].
    time_scale : float
        Stretch factor (2 = twice as slow; see :mod:`~vitraj.animation.resample`).

    Returns
    -------
    RetargetResult

    Raises
    ------
    AnimationFileError
        Unknown joints, frames or configurations (naming the retarget file and key);
        a span outside the clip or a clip too short (naming the clip).
    """
    spec.check_clip(clip)
    spec.check_model(model)
    M = spec.retargeted_configs(model)
    for name in spec.free:
        if model.config_index(name) in M:
            raise spec._err(f"free.{name}", f"configuration {name!r} is retargeted and cannot also be free")
    for name in spec.weights:
        if model.config_index(name) not in M:
            raise spec._err(f"weights.{name}", f"configuration {name!r} is not retargeted (it is free)")
    if clip.n_frames < 2:
        raise AnimationFileError(clip.source, f"the clip has {clip.n_frames} frame(s); a run needs at least 2")
    # channel values on the time grid (degrees, rotations unwrapped), then kinematics
    anim = clip.to_animation(radians=False, unwrap=True)
    tau, src = check_span(anim, dt, duration, start=start, time_scale=time_scale, source=clip.source)
    # the splines through the frames the span reads only: frames before the start (a
    # capture's reference pose at frame 0) do not shape the motion
    values = anim.window(src[0], src[-1]).evaluate(src)
    P, W = _performer_points(clip, spec.pairs, values)
    up_p = spec._performer_up()
    root = clip.joint_index(spec.performer_root) if spec.performer_root else 0
    heading = np.unwrap(_twist_angle(W[:, root, :3, :3], up_p))

    # calibration pose of the performer and its own heading H_cal (0 for the zero pose)
    if spec.calibration_frame is None:
        R0, ends = clip.rest_positions()
        Pc = np.empty((len(spec.pairs), 2, 3))
        for i, p in enumerate(spec.pairs):
            a = clip.joint_index(p.performer[0])
            Pc[i, 0] = R0[a]
            Pc[i, 1] = ends[p.performer[0]] if p.performer[1] == END_SITE else R0[clip.joint_index(p.performer[1])]
        H_cal = 0.0
    else:
        Pc, Wc = _performer_points(clip, spec.pairs, clip.frames[[spec.calibration_frame]])
        Pc = Pc[0]
        H_cal = float(_twist_angle(Wc[0, root, :3, :3], up_p))
    # a segment between two joints at the same point has no direction to follow
    lengths = np.linalg.norm(np.concatenate([P[:, :, 1] - P[:, :, 0], (Pc[:, 1] - Pc[:, 0])[None]]), axis=-1)
    scale_p = max(float(np.abs(P).max()), 1e-300)
    for i, pair in enumerate(spec.pairs):
        if lengths[:, i].min() <= 1e-9 * scale_p:
            of = f" of {clip.source}" if clip.source else ""
            raise spec._err(f"pair[{i}].performer", f"joints {pair.performer[0]!r} and {pair.performer[1]!r}{of} "
                            "are at the same point, so the segment has no direction: pair another joint (or the "
                            "End Site) with the first")
    # the motion is taken relative to the first step: the model starts at its rest
    # position and heading (eq. (8)); H_ref is the performer's heading there
    H_ref = float(heading[0])
    root_ref = W[0, root, :3, 3]

    # heights and scale
    q_rest = spec.rest_configuration(model)
    up_m = spec._model_up()
    h_perf = spec.performer_height or clip.rest_height("XYZ"[int(np.argmax(np.abs(up_p)))])
    h_model = spec.model_height or model_height(model, q_rest, up_m)
    scale = spec.root.scale if spec.root.scale is not None else h_model / h_perf

    # performer directions in the model's axes, heading removed (eq. (5), (6)): by the
    # first step's heading when the model turns with the performer, else by each step's
    A = spec.A
    turn = _rotation_about(up_p, -(np.full(len(tau), H_ref) if spec.root.heading else heading))
    d_perf = np.einsum("ij,tjk,tpk->tpi", A, turn, _unit(P[:, :, 1] - P[:, :, 0]))
    d_cal = _unit(np.einsum("ij,jk,pk->pi", A, _rotation_about(up_p, -H_cal), Pc[:, 1] - Pc[:, 0]))

    # model side
    points = [pt for p in spec.pairs for pt in p.model]
    kin = PointKinematics(model, points, M)
    P_rest, _ = kin.evaluate(q_rest, jacobian=False)
    d_rest = _unit(P_rest[1::2] - P_rest[0::2])
    C = np.array([_smallest_rotation(d_cal[i], d_rest[i]) if p.calibrate else np.eye(3)
                  for i, p in enumerate(spec.pairs)])
    targets = np.einsum("pij,tpj->tpi", C, d_perf)

    # root targets (eq. (8))
    root_rows = []       # (column in M, target values over time, weight)
    disp = scale * np.einsum("ij,jk,tk->ti", A, _rotation_about(up_p, -H_ref), W[:, root, :3, 3] - root_ref)
    for a, name in enumerate(spec.root.position):
        if name:
            j = model.config_index(name)
            root_rows.append((M.index(j), q_rest[j] + disp[:, a], spec.root.position_weight))
    if spec.root.heading:
        j = model.config_index(spec.root.heading)
        root_rows.append((M.index(j), q_rest[j] + heading - H_ref, spec.root.heading_weight))

    w_pair = np.sqrt(np.array([p.weight for p in spec.pairs]))
    w_root = np.sqrt(np.array([w for _, _, w in root_rows]))
    root_cols = np.array([c for c, _, _ in root_rows], dtype=int)
    w_reg = np.sqrt(spec.regularization)
    nM = len(M)

    # the root and regularization rows are linear in q_M: their part of the normal
    # equations is constant (H_lin), their residual a selection of q_M
    root_target = np.column_stack([v for _, v, _ in root_rows]) if root_rows else np.zeros((len(tau), 0))
    H_lin = w_reg ** 2 * np.eye(nM)
    H_lin[root_cols, root_cols] += w_root ** 2

    def residual(q, k):
        """Direction residuals (n_pairs*3,), directions, their Jacobian, and the linear
        rows' residuals (root, regularization)."""
        Pq, J = kin.evaluate(q)
        seg = Pq[1::2] - Pq[0::2]
        L = np.linalg.norm(seg, axis=1)
        d = seg / L[:, None]
        r = (w_pair[:, None] * (d - targets[k])).ravel()
        Jseg = J[1::2] - J[0::2]                                        # (np, 3, nM)
        # (I - d d^T) Jseg / L, weighted
        Jd = (Jseg - d[:, :, None] * np.einsum("pi,pim->pm", d, Jseg)[:, None, :]) \
            * (w_pair / L)[:, None, None]
        qm = q[M]
        lin = np.concatenate([w_root * (qm[root_cols] - root_target[k]), w_reg * (qm - q_rest[M])])
        return r, d, Jd.reshape(-1, nM), lin, qm

    def normal_equations(r, Jd, lin, qm):
        g = Jd.T @ r
        g[root_cols] += w_root * lin[:len(root_cols)]
        g += w_reg * lin[len(root_cols):]
        return Jd.T @ Jd + H_lin, g

    def solve(q, k):
        """Damped Gauss-Newton from ``q`` at step ``k``: (q, directions, cost, iterations)."""
        mu = 0.0                    # Gauss-Newton (w_r > 0 keeps J^T J definite); damped once a step fails
        r, d, Jd, lin, qm = residual(q, k)
        cost = r @ r + lin @ lin
        its = 0
        for _ in range(spec.max_iterations):
            H, g = normal_equations(r, Jd, lin, qm)
            while True:
                step = np.linalg.solve(H + mu * eye, -g)
                qt = q.copy()
                qt[M] += step
                rt, dt_, Jt, lt, qmt = residual(qt, k)
                ct = rt @ rt + lt @ lt
                if ct <= cost or mu > 1e12:
                    break
                mu = max(10.0 * mu, spec.damping)
            its += 1
            small = np.abs(step).max() <= spec.tolerance
            if ct <= cost:
                q, r, d, Jd, lin, qm, cost = qt, rt, dt_, Jt, lt, qmt, ct
                mu = mu / 3.0 if mu > 1e-12 else 0.0
            if small or mu > 1e12:
                break
        return q, d, cost, its

    # the joints (not the root) restart from the rest pose at every step as well: a
    # direction alone does not tell some poses apart (a head up through a yaw-pitch neck:
    # (yaw, pitch) and (yaw + pi, -pitch)), and the warm start alone can drift onto the
    # far branch and stay there; the lower cost, which the regularization toward rest
    # decides between such twins, wins (docs/motion-capture.md, section 2)
    joints = np.array([j not in set(root_cols.tolist()) for j in range(nM)])
    # ... by a margin, so that twins about equally far from rest (a neck turned +-90 deg)
    # do not take turns: the regularization's difference between a joint at 3 pi/4 and
    # its twin at pi/4 (cost here is twice eq. (3))
    switch = spec.regularization * (np.pi ** 2 / 2.0)
    t0 = time.perf_counter()
    n1 = len(tau)
    qM = np.empty((n1, nM))
    dirs = np.empty_like(targets)
    q = q_rest.copy()
    iterations = 0
    eye = np.eye(nM)
    for k in range(n1):
        if k >= 2:                  # warm start: the previous step, extrapolated linearly
            q[M] = 2.0 * qM[k - 1] - qM[k - 2]
        q, d, cost, its = solve(q, k)
        iterations += its
        if k >= 1 and joints.any():
            cold = q.copy()
            cold[np.asarray(M)[joints]] = q_rest[np.asarray(M)[joints]]
            qc, dc, cc, its = solve(cold, k)
            iterations += its
            if cc < cost - switch:
                q, d, cost = qc, dc, cc
        qM[k] = q[M]
        dirs[k] = d
    elapsed = time.perf_counter() - t0
    notes = _half_turns(spec, C, clip.source) + _jumps(model, M, qM, tau, start, time_scale, clip.source)

    # the desired trajectory: solved columns with spline derivatives, free ones nominal
    cfg = list(model.config_names)
    nq = len(cfg)
    qd = np.empty((n1, nq))
    dq = np.zeros_like(qd)
    ddq = np.zeros_like(qd)
    weights = np.empty(nq)
    mapped = np.zeros(nq, dtype=bool)
    for j, name in enumerate(cfg):
        f = spec.free.get(name)
        qd[:, j] = f.nominal if f and f.nominal is not None else (spec.rest.get(name, spec.free_nominal))
        weights[j] = f.weight if f and f.weight is not None else spec.free_weight
    mapped[M] = True
    qd[:, M] = qM
    if n1 >= 3:
        from scipy.interpolate import CubicSpline

        spline = CubicSpline(tau, qM, axis=0)
        dq[:, M] = spline(tau, 1)
        ddq[:, M] = spline(tau, 2)
    else:
        dq[:, M] = np.gradient(qM, tau, axis=0)
    for j in M:
        weights[j] = spec.weights.get(cfg[j], spec.weight)
    channels = tuple("retarget" if m else "" for m in mapped)
    desired = DesiredTrajectory(t=tau.copy(), q=qd, dq=dq, weights=weights, mapped=mapped,
                                config_names=tuple(cfg), ddq=ddq, channels=channels)
    err = np.degrees(np.arccos(np.clip(np.einsum("tpi,tpi->tp", dirs, targets), -1.0, 1.0)))
    names = tuple(p.name for p in spec.pairs)
    cal = {n: float(np.degrees(np.arccos(np.clip((np.trace(c) - 1) / 2, -1, 1)))) for n, c in zip(names, C)}
    return RetargetResult(desired=desired, targets=targets, directions=dirs, errors_deg=err,
                          rms_error_deg=float(np.sqrt(np.mean(err ** 2))),
                          rms_error_by_pair_deg={n: float(np.sqrt(np.mean(e ** 2))) for n, e in zip(names, err.T)},
                          calibration_deg=cal, scale=float(scale), performer_height=float(h_perf),
                          model_height=float(h_model), heading=heading, iterations=iterations,
                          time_s=elapsed, pair_names=names, warnings=_warn(notes))


# ------------------------------------------------------------------ reading
_TOP = {"version", "name", "description", "translation", "performer", "model", "calibration", "root",
        "solver", "pair", "defaults", "weights", "free"}
_PERFORMER = {"up", "forward", "root", "height"}
_MODEL = {"up", "forward", "height"}
_CALIBRATION = {"frame", "rest"}
_ROOT = {"position", "position_weight", "heading", "heading_weight", "scale"}
_SOLVER = {"regularization", "damping", "tolerance", "max_iterations"}
_PAIR = {"name", "performer", "model", "weight", "calibrate"}


def load_retarget(path) -> Retarget:
    """Read a retarget TOML file (format in the module docstring).

    Raises
    ------
    AnimationFileError
        Naming the file and the line (TOML syntax) or key, and the reason.
    """
    return retarget_from_dict(read_toml_file(path), source=str(Path(path)))


def parse_retarget(text: str, source: str | None = None) -> Retarget:
    """Parse retarget TOML text."""
    return retarget_from_dict(parse_toml_text(text, source), source=source)


def _point(c: Checker, value, where: str) -> Point:
    if isinstance(value, str):
        return Point(value)
    c.table(value, where)
    c.known_keys(value, {"frame", "xyz"}, where)
    frame = c.string(value, "frame", where)
    xyz = c.vector(value["xyz"], f"{where}.xyz", 3) if "xyz" in value else [0.0, 0.0, 0.0]
    return Point(frame, tuple(xyz))


def _axis(c: Checker, table, name, where, default):
    return c.string(table, name, where, default=default, choices=tuple(_AXES))


def retarget_from_dict(data: dict, source: str | None = None) -> Retarget:
    """Build a :class:`Retarget` from parsed TOML data (format in the module docstring)."""
    c = Checker(source)
    name, description, translation = c.header(data, _TOP)

    perf = c.table(data.get("performer", {}), "performer")
    c.known_keys(perf, _PERFORMER, "performer")
    p_axes = (_axis(c, perf, "forward", "performer", "+z"), _axis(c, perf, "up", "performer", "+y"))
    p_root = c.string(perf, "root", "performer", default=None)
    p_height = c.number(perf, "height", "performer", None, nonneg=True)
    mod = c.table(data.get("model", {}), "model")
    c.known_keys(mod, _MODEL, "model")
    m_axes = (_axis(c, mod, "forward", "model", "+x"), _axis(c, mod, "up", "model", "+z"))
    m_height = c.number(mod, "height", "model", None, nonneg=True)
    for key, (f, u) in (("performer", p_axes), ("model", m_axes)):
        if f[1] == u[1]:
            raise c.error(f"{key}.up", f"up ({u}) and forward ({f}) must be different axes")
    if p_height == 0 or m_height == 0:
        raise c.error("performer.height" if p_height == 0 else "model.height", "must be > 0")

    cal = c.table(data.get("calibration", {}), "calibration")
    c.known_keys(cal, _CALIBRATION, "calibration")
    frame = c.integer(cal["frame"], "calibration.frame", nonneg=True) if "frame" in cal else None
    rest_t = c.table(cal.get("rest", {}), "calibration.rest")
    rest = {k: c.as_number(v, f"calibration.rest.{k}") for k, v in rest_t.items()}

    rt = c.table(data.get("root", {}), "root")
    c.known_keys(rt, _ROOT, "root")
    position = ("", "", "")
    if "position" in rt:
        pos = rt["position"]
        if not isinstance(pos, list) or len(pos) != 3 or not all(isinstance(x, str) for x in pos):
            raise c.error("root.position", f"expected 3 configuration names (\"\" to skip one), got {describe(pos)}")
        position = tuple(pos)
    scale = None
    if "scale" in rt:
        if rt["scale"] != "height":
            scale = c.as_number(rt["scale"], "root.scale", nonzero=True)
            if scale < 0:
                raise c.error("root.scale", "must be > 0 or \"height\"")
    root = RootSpec(position=position,
                    position_weight=c.number(rt, "position_weight", "root", 1.0, nonneg=True),
                    heading=c.string(rt, "heading", "root", default=""),
                    heading_weight=c.number(rt, "heading_weight", "root", 1.0, nonneg=True),
                    scale=scale)

    sv = c.table(data.get("solver", {}), "solver")
    c.known_keys(sv, _SOLVER, "solver")
    regularization = c.number(sv, "regularization", "solver", 1e-3, nonneg=True)
    damping = c.number(sv, "damping", "solver", 1e-3, nonneg=True)
    tolerance = c.number(sv, "tolerance", "solver", 1e-5, nonneg=True)
    max_iter = c.integer(sv["max_iterations"], "solver.max_iterations", nonneg=True) if "max_iterations" in sv else 50
    if max_iter < 1:
        raise c.error("solver.max_iterations", "must be >= 1")

    if "pair" not in data:
        raise c.error("pair", "missing: give at least one [[pair]]")
    pairs = []
    for i, e in enumerate(c.array(data, "pair", "")):
        key = f"pair[{i}]"
        c.table(e, key)
        c.known_keys(e, _PAIR, key)
        for part in ("performer", "model"):
            if part not in e:
                raise c.error(f"{key}.{part}", "missing required value")
            if not isinstance(e[part], list) or len(e[part]) != 2:
                raise c.error(f"{key}.{part}", f"expected two {'joint names' if part == 'performer' else 'points'}, "
                                               f"got {describe(e[part])}")
        for k, j in enumerate(e["performer"]):
            if not isinstance(j, str):
                raise c.error(f"{key}.performer[{k}]", f"expected a joint name, got {describe(j)}")
        if e["performer"][0] == END_SITE:
            raise c.error(f"{key}.performer[0]", f"{END_SITE!r} can only end a segment")
        pairs.append(SegmentPair(name=c.string(e, "name", key, default=key),
                                 performer=tuple(e["performer"]),
                                 model=tuple(_point(c, v, f"{key}.model[{k}]") for k, v in enumerate(e["model"])),
                                 weight=c.number(e, "weight", key, 1.0, nonneg=True),
                                 calibrate=c.boolean(e, "calibrate", key, default=True), key=key))

    w_map, w_free, nom_free = parse_defaults(c, data)
    wt = c.table(data.get("weights", {}), "weights")
    weights = {k: c.as_number(v, f"weights.{k}", nonneg=True) for k, v in wt.items()}
    free = parse_free_tables(c, data.get("free", {}), None, None)
    return Retarget(pairs, root, performer_axes=p_axes, model_axes=m_axes, performer_root=p_root,
                    performer_height=p_height, model_height_m=m_height, calibration_frame=frame, rest=rest,
                    regularization=regularization, damping=damping, tolerance=tolerance,
                    max_iterations=max_iter, weight=w_map, free_weight=w_free, free_nominal=nom_free,
                    weights=weights, free=free, translation=translation, name=name,
                    description=description, source=source)
