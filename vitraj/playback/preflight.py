"""Preflight: everything that is decided before anything moves.

1. :func:`prepare_sequence` maps the result's kinematic trajectory onto the
   stand's axes, checks it against the limits at the optimizer's ``dt``,
   resamples it to the command rate (the quadratic B-spline of the samples,
   :mod:`vitraj.dynamics.input_curve`: the midpoint rule's own curve, within the
   samples' limits at every instant) and checks the resampled sequence again (a
   guard: finite differences of the curve are averages of its derivatives, so it
   passes whenever the first check does).  Any violation refuses the sequence
   with a :class:`PreflightError` listing the first violations.  This runs
   before the serial port is opened.
2. :func:`build_plan` adds a ramp-in from the stand's present position to the
   first set-point and a ramp-out from the last set-point to rest (at each
   axis's ``home`` if given, else where the sequence ends).  Ramps are quintic
   polynomials matching position, velocity and acceleration at both ends,
   stretched until they use at most ``ramp_margin`` of each limit (all of it
   where the sequence's own boundary state needs more, or no shorter-margin
   ramp exists).  The whole plan is checked once more.

The sequence's boundary state, which a ramp meets, is that of its resampled samples
(:func:`boundary_state`): their own finite differences, within the limits as every
sample's is. (An interpolating not-a-knot spline, used before, extrapolates its end
curvature: where a sequence started or ended at full acceleration its end acceleration
lay beyond the limit and no ramp meeting it passed the plan's check.)  Each ramp is
checked with the sequence's neighbouring samples, as the plan is.

Limits are checked on the discrete sequence with finite differences at its own
step ``h``: velocity ``(x[j+1]-x[j])/h``, acceleration
``(x[j+1]-2x[j]+x[j-1])/h**2``.  Values are in wire (axis) order, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics.input_curve import midpoint_curve
from .result import PlaybackResult
from .stand import Stand

__all__ = ["LimitViolation", "PreflightError", "check_limits", "Sequence", "Plan",
           "prepare_sequence", "boundary_state", "build_plan", "quintic", "ramp",
           "PHASE_RAMP_IN", "PHASE_PLAY", "PHASE_RAMP_OUT"]

PHASE_RAMP_IN, PHASE_PLAY, PHASE_RAMP_OUT = 0, 1, 2
_UNITS = {"position": "m", "velocity": "m/s", "acceleration": "m/s^2"}
_REL_TOL = 1e-9


@dataclass(frozen=True)
class LimitViolation:
    """One sample of a sequence outside a limit.

    Attributes
    ----------
    axis : str
        Axis name (and the kinematic variable it drives in ``drives``).
    drives : str
    kind : {"position", "velocity", "acceleration"}
    index : int
        Sample index in the checked sequence.
    time : float
        Time of the sample, s.
    value, limit : float
        Offending value and the limit it violates (SI units).
    where : str
        Which sequence: e.g. "optimizer sequence", "resampled", "plan".
    """

    axis: str
    drives: str
    kind: str
    index: int
    time: float
    value: float
    limit: float
    where: str

    def __str__(self) -> str:
        u = _UNITS[self.kind]
        rel = "<" if self.kind == "position" and self.value < self.limit else ">"
        return (f"{self.where}: axis {self.axis} ({self.drives}) {self.kind} "
                f"{self.value:.6g} {u} {rel} limit {self.limit:.6g} {u} "
                f"at t={self.time:.4f} s (sample {self.index})")


class PreflightError(RuntimeError):
    """The sequence is refused; ``violations`` holds every violation found."""

    def __init__(self, message: str, violations: list[LimitViolation] | None = None):
        super().__init__(message)
        self.violations = violations or []


def check_limits(x: np.ndarray, h: float, stand: Stand, *, t0: float = 0.0,
                 where: str = "sequence") -> list[LimitViolation]:
    """Check a uniformly sampled sequence against the stand's limits.

    Parameters
    ----------
    x : ndarray, shape (M, n_axes)
        Positions in metres, wire order, sampled every ``h`` seconds.
    h : float
        Sample step, s.
    stand : Stand
    t0 : float
        Time of sample 0, s (for the report).
    where : str
        Label of the sequence in the report.

    Returns
    -------
    list of LimitViolation
        Sorted by time, then axis.  Empty if the sequence is within limits.
    """
    x = np.asarray(x, dtype=float)
    out: list[LimitViolation] = []
    pmin, pmax = stand.position_min, stand.position_max
    vmax, amax = stand.velocity_max, stand.acceleration_max
    checks = []
    lo = x < pmin - _REL_TOL * np.abs(pmin)
    hi = x > pmax + _REL_TOL * np.abs(pmax)
    checks.append(("position", lo, x, np.broadcast_to(pmin, x.shape), 0))
    checks.append(("position", hi, x, np.broadcast_to(pmax, x.shape), 0))
    if len(x) >= 2:
        v = np.diff(x, axis=0) / h
        bad = np.abs(v) > vmax * (1 + _REL_TOL)
        # a velocity between samples j and j+1 is reported at sample j+1
        checks.append(("velocity", bad, v, np.broadcast_to(vmax, v.shape), 1))
    if len(x) >= 3:
        a = (x[2:] - 2 * x[1:-1] + x[:-2]) / h**2
        bad = np.abs(a) > amax * (1 + _REL_TOL)
        checks.append(("acceleration", bad, a, np.broadcast_to(amax, a.shape), 1))
    for kind, bad, val, lim, shift in checks:
        for j, i in np.argwhere(bad):
            ax = stand.axes[i]
            out.append(LimitViolation(ax.name, ax.drives, kind, int(j + shift),
                                      t0 + (j + shift) * h, float(val[j, i]),
                                      float(lim[j, i]), where))
    out.sort(key=lambda v: (v.time, stand.axis_names.index(v.axis), v.kind))
    return out


def _refuse(violations: list[LimitViolation], head: str, n_show: int = 8) -> PreflightError:
    lines = [f"{head}: {len(violations)} limit violation(s); first:"]
    lines += [f"  {v}" for v in violations[:n_show]]
    if len(violations) > n_show:
        lines.append(f"  ... and {len(violations) - n_show} more")
    return PreflightError("\n".join(lines), violations)


@dataclass(frozen=True)
class Sequence:
    """The optimized kinematic sequence, resampled to the command rate.

    Attributes
    ----------
    h : float
        Command period, s.
    t : ndarray, shape (M,)
        Result time of each sample, s (``t[0]`` is the result's ``t[0]``).
    x : ndarray, shape (M, n_axes)
        Set-points, metres, wire order.
    v, a : ndarray, shape (n_axes,)
        Velocity and acceleration at the first sample, of the samples
        (:func:`boundary_state`).
    v_end, a_end : ndarray, shape (n_axes,)
        The same at the last sample.
    """

    h: float
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    v_end: np.ndarray
    a_end: np.ndarray


def prepare_sequence(result: PlaybackResult, stand: Stand,
                     rate: float | None = None) -> Sequence:
    """Map, check and resample the result's kinematic trajectory.

    Parameters
    ----------
    result : PlaybackResult
    stand : Stand
    rate : float, optional
        Command rate, Hz (default ``stand.command_rate``).

    Returns
    -------
    Sequence

    Raises
    ------
    PreflightError
        If the result's kinematic variables and the stand's axes do not
        match, or if the sequence violates a limit (before or after
        resampling).
    """
    rate = stand.command_rate if rate is None else float(rate)
    src = str(result.path) if result.path else "result"
    kn = set(result.kinematic_names)
    missing = [d for d in stand.drives if d not in kn]
    if missing:
        raise PreflightError(f"{src}: stand axes drive {missing}, which are not kinematic "
                             f"variables of the result ({sorted(kn)})")
    undriven = [k for k in result.kinematic_names if k not in stand.drives]
    if undriven:
        raise PreflightError(f"{src}: kinematic variables {undriven} are driven by no axis of "
                             f"stand {stand.name!r}")
    qk = result.kinematic(stand.drives)
    v = check_limits(qk, result.dt, stand, t0=result.t[0], where="optimizer sequence")
    if v:
        raise _refuse(v, f"{src}: refused")
    h = 1.0 / rate
    t0, tn = result.t[0], result.t[-1]
    m = int(round((tn - t0) * rate))
    t = np.minimum(t0 + np.arange(m + 1) * h, tn)
    x = midpoint_curve(qk, result.dt, t, t0=t0)
    v = check_limits(x, h, stand, t0=t0, where=f"resampled to {rate:g} Hz")
    if v:
        raise _refuse(v, f"{src}: refused")
    v0, a0 = boundary_state(x, h)
    vn, an = boundary_state(x, h, end=True)
    return Sequence(h=h, t=t, x=x, v=v0, a=a0, v_end=vn, a_end=an)


def boundary_state(x: np.ndarray, h: float, end: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the first (or last) sample of a sequence, such
    that a curve meeting them continues the samples' own finite differences.

    With ``A = (x_0 - 2 x_1 + x_2) / h^2``, the first second difference (within the
    limits when the sequence is), the state at ``x_0`` is ``a = A`` and
    ``v = (x_1 - x_0) / h - A h / 2``: a curve through ``x_0`` with this velocity,
    acceleration and jerk ``j`` passes ``x_{-1} = x_0 - v h + A h^2 / 2 - j h^3 / 6``,
    so the second difference across the junction is ``A - j h / 6``, the sequence's
    own first acceleration up to the curve's jerk. At the last sample the mirror image
    (``A`` the last second difference, ``v = (x_M - x_{M-1}) / h + A h / 2``). A
    sequence of two samples has ``a = 0`` and the one velocity it has.

    Parameters
    ----------
    x : ndarray, shape (M, n_axes)
        Samples, metres, at step ``h``; ``M >= 2``.
    h : float
        Step, s.
    end : bool
        The state at the last sample instead of the first.

    Returns
    -------
    v, a : ndarray, shape (n_axes,)
        m/s, m/s^2.
    """
    x = np.asarray(x, dtype=float)
    if end:
        x = x[::-1]
    a = (x[0] - 2 * x[1] + x[2]) / h**2 if len(x) >= 3 else np.zeros(x.shape[1])
    v = (x[1] - x[0]) / h - 0.5 * a * h
    return (-v, a) if end else (v, a)


def quintic(p0, v0, a0, p1, v1, a1, T: float, s: np.ndarray) -> np.ndarray:
    """Quintic polynomial segment matching position, velocity, acceleration.

    Parameters
    ----------
    p0, v0, a0, p1, v1, a1 : array_like, shape (n,)
        Boundary position (m), velocity (m/s), acceleration (m/s^2).
    T : float
        Duration, s.
    s : ndarray, shape (M,)
        Times in [0, T] at which to evaluate.

    Returns
    -------
    ndarray, shape (M, n)
    """
    p0, v0, a0, p1, v1, a1 = (np.asarray(z, dtype=float) for z in (p0, v0, a0, p1, v1, a1))
    d = p1 - p0
    c3 = (20 * d - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T**2) / (2 * T**3)
    c4 = (-30 * d + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T**2) / (2 * T**4)
    c5 = (12 * d - 6 * (v1 + v0) * T + (a1 - a0) * T**2) / (2 * T**5)
    s = np.asarray(s, dtype=float)[:, None]
    return p0 + v0 * s + 0.5 * a0 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5


def ramp(p0, v0, a0, p1, v1, a1, h: float, stand: Stand,
         min_duration: float = 0.1, max_duration: float = 120.0, *,
         before=None, after=None) -> np.ndarray:
    """Shortest quintic ramp (on the command grid) within ``ramp_margin`` of the limits.

    The margin is relaxed to the full limit where the boundary velocity or
    acceleration (taken from the optimized sequence) is itself larger, and
    for every axis when no ramp within the margin exists (a sequence that
    starts with a large acceleration leaves only a narrow window of
    durations).

    Parameters
    ----------
    p0, v0, a0, p1, v1, a1 : array_like, shape (n_axes,)
        Start and end states, wire order, SI units.
    h : float
        Command period, s.
    stand : Stand
    min_duration, max_duration : float
        Shortest and longest ramp, s.
    before, after : array_like, shape (n_axes,), optional
        The set-point played just before the ramp's start and just after its end
        (the sequence's neighbouring sample), so that the velocity and acceleration
        across each junction are checked as the plan is: by finite differences of
        the samples actually sent. Default: ``before`` extrapolated from ``p0, v0,
        a0`` (a Taylor step back), ``after`` none (nothing follows). A quintic
        matches the boundary state only to first order in ``h`` in its samples: at
        a boundary acceleration near the limit, the finite difference across the
        junction can exceed it for some durations, which this check rejects.

    Returns
    -------
    ndarray, shape (M, n_axes)
        Samples at s = h, 2h, ..., T (the start state itself excluded, the
        end state included).

    Raises
    ------
    PreflightError
        If no ramp within the limits exists (e.g. the target lies outside
        the position limits).
    """
    f = stand.ramp_margin
    for margin in (f, 1.0) if f < 1.0 else (f,):
        x = _ramp_within(p0, v0, a0, p1, v1, a1, h, stand, margin, min_duration, max_duration, before, after)
        if x is not None:
            return x
    raise PreflightError(f"no ramp of at most {max_duration:g} s within the limits from "
                         f"{np.round(p0, 5)} to {np.round(p1, 5)} (check positions against the "
                         "limits)")


def _ramp_within(p0, v0, a0, p1, v1, a1, h, stand, f, min_duration, max_duration, before=None, after=None):
    """The shortest ramp on the grid within a fraction ``f`` of the limits (checked
    with the samples ``before`` and ``after`` it, :func:`ramp`), or None."""
    if before is None:
        before = np.asarray(p0, float) - np.asarray(v0, float) * h + 0.5 * np.asarray(a0, float) * h**2
    tail = np.empty((0, len(np.atleast_1d(p0)))) if after is None else np.atleast_2d(np.asarray(after, float))
    d = np.abs(np.asarray(p1, float) - np.asarray(p0, float))
    # the ramp may use a fraction f of each limit, or all of it where a boundary
    # state (from the already-checked sequence) itself needs more than f
    vb = np.maximum(np.abs(np.asarray(v0, float)), np.abs(np.asarray(v1, float)))
    ab = np.maximum(np.abs(np.asarray(a0, float)), np.abs(np.asarray(a1, float)))
    vm = np.where(vb > f * stand.velocity_max, stand.velocity_max, f * stand.velocity_max)
    am = np.where(ab > f * stand.acceleration_max, stand.acceleration_max, f * stand.acceleration_max)
    T = max(min_duration, float(np.max(1.875 * d / vm)),
            float(np.max(np.sqrt(5.7735 * d / am))))
    T = np.ceil(T / h) * h
    while T <= max_duration:
        n = int(round(T / h))
        s = np.arange(1, n + 1) * h
        x = quintic(p0, v0, a0, p1, v1, a1, T, s)
        # include the samples around the ramp: the one before p0, p0, and the one after p1
        prev = np.vstack([np.asarray(before, float), np.asarray(p0, float), x, tail])
        ok = (np.all(prev >= stand.position_min - 1e-12)
              and np.all(prev <= stand.position_max + 1e-12)
              and np.all(np.abs(np.diff(prev, axis=0)) / h <= vm * (1 + 1e-6) + 1e-12)
              and np.all(np.abs(np.diff(prev, 2, axis=0)) / h**2 <= am * (1 + 1e-6) + 1e-9))
        if ok:
            return x
        # a boundary acceleration makes long ramps swing wide: the feasible durations
        # can be a narrow window, so step finely at first
        T = np.ceil(min(T + 0.1, 1.25 * T) / h) * h
    return None


@dataclass(frozen=True)
class Plan:
    """The full set-point stream sent to the stand.

    Attributes
    ----------
    h : float
        Command period, s.
    x : ndarray, shape (M, n_axes)
        Set-points, metres, wire order; tick j is due at ``j * h`` after start.
    phase : ndarray of int, shape (M,)
        ``PHASE_RAMP_IN`` (0), ``PHASE_PLAY`` (1) or ``PHASE_RAMP_OUT`` (2).
    play_start : int
        Index of the first ``PHASE_PLAY`` tick.
    t_result : ndarray, shape (M,)
        Result time of each tick: ``result.t[0] + (j - play_start) * h``
        (extrapolated through the ramps), s.
    """

    h: float
    x: np.ndarray
    phase: np.ndarray
    play_start: int
    t_result: np.ndarray

    @property
    def n_ticks(self) -> int:
        """Number of set-points."""
        return len(self.x)

    @property
    def duration(self) -> float:
        """Duration of the stream, s."""
        return self.n_ticks * self.h


def build_plan(seq: Sequence, stand: Stand, present: np.ndarray,
               settle: float = 0.1) -> Plan:
    """Add ramp-in from ``present`` and ramp-out to rest; check the whole plan.

    Parameters
    ----------
    seq : Sequence
        From :func:`prepare_sequence`.
    stand : Stand
    present : ndarray, shape (n_axes,)
        The stand's present position, metres (from its status reply).
    settle : float
        Hold time, s, appended after the ramp-out and prepended before the
        ramp-in so the stand starts and ends at rest.

    Returns
    -------
    Plan

    Raises
    ------
    PreflightError
        If the present position is outside the limits or the plan violates a
        limit.
    """
    present = np.asarray(present, dtype=float)
    h = seq.h
    out = [(i, float(present[i])) for i, ax in enumerate(stand.axes)
           if not ax.position_min <= present[i] <= ax.position_max]
    if out:
        i, p = out[0]
        raise PreflightError(f"stand present position of axis {stand.axes[i].name} "
                             f"({p:.6g} m) is outside its limits; move it by hand first")
    z = np.zeros(stand.n_axes)
    n_settle = max(1, int(round(settle / h)))
    hold_in = np.repeat(present[None], n_settle, axis=0)
    # the ramps are checked across their junctions with the sequence's own neighbouring
    # samples, as the whole plan is below (x[0] is in play)
    rin = ramp(present, z, z, seq.x[0], seq.v, seq.a, h, stand, before=present,
               after=seq.x[1] if len(seq.x) > 1 else None)[:-1]
    end = seq.x[-1]
    target = stand.home_or(end)
    rout = ramp(end, seq.v_end, seq.a_end, target, z, z, h, stand,
                before=seq.x[-2] if len(seq.x) > 1 else None)
    hold_out = np.repeat(rout[-1:], n_settle, axis=0)
    x = np.vstack([hold_in, rin, seq.x, rout, hold_out])
    phase = np.concatenate([np.full(len(hold_in) + len(rin), PHASE_RAMP_IN),
                            np.full(len(seq.x), PHASE_PLAY),
                            np.full(len(rout) + len(hold_out), PHASE_RAMP_OUT)])
    play_start = len(hold_in) + len(rin)
    # prepend the present position as sample -1 so the first step is checked too
    v = check_limits(np.vstack([present, x]), h, stand, t0=-h, where="plan")
    if v:
        raise _refuse(v, "plan refused")
    t_res = seq.t[0] + (np.arange(len(x)) - play_start) * h
    return Plan(h=h, x=x, phase=phase.astype(np.int8), play_start=play_start, t_result=t_res)
