"""Open any supported animation file by its extension."""

from __future__ import annotations

from pathlib import Path

from .bvh import read_bvh
from .errors import AnimationFileError
from .keyframes import load_animation

__all__ = ["read_animation"]


def read_animation(path, *, interpolation: str = "cubic", unwrap: bool = True):
    """Read a keyframe animation (``*.toml``) or a BVH clip (``*.bvh``).

    Parameters
    ----------
    path : str or os.PathLike
        ``*.anim.toml`` / ``*.toml`` keyframes or ``*.bvh`` motion capture.
    interpolation : {"cubic", "pchip", "linear"}
        Between BVH frames (ignored for keyframes, which carry their own).
    unwrap : bool
        Unwrap BVH rotation channels (see :meth:`BVH.to_animation`).

    Returns
    -------
    KeyframeAnimation or SampledAnimation
        Both follow :class:`~vitraj.animation.resample.Animation`; BVH channels
        are named ``"<joint>.<channel>"`` with rotations in radians.

    Raises
    ------
    AnimationFileError
        Unknown extension or malformed file.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".bvh":
        return read_bvh(p).to_animation(interpolation=interpolation, unwrap=unwrap)
    if suffix == ".toml":
        return load_animation(p)
    raise AnimationFileError(p, f"unknown animation file type {p.suffix!r} "
                             "(expected .anim.toml or .bvh)")
