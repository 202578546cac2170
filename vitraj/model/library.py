"""Models built in code: parametric families that a file cannot express.

:func:`hung_chain` builds an n-link planar chain hung from strings at both ends, used
for scaling benchmarks.
"""

from __future__ import annotations

from .model import Model, ModelBuilder

__all__ = ["hung_chain"]


def hung_chain(n: int, link_length: float = 0.2, link_mass: float = 0.1, damping: float = 0.01,
               height: float = 2.0, gravity: float = 9.8) -> Model:
    """An n-link planar chain hung from two strings, one at each end.

    Planar in x-y with gravity ``(0, -gravity, 0)``. The chain floats freely: link 1
    has its start at ``(x, y)`` and absolute angle ``theta1`` (about z); link ``i > 1``
    turns by ``theta<i>`` relative to link ``i - 1``. At zero angles the links lie
    along +x, so the straight chain runs from ``(x, y)`` to ``(x + n l, y)``. One string
    is tied to the start of link 1 (``left``), one to the end of link n (``right``);
    each string's origin slides along a horizontal bar at ``y = height`` (kinematic
    ``left_x`` / ``right_x``) and its length is controlled (kinematic ``left_length``
    / ``right_length``).

    Parameters
    ----------
    n : int
        Number of links (>= 1).
    link_length, link_mass : float
        Length (m) and mass (kg) of each link, a uniform rod
        (``Izz = m l^2 / 12`` about its midpoint).
    damping : float
        Viscous damping on each relative joint ``theta2 .. thetan`` (N m s/rad).
    height : float
        Height of the string bars (m).
    gravity : float
        Magnitude of gravity (m/s^2).

    Returns
    -------
    Model
        Configurations ``x, y, theta1, ..., theta<n>`` (dynamic, ``n + 2``), then
        ``left_x, left_length, right_x, right_length`` (kinematic). A consistent
        pose: ``y = y0``, all angles 0, ``left_x = x``, ``right_x = x + n l``, both
        lengths ``height - y0``.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"hung_chain needs n >= 1 links, got {n}")
    L, m = float(link_length), float(link_mass)
    b = ModelBuilder(f"hung_chain_{n}", gravity=(0.0, -float(gravity), 0.0))
    b.add_frame("base_x", "world", "tx", config="x")
    b.add_frame("base_y", "base_x", "ty", config="y")
    parent = "base_y"
    for i in range(1, n + 1):
        b.add_frame(f"link{i}", parent, "rz", config=f"theta{i}")
        b.add_body(f"link{i}", f"link{i}", m, com=(L / 2, 0.0, 0.0), inertia=(0.0, m * L * L / 12, m * L * L / 12))
        if i > 1 and damping:
            b.add_damping(f"theta{i}", damping)
        b.add_frame(f"link{i}_end", f"link{i}", "tx", value=L)
        parent = f"link{i}_end"
    for side, attach in (("left", "link1"), ("right", f"link{n}_end")):
        b.add_frame(f"{side}_bar", "world", "const", xyz=(0.0, float(height), 0.0))
        b.add_frame(f"{side}_origin", f"{side}_bar", "tx", config=f"{side}_x", kinematic=True)
        b.add_frame(f"{side}_len", f"{side}_origin", "tz", config=f"{side}_length", kinematic=True)
        b.add_distance_constraint(f"{side}_string", attach, f"{side}_origin", length_config=f"{side}_length")
    return b.build()
