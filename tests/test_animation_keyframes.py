"""Keyframe channels, the animation TOML format and resampling (vitraj.animation)."""

from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import (
    AnimationFileError,
    Channel,
    Keyframe,
    KeyframeAnimation,
    SampledAnimation,
    load_animation,
    parse_animation,
    resample,
    time_grid,
)
from vitraj.animation.keyframes import AUTO_HANDLE_FACTOR

MODELS = Path(__file__).resolve().parents[1] / "models"


def bernstein(p0, p1, p2, p3, s):
    """The cubic Bezier curve in parameter form, written independently."""
    s = np.asarray(s, float)[:, None]
    P = [np.asarray(p, float) for p in (p0, p1, p2, p3)]
    return ((1 - s) ** 3 * P[0] + 3 * (1 - s) ** 2 * s * P[1]
            + 3 * (1 - s) * s ** 2 * P[2] + s ** 3 * P[3])


def fd(f, t, h=1e-6):
    return (f(t + h) - f(t - h)) / (2 * h)


# ------------------------------------------------------------ interpolation
def test_constant_interpolation_matches_definition():
    keys = [(0.0, 1.0), (1.0, -2.0), (2.5, 3.0), (4.0, 0.5)]
    ch = Channel("c", [Keyframe(t, v, "constant") for t, v in keys])
    t = np.array([0.0, 0.3, 0.999, 1.0, 2.0, 2.5, 3.9, 4.0])
    expected = [1.0, 1.0, 1.0, -2.0, -2.0, 3.0, 3.0, 0.5]
    np.testing.assert_array_equal(ch(t), expected)
    np.testing.assert_array_equal(ch.derivative(t), 0.0)
    np.testing.assert_array_equal(ch.derivative(t, 2), 0.0)


def test_linear_interpolation_matches_definition():
    times = np.array([0.0, 0.5, 2.0, 3.0])
    values = np.array([0.2, 1.0, -1.0, 0.0])
    ch = Channel("c", [Keyframe(t, v, "linear") for t, v in zip(times, values)])
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 3, 50))
    k = np.searchsorted(times, t, side="right") - 1
    expected = values[k] + (t - times[k]) / (times[k + 1] - times[k]) * (values[k + 1] - values[k])
    np.testing.assert_allclose(ch(t), expected, rtol=0, atol=1e-14)
    slope = (values[k + 1] - values[k]) / (times[k + 1] - times[k])
    np.testing.assert_allclose(ch.derivative(t), slope, atol=1e-14)
    np.testing.assert_array_equal(ch.derivative(t, 2), 0.0)
    np.testing.assert_allclose(ch(times), values, atol=1e-15)


def test_bezier_explicit_handles_match_parametric_cubic():
    k0 = Keyframe(0.0, 0.0, "bezier", right=(0.4, 1.0))
    k1 = Keyframe(1.0, 0.5, "bezier", left=(0.7, -0.3), right=(1.5, 0.9))
    k2 = Keyframe(2.0, 0.2, "bezier", left=(1.9, 0.2))
    ch = Channel("c", [k0, k1, k2])
    s = np.linspace(0, 1, 41)
    for P in ([(0, 0), (0.4, 1.0), (0.7, -0.3), (1, 0.5)],
              [(1, 0.5), (1.5, 0.9), (1.9, 0.2), (2, 0.2)]):
        xy = bernstein(*P, s)
        np.testing.assert_allclose(ch(xy[:, 0]), xy[:, 1], atol=1e-12)
        # dv/dt = (dy/ds) / (dx/ds), by differentiating the parametric form numerically
        h = 1e-6
        sm = s[1:-1]
        dxy = (bernstein(*P, sm + h) - bernstein(*P, sm - h)) / (2 * h)
        np.testing.assert_allclose(ch.derivative(bernstein(*P, sm)[:, 0]),
                                   dxy[:, 1] / dxy[:, 0], rtol=1e-6, atol=1e-7)


def test_bezier_overlong_handles_are_shrunk_like_blender():
    # right handle of key 0 reaches 0.9 s and left handle of key 1 back 0.8 s:
    # 1.7 s of handles in a 1 s segment -> both scaled by 1/1.7.
    ch = Channel("c", [Keyframe(0.0, 0.0, right=(0.9, 0.9)),
                       Keyframe(1.0, 1.0, left=(0.2, 1.4))])
    fac = 1.0 / 1.7
    P1 = np.array([0.0, 0.0]) + fac * np.array([0.9, 0.9])
    P2 = np.array([1.0, 1.0]) + fac * np.array([-0.8, 0.4])
    np.testing.assert_allclose(ch.bezier_control_points(0),
                               [[0, 0], P1, P2, [1, 1]], atol=1e-15)
    s = np.linspace(0, 1, 21)
    xy = bernstein((0, 0), P1, P2, (1, 1), s)
    assert np.all(np.diff(xy[:, 0]) > 0)
    np.testing.assert_allclose(ch(xy[:, 0]), xy[:, 1], atol=1e-12)


def test_auto_handles_follow_blender_auto_clamped():
    times = [0.0, 1.0, 3.0, 3.5, 5.0]
    values = [0.0, 1.0, 2.0, 0.5, 0.5]
    ch = Channel("c", [Keyframe(t, v) for t, v in zip(times, values)])
    hl, hr = ch.handles_left, ch.handles_right
    # interior key 1: direction = mean of secant slopes, time extents dt/2.5614
    slope = 0.5 * ((1 - 0) / 1 + (2 - 1) / 2)
    np.testing.assert_allclose(hl[1], [1 - 1 / AUTO_HANDLE_FACTOR, 1 - slope / AUTO_HANDLE_FACTOR])
    np.testing.assert_allclose(hr[1], [1 + 2 / AUTO_HANDLE_FACTOR, 1 + 2 * slope / AUTO_HANDLE_FACTOR])
    # key 2 is a local maximum: flat handles
    np.testing.assert_allclose(hl[2], [3 - 2 / AUTO_HANDLE_FACTOR, 2.0])
    np.testing.assert_allclose(hr[2], [3 + 0.5 / AUTO_HANDLE_FACTOR, 2.0])
    # key 3: previous value 2 above, next 0.5 equal -> "extremum" (ydiff 0): flat
    np.testing.assert_allclose(hl[3][1], 0.5)
    np.testing.assert_allclose(hr[3][1], 0.5)
    # ends: flat (constant extrapolation)
    assert hr[0][1] == 0.0 and hl[-1][1] == 0.5
    np.testing.assert_allclose(hr[0][0], 1 / AUTO_HANDLE_FACTOR)
    np.testing.assert_allclose(hl[3][0], 3.5 - 0.5 / AUTO_HANDLE_FACTOR)
    np.testing.assert_allclose(hr[3][0], 3.5 + 1.5 / AUTO_HANDLE_FACTOR)
    # velocity is continuous through every key
    eps = 1e-7
    for t in times[1:-1]:
        assert abs(ch.derivative(t - eps) - ch.derivative(t + eps)) < 1e-5


def test_auto_handles_are_clamped_to_neighbour_values():
    # key 1: the left side (1 s) is limited to 5x the right side (0.1 s): its handle is
    # 0.5/2.5614 s long; the direction is mean(0.1/1, 2/0.1) = 10.05, so the handle would
    # fall to 0.1 - 10.05*0.5/2.5614 < 0.0 = previous value -> clamped to 0.0, and the
    # right handle is aligned with it.
    ch = Channel("c", [Keyframe(0.0, 0.0), Keyframe(1.0, 0.1), Keyframe(1.1, 2.1)])
    hl, hr = ch.handles_left, ch.handles_right
    np.testing.assert_allclose(hl[1], [1.0 - 0.5 / AUTO_HANDLE_FACTOR, 0.0], atol=1e-15)
    slope = (0.1 - 0.0) / (0.5 / AUTO_HANDLE_FACTOR)
    np.testing.assert_allclose(hr[1], [1.0 + 0.1 / AUTO_HANDLE_FACTOR,
                                       0.1 + slope * 0.1 / AUTO_HANDLE_FACTOR])
    vals = ch(np.linspace(0, 1.1, 200))
    assert vals.min() >= -1e-12 and vals.max() <= 2.1 + 1e-12


def test_vector_handles_point_one_third_to_neighbours():
    ch = Channel("c", [Keyframe(0.0, 0.0, right="vector"),
                       Keyframe(3.0, 3.0, left="vector", right="vector"),
                       Keyframe(4.5, 0.0, left="vector")])
    np.testing.assert_allclose(ch.handles_right[0], [1.0, 1.0])
    np.testing.assert_allclose(ch.handles_left[1], [2.0, 2.0])
    np.testing.assert_allclose(ch.handles_right[1], [3.5, 2.0])
    # a vector-vector segment whose handles lie on the secant is a straight line
    np.testing.assert_allclose(ch(np.linspace(0, 3, 7)), np.linspace(0, 3, 7), atol=1e-12)


def test_held_constant_outside_key_range_and_vectorized():
    ch = Channel("c", [Keyframe(1.0, 2.0), Keyframe(2.0, 5.0, "linear"), Keyframe(3.0, 4.0)])
    t = np.array([[-5.0, 0.999], [3.001, 100.0]])
    np.testing.assert_array_equal(ch(t), [[2.0, 2.0], [4.0, 4.0]])
    np.testing.assert_array_equal(ch.derivative(t), 0.0)
    np.testing.assert_array_equal(ch.derivative(t, 2), 0.0)
    assert ch(t).shape == (2, 2)
    assert np.ndim(ch(1.5)) == 0
    single = Channel("s", [Keyframe(0.5, 7.0)])
    np.testing.assert_array_equal(single(np.array([0.0, 0.5, 9.0])), 7.0)


def test_derivatives_match_finite_differences():
    ch = Channel("c", [Keyframe(0.0, 0.1), Keyframe(0.7, 1.2),
                       Keyframe(1.5, 0.4, right=(1.9, 0.0)),
                       Keyframe(2.4, 0.9, "linear", left=(2.1, 0.3)),
                       Keyframe(3.0, 0.2), Keyframe(4.0, 0.6)])
    t = np.linspace(0.01, 3.99, 157)
    t = t[np.min(np.abs(t[:, None] - ch.times[None, :]), axis=1) > 1e-3]
    np.testing.assert_allclose(ch.derivative(t), fd(ch, t), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ch.derivative(t, 2), fd(ch.derivative, t), rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------- format
def test_toml_keys_and_compact_forms_agree():
    a = parse_animation("""
        interpolation = "linear"
        [channels.x]
        keys = [ { time = 0.0, value = 1.0 }, { time = 2.0, value = 3.0 } ]
        [channels.y]
        times = [0.0, 2.0]
        values = [1.0, 3.0]
        [channels.z]
        interpolation = "bezier"
        keys = [ { time = 0.0, value = 0.0, right = [0.5, 1.0] },
                 { time = 1.0, value = 1.0, left = "vector", interpolation = "constant" },
                 { time = 2.0, value = 0.0 } ]
    """)
    assert a.channel_names == ("x", "y", "z")
    t = np.linspace(-1, 3, 17)
    np.testing.assert_array_equal(a["x"](t), a["y"](t))
    np.testing.assert_allclose(a["x"](1.0), 2.0)
    assert a["z"].interpolations == ("bezier", "constant", "bezier")
    np.testing.assert_allclose(a["z"].handles_left[1], [1 - 1 / 3, 1 - 1 / 3])
    assert a["z"](1.5) == 1.0
    v = a.evaluate(t)
    assert v.shape == (17, 3)
    np.testing.assert_array_equal(v[:, 2], a["z"](t))
    assert a.start_time == 0.0 and a.end_time == 2.0


def test_waving_arm_animation_is_the_papers_motion():
    a = load_animation(MODELS / "waving_arm.anim.toml")
    assert set(a.channel_names) == {"shoulder", "elbow"}
    assert a.start_time == 0.0 and a.end_time == 8.0
    t = np.linspace(0, 8, 801)
    sh, el = a["shoulder"](t), a["elbow"](t)
    # starts and ends lowered, at rest
    assert sh[0] == pytest.approx(0.1) and el[0] == pytest.approx(0.6)
    assert sh[-1] == pytest.approx(0.1) and el[-1] == pytest.approx(0.6)
    assert np.all(a["shoulder"].derivative([0.0, 8.0]) == 0.0)
    assert np.all(a["elbow"].derivative([0.0, 8.0]) == 0.0)
    # raised (upper arm near horizontal) within 2.2 s, still until 0.5 s
    assert 1.2 <= sh.max() <= 1.3
    assert sh[t <= 2.2].max() >= 1.2 and sh[t <= 0.5].max() < 0.11
    # three waves while the arm is up: three elbow maxima near 1.95, troughs near 1.45
    up = (t > 2.2) & (t < 5.4)
    e = el[up]
    peaks = np.where((e[1:-1] > e[:-2]) & (e[1:-1] >= e[2:]))[0]
    troughs = np.where((e[1:-1] < e[:-2]) & (e[1:-1] <= e[2:]))[0]
    assert len(peaks) == 3 and np.all(np.abs(e[peaks + 1] - 1.95) < 0.02)
    assert len(troughs) == 3 and np.all(np.abs(e[troughs + 1] - 1.45) < 0.06)
    assert np.ptp(sh[up]) < 0.15   # the shoulder moves only a little while waving
    assert all(kf.interpolation == "bezier" and kf.left == "auto" and kf.right == "auto"
               for ch in a.channels.values() for kf in ch.keyframes)


def _string_holding_the_arm(shoulder, elbow, bar_height=2.0):
    """Closed-form statics of the marionette arm (models/marionette_arm.toml): the hand
    force F that holds the pose at rest (J^T F = dV/dq), and where a string along F
    meets the bar. Independent of the model code (geometry written out here)."""
    l1, l2, m, g = 0.25, 0.2577, 0.5, 9.8
    c1, c2 = 0.125, 0.12885            # centres of mass along each link
    phi = shoulder + elbow
    J = np.array([[l1 * np.cos(shoulder) + l2 * np.cos(phi), l2 * np.cos(phi)],
                  [l1 * np.sin(shoulder) + l2 * np.sin(phi), l2 * np.sin(phi)]])
    dV = m * g * np.array([(c1 + l1) * np.sin(shoulder) + c2 * np.sin(phi), c2 * np.sin(phi)])
    F = np.linalg.solve(J.T, dV)
    hand = np.array([l1 * np.sin(shoulder) + l2 * np.sin(phi), -l1 * np.cos(shoulder) - l2 * np.cos(phi)])
    s = (bar_height - hand[1]) / F[1]
    return F, hand + s * F


def test_closed_form_statics_agree_with_the_model_equilibrium():
    from vitraj.dynamics.vi import static_equilibrium
    from vitraj.model.files import load_model

    model = load_model(MODELS / "marionette_arm.toml")
    for pose in [(0.1, 0.6), (1.2, 1.6), (0.45, 1.5)]:
        F, origin = _string_holding_the_arm(*pose)
        assert F[1] > 0 and origin[1] == pytest.approx(2.0)
        phi = pose[0] + pose[1]
        hand = np.array([0.25 * np.sin(pose[0]) + 0.2577 * np.sin(phi),
                         -0.25 * np.cos(pose[0]) - 0.2577 * np.cos(phi)])
        length = np.linalg.norm(origin - hand)
        # the model's static equilibrium with that string origin and length is the pose
        q, _ = static_equilibrium(model, np.array([pose[0], pose[1], origin[0], length]))
        np.testing.assert_allclose(q[:2], pose, atol=1e-8)


def test_waving_arm_poses_are_ones_a_string_from_above_can_hold():
    # Every pose of the bundled wave can be held at rest by the hand string pulling up
    # toward its bar (F_y > 0), with the string origin on a bounded stretch of the bar.
    a = load_animation(MODELS / "waving_arm.anim.toml")
    t = np.linspace(0, 8, 801)
    forces, origins = zip(*(_string_holding_the_arm(s, e) for s, e in zip(a["shoulder"](t), a["elbow"](t))))
    assert np.min(np.array(forces)[:, 1]) > 0.5        # N, always pulling up
    x = np.array(origins)[:, 0]
    assert 0.1 < x.min() and x.max() < 1.8
    # a nearly straight arm is not such a pose: it would need the string to push down
    assert _string_holding_the_arm(0.15, 0.1)[0][1] < 0


# ---------------------------------------------------------------- resampling
def test_resample_on_grid_with_time_scale():
    a = load_animation(MODELS / "waving_arm.anim.toml")
    r = resample(a, 0.01)
    assert r.t.shape == (801,) and r.t[-1] == pytest.approx(8.0)
    np.testing.assert_allclose(np.diff(r.t), 0.01)
    np.testing.assert_array_equal(r.values, a.evaluate(r.t))
    np.testing.assert_array_equal(r.rates, a.evaluate(r.t, 1))
    slow = resample(a, 0.02, time_scale=2.0)
    assert slow.t[-1] == pytest.approx(16.0) and slow.N == 800
    np.testing.assert_allclose(slow.values, r.values, atol=1e-12)
    np.testing.assert_allclose(slow.rates, r.rates / 2, atol=1e-12)
    np.testing.assert_allclose(slow.accelerations, r.accelerations / 4, atol=1e-12)
    fast = resample(a, 0.01, 2.0, time_scale=0.5, channels=["elbow"])
    assert fast.channel_names == ("elbow",) and fast.values.shape == (201, 1)
    np.testing.assert_allclose(fast.values[:, 0], a["elbow"](2 * fast.t))
    np.testing.assert_allclose(fast.rates[:, 0], 2 * a["elbow"].derivative(2 * fast.t))
    # default duration rounds down to whole steps
    assert resample(a, 0.3).t[-1] == pytest.approx(7.8)
    with pytest.raises(ValueError, match="whole number of steps"):
        resample(a, 0.3, 8.0)
    with pytest.raises(ValueError, match="time_scale"):
        resample(a, 0.01, time_scale=0.0)
    np.testing.assert_allclose(time_grid(0.25, 1.0), [0, 0.25, 0.5, 0.75, 1.0])


def test_sampled_animation_interpolates_and_differentiates():
    t = np.linspace(0, 2, 21)
    vals = np.stack([np.sin(t), t ** 2], axis=1)
    for interp, tol in (("cubic", 1e-3), ("pchip", 5e-3), ("linear", 5e-3)):
        s = SampledAnimation(t, vals, ["a", "b"], interpolation=interp)
        np.testing.assert_allclose(s.evaluate(t), vals, atol=1e-12)
        tm = np.linspace(0.05, 1.95, 20)
        np.testing.assert_allclose(s.evaluate(tm)[:, 0], np.sin(tm), atol=tol)
        inner = tm[np.min(np.abs(tm[:, None] - t[None]), axis=1) > 1e-3]
        np.testing.assert_allclose(s.evaluate(inner, 1), fd(s.evaluate, inner), rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_array_equal(s.evaluate([-1.0, 3.0]), vals[[0, -1]])
        np.testing.assert_array_equal(s.evaluate([-1.0, 3.0], 1), 0.0)
    s = SampledAnimation(t, vals, ["a", "b"])
    np.testing.assert_allclose(s.evaluate(t, 1)[:, 1], 2 * t, atol=1e-10)


# ------------------------------------------------------------------ errors
BAD_ANIMATIONS = [
    ("syntax", "[channels.x]\nkeys = [ { time = 0.0, value = } ]\n", r":2: invalid TOML"),
    ("decreasing", "[channels.x]\nkeys = [{ time = 1.0, value = 0.0 }, { time = 0.5, value = 1.0 }]\n",
     r": channels\.x\.keys\[1\]\.time: key times must be strictly increasing"),
    ("nonnumeric", "[channels.x]\nkeys = [{ time = 0.0, value = \"up\" }]\n",
     r": channels\.x\.keys\[0\]\.value: expected a number, got 'up'"),
    ("interp", "[channels.x]\nkeys = [{ time = 0.0, value = 0.0, interpolation = \"cubic\" }]\n",
     r": channels\.x\.keys\[0\]\.interpolation: 'cubic' is not one of"),
    ("handle", "[channels.x]\nkeys = [{ time = 0.0, value = 0.0 }, "
               "{ time = 1.0, value = 1.0, left = [1.2, 1.0] }]\n",
     r": channels\.x\.keys\[1\]\.left: the left handle's time \(1\.2\) must be before"),
    ("unknownkey", "[channels.x]\nkeys = [{ time = 0.0, value = 0.0, vlaue = 1.0 }]\n",
     r": channels\.x\.keys\[0\]\.vlaue: unknown key"),
    ("nochannels", "name = \"empty\"\n", r": channels: missing required table"),
    ("lengths", "[channels.x]\ntimes = [0.0, 1.0]\nvalues = [0.0]\n",
     r": channels\.x: 'times' has 2 entries but 'values' has 1"),
    ("handletype", "[channels.x]\nkeys = [{ time = 0.0, value = 0.0, right = \"smooth\" }]\n",
     r": channels\.x\.keys\[0\]\.right: 'smooth' is not one of"),
    ("bool", "[channels.x]\ntimes = [0.0, true]\nvalues = [0.0, 1.0]\n",
     r": channels\.x\.times\[1\]: expected a number, got True"),
]


@pytest.mark.parametrize("name,text,pattern", BAD_ANIMATIONS, ids=[b[0] for b in BAD_ANIMATIONS])
def test_malformed_animation_files_name_file_and_key(tmp_path, name, text, pattern):
    path = tmp_path / f"bad_{name}.anim.toml"
    path.write_text(text)
    with pytest.raises(AnimationFileError, match=pattern) as info:
        load_animation(path)
    msg = str(info.value)
    assert msg.startswith(str(path))
    assert info.value.path == str(path)
    assert info.value.line is not None or info.value.key


def test_duplicate_channel_in_code_is_an_error():
    ch = Channel("x", [Keyframe(0.0, 0.0)])
    with pytest.raises(AnimationFileError, match="duplicate channel 'x'"):
        KeyframeAnimation([ch, ch])


def test_a_byte_order_mark_is_dropped(tmp_path):
    """Some Windows editors start UTF-8 files with a byte-order mark; it used to be an
    'Invalid statement' at line 1 (every TOML file goes through vitraj.tomlfile)."""
    from vitraj.animation import read_animation

    src = Path(__file__).resolve().parents[1] / "models" / "waving_arm.anim.toml"
    bom = tmp_path / "bom.anim.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + src.read_bytes())
    from vitraj.animation import resample

    a, b = resample(read_animation(src), 0.05), resample(read_animation(bom), 0.05)
    assert a.channel_names == b.channel_names
    np.testing.assert_array_equal(a.values, b.values)
