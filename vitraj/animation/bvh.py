"""BVH (Biovision hierarchy) motion capture: reading, writing, kinematics.

A BVH file has a ``HIERARCHY`` section (``ROOT``/``JOINT`` blocks with
``OFFSET x y z``, ``CHANNELS n name...`` and optional ``End Site`` blocks) and a
``MOTION`` section (``Frames: F``, ``Frame Time: dt`` and ``F`` lines of channel
values in hierarchy order). Channel names are ``Xposition Yposition Zposition
Xrotation Yrotation Zrotation`` in any order and any subset.

Conventions (the usual BVH ones):

* Rotations in the file are in degrees. A joint's local rotation is the product
  of elementary rotations in the order its rotation channels are listed:
  ``CHANNELS 3 Zrotation Xrotation Yrotation`` gives ``R = Rz(z) @ Rx(x) @ Ry(y)``
  (intrinsic Z-X-Y; scipy ``Rotation.from_euler("ZXY", [z, x, y], degrees=True)``).
* A joint's local transform is ``[R | t]``, the translation applied after
  (outside) the rotation whatever the channel order; world transform = parent's
  world transform @ local transform. The translation ``t`` depends on the clip's
  *translation convention* (:attr:`BVH.translation`), because files in the wild
  are written both ways:

  - ``"add"`` (the original Biovision convention, and this project's files):
    ``t = OFFSET + p``, where ``p`` are the joint's position channels (zero
    where it has none); the channels are displacements from the OFFSET.
  - ``"replace"``: a position channel *replaces* the OFFSET's component along
    its axis, ``t_a = p_a`` where the joint has an ``<a>position`` channel and
    ``t_a = OFFSET_a`` elsewhere; the channels are the local translation
    itself. Exporters that write six channels on every joint (the positions
    repeating the OFFSETs) or an absolute root position together with a
    non-zero root OFFSET (the rest position) mean this.

  Both agree when every joint with position channels has a zero OFFSET along
  them (the common case of a root at OFFSET 0). :func:`detect_translation`
  decides from the file (docs/motion-capture.md, section 1, gives the rule);
  :func:`read_bvh` and :func:`parse_bvh` take ``translation="auto"`` (detect),
  ``"add"`` or ``"replace"``, and :meth:`BVH.converted` rewrites a clip in the
  other convention with the same motion.
* Frame ``i`` is at time ``i * frame_time``; a clip of ``F`` frames lasts
  ``(F - 1) * frame_time``.
* Lengths are in the file's unit (this project's own files use metres).

Channel names in this module are ``"<joint>.<channel>"``, e.g.
``"LeftForearm.Zrotation"``. :meth:`BVH.to_animation` turns a clip (or a
selection of its channels) into a :class:`~vitraj.animation.resample.SampledAnimation`
with rotations converted to radians.

Malformed files raise :class:`~vitraj.animation.errors.AnimationFileError` whose
message names the file, the line and the reason.
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import AnimationFileError
from .resample import SampledAnimation

__all__ = [
    "CHANNEL_TYPES",
    "BVHJoint",
    "BVH",
    "read_bvh",
    "parse_bvh",
    "write_bvh",
    "format_bvh",
    "euler_matrix",
    "TRANSLATIONS",
    "TranslationDetection",
    "detect_translation",
]

#: The six BVH channel types.
CHANNEL_TYPES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
#: Translation conventions: position channels add to the OFFSET, or replace it.
TRANSLATIONS = ("add", "replace")


def euler_matrix(order: str, angles, degrees: bool = True) -> np.ndarray:
    """Rotation matrix ``R = R_order[0](a0) @ R_order[1](a1) @ ...`` (intrinsic).

    Parameters
    ----------
    order : str
        Axes, e.g. ``"ZXY"``; any length 0..3 (letters X, Y, Z, repeats allowed).
    angles : array_like, shape (..., len(order))
        Angles in the same order.
    degrees : bool
        Angles in degrees (True, BVH) or radians.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    a = np.asarray(angles, dtype=float)
    if a.shape[-1:] != (len(order),):
        raise ValueError(f"angles must have last dimension {len(order)}, got shape {a.shape}")
    if degrees:
        a = np.deg2rad(a)
    R = np.broadcast_to(np.eye(3), a.shape[:-1] + (3, 3)).copy()
    for i, axis in enumerate(order.upper()):
        c, s = np.cos(a[..., i]), np.sin(a[..., i])
        E = np.zeros(a.shape[:-1] + (3, 3))
        j = "XYZ".index(axis)
        k, m = (j + 1) % 3, (j + 2) % 3
        E[..., j, j] = 1.0
        E[..., k, k] = c
        E[..., m, m] = c
        E[..., k, m] = -s
        E[..., m, k] = s
        R = R @ E
    return R


@dataclass
class BVHJoint:
    """One joint of a BVH hierarchy.

    Parameters
    ----------
    name : str
        Unique joint name.
    offset : array_like, shape (3,)
        Position of the joint in its parent's frame (file length unit).
    channels : sequence of str
        Channel types in file order (subset of :data:`CHANNEL_TYPES`).
    parent : int or None
        Index of the parent joint in :attr:`BVH.joints` (None for a root).
    end_site : array_like, shape (3,), optional
        Offset of the ``End Site`` block, if any.
    """

    name: str
    offset: np.ndarray
    channels: tuple = ()
    parent: int | None = None
    end_site: np.ndarray | None = None

    def __post_init__(self):
        self.offset = np.asarray(self.offset, dtype=float).reshape(3)
        self.channels = tuple(self.channels)
        if self.end_site is not None:
            self.end_site = np.asarray(self.end_site, dtype=float).reshape(3)
        for c in self.channels:
            if c not in CHANNEL_TYPES:
                raise ValueError(f"joint {self.name!r}: unknown channel {c!r}")
        if len(set(self.channels)) != len(self.channels):
            raise ValueError(f"joint {self.name!r}: repeated channel in {self.channels}")

    @property
    def rotation_order(self) -> str:
        """Axes of the rotation channels in file order, e.g. ``"ZXY"``."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))

    @property
    def is_root(self) -> bool:
        """True for a ``ROOT`` joint."""
        return self.parent is None


class BVH:
    """A BVH clip: hierarchy plus motion.

    Parameters
    ----------
    joints : sequence of BVHJoint
        In file (depth-first) order; parents before children.
    frame_time : float
        Seconds per frame, > 0.
    frames : array_like, shape (n_frames, n_channels)
        Channel values per frame, columns in joint order then channel order
        (positions in length units, rotations in degrees).
    source : str, optional
        File the clip was read from.
    translation : {"add", "replace"}
        How position channels combine with the OFFSETs (module docstring).
    detection : TranslationDetection, optional
        The evidence behind ``translation`` when it was detected from the file.
    """

    def __init__(self, joints: Sequence[BVHJoint], frame_time: float, frames, *,
                 source: str | None = None, translation: str = "add",
                 detection: TranslationDetection | None = None):
        self.joints = list(joints)
        self.source = source
        if translation not in TRANSLATIONS:
            raise ValueError(f"translation must be one of {TRANSLATIONS}, got {translation!r}")
        self.translation = translation
        self.detection = detection
        if not self.joints:
            raise ValueError("a BVH clip needs at least one joint")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"duplicate joint names {dup}")
        for i, j in enumerate(self.joints):
            if j.parent is not None and not (0 <= j.parent < i):
                raise ValueError(f"joint {j.name!r}: parent index {j.parent} must refer "
                                 "to an earlier joint")
        if self._dfs_order() != list(range(len(self.joints))):
            raise ValueError("joints must be listed in depth-first order (as in a BVH file)")
        if not (np.isfinite(frame_time) and frame_time > 0):
            raise ValueError(f"frame_time must be > 0, got {frame_time!r}")
        self.frame_time = float(frame_time)
        self._offsets = np.cumsum([0] + [len(j.channels) for j in self.joints])
        frames = np.asarray(frames, dtype=float)
        if frames.ndim == 1 and frames.size == 0:
            frames = frames.reshape(0, self.n_channels)
        if frames.ndim != 2 or frames.shape[1] != self.n_channels:
            raise ValueError(f"frames must have shape (n_frames, {self.n_channels}), "
                             f"got {frames.shape}")
        self.frames = frames

    def _dfs_order(self):
        kids = [[] for _ in self.joints]
        roots = []
        for i, j in enumerate(self.joints):
            (roots if j.parent is None else kids[j.parent]).append(i)
        order = []

        def visit(i):
            order.append(i)
            for c in kids[i]:
                visit(c)
        for r in roots:
            visit(r)
        return order

    # ------------------------------------------------------------ structure
    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return self.frames.shape[0]

    @property
    def n_channels(self) -> int:
        """Total number of channels."""
        return int(sum(len(j.channels) for j in self.joints))

    @property
    def joint_names(self) -> list:
        """Joint names in file order."""
        return [j.name for j in self.joints]

    @property
    def channel_names(self) -> list:
        """``"<joint>.<channel>"`` for every column of :attr:`frames`."""
        return [f"{j.name}.{c}" for j in self.joints for c in j.channels]

    @property
    def times(self) -> np.ndarray:
        """Frame times ``i * frame_time`` [s], shape (n_frames,)."""
        return np.arange(self.n_frames) * self.frame_time

    @property
    def duration(self) -> float:
        """``(n_frames - 1) * frame_time`` [s]."""
        return max(self.n_frames - 1, 0) * self.frame_time

    def joint_index(self, name: str) -> int:
        """Index of a joint by name."""
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"no joint {name!r}; joints are {self.joint_names}")

    def joint(self, name: str) -> BVHJoint:
        """A joint by name."""
        return self.joints[self.joint_index(name)]

    def children(self, name: str) -> list:
        """Names of a joint's children."""
        i = self.joint_index(name)
        return [j.name for j in self.joints if j.parent == i]

    def channel_index(self, name: str) -> int:
        """Column of channel ``"<joint>.<channel>"`` in :attr:`frames`."""
        try:
            return self.channel_names.index(name)
        except ValueError:
            raise KeyError(f"no channel {name!r}; channels are {self.channel_names}") from None

    def channel(self, name: str) -> np.ndarray:
        """Values of one channel over all frames (file units), shape (n_frames,)."""
        return self.frames[:, self.channel_index(name)]

    def select(self, patterns: str | Iterable[str]) -> list:
        """Channel names matching shell-style patterns, in file order.

        Parameters
        ----------
        patterns : str or iterable of str
            E.g. ``"LeftArm.*"``, ``"*.Zrotation"`` or exact names.

        Returns
        -------
        list of str

        Raises
        ------
        KeyError
            If a pattern matches no channel.
        """
        if isinstance(patterns, str):
            patterns = [patterns]
        names = self.channel_names
        chosen = set()
        for p in patterns:
            hit = [n for n in names if fnmatch.fnmatchcase(n, p)]
            if not hit:
                raise KeyError(f"pattern {p!r} matches no channel; channels are {names}")
            chosen.update(hit)
        return [n for n in names if n in chosen]

    def __eq__(self, other):
        if not isinstance(other, BVH):
            return NotImplemented
        return (self.frame_time == other.frame_time
                and self.translation == other.translation
                and len(self.joints) == len(other.joints)
                and all(a.name == b.name and a.parent == b.parent and a.channels == b.channels
                        and np.array_equal(a.offset, b.offset)
                        and ((a.end_site is None and b.end_site is None)
                             or (a.end_site is not None and b.end_site is not None
                                 and np.array_equal(a.end_site, b.end_site)))
                        for a, b in zip(self.joints, other.joints))
                and np.array_equal(self.frames, other.frames))

    def __repr__(self):
        return (f"BVH({len(self.joints)} joints, {self.n_channels} channels, "
                f"{self.n_frames} frames @ {self.frame_time:g} s, translation {self.translation!r})")

    # ----------------------------------------------------------- kinematics
    def _joint_values(self, i: int, frames):
        j = self.joints[i]
        cols = self.frames[frames, self._offsets[i]:self._offsets[i + 1]]
        return j, cols

    def local_rotation(self, name: str, frames=slice(None)) -> np.ndarray:
        """Local rotation matrices of a joint from its rotation channels.

        Parameters
        ----------
        name : str
            Joint name.
        frames : int, slice or array of int
            Frames (default all).

        Returns
        -------
        ndarray, shape (..., 3, 3)
        """
        j, cols = self._joint_values(self.joint_index(name), frames)
        rot = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
        return euler_matrix(j.rotation_order, cols[..., rot], degrees=True)

    def local_translation(self, name: str, frames=slice(None)) -> np.ndarray:
        """Local translation of a joint, shape (..., 3): ``OFFSET + position
        channels`` (``"add"``) or the position channels in place of the OFFSET's
        components (``"replace"``); see the module docstring."""
        j, cols = self._joint_values(self.joint_index(name), frames)
        p = np.zeros(cols.shape[:-1] + (3,)) + j.offset
        for k, c in enumerate(j.channels):
            if c.endswith("position"):
                a = "XYZ".index(c[0])
                if self.translation == "add":
                    p[..., a] += cols[..., k]
                else:
                    p[..., a] = cols[..., k]
        return p

    def world_transforms(self, frames=slice(None)) -> np.ndarray:
        """World (global) 4x4 transforms of every joint.

        Parameters
        ----------
        frames : int, slice or array of int
            Frames (default all).

        Returns
        -------
        ndarray, shape (..., n_joints, 4, 4)
        """
        out = []
        for j in self.joints:
            R = self.local_rotation(j.name, frames)
            T = np.zeros(R.shape[:-2] + (4, 4))
            T[..., :3, :3] = R
            T[..., :3, 3] = self.local_translation(j.name, frames)
            T[..., 3, 3] = 1.0
            out.append(T if j.parent is None else out[j.parent] @ T)
        return np.stack(out, axis=-3)

    def joint_positions(self, frames=slice(None)) -> np.ndarray:
        """World positions of every joint, shape (..., n_joints, 3)."""
        return self.world_transforms(frames)[..., :3, 3]

    def end_site_positions(self, frames=slice(None)) -> dict:
        """World positions of the End Sites, ``{joint name: (..., 3)}``."""
        W = self.world_transforms(frames)
        return {j.name: W[..., i, :3, :3] @ j.end_site + W[..., i, :3, 3]
                for i, j in enumerate(self.joints) if j.end_site is not None}

    def rest_positions(self) -> tuple:
        """World positions of the joints and End Sites in the skeleton's zero pose.

        The zero pose has every rotation zero and every local translation equal
        to the joint's OFFSET (in both conventions: the OFFSETs are the skeleton).

        Returns
        -------
        joints : ndarray, shape (n_joints, 3)
        end_sites : dict
            ``{joint name: (3,)}`` for the joints with an End Site.
        """
        P = np.zeros((len(self.joints), 3))
        for i, j in enumerate(self.joints):
            P[i] = j.offset + (0.0 if j.parent is None else P[j.parent])
        ends = {j.name: P[i] + j.end_site for i, j in enumerate(self.joints)
                if j.end_site is not None}
        return P, ends

    def rest_height(self, up: str = "Y") -> float:
        """Extent of the zero pose (joints and End Sites) along the axis ``up``
        (``"X"``, ``"Y"`` or ``"Z"``; BVH files are usually Y-up), file units."""
        a = "XYZ".index(up.upper())
        P, ends = self.rest_positions()
        h = np.concatenate([P[:, a], [e[a] for e in ends.values()]])
        return float(h.max() - h.min())

    def describe(self, up: str = "Y") -> list:
        """Lines describing the clip for a person (``vitraj inspect CLIP.bvh``): the
        joint tree with channels, frames, frame time, duration, the rest pose's height
        along ``up`` and the translation convention with its evidence."""
        depth = []
        for j in self.joints:
            depth.append(0 if j.parent is None else depth[j.parent] + 1)
        six = sum(1 for j in self.joints if len(j.channels) == 6)
        order = sorted({j.rotation_order for j in self.joints if j.rotation_order})
        lines = [f"clip {Path(self.source).name if self.source else '<string>'}"
                 + (f" ({self.source})" if self.source else ""),
                 f"  joints    {len(self.joints)} ({six} with 6 channels; rotation orders {', '.join(order) or '-'})",
                 f"  channels  {self.n_channels}",
                 f"  frames    {self.n_frames} at {self.frame_time:g} s ({1 / self.frame_time:g} fps), "
                 f"lasting {self.duration:g} s",
                 f"  rest pose height along {up.upper()}: {self.rest_height(up):.6g} (file units)"]
        how = "detected" if self.detection is not None else "given"
        conv = {"add": "position channels add to the OFFSET",
                "replace": "position channels replace the OFFSET"}[self.translation]
        lines.append(f"  translation {self.translation!r} ({how}): {conv}"
                     + (f"; {self.detection.reason}" if self.detection is not None else ""))
        lines.append("  hierarchy (OFFSET; channels):")
        for j, d in zip(self.joints, depth):
            off = " ".join(f"{x + 0.0:.6g}" for x in j.offset)
            end = f"; End Site {' '.join(f'{x + 0.0:.6g}' for x in j.end_site)}" if j.end_site is not None else ""
            lines.append(f"    {'  ' * d}{j.name}  ({off}; {' '.join(j.channels) or '-'}{end})")
        return lines

    def converted(self, translation: str, *, every_joint: bool = False,
                  root_offset=None) -> BVH:
        """The same motion written in the other translation convention.

        Parameters
        ----------
        translation : {"add", "replace"}
            Convention of the returned clip.
        every_joint : bool
            Give every joint six channels (positions first, in X Y Z order, then
            its rotation channels), as some exporters do; the new position
            channels hold the joint's local translation (``"replace"``) or zero
            (``"add"``).
        root_offset : array_like, shape (3,), optional
            A new OFFSET for the root(s) (e.g. the rest position of the hips);
            the root's position channels change so that its motion stays the same.
            The root needs all three position channels for this.

        Returns
        -------
        BVH
            World transforms equal to this clip's (to round-off) at every frame.
        """
        if translation not in TRANSLATIONS:
            raise ValueError(f"translation must be one of {TRANSLATIONS}, got {translation!r}")
        joints, columns = [], []
        for j in self.joints:
            offset = j.offset.copy()
            if j.parent is None and root_offset is not None:
                if not all(f"{a}position" in j.channels for a in "XYZ"):
                    raise ValueError(f"root {j.name!r} needs X, Y and Z position channels "
                                     "to take a new OFFSET")
                offset = np.asarray(root_offset, dtype=float).reshape(3)
            chans = list(j.channels)
            if every_joint:
                chans = [f"{a}position" for a in "XYZ"] + [c for c in chans if c.endswith("rotation")]
            t = self.local_translation(j.name)              # (n_frames, 3), the motion to keep
            _, cols = self._joint_values(self.joint_index(j.name), slice(None))
            for c in chans:
                if c.endswith("rotation"):
                    columns.append(cols[:, j.channels.index(c)])
                else:
                    a = "XYZ".index(c[0])
                    columns.append(t[:, a] - offset[a] if translation == "add" else t[:, a])
            if not every_joint:
                # a component without a position channel keeps the OFFSET: it must not move
                for a in range(3):
                    if f"{'XYZ'[a]}position" not in chans and self.n_frames and \
                            not np.allclose(t[:, a], offset[a], rtol=0, atol=1e-12 * (1 + abs(offset[a]))):
                        raise ValueError(f"joint {j.name!r}: the new OFFSET changes its "
                                         f"{'XYZ'[a]} translation, which has no channel")
            joints.append(BVHJoint(j.name, offset, chans, j.parent, end_site=j.end_site))
        frames = (np.column_stack(columns) if columns else np.zeros((self.n_frames, 0)))
        return BVH(joints, self.frame_time, frames.reshape(self.n_frames, -1), source=self.source,
                   translation=translation)

    # ------------------------------------------------------------ animation
    def to_animation(self, channels: str | Iterable[str] | None = None, *,
                     radians: bool = True, unwrap: bool = True,
                     interpolation: str = "cubic", positions: str = "channels") -> SampledAnimation:
        """The clip (or a selection of its channels) as a sampled animation.

        Parameters
        ----------
        channels : str or iterable of str, optional
            Channel names or shell patterns (see :meth:`select`); default all.
        radians : bool
            Convert rotation channels from degrees to radians (default True,
            the project's unit).
        unwrap : bool
            Remove 360-degree jumps between consecutive frames of rotation
            channels (``np.unwrap``), so a wrap at +-180 degrees does not become a
            jump in the desired trajectory.
        interpolation : {"cubic", "pchip", "linear"}
            Interpolation between frames (see :class:`SampledAnimation`).
        positions : {"channels", "local"}
            What a ``*position`` channel of the animation holds: the value in the
            file (``"channels"``), or the joint's local translation along that
            axis under the clip's convention (``"local"``: OFFSET + channel for
            ``"add"``, the channel for ``"replace"``), which means the same on
            files written either way.

        Returns
        -------
        SampledAnimation
            Channel names ``"<joint>.<channel>"``, time 0 at frame 0.
        """
        if self.n_frames == 0:
            raise ValueError("the clip has no frames")
        if positions not in ("channels", "local"):
            raise ValueError(f"positions must be 'channels' or 'local', got {positions!r}")
        names = self.channel_names if channels is None else self.select(channels)
        cols = [self.channel_index(n) for n in names]
        vals = self.frames[:, cols].copy()
        turns = np.zeros_like(vals)   # what unwrapping added, so that a window can start at the file's value
        for k, n in enumerate(names):
            if positions == "local" and n.endswith("position") and self.translation == "add":
                joint, chan = n.rsplit(".", 1)
                vals[:, k] += self.joint(joint).offset["XYZ".index(chan[0])]
            if n.endswith("rotation"):
                if unwrap and len(vals) > 1:
                    raw = vals[:, k].copy()
                    vals[:, k] = np.rad2deg(np.unwrap(np.deg2rad(vals[:, k])))
                    turns[:, k] = np.round((vals[:, k] - raw) / 360.0) * 360.0
                if radians:
                    vals[:, k] = np.deg2rad(vals[:, k])
                    turns[:, k] = np.deg2rad(turns[:, k])
        anim = SampledAnimation(self.times, vals, names, interpolation=interpolation,
                                name=Path(self.source).stem if self.source else "")
        anim._unwrap_turns = turns   # used by SampledAnimation.window
        return anim

    @classmethod
    def from_animation(cls, joints: Sequence[BVHJoint], animation, frame_time: float,
                       n_frames: int, *, start: float = 0.0) -> BVH:
        """Sample an animation into a BVH clip.

        Parameters
        ----------
        joints : sequence of BVHJoint
            The hierarchy.
        animation : Animation
            Channels named ``"<joint>.<channel>"``; positions in length units,
            rotations in radians (converted to degrees). Channels of the
            hierarchy that the animation lacks are 0.
        frame_time : float
            Seconds per frame.
        n_frames : int
            Number of frames.
        start : float
            Animation time of frame 0.

        Returns
        -------
        BVH
        """
        probe = cls(joints, frame_time, np.zeros((0, sum(len(j.channels) for j in joints))))
        t = start + np.arange(n_frames) * frame_time
        frames = np.zeros((n_frames, probe.n_channels))
        have = list(animation.channel_names)
        unknown = [n for n in have if n not in probe.channel_names]
        if unknown:
            raise KeyError(f"animation channels {unknown} are not channels of the hierarchy")
        if have:
            vals = np.asarray(animation.evaluate(t, 0))
            for k, n in enumerate(have):
                col = vals[:, k]
                frames[:, probe.channel_index(n)] = np.rad2deg(col) if n.endswith("rotation") else col
        return cls(joints, frame_time, frames)


# ------------------------------------------------------ translation convention
@dataclass(frozen=True)
class TranslationDetection:
    """What :func:`detect_translation` decided and why.

    Attributes
    ----------
    convention : {"add", "replace"}
    reason : str
        One sentence naming the evidence (joints, channels, values).
    add_votes, replace_votes : float
        Summed ``|OFFSET|`` components whose channels look like displacements
        (``add``) or like the translation itself (``replace``).
    ambiguous : bool
        True when no joint with position channels has a non-zero OFFSET along
        them: both conventions then give the same motion.
    """

    convention: str
    reason: str
    add_votes: float = 0.0
    replace_votes: float = 0.0
    ambiguous: bool = False


def detect_translation(bvh: BVH) -> TranslationDetection:
    """Decide whether a clip's position channels add to the OFFSETs or replace them.

    Only a position channel whose joint has a non-zero OFFSET along its axis
    tells the two apart. Each such (joint, axis) votes with weight
    ``|OFFSET_a|``: for "replace" when its channel is closer to the OFFSET than
    to zero (``|p - OFFSET_a| < |p|``), for "add" otherwise. A non-root joint's
    channel is judged by its median over all frames (bone translations are
    constant); a root's by its value in the first frame (it travels). The larger
    vote wins; ties and no votes give "add", the original convention.
    docs/motion-capture.md, section 1.

    Parameters
    ----------
    bvh : BVH

    Returns
    -------
    TranslationDetection
    """
    scale = max([float(np.abs(j.offset).max()) for j in bvh.joints] + [1e-300])
    votes = {"add": 0.0, "replace": 0.0}
    examples = {"add": [], "replace": []}
    six = sum(1 for j in bvh.joints if len(j.channels) == 6)
    for i, j in enumerate(bvh.joints):
        _, cols = bvh._joint_values(i, slice(None))
        for k, c in enumerate(j.channels):
            if not c.endswith("position") or bvh.n_frames == 0:
                continue
            a = "XYZ".index(c[0])
            o = float(j.offset[a])
            if abs(o) <= 1e-9 * scale:
                continue
            p = float(cols[0, k] if j.parent is None else np.median(cols[:, k]))
            kind = "replace" if abs(p - o) < abs(p) else "add"
            votes[kind] += abs(o)
            examples[kind].append(f"{'root ' if j.parent is None else ''}{j.name} {c} "
                                  f"{p:.6g} {'~' if kind == 'replace' else 'vs'} OFFSET {o:.6g}")
    if votes["add"] == 0.0 and votes["replace"] == 0.0:
        return TranslationDetection("add", "no joint with position channels has a non-zero OFFSET "
                                    "along them, so adding and replacing give the same motion",
                                    ambiguous=True)
    kind = "replace" if votes["replace"] > votes["add"] else "add"
    other = "add" if kind == "replace" else "replace"
    what = ("position channels hold the translation itself (they repeat the non-zero OFFSET)"
            if kind == "replace" else "position channels are displacements from the OFFSET")
    ex = "; ".join(examples[kind][:2]) + (f"; and {len(examples[kind]) - 2} more"
                                          if len(examples[kind]) > 2 else "")
    extra = f"; {six} of {len(bvh.joints)} joints have six channels" if kind == "replace" and six > 1 else ""
    against = (f" (against: {len(examples[other])} channel(s), weight {votes[other]:.3g})"
               if examples[other] else "")
    return TranslationDetection(kind, f"{what}: {ex}{extra}{against}", votes["add"], votes["replace"])


# ------------------------------------------------------------------ reading
class _Lines:
    """Token items (line number, token) with braces split out."""

    def __init__(self, text: str, source: str | None):
        self.source = source
        self.lines = text.splitlines()
        self.items = []   # (lineno, [tokens]) with '{' and '}' as their own items
        self.pos = 0
        self.motion_line = None
        for n, raw in enumerate(self.lines, start=1):
            toks = raw.replace("{", " { ").replace("}", " } ").split()
            cur = []
            for tok in toks:
                if tok in "{}":
                    if cur:
                        self.items.append((n, cur))
                        cur = []
                    self.items.append((n, [tok]))
                else:
                    cur.append(tok)
            if cur:
                self.items.append((n, cur))
            # MOTION starts the line, or follows the hierarchy's closing brace on it ("} MOTION")
            if any(t == "MOTION" and (k == 0 or toks[k - 1] in "{}") for k, t in enumerate(toks)):
                self.motion_line = n
                break

    def error(self, line, reason):
        return AnimationFileError(self.source, reason, line=line)

    def peek(self):
        if self.pos < len(self.items):
            return self.items[self.pos]
        return (len(self.lines) or 1, None)

    def next(self, what: str):
        if self.pos >= len(self.items):
            raise self.error(len(self.lines) or 1, f"unexpected end of file, expected {what}")
        item = self.items[self.pos]
        self.pos += 1
        return item


def _numbers(lines: _Lines, line: int, toks, count: int, what: str):
    if len(toks) != count:
        raise lines.error(line, f"{what} needs {count} numbers, got {len(toks)}")
    out = []
    for t in toks:
        try:
            x = float(t)
        except ValueError:
            raise lines.error(line, f"{what}: {t!r} is not a number") from None
        if not np.isfinite(x):
            raise lines.error(line, f"{what}: {t!r} is not a finite number")
        out.append(x)
    return out


def _parse_joint(lines: _Lines, name: str, parent, joints: list, line: int):
    if any(j.name == name for j in joints):
        raise lines.error(line, f"duplicate joint name {name!r}")
    ln, toks = lines.next(f"'{{' opening joint {name!r}")
    if toks != ["{"]:
        raise lines.error(ln, f"expected '{{' after joint {name!r}, got {' '.join(toks)!r}")
    ln, toks = lines.next(f"OFFSET of joint {name!r}")
    if toks[0] != "OFFSET":
        raise lines.error(ln, f"expected OFFSET in joint {name!r}, got {toks[0]!r}")
    offset = _numbers(lines, ln, toks[1:], 3, "OFFSET")
    channels = ()
    ln, toks = lines.peek()
    if toks and toks[0] == "CHANNELS":
        lines.next("CHANNELS")
        if len(toks) < 2:
            raise lines.error(ln, "CHANNELS needs a count")
        try:
            count = int(toks[1])
        except ValueError:
            raise lines.error(ln, f"CHANNELS count {toks[1]!r} is not an integer") from None
        names = toks[2:]
        if count < 0 or count > 6:
            raise lines.error(ln, f"CHANNELS count must be 0..6, got {count}")
        if len(names) != count:
            raise lines.error(ln, f"CHANNELS declares {count} channels but lists {len(names)}")
        for c in names:
            if c not in CHANNEL_TYPES:
                raise lines.error(ln, f"unknown channel {c!r} (expected one of "
                                  + ", ".join(CHANNEL_TYPES) + ")")
        if len(set(names)) != len(names):
            raise lines.error(ln, f"repeated channel in CHANNELS of joint {name!r}")
        channels = tuple(names)
    index = len(joints)
    joints.append(BVHJoint(name, offset, channels, parent))
    while True:
        ln, toks = lines.next(f"'}}' closing joint {name!r}")
        head = toks[0]
        if head == "}":
            return
        if head == "JOINT":
            if len(toks) < 2:
                raise lines.error(ln, "JOINT without a name")
            _parse_joint(lines, " ".join(toks[1:]), index, joints, ln)
        elif head == "End" and toks[1:2] == ["Site"]:
            if joints[index].end_site is not None:
                raise lines.error(ln, f"joint {name!r} has more than one End Site")
            ln2, t2 = lines.next("'{' opening End Site")
            if t2 != ["{"]:
                raise lines.error(ln2, f"expected '{{' after End Site, got {' '.join(t2)!r}")
            ln2, t2 = lines.next("OFFSET of End Site")
            if t2[0] != "OFFSET":
                raise lines.error(ln2, f"expected OFFSET in End Site, got {t2[0]!r}")
            joints[index].end_site = np.array(_numbers(lines, ln2, t2[1:], 3, "OFFSET"))
            ln2, t2 = lines.next("'}' closing End Site")
            if t2 != ["}"]:
                raise lines.error(ln2, f"expected '}}' closing End Site, got {' '.join(t2)!r}")
        else:
            raise lines.error(ln, f"expected JOINT, End Site or '}}' in joint {name!r}, "
                              f"got {' '.join(toks)!r}")


def parse_bvh(text: str, source: str | None = None, translation: str = "auto") -> BVH:
    """Parse BVH text.

    Parameters
    ----------
    text : str
        File contents.
    source : str, optional
        Name used in error messages (default ``<string>``).
    translation : {"auto", "add", "replace"}
        The clip's translation convention (module docstring); ``"auto"``
        detects it (:func:`detect_translation`, kept in :attr:`BVH.detection`).

    Returns
    -------
    BVH

    Raises
    ------
    AnimationFileError
        Naming the file, line and reason.
    """
    if translation not in ("auto",) + TRANSLATIONS:
        raise AnimationFileError(source, f"translation must be 'auto', 'add' or 'replace', "
                                 f"got {translation!r}")
    lines = _Lines(text, source)
    ln, toks = lines.peek()
    if toks != ["HIERARCHY"]:
        got = "end of file" if toks is None else repr(" ".join(toks))
        raise lines.error(ln, f"expected 'HIERARCHY' at the start of the file, got {got}")
    lines.next("HIERARCHY")
    joints: list = []
    while True:
        ln, toks = lines.peek()
        if toks is None:
            raise lines.error(ln, "missing MOTION section")
        if toks[0] == "ROOT":
            lines.next("ROOT")
            if len(toks) < 2:
                raise lines.error(ln, "ROOT without a name")
            _parse_joint(lines, " ".join(toks[1:]), None, joints, ln)
        elif toks[0] == "MOTION":
            if len(toks) != 1:
                raise lines.error(ln, f"unexpected text after MOTION: {' '.join(toks[1:])!r}")
            break
        else:
            raise lines.error(ln, f"expected ROOT or MOTION, got {' '.join(toks)!r}")
    if not joints:
        raise lines.error(ln, "HIERARCHY has no ROOT joint")
    nchan = sum(len(j.channels) for j in joints)

    # MOTION: line-oriented from here on.
    raw = lines.lines
    i = lines.motion_line  # 0-based index of the line after MOTION

    def next_content(what):
        nonlocal i
        while i < len(raw) and not raw[i].strip():
            i += 1
        if i >= len(raw):
            raise lines.error(len(raw) or 1, f"unexpected end of file, expected {what}")
        i += 1
        return i, raw[i - 1].strip()

    ln, s = next_content("'Frames: <count>'")
    if not s.startswith("Frames:"):
        raise lines.error(ln, f"expected 'Frames: <count>', got {s!r}")
    try:
        n_frames = int(s[len("Frames:"):].strip())
    except ValueError:
        raise lines.error(ln, f"frame count {s[len('Frames:'):].strip()!r} is not an "
                          "integer") from None
    if n_frames < 0:
        raise lines.error(ln, f"frame count must be >= 0, got {n_frames}")
    ln, s = next_content("'Frame Time: <seconds>'")
    m = re.fullmatch(r"Frame\s+Time:\s*(\S+)", s)
    if not m:
        raise lines.error(ln, f"expected 'Frame Time: <seconds>', got {s!r}")
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise lines.error(ln, f"frame time {m.group(1)!r} is not a number") from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise lines.error(ln, f"frame time must be > 0, got {m.group(1)}")
    # the frame lines present, counted before anything is allocated: a 'Frames:' count
    # the file does not back (a damaged or hand-edited header) is an error, not a huge array
    present = [n for n in range(i + 1, len(raw) + 1) if raw[n - 1].strip()]
    if n_frames > len(present) and nchan > 0:
        raise lines.error(len(raw), f"'Frames:' declares {n_frames} frames but the file has "
                          f"{len(present)} frame lines")
    frames = np.zeros((n_frames, nchan))
    k = 0
    for lineno in present:
        toks = raw[lineno - 1].split()
        if k >= n_frames:
            raise lines.error(lineno, f"more frame lines than the {n_frames} declared by "
                              "'Frames:'")
        if len(toks) != nchan:
            raise lines.error(lineno, f"frame {k} has {len(toks)} values, expected {nchan} "
                              "(one per channel)")
        for c, tok in enumerate(toks):
            try:
                frames[k, c] = float(tok)
            except ValueError:
                raise lines.error(lineno, f"frame {k}, value {c + 1}: {tok!r} is not a "
                                  "number") from None
        if not np.all(np.isfinite(frames[k])):
            raise lines.error(lineno, f"frame {k} has a non-finite value")
        k += 1
    clip = BVH(joints, frame_time, frames, source=source)
    if translation == "auto":
        clip.detection = detect_translation(clip)
        clip.translation = clip.detection.convention
    else:
        clip.translation = translation
    return clip


def read_bvh(path, translation: str = "auto") -> BVH:
    """Read a BVH file: UTF-8 text (a byte-order mark is dropped), else Latin-1.

    Parameters
    ----------
    path : str or os.PathLike
    translation : {"auto", "add", "replace"}
        See :func:`parse_bvh`.

    Returns
    -------
    BVH

    Raises
    ------
    AnimationFileError
        For malformed content, naming the file, line and reason; also for a
        path that does not exist (``PATH: not found``), is a directory or
        cannot be read.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise AnimationFileError(path, "not found") from None
    except IsADirectoryError:
        raise AnimationFileError(path, "is a directory, not a BVH file") from None
    except OSError as exc:
        raise AnimationFileError(path, f"cannot read the file: {exc.strerror or exc}") from None
    try:  # UTF-8 (a byte-order mark dropped), else Latin-1, which older exporters write
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, source=str(path), translation=translation)


def _fmt(x: float, precision: int) -> str:
    s = f"{x:.{precision}f}"
    if s.lstrip("-").strip("0.") == "":
        s = s.lstrip("-")  # no "-0.000000"
    return s


def format_bvh(bvh: BVH, precision: int = 6) -> str:
    """BVH text for a clip (tabs for indentation, one frame per line).

    Parameters
    ----------
    bvh : BVH
    precision : int
        Decimals for offsets and frame values (the frame time is written
        exactly, with Python's shortest round-trip representation).

    Returns
    -------
    str
    """
    out = ["HIERARCHY"]
    kids = [[] for _ in bvh.joints]
    for i, j in enumerate(bvh.joints):
        if j.parent is not None:
            kids[j.parent].append(i)

    def num3(v):
        return " ".join(_fmt(x, precision) for x in v)

    def emit(i, depth):
        j = bvh.joints[i]
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if j.parent is None else 'JOINT'} {j.name}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {num3(j.offset)}")
        if j.channels or j.parent is None:
            out.append(f"{ind}\tCHANNELS {len(j.channels)}"
                       + "".join(" " + c for c in j.channels))
        for c in kids[i]:
            emit(c, depth + 1)
        if j.end_site is not None:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {num3(j.end_site)}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    for i, j in enumerate(bvh.joints):
        if j.parent is None:
            emit(i, 0)
    out.append("MOTION")
    out.append(f"Frames: {bvh.n_frames}")
    out.append(f"Frame Time: {bvh.frame_time!r}")
    for row in bvh.frames:
        out.append(" ".join(_fmt(x, precision) for x in row))
    return "\n".join(out) + "\n"


def write_bvh(bvh: BVH, path, precision: int = 6) -> Path:
    """Write a clip to a BVH file (atomically: a temporary file is renamed).

    Parameters
    ----------
    bvh : BVH
    path : str or os.PathLike
    precision : int
        Decimals for offsets and frame values.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    import os
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(format_bvh(bvh, precision), encoding="utf-8")
    os.replace(tmp, path)
    return path
