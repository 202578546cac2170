"""The continuous curve a discrete kinematic input sequence stands for: what the stand
plays between the optimizer's samples, and what the finer replay feeds the dynamics.

Convention (docs/constraints.md §5). The samples ``q_0, ..., q_N`` of a kinematic
configuration at ``t_k = t_0 + k dt`` are the control points of the uniform *quadratic*
B-spline whose knots are the step midpoints ``t_{k+1/2}``. On ``[t_{k-1/2}, t_{k+1/2}]``,
with ``s = (t - t_k) / dt`` in ``[-1/2, 1/2]``::

    q(t)   = q_k + s (q_{k+1} - q_{k-1}) / 2 + (s^2 / 2 + 1/8) (q_{k+1} - 2 q_k + q_{k-1})
    q'(t)  = ((q_{k+1} - q_{k-1}) / 2 + s (q_{k+1} - 2 q_k + q_{k-1})) / dt
    q''(t) = (q_{k+1} - 2 q_k + q_{k-1}) / dt^2

Two ghost points ``q_{-1} = 2 q_0 - q_1`` and ``q_{N+1} = 2 q_N - q_{N-1}`` make the first
and last half steps straight, so the curve starts at ``q_0`` and ends at ``q_N``.

Why this curve and not an interpolating cubic spline:

* It is the midpoint rule's own picture of the motion. At every midpoint it passes
  ``(q_k + q_{k+1}) / 2`` with velocity ``(q_{k+1} - q_k) / dt``: exactly the configuration
  and velocity at which the midpoint VI evaluates the Lagrangian over step ``k``
  (docs/algorithms.md §2). Its acceleration over the cell around ``t_k`` is the second
  difference, the acceleration the optimizer's stand rows bound.
* Limits on the samples hold at every instant. B-spline basis functions are
  non-negative and sum to one, so ``q(t)`` is a convex combination of neighbouring
  samples; ``q'`` interpolates the first differences linearly and ``q''`` is piecewise
  constant at the second differences (de Boor, *A Practical Guide to Splines*, rev. ed.,
  Springer 2001, ch. IX: the convex-hull property and differentiation of B-spline
  series). So a sequence whose samples, first and second differences are within a
  stand's position, velocity and acceleration limits is within them in continuous time,
  and its resampling at any rate is too (finite differences of the curve are averages of
  its derivatives). An interpolating C2 cubic spline's acceleration at the knots solves
  ``M_{k-1} + 4 M_k + M_{k+1} = 6 (second difference)``: it rings around any jump of the
  second differences (ratio ``-(2 - sqrt 3)`` per knot) and overshoots them.
* The price: the curve does not pass through the samples in between the ends; at ``t_k``
  it is ``q_k + dt^2 q''_k / 8``, an offset of second order in ``dt``, the order of the
  midpoint rule's own error.

Measured (docs/constraints.md §5): on the bundled wave's optimum the replayed string
tension dips to -2.37 N through the cubic spline and to -0.08 N through this curve.
"""

from __future__ import annotations

import numpy as np

__all__ = ["midpoint_curve"]


def midpoint_curve(samples, dt: float, t, derivative: int = 0, t0: float = 0.0) -> np.ndarray:
    """Evaluate the quadratic B-spline of the samples (module docstring) or a derivative.

    Parameters
    ----------
    samples : array_like, shape (N+1,) or (N+1, n)
        ``q_k`` at ``t_0 + k dt``, ``N >= 0`` (one sample: a constant curve).
    dt : float
        Sample step [s], > 0.
    t : array_like, shape (M,)
        Times [s] in ``[t_0, t_0 + N dt]`` (a rounding-level excess is clipped).
    derivative : {0, 1, 2}
        The curve, its velocity or its acceleration (units of ``samples`` per s^derivative).
    t0 : float
        Time of the first sample [s].

    Returns
    -------
    ndarray, shape (M,) or (M, n)

    Raises
    ------
    ValueError
        For a bad ``dt`` or ``derivative``, or times outside the samples' span.
    """
    q = np.asarray(samples, dtype=float)
    vector = q.ndim == 2
    q = q if vector else q[:, None]
    if q.ndim != 2 or len(q) < 1:
        raise ValueError(f"samples must have shape (N+1,) or (N+1, n) with N >= 0; got {np.shape(samples)}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    if derivative not in (0, 1, 2):
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative}")
    N = len(q) - 1
    tau = (np.atleast_1d(np.asarray(t, dtype=float)) - t0) / dt
    slack = 1e-9 * max(N, 1)
    if np.any(~np.isfinite(tau)) or np.any(tau < -slack) or np.any(tau > N + slack):
        raise ValueError(f"times must lie in [{t0}, {t0 + N * dt}] (the samples' span)")
    if N == 0:
        out = np.repeat(q, len(tau), axis=0) if derivative == 0 else np.zeros((len(tau), q.shape[1]))
        return out if vector else out[:, 0]
    tau = np.clip(tau, 0.0, N)
    ext = np.vstack([2 * q[0] - q[1], q, 2 * q[-1] - q[-2]])  # ghosts: straight end half steps
    k = np.minimum(np.floor(tau + 0.5).astype(int), N)
    s = (tau - k)[:, None]
    before, here, after = ext[k], ext[k + 1], ext[k + 2]
    half_diff = 0.5 * (after - before)
    second = after - 2.0 * here + before
    if derivative == 0:
        out = here + s * half_diff + (0.5 * s * s + 0.125) * second
    elif derivative == 1:
        out = (half_diff + s * second) / dt
    else:
        out = second / dt**2
    return out if vector else out[:, 0]
