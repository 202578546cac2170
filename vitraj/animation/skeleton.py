"""A small keyframed humanoid skeleton, written as BVH by the project's own writer.

This generates ``models/wave_skeleton.bvh``, the motion-capture example the
project ships (it is the project's own output, not third-party capture data)::

    python -m vitraj.animation.skeleton [OUTPUT.bvh]

Skeleton (metres, BVH convention: y up, the character faces +z, so its left is
+x): a ``Torso`` root at the hips with 6 channels (position, then ZXY rotation),
a ``Head``, two-link arms (``*UpperArm``, ``*Forearm``) and two-link legs
(``*Thigh``, ``*Shin``), every non-root joint with ``Zrotation Xrotation
Yrotation`` channels. At zero rotation the arms and legs hang straight down.
The left arm has the seed paper's arm lengths (0.25 m, 0.2577 m), and its
``Zrotation`` channels rotate it in the frontal (x-y) plane, counter-clockwise
positive seen from the front, like the planar marionette arm's shoulder and
elbow angles.

Motion (4 s at 30 fps, 121 frames): the left arm raises, waves three times and
lowers; the torso sways gently from side to side and the head counters the sway.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .bvh import BVH, BVHJoint, write_bvh
from .keyframes import Channel, Keyframe, KeyframeAnimation

__all__ = ["wave_skeleton_joints", "wave_skeleton_animation", "build_wave_skeleton",
           "write_wave_skeleton", "DEFAULT_PATH"]

#: Where the shipped clip lives (``models/wave_skeleton.bvh`` in the repository).
DEFAULT_PATH = Path(__file__).resolve().parents[2] / "models" / "wave_skeleton.bvh"

_ROT = ("Zrotation", "Xrotation", "Yrotation")
_ROOT = ("Xposition", "Yposition", "Zposition") + _ROT
_HIP_HEIGHT = 0.6


def wave_skeleton_joints() -> list:
    """The humanoid hierarchy (10 joints, depth-first order).

    Returns
    -------
    list of BVHJoint
    """
    J = BVHJoint
    return [
        J("Torso", (0.0, 0.0, 0.0), _ROOT, None),
        J("Head", (0.0, 0.40, 0.0), _ROT, 0, end_site=(0.0, 0.15, 0.0)),
        J("LeftUpperArm", (0.12, 0.36, 0.0), _ROT, 0),
        J("LeftForearm", (0.0, -0.25, 0.0), _ROT, 2, end_site=(0.0, -0.2577, 0.0)),
        J("RightUpperArm", (-0.12, 0.36, 0.0), _ROT, 0),
        J("RightForearm", (0.0, -0.25, 0.0), _ROT, 4, end_site=(0.0, -0.2577, 0.0)),
        J("LeftThigh", (0.07, 0.0, 0.0), _ROT, 0),
        J("LeftShin", (0.0, -0.30, 0.0), _ROT, 6, end_site=(0.0, -0.30, 0.0)),
        J("RightThigh", (-0.07, 0.0, 0.0), _ROT, 0),
        J("RightShin", (0.0, -0.30, 0.0), _ROT, 8, end_site=(0.0, -0.30, 0.0)),
    ]


def _ch(name, keys):
    return Channel(name, [Keyframe(t, v) for t, v in keys])


def wave_skeleton_animation() -> KeyframeAnimation:
    """The keyframed 4 s waving motion (radians, metres; Bezier auto handles).

    Returns
    -------
    KeyframeAnimation
        Channels named ``"<joint>.<channel>"``; channels of the hierarchy not
        listed stay 0.
    """
    sway = 0.012   # m
    lean = 0.04    # rad
    return KeyframeAnimation([
        _ch("Torso.Xposition", [(0, 0), (1, sway), (2, -sway), (3, sway), (4, 0)]),
        _ch("Torso.Yposition", [(0, _HIP_HEIGHT)]),
        _ch("Torso.Zrotation", [(0, 0), (1, -lean), (2, lean), (3, -lean), (4, 0)]),
        _ch("Head.Zrotation", [(0, 0), (1, 0.75 * lean), (2, -0.75 * lean),
                               (3, 0.75 * lean), (4, 0)]),
        _ch("LeftUpperArm.Zrotation", [(0, 0.15), (0.2, 0.15), (1.0, 1.30), (1.55, 1.36),
                                       (2.25, 1.26), (2.95, 1.34), (3.15, 1.30),
                                       (3.9, 0.15), (4.0, 0.15)]),
        _ch("LeftForearm.Zrotation", [(0, 0.10), (0.2, 0.10), (1.0, 0.80), (1.2, 1.30),
                                      (1.55, 0.30), (1.9, 1.30), (2.25, 0.30), (2.6, 1.30),
                                      (2.95, 0.30), (3.15, 0.60), (3.9, 0.10), (4.0, 0.10)]),
        _ch("RightUpperArm.Zrotation", [(0, -0.15), (1, -0.12), (2, -0.18), (3, -0.12),
                                        (4, -0.15)]),
        _ch("RightForearm.Zrotation", [(0, -0.10)]),
        _ch("LeftShin.Xrotation", [(0, 0.0), (1, 0.05), (2, 0.0), (3, 0.05), (4, 0.0)]),
        _ch("RightShin.Xrotation", [(0, 0.05), (1, 0.0), (2, 0.05), (3, 0.0), (4, 0.05)]),
    ], name="wave_skeleton", description="4 s keyframed wave with a small sway")


def build_wave_skeleton(fps: float = 30.0, duration: float = 4.0) -> BVH:
    """Sample the keyframed skeleton motion into a BVH clip.

    Parameters
    ----------
    fps : float
        Frames per second.
    duration : float
        Clip length [s]; frames at ``0, 1/fps, ..., duration``.

    Returns
    -------
    BVH
    """
    n = int(round(duration * fps)) + 1
    return BVH.from_animation(wave_skeleton_joints(), wave_skeleton_animation(),
                              1.0 / fps, n)


def write_wave_skeleton(path=DEFAULT_PATH, fps: float = 30.0, duration: float = 4.0) -> Path:
    """Generate the skeleton clip and write it as BVH.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (default ``models/wave_skeleton.bvh``).
    fps, duration : float
        See :func:`build_wave_skeleton`.

    Returns
    -------
    pathlib.Path
    """
    return write_bvh(build_wave_skeleton(fps, duration), path)


def main(argv=None) -> int:
    """``python -m vitraj.animation.skeleton [OUTPUT.bvh]``."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__.strip().splitlines()[0])
        print("usage: python -m vitraj.animation.skeleton [OUTPUT.bvh]")
        return 0
    out = write_wave_skeleton(argv[0] if argv else DEFAULT_PATH)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
