"""Mapping animations onto a dynamic model's configurations (vitraj.animation.mapping)."""

from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import (
    DEFAULT_FREE_NOMINAL,
    DEFAULT_FREE_WEIGHT,
    DEFAULT_WEIGHT,
    AnimationFileError,
    ChannelMap,
    DesiredTrajectory,
    Mapping,
    desired_trajectory,
    load_animation,
    load_mapping,
    parse_animation,
    parse_mapping,
    read_animation,
    read_bvh,
)

MODELS = Path(__file__).resolve().parents[1] / "models"


class StandIn:
    """The only thing the mapping needs from a model."""

    def __init__(self, names):
        self.config_names = list(names)


ARM = StandIn(["shoulder", "elbow", "string_x", "string_length"])

ANIM = parse_animation("""
[channels.a]
keys = [ { time = 0.0, value = 0.0 }, { time = 1.0, value = 1.0 }, { time = 2.0, value = 0.4 } ]
[channels.b]
interpolation = "linear"
times = [0.0, 2.0]
values = [1.0, -1.0]
[channels.unused]
times = [0.0]
values = [5.0]
""", "anim")


def test_values_and_weights_land_on_the_right_configurations():
    m = parse_mapping("""
        [defaults]
        free_weight = 0.5
        free_nominal = 0.25
        [[map]]
        channel = "b"
        config = "z"
        sign = -1
        scale = 2.0
        offset = 0.1
        weight = 7.0
        [[map]]
        channel = "a"
        config = "x"
        [[map]]
        channel = "a"
        config = "w"
        scale = 0.5
        [free.y]
        nominal = 3.0
        weight = 0.002
    """, "m.map.toml")
    model = StandIn(["y", "z", "free2", "x", "w"])
    d = desired_trajectory(ANIM, m, model, 0.1)
    assert d.config_names == ("y", "z", "free2", "x", "w")
    assert d.t.shape == (21,) and d.q.shape == (21, 5) and d.dq.shape == (21, 5)
    t = d.t
    np.testing.assert_allclose(d.q[:, 1], 0.1 - 2.0 * ANIM["b"](t))
    np.testing.assert_allclose(d.dq[:, 1], -2.0 * ANIM["b"].derivative(t))
    np.testing.assert_allclose(d.q[:, 3], ANIM["a"](t))
    np.testing.assert_allclose(d.dq[:, 3], ANIM["a"].derivative(t))
    np.testing.assert_allclose(d.ddq[:, 3], ANIM["a"].derivative(t, 2))
    np.testing.assert_allclose(d.q[:, 4], 0.5 * ANIM["a"](t))
    np.testing.assert_array_equal(d.q[:, 0], 3.0)
    np.testing.assert_array_equal(d.q[:, 2], 0.25)
    np.testing.assert_array_equal(d.dq[:, [0, 2]], 0.0)
    np.testing.assert_array_equal(d.weights, [0.002, 7.0, 0.5, DEFAULT_WEIGHT, DEFAULT_WEIGHT])
    np.testing.assert_array_equal(d.mapped, [False, True, False, True, True])
    assert d.channels == ("", "b", "", "a", "a")
    np.testing.assert_array_equal(d["z"], d.q[:, 1])
    assert d.dt == pytest.approx(0.1) and d.N == 20 and d.nq == 5


def test_rates_are_consistent_with_values():
    m = Mapping([ChannelMap("a", "x", sign=-1.0, scale=3.0, offset=1.0)])
    d = desired_trajectory(ANIM, m, ["x", "s"], 0.001, time_scale=1.5)
    assert d.t[-1] == pytest.approx(3.0)
    # the key at 1 s (1.5 s scaled) joins two Bezier segments: ddq jumps there
    inner = np.abs(d.t[1:-1] - 1.5) > 0.01
    central = (d.q[2:] - d.q[:-2]) / (2 * d.dt)
    np.testing.assert_allclose(d.dq[1:-1][inner], central[inner], atol=1e-5)
    central2 = (d.dq[2:] - d.dq[:-2]) / (2 * d.dt)
    np.testing.assert_allclose(d.ddq[1:-1][inner], central2[inner], atol=1e-3)
    np.testing.assert_allclose(d.q[:, 0], 1.0 - 3.0 * ANIM["a"](d.t / 1.5))
    # defaults for a mapping built in code
    np.testing.assert_array_equal(d.weights, [DEFAULT_WEIGHT, DEFAULT_FREE_WEIGHT])
    np.testing.assert_array_equal(d.q[:, 1], DEFAULT_FREE_NOMINAL)


def test_waving_arm_mapping_on_the_marionette_arm():
    a = load_animation(MODELS / "waving_arm.anim.toml")
    m = load_mapping(MODELS / "waving_arm.map.toml")
    d = desired_trajectory(a, m, ARM, 0.01)
    assert d.config_names == ("shoulder", "elbow", "string_x", "string_length")
    assert d.t.shape == (801,) and d.t[-1] == pytest.approx(8.0)
    np.testing.assert_array_equal(d.mapped, [True, True, False, False])
    np.testing.assert_array_equal(d.weights, [100.0, 100.0, 0.01, 0.01])
    np.testing.assert_array_equal(d.q[:, 0], a["shoulder"](d.t))
    np.testing.assert_array_equal(d.q[:, 1], a["elbow"](d.t))
    np.testing.assert_array_equal(d.q[:, 2:], np.broadcast_to([1.0, 2.576], d.q[:, 2:].shape))  # the map file's nominals
    np.testing.assert_array_equal(d.dq[:, 2:], 0.0)
    np.testing.assert_array_equal(d.dq[:, 0], a["shoulder"].derivative(d.t))


def test_bvh_channels_map_like_keyframe_channels():
    clip = read_bvh(MODELS / "wave_skeleton.bvh").to_animation("LeftForearm.*")
    m = Mapping([ChannelMap("LeftForearm.Xrotation", "elbow", sign=-1, weight=10.0)])
    d = desired_trajectory(clip, m, ARM, 0.01)
    assert d.t[-1] == pytest.approx(4.0)
    np.testing.assert_allclose(d.q[::10, 1][:5], -np.deg2rad(
        read_bvh(MODELS / "wave_skeleton.bvh").channel("LeftForearm.Xrotation")[:15:3]),
        atol=1e-6)
    assert 1.85 < d.q[:, 1].max() < 1.95


# ------------------------------------------- the shipped clip on the 3-D marionette
def _hand_string_statics(a, b):
    """Closed-form statics of a marionette3d arm in its sagittal plane (geometry and
    masses of models/marionette3d.toml written out: upper arm 0.16 m, 0.06 kg; forearm
    0.18 m, 0.05 kg; uniform): upper arm ``a`` forward of vertical, forearm ``b``
    relative to it, held at rest by a string at the hand. Returns the hand force
    ``(F_forward, F_up)``, the string's angle from vertical and its angle to the forearm
    (degrees; near 0 the string cannot turn the elbow)."""
    l1, l2, m1, m2, g = 0.16, 0.18, 0.06, 0.05, 9.81
    phi = a + b
    J = np.array([[l1 * np.cos(a) + l2 * np.cos(phi), l2 * np.cos(phi)],
                  [l1 * np.sin(a) + l2 * np.sin(phi), l2 * np.sin(phi)]])
    dV = g * np.array([m1 * l1 / 2 * np.sin(a) + m2 * (l1 * np.sin(a) + l2 / 2 * np.sin(phi)),
                       m2 * l2 / 2 * np.sin(phi)])
    F = np.linalg.solve(J.T, dV)
    forearm = np.array([np.sin(phi), -np.cos(phi)])
    return F, np.degrees(np.arctan2(F[0], F[1])), np.degrees(np.arccos(abs(F @ forearm) / np.linalg.norm(F)))


def _wave_desired(duration=None):
    names = ["torso_x", "torso_y", "torso_z", "torso_yaw", "torso_pitch", "torso_roll", "neck_yaw",
             "neck_pitch", "l_shoulder_pitch", "l_shoulder_roll", "l_elbow", "r_shoulder_pitch",
             "r_shoulder_roll", "r_elbow", "l_hip_pitch", "l_hip_roll", "l_knee", "r_hip_pitch",
             "r_hip_roll", "r_knee"] + [f"{s}_string_{c}" for s in ("head", "l_hand", "r_hand", "l_knee",
                                                                  "r_knee", "back") for c in ("x", "y", "length")]
    return desired_trajectory(read_animation(MODELS / "wave_skeleton.bvh"),
                              load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml"), StandIn(names), 0.01,
                              duration=duration)


def test_wave_skeleton_maps_rotations_onto_joints_that_turn_the_same_way():
    m = load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml")
    for e in m.entries:
        axis = e.channel.rsplit(".", 1)[1]
        if axis == "Xrotation":        # about the character's left: the marionette's pitch joints
            assert e.config.endswith(("pitch", "elbow", "knee")), e
        elif axis == "Zrotation":      # about forward: roll
            assert e.config.endswith("roll"), e
        assert e.gain == 1.0
    assert {e.config for e in m.entries} >= {"l_shoulder_pitch", "l_elbow"}


def test_wave_skeleton_arm_poses_are_ones_a_hand_string_can_hold():
    # Every pose of the left arm in the mapped clip (all 4 s) can be held at rest by its
    # hand string pulling up from the control bar, within 45 degrees of vertical and at
    # least 20 degrees away from the forearm. The marionette's torso leans forward by the
    # map's torso_pitch nominal, which adds to the upper arm's angle from vertical.
    d = _wave_desired()
    lean = d["torso_pitch"][0]
    a, b = -(d["l_shoulder_pitch"] + lean), -d["l_elbow"]
    assert 0.25 < a.max() < 0.4 and 1.85 < b.max() < 1.95
    out = np.array([(F[1], up, fore) for F, up, fore in (_hand_string_statics(x, y) for x, y in zip(a, b))])
    assert out[:, 0].min() > 0.2           # N, always pulling up
    assert np.abs(out[:, 1]).max() < 45.0
    assert out[:, 2].min() > 20.0
    # the rest pose is held with the forearm lifted; the right arm holds it throughout
    assert b[0] == pytest.approx(b[-1]) and b[0] > 0.6
    np.testing.assert_allclose(d["r_elbow"], d["l_elbow"][0], atol=1e-9)
    # what the old clip asked for: a nearly straight raised arm needs the string to push
    # down, and a forearm pointing straight up leaves the string along it
    assert _hand_string_statics(0.15, 0.1)[0][1] < 0
    assert _hand_string_statics(1.2, 1.9)[2] < 2.0


def test_wave_skeleton_legs_hang_from_their_knee_strings():
    # nothing holds a shin but its knee: at rest it hangs vertical (knee = -(torso pitch + hip))
    d = _wave_desired()
    lean = d["torso_pitch"][0]
    for side in ("l", "r"):
        np.testing.assert_allclose(d[f"{side}_knee"] + d[f"{side}_hip_pitch"] + lean, 0.0, atol=1e-3)
        assert d[f"{side}_hip_pitch"].max() + lean < -0.2      # thigh lifted: the knee string pulls


def test_wave_skeleton_rest_pose_is_the_marionettes_static_equilibrium():
    # The clip starts in the pose the strings hold at rest (the map's nominals): the model's
    # static equilibrium from it does not move, every string pulls, and the string
    # constraints are well conditioned there (the standing pose, limbs straight under
    # vertical strings, is singular).
    from vitraj.dynamics.strings import world_points
    from vitraj.dynamics.vi import static_equilibrium
    from vitraj.model.elements import DistanceConstraint
    from vitraj.model.files import load_model
    from vitraj.pipeline import consistent_pose

    model = load_model(MODELS / "marionette3d.toml")
    d = _wave_desired(duration=0.1)
    assert list(d.config_names) == list(model.config_names)
    q0 = consistent_pose(model, d.q[0])
    np.testing.assert_allclose(q0[model.kinematic_indices], d.q[0, model.kinematic_indices], atol=2e-4)
    q, lam = static_equilibrium(model, q0)
    assert np.abs(q - q0).max() < 1e-3
    strings = [c for c in model.constraints if isinstance(c, DistanceConstraint)]
    rows = np.cumsum([0] + [c.size for c in model.constraints])[:-1]
    tension = {c.name: -2 * np.linalg.norm(np.subtract(*world_points(model, q, [c.a, c.b]))) * lam[r]
               for c, r in zip(model.constraints, rows) if isinstance(c, DistanceConstraint)}
    assert len(tension) == len(strings) and min(tension.values()) > 0.2, tension
    Dh = model.kernels().con1(q)["Dh"][:, model.dynamic_indices]
    assert np.linalg.svd(Dh / np.linalg.norm(Dh, axis=1, keepdims=True), compute_uv=False)[-1] > 0.05


def test_desired_trajectory_checks_shapes():
    with pytest.raises(ValueError, match="dq must have shape"):
        DesiredTrajectory(t=np.zeros(3), q=np.zeros((3, 2)), dq=np.zeros((2, 2)),
                          weights=np.ones(2), mapped=np.ones(2, bool), config_names=("a", "b"))


# ------------------------------------------------------------------ errors
GOOD = """
[[map]]
channel = "a"
config = "shoulder"
"""

BAD_MAPPINGS = [
    ("unknown_channel", GOOD.replace('"a"', '"wrist"'),
     r": map\[0\]\.channel: unknown channel 'wrist'; the animation has \['a', 'b', 'unused'\]"),
    ("unknown_config", GOOD.replace('"shoulder"', '"hip"'),
     r": map\[0\]\.config: unknown configuration 'hip'"),
    ("duplicate", GOOD + GOOD.replace('"a"', '"b"'),
     r": map\[1\]\.config: duplicate mapping of configuration 'shoulder' \(also mapped by map\[0\]\)"),
    ("nonnumeric", GOOD + 'weight = "heavy"\n',
     r": map\[0\]\.weight: expected a number, got 'heavy'"),
    ("negative", GOOD + "weight = -1.0\n", r": map\[0\]\.weight: must be >= 0"),
    ("sign", GOOD + "sign = 2\n", r": map\[0\]\.sign: must be 1 or -1, got 2"),
    ("scale", GOOD + "scale = 0\n", r": map\[0\]\.scale: must be non-zero"),
    ("typo", GOOD + "ofset = 0.1\n", r": map\[0\]\.ofset: unknown key"),
    ("missing", '[[map]]\nconfig = "elbow"\n', r": map\[0\]\.channel: missing required value"),
    ("nomap", "[defaults]\nweight = 1.0\n", r": map: missing"),
    ("free_mapped", GOOD + "[free.shoulder]\nweight = 0.1\n",
     r": free\.shoulder: configuration 'shoulder' is mapped"),
    ("free_unknown", GOOD + "[free.wrist]\nweight = 0.1\n",
     r": free\.wrist: unknown configuration 'wrist'"),
    ("free_value", GOOD + "[free.elbow]\nnominal = [0.0]\n",
     r": free\.elbow\.nominal: expected a number, got \[0\.0\]"),
    ("defaults", GOOD + "[defaults]\nfree_weight = true\n",
     r": defaults\.free_weight: expected a number, got True"),
    ("syntax", GOOD + "weight = = 3\n", r"\.map\.toml:5: invalid TOML"),
]


@pytest.mark.parametrize("name,text,pattern", BAD_MAPPINGS, ids=[b[0] for b in BAD_MAPPINGS])
def test_malformed_mapping_files_name_file_and_key(tmp_path, name, text, pattern):
    path = tmp_path / f"bad_{name}.map.toml"
    path.write_text(text)
    with pytest.raises(AnimationFileError, match=pattern) as info:
        desired_trajectory(ANIM, load_mapping(path), ARM, 0.5)
    assert str(info.value).startswith(str(path) + ":")
    assert info.value.key or info.value.line


def test_non_string_config_names_are_rejected():
    with pytest.raises(TypeError, match="config_names"):
        desired_trajectory(ANIM, Mapping([ChannelMap("a", "x")]), StandIn(["x", 3]), 0.5)


def test_read_animation_dispatches_on_extension(tmp_path):
    k = read_animation(MODELS / "waving_arm.anim.toml")
    assert k.channel_names == ("shoulder", "elbow")
    b = read_animation(MODELS / "wave_skeleton.bvh")
    assert "LeftForearm.Zrotation" in b.channel_names and b.end_time == pytest.approx(4.0)
    bad = tmp_path / "clip.fbx"
    bad.write_text("")
    with pytest.raises(AnimationFileError, match=r"clip\.fbx: unknown animation file type"):
        read_animation(bad)


def test_a_span_reads_the_clip_as_if_it_began_at_its_first_frame():
    """A rotation channel that wraps before the span (170 -> -170 deg) starts at the
    file's own value, -170 deg, not at the 190 deg the clip-wide unwrapping made of it,
    and the spline ignores the frames before the span."""
    from vitraj.animation import BVH, BVHJoint

    values = np.array([0.0, 170.0, -170.0, -150.0, -130.0, -110.0, -90.0])[:, None]
    clip = BVH([BVHJoint("a", (0, 0, 0), ("Zrotation",))], 0.1, values)
    late = BVH(clip.joints, 0.1, values[2:])
    m = Mapping([ChannelMap("a.Zrotation", "z")])
    d = desired_trajectory(clip.to_animation(), m, ["z"], 0.05, duration=0.3, start=0.2)
    ref = desired_trajectory(late.to_animation(), m, ["z"], 0.05, duration=0.3, start=0.0)
    assert d.q[0, 0] == pytest.approx(np.deg2rad(-170.0))
    np.testing.assert_allclose(d.q, ref.q, atol=1e-12)
    np.testing.assert_allclose(d.dq, ref.dq, atol=1e-12)
    np.testing.assert_allclose(d.ddq, ref.ddq, atol=1e-12)
