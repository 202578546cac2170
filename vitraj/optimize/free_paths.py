"""Desired paths of the *free* kinematic configurations, made consistent with the cost.

A desired trajectory's free configurations (string origins and lengths that no mapping
or retarget animates) get their desired values from the method, not from the user: a
constant nominal, a string-held start, or with ``hold_start(follow=True)`` the hooks'
horizontal displacement in the retargeted motion. The tracking cost weights their
positions lightly but their accelerations heavily (the kinematic-acceleration term
that keeps string motion smooth), and it weights the acceleration *error* against the
desired path's own second differences. A followed path carries every jitter of the
capture, amplified by ``1/dt^2`` (measured on the walk clip: string origins with
11-20 m/s^2 rms and up to 117 m/s^2), so the cost asked the strings to shake.

:func:`smooth_free_path` replaces such a path ``f`` by the minimizer of the cost's own
terms for that configuration taken alone (docs/constraints.md §6, eq. 6.1),

    sum_k dt [ ½ w_q (o_k - f_k)^2 + ½ w_v (Do_k - Df_k)^2 + ½ w_a (D2o_k)^2 ],

``D`` and ``D2`` the first and second differences divided by ``dt`` and ``dt^2``, with
the first sample held (``o_0 = f_0``: the start). It is a Whittaker (Hodrick-Prescott)
smoother whose trade-off is the cost's: with ``w_a = 0`` it returns ``f``; a path of
constant velocity (no acceleration) is returned unchanged.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["smooth_free_path"]


def smooth_free_path(f, dt, position_weight, velocity_weight, acceleration_weight):
    """The minimizer of eq. (6.1) of docs/constraints.md for one configuration's path.

    Parameters
    ----------
    f : array (N+1,)
        The desired path (units of the configuration, e.g. m), sampled every ``dt``.
    dt : float
        Time step [s].
    position_weight, velocity_weight, acceleration_weight : float
        ``w_q`` [per unit^2 and second] (the configuration's weight plus that of the
        string input toward it), ``w_v`` [per (unit/s)^2 and second], ``w_a`` [per
        (unit/s^2)^2 and second]: the cost's own weights (½ convention). Not negative.

    Returns
    -------
    ndarray (N+1,)
        The smoothed path, with ``o_0 = f_0``. ``f`` itself (a copy) when
        ``acceleration_weight`` is 0, the path is constant, it has fewer than three
        samples, or nothing but the acceleration is weighted (no unique minimizer).
    """
    f = np.asarray(f, dtype=float)
    wq, wv, wa = float(position_weight), float(velocity_weight), float(acceleration_weight)
    if min(wq, wv, wa) < 0:
        raise ValueError("weights must not be negative")
    n = len(f)
    if wa == 0 or n < 3 or np.ptp(f) == 0 or wq + wv == 0:
        return f.copy()
    D1 = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n)) / dt
    D2 = sp.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n)) / dt ** 2
    H = (wq * sp.eye(n) + wv * (D1.T @ D1) + wa * (D2.T @ D2)).tocsc()
    # solved for the change o - f (zero at the held start): H (o - f) = -w_a D2'D2 f, whose
    # right-hand side is the path's own acceleration term, so a path without acceleration
    # comes back to rounding of f, not to rounding of the system's condition (~w_a/dt^4)
    rhs = -wa * (D2.T @ (D2 @ f))
    free = np.arange(1, n)                # o_0 = f_0 held: the start
    out = f.copy()
    out[free] += spla.spsolve(H[free][:, free].tocsc(), rhs[free])
    return out
