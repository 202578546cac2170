"""The error raised for malformed animation, motion-capture and mapping input."""

from __future__ import annotations

__all__ = ["AnimationFileError", "SpanError", "RetargetWarning"]


class AnimationFileError(ValueError):
    """A malformed animation, BVH or mapping file (or equivalent in-memory data).

    The message always starts with the file and, when known, the line number
    (BVH, TOML syntax errors) or the dotted key (TOML content errors), then the
    reason, e.g. ``walk.bvh:12: unknown channel 'Xrot'`` or
    ``arm.map.toml: map[1].weight: expected a number, got 'heavy'``.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file the data came from; ``None`` for data built in code
        (reported as ``<string>``).
    reason : str
        What is wrong, in plain words.
    line : int, optional
        1-based line number.
    key : str, optional
        Dotted key path of the offending TOML value, e.g. ``channels.elbow.keys[2].time``.

    Attributes
    ----------
    path, reason, line, key
        As given.
    """

    def __init__(self, path, reason: str, *, line: int | None = None, key: str | None = None):
        self.path = "<string>" if path is None else str(path)
        self.reason = reason
        self.line = line
        self.key = key
        where = self.path
        if line is not None:
            where += f":{line}"
        if key:
            where += f": {key}"
        super().__init__(f"{where}: {reason}")


class SpanError(AnimationFileError):
    """The span a run asks of an animation (its start, duration or step) that the
    animation does not cover, or that is not a whole number of steps:
    :class:`AnimationFileError` of the animation file, with ``problem_key`` the problem
    key whose value is at fault (``animation.duration``, ``animation.start``, ``dt``),
    so that a run of a problem can name that key (or the flag that set it) instead.
    """

    def __init__(self, path, reason: str, *, problem_key: str):
        super().__init__(path, reason)
        self.problem_key = problem_key


class RetargetWarning(UserWarning):
    """A retargeted motion that runs but is likely not what the performer did: a joint
    that jumps between two steps, or a calibration near a half turn (a wrong axis or a
    pair's joints swapped). The message names the joint or pair, the time and the size;
    :attr:`RetargetResult.warnings <vitraj.animation.retarget.RetargetResult>` keeps
    them (``result.json``: ``retarget.warnings``)."""
