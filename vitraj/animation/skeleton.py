"""A small keyframed humanoid skeleton, written as BVH by the project's own writer.

This generates ``models/wave_skeleton.bvh``, the motion-capture example the
project ships (it is the project's own output, not third-party capture data)::

    python -m vitraj.animation.skeleton [OUTPUT.bvh]

The output is deterministic: the same keyframes, sampled at 30 fps, written with
six decimals (``tests/test_animation_bvh.py`` checks the shipped file is exactly
this output).

Skeleton (metres, BVH convention: y up, the character faces +z, so its left is
+x): a ``Torso`` root at the hips with 6 channels (position, then ZXY rotation),
a ``Head``, two-link arms (``*UpperArm``, ``*Forearm``) and two-link legs
(``*Thigh``, ``*Shin``), every non-root joint with ``Zrotation Xrotation
Yrotation`` channels. At zero rotation the arms and legs hang straight down.
The left arm has the seed paper's arm lengths (0.25 m, 0.2577 m). ``Xrotation``
turns a limb about the character's left axis; a negative one swings its lower
end forward (+z), as a negative pitch does on ``models/marionette3d.toml``.

The motion is one a string marionette can perform (it is made for
``models/marionette3d.toml`` through ``models/wave_skeleton_marionette3d.map.toml``,
whose comments give the statics behind it):

* It starts and ends in the marionette's rest pose (:data:`REST`): both arms
  hang with the upper arm about vertical (on the marionette, whose torso hangs
  leaning 0.11 rad forward, :data:`REST_TORSO_PITCH`) and the forearm lifted 0.68 rad,
  the thighs are lifted 0.35 rad and the shins bent back 0.24 rad, so that every
  hand and knee string carries load. Straight limbs under vertical strings are
  collinear with them, a singular pose for the strings (their tensions are then
  undetermined and a projection fails on any perturbation); the old clip started
  there.
* The left arm moves in the sagittal (y-z) plane only, the plane of the
  marionette's shoulder pitch and elbow: the forearm leads (lifts first), then the
  upper arm swings forward to about 0.3 rad from vertical (on the marionette, whose
  torso hangs leaning 0.11 rad forward); the forearm waves three times between
  1.3 and 1.9 rad, and the arm lowers. The marionette's elbow cannot bend in the
  frontal plane, so the old frontal-plane wave could not be followed.
  Throughout, a hand string pulling up from the control bar can hold the arm at
  rest, within 45 degrees of vertical and at least 20 degrees away from the
  forearm (a string along the forearm cannot turn the elbow).
* The right arm, the legs and the head stay in the rest pose; the torso sways
  1.2 cm side to side and rolls 0.04 rad with it.

Timeline (4 s at 30 fps, 121 frames): rest until 0.2 s; raise 0.2-1.0 s; waves
(forearm up) at 1.25, 2.05, 2.85 s, down at 1.65, 2.45 s; lower 2.85-3.8 s; rest.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .bvh import BVH, BVHJoint, write_bvh
from .keyframes import Channel, Keyframe, KeyframeAnimation

__all__ = ["wave_skeleton_joints", "wave_skeleton_animation", "build_wave_skeleton",
           "write_wave_skeleton", "DEFAULT_PATH", "REST", "REST_TORSO_PITCH"]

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


#: The marionette's rest pose as joint angles of the skeleton [rad]: shoulder and
#: elbow ``Xrotation`` of both arms, thigh and shin ``Xrotation`` of both legs. They
#: are the static equilibrium of ``models/marionette3d.toml`` with the string
#: placements of the map file (``experiments/mocap_marionette3d.py --rest`` prints it).
REST = {"shoulder": -0.1396, "elbow": -0.6761, "hip": -0.3521, "knee": 0.2417}
#: The marionette's torso pitch at rest [rad] (leaning forward; the skeleton's torso
#: stays upright, the map leaves the marionette's torso pitch free).
REST_TORSO_PITCH = 0.1104

#: The wave: upper arm angle forward from vertical on the marionette [rad] (the
#: shoulder channel is this minus the torso lean), its sway, and the forearm angle
#: relative to the upper arm at the bottom and top of each wave [rad].
WAVE_UPPER_ARM, WAVE_UPPER_ARM_SWAY = 0.30, 0.03
WAVE_ELBOW_LOW, WAVE_ELBOW_HIGH = 1.3, 1.9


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
    sh0, el0 = REST["shoulder"], REST["elbow"]

    def shoulder(forward):          # upper-arm angle forward of vertical -> channel
        return -(forward + REST_TORSO_PITCH)

    up, dup = WAVE_UPPER_ARM, WAVE_UPPER_ARM_SWAY
    lo, hi = -WAVE_ELBOW_LOW, -WAVE_ELBOW_HIGH
    mid = 0.5 * (lo + hi)
    return KeyframeAnimation([
        _ch("Torso.Xposition", [(0, 0), (1, sway), (2, -sway), (3, sway), (4, 0)]),
        _ch("Torso.Yposition", [(0, _HIP_HEIGHT)]),
        _ch("Torso.Zrotation", [(0, 0), (1, -lean), (2, lean), (3, -lean), (4, 0)]),
        _ch("LeftUpperArm.Xrotation", [(0, sh0), (0.2, sh0), (0.6, shoulder(0.6 * up)), (1.0, shoulder(up)),
                                       (1.25, shoulder(up + dup)), (1.65, shoulder(up - dup)),
                                       (2.05, shoulder(up + dup)), (2.45, shoulder(up - dup)),
                                       (2.85, shoulder(up + dup)), (3.1, shoulder(up)),
                                       (3.45, shoulder(0.6 * up)), (3.8, sh0), (4.0, sh0)]),
        _ch("LeftForearm.Xrotation", [(0, el0), (0.2, el0), (0.6, 0.66 * mid - 0.2), (1.0, mid),
                                      (1.25, hi), (1.65, lo), (2.05, hi), (2.45, lo), (2.85, hi),
                                      (3.1, mid), (3.45, 0.66 * mid), (3.8, el0), (4.0, el0)]),
        _ch("RightUpperArm.Xrotation", [(0, sh0)]),
        _ch("RightForearm.Xrotation", [(0, el0)]),
        _ch("LeftThigh.Xrotation", [(0, REST["hip"])]),
        _ch("LeftShin.Xrotation", [(0, REST["knee"])]),
        _ch("RightThigh.Xrotation", [(0, REST["hip"])]),
        _ch("RightShin.Xrotation", [(0, REST["knee"])]),
    ], name="wave_skeleton", description="4 s keyframed wave a marionette can perform, with a small sway")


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
