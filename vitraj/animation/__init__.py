"""Animation input and mapping: from an animator's motion to a desired trajectory.

Conventions (for the whole package): time in seconds, angles in radians, lengths
in metres (BVH files: rotations in degrees in the file, converted to radians by
:meth:`BVH.to_animation`; lengths in the file's unit). Arrays are time-first.

* :mod:`~vitraj.animation.keyframes` -- keyframe channels (constant, linear,
  Blender-style Bezier with auto-clamped/vector/explicit handles) and their
  ``*.anim.toml`` format.
* :mod:`~vitraj.animation.bvh` -- BVH motion capture: read, write, channel
  selection, rotation orders, translation conventions, forward kinematics.
* :mod:`~vitraj.animation.resample` -- sampled animations and resampling to the
  optimizer's ``dt`` with an optional time scale.
* :mod:`~vitraj.animation.mapping` -- conceptual channels to a dynamic model's
  configurations (offset, sign, scale, weight; free configurations), the
  ``*.map.toml`` format and :class:`DesiredTrajectory`.
* :mod:`~vitraj.animation.retarget` -- retargeting a BVH skeleton onto a model by
  segment directions (damped least squares over the model's kinematics, rest-pose
  calibration, root position and heading) and the ``*.retarget.toml`` format.
* :func:`read_animation` -- open a ``*.anim.toml`` or ``*.bvh`` file by extension.
* :mod:`~vitraj.animation.skeleton` -- the keyframed humanoid that generates
  ``models/wave_skeleton.bvh``.

Every malformed input raises :class:`AnimationFileError` (a ``ValueError``)
naming the file and the line or key.
"""

from .bvh import BVH, BVHJoint, euler_matrix, format_bvh, parse_bvh, read_bvh, write_bvh
from .errors import AnimationFileError, RetargetWarning
from .keyframes import Channel, Keyframe, KeyframeAnimation, animation_from_dict, load_animation, parse_animation
from .loading import read_animation
from .mapping import (
                        DEFAULT_FREE_NOMINAL,
                        DEFAULT_FREE_WEIGHT,
                        DEFAULT_WEIGHT,
                        ChannelMap,
                        DesiredTrajectory,
                        FreeConfig,
                        Mapping,
                        desired_trajectory,
                        load_mapping,
                        mapping_from_dict,
                        parse_mapping,
)
from .resample import Animation, ResampledAnimation, SampledAnimation, resample, time_grid
from .retarget import Retarget, RetargetResult, load_retarget, parse_retarget, retarget

__all__ = [
    "AnimationFileError",
    "RetargetWarning",
    "Keyframe", "Channel", "KeyframeAnimation",
    "load_animation", "parse_animation", "animation_from_dict", "read_animation",
    "BVH", "BVHJoint", "read_bvh", "parse_bvh", "write_bvh", "format_bvh", "euler_matrix",
    "Animation", "SampledAnimation", "ResampledAnimation", "resample", "time_grid",
    "ChannelMap", "FreeConfig", "Mapping", "DesiredTrajectory",
    "load_mapping", "parse_mapping", "mapping_from_dict", "desired_trajectory",
    "DEFAULT_WEIGHT", "DEFAULT_FREE_WEIGHT", "DEFAULT_FREE_NOMINAL",
    "Retarget", "RetargetResult", "load_retarget", "parse_retarget", "retarget",
]
