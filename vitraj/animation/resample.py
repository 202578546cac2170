"""Sampled animations and resampling of any animation onto the optimizer's time grid.

An *animation* here is anything with ``channel_names`` (sequence of str),
``start_time`` and ``end_time`` (float, seconds) and
``evaluate(t, derivative=0)`` returning an array of shape
``np.shape(t) + (n_channels,)`` (see :class:`Animation`). Both
:class:`~vitraj.animation.keyframes.KeyframeAnimation` and
:class:`SampledAnimation` (what a BVH clip becomes) qualify.

Time scale: ``time_scale`` stretches the animation's time axis. Output time
``tau`` in ``[0, T]`` reads the animation at ``start + tau / time_scale``, so
``time_scale = 2`` plays it twice as slowly (and halves velocities, quarters
accelerations); ``time_scale = 0.5`` plays it twice as fast.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Animation", "SampledAnimation", "ResampledAnimation", "resample", "time_grid", "check_span"]


@runtime_checkable
class Animation(Protocol):
    """What resampling and mapping need from an animation."""

    channel_names: Sequence[str]

    @property
    def start_time(self) -> float: ...

    @property
    def end_time(self) -> float: ...

    def evaluate(self, t, derivative: int = 0) -> np.ndarray: ...


class SampledAnimation:
    """Channels given as samples at known times, interpolated between them.

    Parameters
    ----------
    times : array_like, shape (n,)
        Strictly increasing sample times [s].
    values : array_like, shape (n, n_channels)
        Samples.
    channel_names : sequence of str
        One name per column.
    interpolation : {"cubic", "pchip", "linear"}
        ``"cubic"``: not-a-knot cubic spline (C2); ``"pchip"``: shape-preserving
        piecewise cubic Hermite (C1, no overshoot); ``"linear"``: piecewise linear
        (its derivative is piecewise constant, its second derivative zero).
        With fewer than 3 samples the spline methods fall back to linear.
    name : str
        Informative.

    Notes
    -----
    Outside ``[times[0], times[-1]]`` values are held constant and derivatives
    are zero, as for keyframe channels.
    """

    INTERPOLATIONS = ("cubic", "pchip", "linear")

    def __init__(self, times, values, channel_names: Sequence[str], *,
                 interpolation: str = "cubic", name: str = ""):
        times = np.asarray(times, dtype=float)
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = values[:, None]
        if times.ndim != 1 or len(times) < 1:
            raise ValueError("times must be a non-empty 1-D array")
        if values.shape != (len(times), len(channel_names)):
            raise ValueError(f"values must have shape ({len(times)}, {len(channel_names)}), "
                             f"got {values.shape}")
        if np.any(np.diff(times) <= 0):
            raise ValueError("times must be strictly increasing")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(values))):
            raise ValueError("times and values must be finite")
        if interpolation not in self.INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {self.INTERPOLATIONS}, "
                             f"got {interpolation!r}")
        if len(set(channel_names)) != len(channel_names):
            raise ValueError("channel names must be unique")
        self.times = times
        self.values = values
        self.channel_names = tuple(channel_names)
        self.interpolation = interpolation
        self.name = name
        self._spline = None
        if len(times) >= 3 and interpolation != "linear":
            from scipy.interpolate import CubicSpline, PchipInterpolator
            if interpolation == "cubic":
                self._spline = CubicSpline(times, values, axis=0)
            else:
                self._spline = PchipInterpolator(times, values, axis=0)

    #: Samples a :meth:`window` keeps at least (when the animation has them): four make
    #: the not-a-knot cubic a true cubic spline rather than one parabola or line.
    WINDOW_MIN_SAMPLES = 4
    #: A span starting less than this fraction of a sample period before a sample starts
    #: the window at that sample (its first step extrapolates that little): the walk's
    #: problem file starts at 0.0083 s, 0.004 of a frame before frame 1 (1/120 s), to
    #: read from frame 1, not from the calibration pose at frame 0.
    WINDOW_SNAP = 0.01

    def window(self, t0: float, t1: float) -> SampledAnimation:
        """The animation refitted on only the samples a span ``[t0, t1]`` reads.

        The samples kept run from the one at or just before ``t0`` (or just after it,
        when ``t0`` is less than :attr:`WINDOW_SNAP` of a sample period before it) to
        the one at or just after ``t1`` (further samples after it, up to :attr:`WINDOW_MIN_SAMPLES`
        in all, when the span lies within fewer), so samples before ``t0`` do not
        shape the interpolation: a spline through the whole clip carries, e.g., a
        capture's reference pose at frame 0 into the motion from frame 1 on. Channels
        unwrapped by :meth:`~vitraj.animation.bvh.BVH.to_animation` start at the
        file's own value at the first kept sample, as if the clip began there.

        Parameters
        ----------
        t0, t1 : float
            First and last time the span reads [s], ``t0 <= t1``.

        Returns
        -------
        SampledAnimation
            Same channels, interpolation and name; ``self`` when every sample is kept.
        """
        n = len(self.times)
        snap = self.WINDOW_SNAP * float(np.median(np.diff(self.times))) if n > 1 else 0.0
        i0 = int(np.clip(np.searchsorted(self.times, t0 + snap, side="right") - 1, 0, n - 1))
        i1 = int(np.clip(np.searchsorted(self.times, t1, side="left"), i0, n - 1))
        i1 = min(max(i1, i0 + self.WINDOW_MIN_SAMPLES - 1), n - 1)
        if i0 == 0 and i1 == n - 1:
            return self
        values = self.values[i0:i1 + 1].copy()
        turns = getattr(self, "_unwrap_turns", None)
        if turns is not None:  # whole turns the clip-wide unwrapping added before sample i0
            values -= turns[i0]
        out = SampledAnimation(self.times[i0:i1 + 1], values, self.channel_names,
                               interpolation=self.interpolation, name=self.name)
        if turns is not None:
            out._unwrap_turns = turns[i0:i1 + 1] - turns[i0]
        for attr in ("source",):
            if hasattr(self, attr):
                setattr(out, attr, getattr(self, attr))
        return out

    @property
    def start_time(self) -> float:
        """First sample time [s]."""
        return float(self.times[0])

    @property
    def end_time(self) -> float:
        """Last sample time [s]."""
        return float(self.times[-1])

    @property
    def duration(self) -> float:
        """``end_time - start_time`` [s]."""
        return self.end_time - self.start_time

    def __repr__(self):
        return (f"SampledAnimation({self.name!r}, {len(self.times)} samples, "
                f"{len(self.channel_names)} channels, {self.interpolation})")

    def evaluate(self, t, derivative: int = 0, channels: Sequence[str] | None = None) -> np.ndarray:
        """Evaluate channels (or their time derivatives) at times ``t``.

        Parameters
        ----------
        t : float or array_like
            Times [s].
        derivative : {0, 1, 2}
            Value, first or second time derivative.
        channels : sequence of str, optional
            Subset of channel names (default all).

        Returns
        -------
        ndarray, shape ``np.shape(t) + (n_channels,)``
        """
        if derivative not in (0, 1, 2):
            raise ValueError(f"derivative must be 0, 1 or 2, got {derivative!r}")
        t = np.asarray(t, dtype=float)
        tf = t.ravel()
        nc = len(self.channel_names)
        out = np.zeros((tf.size, nc))
        t0, t1 = self.times[0], self.times[-1]
        below, above = tf < t0, tf > t1
        inside = ~(below | above)
        if derivative == 0:
            out[below] = self.values[0]
            out[above] = self.values[-1]
        ti = tf[inside]
        if len(self.times) == 1:
            if derivative == 0:
                out[inside] = self.values[0]
        elif self._spline is not None:
            out[inside] = self._spline(ti, derivative) if derivative else self._spline(ti)
        else:
            k = np.clip(np.searchsorted(self.times, ti, side="right") - 1, 0, len(self.times) - 2)
            ta, tb = self.times[k], self.times[k + 1]
            slope = (self.values[k + 1] - self.values[k]) / (tb - ta)[:, None]
            if derivative == 0:
                out[inside] = self.values[k] + (ti - ta)[:, None] * slope
            elif derivative == 1:
                out[inside] = slope
        out = out.reshape(t.shape + (nc,))
        if channels is not None:
            idx = [self.channel_names.index(c) for c in channels]
            out = out[..., idx]
        return out


@dataclass(frozen=True)
class ResampledAnimation:
    """An animation sampled on a uniform grid ``t_k = k dt``, ``k = 0..N``.

    Attributes
    ----------
    t : ndarray, shape (N+1,)
        Output times [s], starting at 0.
    values : ndarray, shape (N+1, n_channels)
        Channel values.
    rates : ndarray, shape (N+1, n_channels)
        First derivatives with respect to output time.
    accelerations : ndarray, shape (N+1, n_channels)
        Second derivatives with respect to output time.
    channel_names : tuple of str
    dt : float
        Grid step [s].
    time_scale : float
        Stretch factor used (see the module docstring).
    source_times : ndarray, shape (N+1,)
        The animation times that were read.
    """

    t: np.ndarray
    values: np.ndarray
    rates: np.ndarray
    accelerations: np.ndarray
    channel_names: tuple
    dt: float
    time_scale: float
    source_times: np.ndarray

    @property
    def N(self) -> int:
        """Number of steps (``len(t) - 1``)."""
        return len(self.t) - 1

    def column(self, name: str) -> np.ndarray:
        """Values of one channel, shape (N+1,)."""
        return self.values[:, self.channel_names.index(name)]


def time_grid(dt: float, duration: float) -> np.ndarray:
    """Uniform grid ``k dt``, ``k = 0..N`` with ``N dt = duration``.

    Parameters
    ----------
    dt : float
        Step [s], > 0.
    duration : float
        ``T`` [s], >= 0; must be a whole number of steps (relative tolerance 1e-9).

    Returns
    -------
    ndarray, shape (N+1,)

    Raises
    ------
    ValueError
        If ``duration`` is not a multiple of ``dt``.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    if not (np.isfinite(duration) and duration >= 0):
        raise ValueError(f"duration must be a non-negative number, got {duration!r}")
    n = int(round(duration / dt))
    if abs(n * dt - duration) > 1e-9 * max(1.0, duration):
        raise ValueError(f"duration {duration:g} s is not a whole number of steps of "
                         f"dt = {dt:g} s (nearest: {n * dt:g} s)")
    return np.arange(n + 1) * dt


#: the most steps a run's grid may have (a run of 10^7 steps would need gigabytes for the
#: desired trajectory alone, and far more in the optimizer; docs/file-formats.md)
MAX_STEPS = 10_000_000


def check_span(animation: Animation, dt: float, duration: float | None = None, *,
               start: float | None = None, time_scale: float = 1.0, source=None) -> tuple:
    """Check that an animation covers a run's span; the grid and the times it reads.

    A run needs at least one step: an animation of one sample (a one-frame
    clip), ``duration <= 0``, a ``start`` outside the animation and a span
    ``start + duration / time_scale`` past its end are errors (a run past the
    end used to hold the last value silently).

    Parameters
    ----------
    animation : Animation
    dt : float
        Step [s], > 0.
    duration : float, optional
        ``T`` [s]; default the rest of the animation, rounded down to whole steps.
    start : float, optional
        Animation time at ``tau = 0`` (default its start).
    time_scale : float
        See the module docstring.
    source : str, optional
        The animation's file, for messages (default ``animation.source``).

    Returns
    -------
    tau : ndarray, shape (N+1,)
        Output times, ``N >= 1``.
    src : ndarray, shape (N+1,)
        Animation times read.

    Raises
    ------
    AnimationFileError
        Naming the file and the reason, e.g. ``walk.bvh: the run (start 0 s,
        duration 5 s) ends at 5 s, past the clip's end at 2.858 s``.
    """
    from .errors import AnimationFileError, SpanError

    src_name = source if source is not None else getattr(animation, "source", None)

    def fail(reason, key=None):
        """The animation file's error; with ``key`` the problem key at fault (a SpanError)."""
        return AnimationFileError(src_name, reason) if key is None else SpanError(src_name, reason, problem_key=key)

    if not (np.isfinite(dt) and dt > 0):
        raise fail(f"dt must be a positive number, got {dt!r}", "dt")
    if not (np.isfinite(time_scale) and time_scale > 0):
        raise fail(f"time_scale must be a positive number, got {time_scale!r}")
    t0, t1 = float(animation.start_time), float(animation.end_time)
    n_samples = len(getattr(animation, "times", (0, 1)))
    if n_samples < 2:
        raise fail(f"the clip has {n_samples} frame; a run needs at least 2 frames")
    t_start = t0 if start is None else float(start)
    eps = 1e-9 * max(1.0, abs(t1))
    if t1 - t0 <= eps:  # e.g. every channel keyed once: a pose, not a motion
        raise fail(f"the animation lasts 0 s (every key is at {t0:g} s); a run needs keys at two times at "
                   "least: key the pose again at the time it should be held until")
    if not np.isfinite(t_start) or t_start < t0 - eps or t_start >= t1 - eps:
        raise fail(f"start {t_start:g} s is outside the animation ({t0:g} s to {t1:g} s; "
                   f"a run needs at least one step before its end)", "animation.start")
    if duration is None:
        n = int(np.floor((t1 - t_start) * time_scale / dt + 1e-6))
        if n < 1:  # the step asked for, or the start (when the whole animation holds a step)
            at_fault = "animation.start" if start is not None and (t1 - t0) * time_scale / dt >= 1 else "dt"
            raise fail(f"the animation from {t_start:g} s to its end at {t1:g} s is shorter "
                       f"than one step of {dt:g} s", at_fault)
        if n > MAX_STEPS:
            raise fail(f"the animation from {t_start:g} s to its end at {t1:g} s is {n:.3g} steps of {dt:g} s, "
                       f"more than a run takes ({MAX_STEPS:.0e}): give a duration, or a larger dt", "dt")
        tau = np.arange(n + 1) * dt
    else:
        if not (np.isfinite(duration) and duration > 0):
            raise fail(f"the run's duration must be > 0 s, got {duration:g}", "animation.duration")
        end = t_start + duration / time_scale
        if duration / dt > MAX_STEPS:
            raise fail(f"a run of {duration:g} s is {duration / dt:.3g} steps of {dt:g} s, more than a run takes "
                       f"({MAX_STEPS:.0e}): a shorter duration or a larger dt", "animation.duration")
        if end > t1 + eps:
            raise fail(f"the run (start {t_start:g} s, duration {duration:g} s"
                       + (f", time scale {time_scale:g}" if time_scale != 1 else "")
                       + f") ends at {end:g} s, past the animation's end at {t1:g} s", "animation.duration")
        try:
            tau = time_grid(dt, duration)
        except ValueError as exc:
            raise fail(str(exc), "animation.duration") from None
    return tau, t_start + tau / time_scale


def resample(animation: Animation, dt: float, duration: float | None = None, *,
             time_scale: float = 1.0, start: float | None = None,
             channels: Sequence[str] | None = None) -> ResampledAnimation:
    """Sample an animation on the optimizer's grid over ``[0, T]``.

    Parameters
    ----------
    animation : Animation
        Keyframe, sampled (BVH) or any object following :class:`Animation`.
    dt : float
        Output step [s].
    duration : float, optional
        Output length ``T`` [s], a whole number of steps. Default: the
        animation's remaining length times ``time_scale``, rounded *down* to a
        whole number of steps (times past the animation's end hold its last value).
    time_scale : float
        > 0; output time ``tau`` reads the animation at ``start + tau / time_scale``
        (``2`` = twice as slow).
    start : float, optional
        Animation time read at ``tau = 0`` (default ``animation.start_time``).
    channels : sequence of str, optional
        Channels to sample (default all).

    Returns
    -------
    ResampledAnimation
        Values and analytic first and second derivatives with respect to the
        output time (chain rule: ``d/dtau = (1/time_scale) d/dt``).
    """
    if not (np.isfinite(time_scale) and time_scale > 0):
        raise ValueError(f"time_scale must be a positive number, got {time_scale!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    names = tuple(animation.channel_names) if channels is None else tuple(channels)
    missing = [c for c in names if c not in animation.channel_names]
    if missing:
        raise KeyError(f"animation has no channel(s) {missing}; it has "
                       f"{list(animation.channel_names)}")
    t_start = animation.start_time if start is None else float(start)
    if duration is None:
        length = max(animation.end_time - t_start, 0.0) * time_scale
        n = int(np.floor(length / dt + 1e-6))
        tau = np.arange(n + 1) * dt
    else:
        tau = time_grid(dt, duration)
    src = t_start + tau / time_scale
    idx = [list(animation.channel_names).index(c) for c in names]

    def ev(d):
        a = np.asarray(animation.evaluate(src, d), dtype=float)
        return a[:, idx] * (1.0 / time_scale) ** d

    return ResampledAnimation(t=tau, values=ev(0), rates=ev(1), accelerations=ev(2),
                              channel_names=names, dt=float(dt), time_scale=float(time_scale),
                              source_times=src)
