"""Mapping animations onto a dynamic model's configurations (vitraj.animation.mapping)."""

from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import (DEFAULT_FREE_NOMINAL, DEFAULT_FREE_WEIGHT, DEFAULT_WEIGHT,
                              AnimationFileError, ChannelMap, DesiredTrajectory, Mapping,
                              desired_trajectory, load_animation, load_mapping, parse_animation,
                              parse_mapping, read_animation, read_bvh)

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
    clip = read_bvh(MODELS / "wave_skeleton.bvh").to_animation("LeftUpperArm.*")
    m = Mapping([ChannelMap("LeftUpperArm.Zrotation", "shoulder", weight=10.0)])
    d = desired_trajectory(clip, m, ARM, 0.01)
    assert d.t[-1] == pytest.approx(4.0)
    np.testing.assert_allclose(d.q[::10, 0][:5], np.deg2rad(
        read_bvh(MODELS / "wave_skeleton.bvh").channel("LeftUpperArm.Zrotation")[:15:3]),
        atol=1e-6)
    assert 1.2 < d.q[:, 0].max() < 1.4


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
