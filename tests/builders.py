"""Small models built with the builder API, for tests that must not depend on files."""

import numpy as np

from vitraj.model.model import ModelBuilder


def pendulum(mass=1.0, length=1.0, g=9.8, damping=0.0):
    b = ModelBuilder("pendulum", gravity=(0, -g, 0))
    b.add_frame("theta", "world", "rz", config="theta")
    b.add_frame("bob", "theta", "ty", value=-length)
    b.add_body("bob", "bob", mass=mass)
    b.add_force_input("torque", "theta")
    if damping:
        b.add_damping("theta", damping)
    return b.build()


def spatial_chain():
    """A 3-D chain with every primitive kind, full inertias, a config spring and a
    point spring: exercises all derivative paths."""
    b = ModelBuilder("spatial_chain", gravity=(0.1, -0.3, -9.81))
    b.add_frame("base_x", "world", "tx", config="x")
    b.add_frame("yaw", "base_x", "rz", config="yaw")
    b.add_frame("off", "yaw", "const", xyz=(0.1, 0.2, -0.05), rpy=(0.3, -0.2, 0.5))
    b.add_frame("pitch", "off", "ry", config="pitch")
    b.add_frame("roll", "pitch", "rx", config="roll")
    b.add_frame("slide", "roll", "tz", config="slide")
    b.add_frame("tip", "slide", "const", xyz=(0.3, -0.1, 0.2))
    I1 = np.array([[0.2, 0.01, -0.02], [0.01, 0.15, 0.03], [-0.02, 0.03, 0.1]])
    b.add_body("cart", "base_x", 2.0, com=(0.0, 0.1, 0.0), inertia=(0.1, 0.2, 0.3))
    b.add_body("link1", "pitch", 1.5, com=(0.05, -0.2, 0.1), inertia=I1)
    b.add_body("link2", "slide", 0.7, com=(0.1, 0.0, -0.1), inertia=(0.01, 0.02, 0.025))
    b.add_body("tipmass", "tip", 0.3)
    b.add_config_spring("sx", "x", 3.0, neutral=0.2)
    b.add_point_spring("ps", ("tip", (0, 0, 0)), ("world", (0.5, 1.0, 1.0)), 4.0, neutral=0.4)
    b.add_damping("yaw", 0.3)
    b.add_force_input("push", "x")
    return b.build()


def string_arm():
    """The seed paper's 2-D marionette arm (the seed paper, section IV)."""
    b = ModelBuilder("marionette_arm", gravity=(0, -9.8, 0))
    b.add_frame("shoulder", "world", "rz", config="shoulder")
    b.add_frame("elbow_pos", "shoulder", "ty", value=-0.25)
    b.add_frame("elbow", "elbow_pos", "rz", config="elbow")
    b.add_frame("hand", "elbow", "ty", value=-0.2577)
    b.add_body("upper", "shoulder", 0.5, com=(0, -0.125, 0), inertia=(0, 0, 0.05))
    b.add_body("fore", "elbow", 0.5, com=(0, -0.12885, 0), inertia=(0, 0, 0.05))
    b.add_frame("string_plane", "world", "const", xyz=(0, 2.0, 0))
    b.add_frame("string_origin", "string_plane", "tx", config="string_x", kinematic=True)
    b.add_frame("string_len", "world", "tz", config="string_length", kinematic=True)
    b.add_distance_constraint("string", "hand", "string_origin", length_config="string_length")
    b.add_damping("shoulder", 0.2)
    b.add_damping("elbow", 0.2)
    return b.build()


def closed_chain_3d():
    """Two 3-D branches joined by a point constraint, plus a plane constraint."""
    b = ModelBuilder("closed3d", gravity=(0, 0, -9.81))
    b.add_frame("a1", "world", "ry", config="a1")
    b.add_frame("a1e", "a1", "const", xyz=(0.4, 0, 0))
    b.add_frame("a2", "a1e", "rz", config="a2")
    b.add_frame("a2e", "a2", "const", xyz=(0.4, 0.05, 0))
    b.add_frame("bbase", "world", "const", xyz=(0.6, 0.0, 0.1), rpy=(0.1, 0.2, 0.3))
    b.add_frame("b1", "bbase", "rx", config="b1")
    b.add_frame("b1e", "b1", "const", xyz=(0.0, 0.0, -0.3))
    b.add_frame("b2", "b1e", "ty", config="b2", kinematic=True)
    b.add_body("l1", "a1", 1.0, com=(0.2, 0, 0), inertia=(0.01, 0.02, 0.02))
    b.add_body("l2", "a2", 1.0, com=(0.2, 0, 0), inertia=(0.01, 0.02, 0.02))
    b.add_body("l3", "b1", 0.5, com=(0, 0, -0.15), inertia=(0.01, 0.01, 0.002))
    b.add_point_constraint("join", "a2e", ("b2", (0.1, 0, 0)), axes="x")
    b.add_plane_constraint("plane", ("a1e", (0, 0.1, 0)), ("b1", (0, 0, 0)), normal=(0, 1, 0.2))
    return b.build()


def write_animation(path, channels, name="test", interpolation=None):
    """Write a keyframe animation file: ``channels`` maps a channel name to its keys
    ``[(time, value), ...]``; returns ``path``."""
    lines = ["version = 1", f'name = "{name}"']
    if interpolation:
        lines.append(f'interpolation = "{interpolation}"')
    for ch, keys in channels.items():
        lines.append(f"[channels.{ch}]")
        lines.append("keys = [ " + ", ".join(f"{{ time = {t!r}, value = {v!r} }}" for t, v in keys) + " ]")
    path.write_text("\n".join(lines) + "\n")
    return path
