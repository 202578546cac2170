"""Pinocchio interop: export a vitraj model, import a URDF.

:func:`to_pinocchio` builds the equivalent :class:`pinocchio.Model` of a vitraj
model's frame tree; :func:`from_urdf` imports a URDF (through
``pinocchio.buildModelFromUrdf``) as a vitraj model.

Correspondence
--------------
* Each configuration frame (``tx``..``rz`` with a ``config``) becomes one pinocchio
  joint (``JointModelPX/PY/PZ``, ``JointModelRX/RY/RZ``) named after the
  configuration. Joints are added in ``model.configs`` order, so joint ``i + 1``
  is configuration ``i`` and pinocchio's ``q`` and ``v`` (``nq = nv = model.nq``)
  use exactly the order of ``model.config_names``. Kinematic configurations are
  ordinary joints in pinocchio.
* Constant frames (``const`` and ``t*``/``r*`` with a constant ``value``) become
  joint placements: the placement of a joint is the pose of its frame's parent
  relative to the nearest joint (or the universe) above it.
* Each body becomes a :class:`pinocchio.Inertia` (mass, centre of mass, inertia
  about the centre of mass) appended to the joint of its frame with the frame's
  placement relative to that joint.
* Each vitraj frame also becomes a pinocchio ``OP_FRAME`` of the same name (the
  vitraj ``"world"`` is pinocchio's ``"universe"``), and each joint gets a ``JOINT``
  frame.
* Gravity is set from ``model.gravity``; viscous damping goes to
  ``pinocchio.Model.damping``. Constraints, springs and force inputs have no
  pinocchio counterpart and are not exported.

With this, the pinocchio quantities equal the Lagrangian's derivatives from
``model.kernels().lag2(q, v)``: ``crba(q) = Ldqdq``, ``computeGeneralizedGravity(q) =
-Lq(q, 0)`` and ``rnea(q, v, 0) = Lqdq^T v - Lq(q, v)`` (springs excluded).
"""

from __future__ import annotations

import difflib
import re
from pathlib import Path

import numpy as np

from .elements import WORLD, rotation_about
from .model import Model, ModelBuilder, ModelError

__all__ = ["to_pinocchio", "from_urdf", "pinocchio_configuration", "pinocchio_velocity_indices"]

_JOINTS = {"tx": "JointModelPX", "ty": "JointModelPY", "tz": "JointModelPZ",
           "rx": "JointModelRX", "ry": "JointModelRY", "rz": "JointModelRZ"}


def _pin():
    try:
        import pinocchio
    except ImportError as exc:  # pragma: no cover - pin is a dependency
        raise ImportError("Pinocchio interop needs the 'pin' package (pip install pin)") from exc
    return pinocchio


def _primitive(pin, kind, value=0.0, xyz=None, R=None):
    """The SE3 of one primitive transform."""
    if kind == "const":
        return pin.SE3(np.asarray(R, dtype=float), np.asarray(xyz, dtype=float))
    axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[kind[1]]
    if kind[0] == "t":
        return pin.SE3(np.eye(3), value * np.array(axis))
    return pin.SE3(rotation_about(axis, value), np.zeros(3))


def to_pinocchio(model: Model):
    """The equivalent :class:`pinocchio.Model` of a vitraj model's frame tree.

    Parameters
    ----------
    model : Model

    Returns
    -------
    pinocchio.Model
        One joint per configuration, in ``model.config_names`` order (joint ``i + 1``
        is configuration ``i``; ``q`` and ``v`` are in that order), bodies as joint
        inertias, gravity set. Constraints, springs and inputs are not exported.
    """
    pin = _pin()
    pm = pin.Model()
    pm.name = model.name
    # for every frame: (pinocchio joint id it moves with, pose relative to that joint,
    # pinocchio frame id)
    where = {WORLD: (0, pin.SE3.Identity(), 0)}
    for fr in model.frames:
        pj, pose, pfid = where[fr.parent]
        if fr.config is not None:
            jm = getattr(pin, _JOINTS[fr.kind])()
            j = pm.addJoint(pj, jm, pose, fr.config)
            jfid = pm.addJointFrame(j, pfid)
            placement = pin.SE3.Identity()
            joint_id = j
            prev = jfid
        else:
            placement = pose * _primitive(pin, fr.kind, fr.value, fr.xyz, fr.R)
            joint_id = pj
            prev = pfid
        fid = pm.addFrame(pin.Frame(fr.name, joint_id, prev, placement, pin.FrameType.OP_FRAME))
        where[fr.name] = (joint_id, placement, fid)
    for b in model.bodies:
        j, pose, _ = where[b.frame]
        Y = pin.Inertia(float(b.mass), np.asarray(b.com, dtype=float), np.asarray(b.inertia, dtype=float))
        pm.appendBodyToJoint(j, Y, pose)
    pm.gravity = pin.Motion(np.asarray(model.gravity, dtype=float), np.zeros(3))
    if hasattr(pm, "damping"):
        pm.damping = np.asarray(model.damping_vector(), dtype=float)
    return pm


# --------------------------------------------------------------------------- URDF
def _rot_z_to(a) -> np.ndarray:
    """A rotation matrix R with R e_z = a (a unit)."""
    a = np.asarray(a, dtype=float)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, a))
    if c > 1 - 1e-15:
        return np.eye(3)
    if c < -1 + 1e-15:
        return rotation_about((1.0, 0.0, 0.0), np.pi)
    k = np.cross(z, a)
    return rotation_about(k / np.linalg.norm(k), np.arccos(np.clip(c, -1.0, 1.0)))


def _clean_rotation(R) -> np.ndarray:
    """Re-orthonormalize a rotation (SVD) so the builder's 1e-9 check passes."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:  # pragma: no cover - R is a rotation
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


_SUPPORTED = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
              "JointModelRUBX", "JointModelRUBY", "JointModelRUBZ",
              "JointModelRevoluteUnboundedUnaligned",
              "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}


def _joint_axis(pin, pm, j):
    """('r' | 't', unit axis in the joint frame) of a 1-dof joint, from its motion subspace."""
    jm = pm.joints[j]
    jd = jm.createData()
    q0 = pin.neutral(pm)[jm.idx_q:jm.idx_q + jm.nq]
    jm.calc(jd, q0)
    S = np.asarray(jd.S, dtype=float).reshape(6)
    lin, ang = S[:3], S[3:]
    if np.linalg.norm(lin) < 1e-12 and abs(np.linalg.norm(ang) - 1) < 1e-9:
        return "r", ang / np.linalg.norm(ang)
    if np.linalg.norm(ang) < 1e-12 and abs(np.linalg.norm(lin) - 1) < 1e-9:
        return "t", lin / np.linalg.norm(lin)
    return None, None  # pragma: no cover - filtered by _SUPPORTED


def from_urdf(path, kinematic=(), gravity=(0.0, 0.0, -9.81), name=None) -> Model:
    """Import a URDF as a vitraj model (through ``pinocchio.buildModelFromUrdf``).

    Revolute and continuous joints become rotation frames, prismatic joints
    translation frames; fixed joints are merged by pinocchio (their links' inertias
    join the moving parent, their links become constant frames). A joint axis that
    is not +x, +y or +z gets a constant frame rotating z onto the axis before an
    ``rz``/``tz`` frame and one rotating back after it, so the frame named after the
    joint always has the joint's own axes. Each URDF link (with its pinocchio
    placement) becomes a constant frame of the link's name (``<link>_link`` when a
    joint has that name), for attaching points.

    Parameters
    ----------
    path : str or os.PathLike
        The URDF file.
    kinematic : iterable of str
        Names of joints whose configurations are kinematic (perfectly controlled);
        the others are dynamic.
    gravity : 3 numbers
        Gravity of the model (a URDF has none), default ``(0, 0, -9.81)``.
    name : str, optional
        Model name; default the URDF robot name.

    Returns
    -------
    Model
        Configurations named after the joints, in pinocchio's joint order (a
        depth-first order of the URDF tree). Continuous joints have one angle
        (pinocchio uses ``cos, sin``; see :func:`pinocchio_configuration`).

    Raises
    ------
    ModelError
        Unreadable or invalid URDF, unsupported joint type (floating, planar, ...),
        unknown names in ``kinematic``, or a dynamic joint that moves no mass.
    """
    pin = _pin()
    src = str(path)
    if not Path(path).is_file():
        raise ModelError("no such URDF file", "", src)
    try:
        pm = pin.buildModelFromUrdf(src)
    except Exception as exc:  # pinocchio raises ValueError/RuntimeError with urdfdom's text
        msg = " ".join(str(exc).split())
        raise ModelError(f"cannot read the URDF: {msg}", "", src) from None
    joint_names = list(pm.names)[1:]
    kin = list(kinematic)
    for k in kin:
        if k not in joint_names:
            m = difflib.get_close_matches(k, joint_names, n=1)
            hint = f"; did you mean {m[0]!r}?" if m else ""
            raise ModelError(f"no joint named {k!r} in the URDF{hint} (joints: {', '.join(joint_names)})",
                             "kinematic", src)
    b = ModelBuilder(name or pm.name or Path(path).stem, gravity=gravity, source=src)
    used = {WORLD}

    def fresh(base):
        n, i = base, 2
        while n in used:
            n, i = f"{base}_{i}", i + 1
        used.add(n)
        return n

    joint_frame = {0: WORLD}
    cfg_frame = {}  # frame carrying a joint's configuration -> joint name
    used.update(joint_names)  # reserve joint names for the joints' own frames
    for j in range(1, pm.njoints):
        jm = pm.joints[j]
        jname = pm.names[j]
        key = f"joint[{jname}]"
        if jm.shortname() not in _SUPPORTED or jm.nv != 1:
            raise ModelError(f"unsupported joint type {jm.shortname()} (supported: revolute, continuous, "
                             "prismatic, fixed)", key, src)
        kind, axis = _joint_axis(pin, pm, j)
        M = pm.jointPlacements[j]
        parent = joint_frame[pm.parents[j]]
        aligned = [k for k in range(3) if abs(axis[k] - 1.0) < 1e-12]
        R0, p0 = np.asarray(M.rotation), np.asarray(M.translation)
        is_kin = jname in kin
        jframe = jname if jname != WORLD else fresh("world_joint")
        if aligned:
            prim = kind + "xyz"[aligned[0]]
            if not (np.allclose(R0, np.eye(3), atol=0, rtol=0) and not np.any(p0)):
                pf = fresh(f"{jname}_origin")
                b.add_frame(pf, parent, "const", xyz=p0, R=_clean_rotation(R0))
                parent = pf
            b.add_frame(jframe, parent, prim, config=jname, kinematic=is_kin)
            cfg_frame[jframe] = jname
        else:
            Ra = _rot_z_to(axis)
            pf = fresh(f"{jname}_origin")
            b.add_frame(pf, parent, "const", xyz=p0, R=_clean_rotation(R0 @ Ra))
            af = fresh(f"{jname}_{kind}z")
            b.add_frame(af, pf, kind + "z", config=jname, kinematic=is_kin)
            cfg_frame[af] = jname
            b.add_frame(jframe, af, "const", R=_clean_rotation(Ra.T))
        joint_frame[j] = jframe
    # links (BODY frames) as constant frames under their joint
    body_name = {}
    for fr in pm.frames:
        if fr.type != pin.FrameType.BODY:
            continue
        fn = fresh(fr.name if fr.name not in used else f"{fr.name}_link")
        P = fr.placement
        b.add_frame(fn, joint_frame[fr.parentJoint], "const", xyz=np.asarray(P.translation),
                    R=_clean_rotation(P.rotation))
        body_name.setdefault(fr.parentJoint, fr.name)
    for j in range(1, pm.njoints):
        Y = pm.inertias[j]
        I = np.asarray(Y.inertia, dtype=float)
        if Y.mass == 0 and not np.any(I):
            continue
        b.add_body(body_name.get(j, f"{pm.names[j]}_body"), joint_frame[j], float(Y.mass),
                   com=np.asarray(Y.lever, dtype=float), inertia=0.5 * (I + I.T))
    try:
        return b.build()
    except ModelError as exc:
        m = re.fullmatch(r"frames\.(.+)\.config", exc.key or "")
        key = f"joint[{cfg_frame.get(m.group(1), m.group(1))}]" if m else exc.key
        raise ModelError(exc.reason + " (a joint whose child links have no mass must be listed "
                         "in kinematic=...)", key, src) from None


# ------------------------------------------------------------------- q conversions
def pinocchio_configuration(pin_model, config_names, q) -> np.ndarray:
    """Pinocchio's ``q`` for a vitraj configuration vector.

    Joints are matched by name (``pin_model.names``); an unbounded (continuous)
    joint gets ``(cos, sin)`` of its angle. Pinocchio joints not in
    ``config_names`` keep their neutral value.

    Parameters
    ----------
    pin_model : pinocchio.Model
    config_names : list of str
        The vitraj configuration names (``model.config_names``).
    q : array_like, shape (len(config_names),)
    """
    pin = _pin()
    qp = pin.neutral(pin_model).copy()
    pos = {n: i for i, n in enumerate(config_names)}
    for j in range(1, pin_model.njoints):
        n = pin_model.names[j]
        if n not in pos:
            continue
        jm = pin_model.joints[j]
        x = float(q[pos[n]])
        if jm.nq == 2:
            qp[jm.idx_q:jm.idx_q + 2] = (np.cos(x), np.sin(x))
        else:
            qp[jm.idx_q] = x
    return qp


def pinocchio_velocity_indices(pin_model, config_names) -> np.ndarray:
    """``idx[i]``: index in pinocchio's ``v`` of vitraj configuration ``i`` (by name),
    so that ``v_pin[idx] = dq`` and ``M_vitraj = M_pin[np.ix_(idx, idx)]``."""
    ids = {pin_model.names[j]: pin_model.joints[j].idx_v for j in range(1, pin_model.njoints)}
    missing = [n for n in config_names if n not in ids]
    if missing:
        raise KeyError(f"pinocchio model has no joints {missing}")
    return np.array([ids[n] for n in config_names], dtype=int)
