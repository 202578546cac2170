"""Retargeting by kinematics (vitraj.animation.retarget): exact recovery of a motion the
model can do, heading and root conventions, rest-pose calibration, the tree Jacobians
against finite differences and Pinocchio, and located errors in retarget files."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vitraj.animation import AnimationFileError, RetargetWarning, format_bvh, parse_bvh
from vitraj.animation.bvh import BVH
from vitraj.animation.retarget import axes_rotation, load_retarget, model_height, parse_retarget, retarget
from vitraj.animation.skeleton import build_wave_skeleton
from vitraj.dynamics.kinematics import PointKinematics
from vitraj.dynamics.strings import world_points
from vitraj.model.elements import Point
from vitraj.model.files import load_model

MODELS = Path(__file__).resolve().parents[1] / "models"

#: The wave skeleton onto the 3-D marionette: the skeleton's joints are the marionette's
#: (sagittal arms and legs, a rolling torso), both hang straight in their zero poses.
WAVE = """
name = "wave"
[calibration.rest]
torso_z = 0.4
[root]
position = ["torso_x", "torso_y", "torso_z"]
position_weight = 100.0
{heading}
[solver]
regularization = {reg}
tolerance = 1e-12
[[pair]]
name = "spine"
performer = ["Torso", "Head"]
model = ["torso_roll", "neck"]
[[pair]]
name = "pelvis"
performer = ["RightThigh", "LeftThigh"]
model = ["r_hip", "l_hip"]
[[pair]]
name = "head"
performer = ["Head", "End Site"]
model = ["neck_pitch", {{ frame = "neck_pitch", xyz = [0, 0, 0.16] }}]
[[pair]]
name = "left upper arm"
performer = ["LeftUpperArm", "LeftForearm"]
model = ["l_shoulder_roll", "l_elbow_pos"]
[[pair]]
name = "left forearm"
performer = ["LeftForearm", "End Site"]
model = ["l_elbow", "l_hand"]
[[pair]]
name = "right upper arm"
performer = ["RightUpperArm", "RightForearm"]
model = ["r_shoulder_roll", "r_elbow_pos"]
[[pair]]
name = "right forearm"
performer = ["RightForearm", "End Site"]
model = ["r_elbow", "r_hand"]
[[pair]]
name = "left thigh"
performer = ["LeftThigh", "LeftShin"]
model = ["l_hip_roll", "l_knee_pos"]
[[pair]]
name = "left shin"
performer = ["LeftShin", "End Site"]
model = ["l_knee", "l_foot"]
[[pair]]
name = "right thigh"
performer = ["RightThigh", "RightShin"]
model = ["r_hip_roll", "r_knee_pos"]
[[pair]]
name = "right shin"
performer = ["RightShin", "End Site"]
model = ["r_knee", "r_foot"]
"""


def wave_spec(heading=True, reg=1e-12, extra=""):
    h = 'heading = "torso_yaw"\nheading_weight = 100.0' if heading else ""
    return parse_retarget(WAVE.format(heading=h, reg=reg) + extra, "wave.retarget.toml")


@pytest.fixture(scope="module")
def puppet():
    return load_model(MODELS / "marionette3d.toml")


def _yawed(clip: BVH, psi) -> BVH:
    """The clip with its root turned by psi(t) [rad] about the vertical (BVH +y) axis,
    position included: the performer facing and walking another way."""
    frames = clip.frames.copy()
    root = clip.joints[0]
    rot = [k for k, c in enumerate(root.channels) if c.endswith("rotation")]
    order = root.rotation_order
    psi = np.broadcast_to(psi, (clip.n_frames,))
    Y = Rotation.from_euler("y", np.asarray(psi, dtype=float)[:, None])
    R = Y * Rotation.from_euler(order, frames[:, rot], degrees=True)
    frames[:, rot] = R.as_euler(order, degrees=True)
    pos = [root.channels.index(f"{a}position") for a in "XYZ"]
    frames[:, pos] = Y.apply(frames[:, pos])
    return BVH(clip.joints, clip.frame_time, frames)


def test_a_motion_the_model_can_do_is_recovered_exactly(puppet):
    clip = build_wave_skeleton()
    r = retarget(clip, wave_spec(), puppet, 0.01, duration=2.0, start=0.5)
    assert r.rms_error_deg < 1e-5 and r.errors_deg.max() < 1e-4
    assert all(v == 0.0 for v in r.calibration_deg.values())    # both zero poses hang straight
    d = r.desired
    t = 0.5 + d.t
    anim = clip.to_animation().window(t[0], t[-1])   # the splines through the span's frames, as retarget reads them
    # the skeleton's joint angles are the marionette's (axes: BVH z forward -> x, x left -> y)
    for chan, cfg in [("LeftUpperArm.Xrotation", "l_shoulder_pitch"), ("LeftForearm.Xrotation", "l_elbow"),
                      ("RightUpperArm.Xrotation", "r_shoulder_pitch"), ("LeftThigh.Xrotation", "l_hip_pitch"),
                      ("RightShin.Xrotation", "r_knee"), ("Torso.Zrotation", "torso_roll")]:
        np.testing.assert_allclose(d[cfg], anim.evaluate(t, channels=[chan])[:, 0], atol=1e-6, err_msg=cfg)
    # the root: the sway along BVH x (left) is the marionette's y, scaled by body height
    assert r.performer_height == pytest.approx(1.15) and r.model_height == pytest.approx(0.88)
    sway = anim.evaluate(t, channels=["Torso.Xposition"])[:, 0]
    np.testing.assert_allclose(d["torso_y"], 0.88 / 1.15 * (sway - sway[0]), atol=1e-6)
    np.testing.assert_allclose(d["torso_z"], 0.4, atol=1e-9)
    np.testing.assert_allclose(d["torso_yaw"], 0.0, atol=1e-9)
    # rates and accelerations: the spline through the solved steps, against the clip's own
    j = puppet.config_index("l_elbow")
    rate = anim.evaluate(t, 1, channels=["LeftForearm.Xrotation"])[:, 0]
    acc = anim.evaluate(t, 2, channels=["LeftForearm.Xrotation"])[:, 0]
    assert np.abs(rate).max() > 2.0
    np.testing.assert_allclose(d.dq[5:-5, j], rate[5:-5], atol=2e-3 * np.abs(rate).max())
    np.testing.assert_allclose(d.ddq[5:-5, j], acc[5:-5], atol=2e-2 * np.abs(acc).max())
    assert d.mapped.sum() == puppet.nd and not d.mapped[puppet.kinematic_indices].any()
    assert np.all(d.weights[d.mapped] == 100.0) and np.all(d.weights[~d.mapped] == 0.01)


def test_heading_and_travel_are_taken_from_the_first_step(puppet):
    clip = build_wave_skeleton()
    base = retarget(clip, wave_spec(), puppet, 0.01, duration=2.0).desired
    # facing another way altogether: the same motion, the marionette facing forward
    turned = retarget(_yawed(clip, np.pi / 2), wave_spec(), puppet, 0.01, duration=2.0).desired
    np.testing.assert_allclose(turned.q, base.q, atol=1e-6)
    # turning while waving: with [root] heading the marionette turns as much, else not
    psi = 0.8 * clip.times
    follow = retarget(_yawed(clip, psi), wave_spec(), puppet, 0.01, duration=2.0).desired
    np.testing.assert_allclose(follow["torso_yaw"], 0.8 * follow.t, atol=1e-6)
    # the sway turns with the performer: left (y) becomes backwards (-x) as it turns
    sway = base["torso_y"]
    np.testing.assert_allclose(follow["torso_x"], -np.sin(0.8 * follow.t) * sway, atol=1e-6)
    np.testing.assert_allclose(follow["torso_y"], np.cos(0.8 * follow.t) * sway, atol=1e-6)
    still = retarget(_yawed(clip, psi), wave_spec(heading=False), puppet, 0.01, duration=2.0).desired
    others = [i for i, n in enumerate(puppet.config_names) if n not in ("torso_x", "torso_y")]
    np.testing.assert_allclose(still.q[:, others], base.q[:, others], atol=1e-6)


def test_rest_pose_calibration(puppet):
    clip = build_wave_skeleton()
    # the marionette rests with its elbows bent 0.6 rad: the forearm's calibration turns the
    # skeleton's hanging forearm by 0.6 rad, and the skeleton's zero pose gives the rest pose
    spec = wave_spec(extra="")
    spec.rest.update({"l_elbow": -0.6, "r_elbow": -0.6})
    zero = BVH(clip.joints, clip.frame_time, np.zeros((3, clip.n_channels)))
    zero.frames[:, clip.channel_index("Torso.Yposition")] = 0.6
    r = retarget(zero, spec, puppet, 0.01, duration=0.02)
    assert r.calibration_deg["left forearm"] == pytest.approx(np.degrees(0.6), abs=1e-9)
    assert r.calibration_deg["left upper arm"] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(r.desired["l_elbow"], -0.6, atol=1e-6)
    np.testing.assert_allclose(r.desired["l_shoulder_pitch"], 0.0, atol=1e-6)
    # calibrating on a clip frame: in that frame the targets are the rest directions
    spec2 = wave_spec(extra="")
    spec2.calibration_frame = 40
    spec2.rest.update({"l_elbow": -1.0, "l_shoulder_pitch": 0.3})
    # (with w_r = 1e-12 nothing holds the upright head's yaw: it swings 1.56 rad in the
    # first step, and the retarget says so)
    with pytest.warns(RetargetWarning, match="neck_yaw jumps by 1.56 rad"):
        r2 = retarget(clip, spec2, puppet, 0.01, duration=0.5, start=40 * clip.frame_time)
    kin = PointKinematics(puppet, [p for pair in spec2.pairs for p in pair.model], [])
    P, _ = kin.evaluate(spec2.rest_configuration(puppet), jacobian=False)
    rest_dirs = (P[1::2] - P[0::2]) / np.linalg.norm(P[1::2] - P[0::2], axis=1, keepdims=True)
    np.testing.assert_allclose(r2.targets[0], rest_dirs, atol=1e-9)
    assert r2.desired["l_elbow"][0] == pytest.approx(-1.0, abs=1e-6)


def test_the_same_motion_written_either_way_retargets_the_same(puppet, tmp_path):
    clip = build_wave_skeleton()
    add = parse_bvh(format_bvh(clip))
    rep = parse_bvh(format_bvh(clip.converted("replace", every_joint=True, root_offset=(0, 0.6, 0))))
    assert rep.translation == "replace"
    a = retarget(add, wave_spec(), puppet, 0.01, duration=1.0).desired
    b = retarget(rep, wave_spec(), puppet, 0.01, duration=1.0).desired
    np.testing.assert_allclose(a.q, b.q, atol=1e-5)


def test_point_jacobians_against_finite_differences_and_pinocchio(puppet):
    import pinocchio as pin

    rng = np.random.default_rng(7)
    q = rng.uniform(-0.8, 0.8, puppet.nq)
    q[puppet.config_index("torso_z")] = 0.4
    pts = [Point("l_hand"), Point("neck_pitch", (0.0, 0.0, 0.16)), Point("r_knee_pos", (0.03, 0.0, 0.0)),
           Point("head_string_origin"), Point("world", (1.0, 2.0, 3.0))]
    cols = list(range(puppet.nq))
    P, J = PointKinematics(puppet, pts, cols).evaluate(q)
    np.testing.assert_allclose(P, world_points(puppet, q, pts), atol=1e-14)
    h = 1e-6
    for j in cols:
        dq = np.zeros(puppet.nq)
        dq[j] = h
        fd = (world_points(puppet, q + dq, pts) - world_points(puppet, q - dq, pts)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-8, err_msg=puppet.config_names[j])
    pm = puppet.to_pinocchio()
    data = pm.createData()
    pin.computeJointJacobians(pm, data, q)
    pin.updateFramePlacements(pm, data)
    frames = ["l_hand", "l_elbow_pos", "r_foot", "neck", "back_string_origin"]
    Pf, Jf = PointKinematics(puppet, [Point(f) for f in frames], cols).evaluate(q)
    for i, f in enumerate(frames):
        fid = pm.getFrameId(f, pin.FrameType.OP_FRAME)
        Jp = pin.getFrameJacobian(pm, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        np.testing.assert_allclose(Jf[i], Jp, atol=1e-12, err_msg=f)
        np.testing.assert_allclose(Pf[i], data.oMf[fid].translation, atol=1e-12)


def test_axes_and_model_height(puppet):
    A = axes_rotation("+z", "+y", "+x", "+z")      # BVH -> marionette: forward z -> x, up y -> z, left x -> y
    np.testing.assert_allclose(A, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    assert np.linalg.det(A) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="orthogonal"):
        axes_rotation("+z", "+z", "+x", "+z")
    q = np.zeros(puppet.nq)
    assert model_height(puppet, q) == pytest.approx(0.88)      # feet at -0.40, head hook at +0.48
    q[puppet.config_index("l_hip_pitch")] = -np.pi / 2          # one leg held out in front
    assert model_height(puppet, q) == pytest.approx(0.88)      # the other still hangs
    q[puppet.config_index("r_hip_pitch")] = -np.pi / 2
    assert model_height(puppet, q) == pytest.approx(0.48 + 0.06)   # now the hands are lowest (0.28 - 0.34)


GOOD = """
[[pair]]
performer = ["LeftUpperArm", "LeftForearm"]
model = ["l_shoulder_roll", "l_elbow_pos"]
"""

BAD_FILES = [
    ("nopair", "name = 'x'\n", r": pair: missing: give at least one \[\[pair\]\]"),
    ("typo", GOOD + "wieght = 1\n", r": pair\[0\]\.wieght: unknown key"),
    ("top", "scale = 1\n" + GOOD, r": scale: unknown key"),
    ("perf", GOOD.replace('["LeftUpperArm", "LeftForearm"]', '["LeftUpperArm"]'),
     r": pair\[0\]\.performer: expected two joint names"),
    ("endfirst", GOOD.replace('["LeftUpperArm", "LeftForearm"]', '["End Site", "LeftForearm"]'),
     r": pair\[0\]\.performer\[0\]: 'End Site' can only end a segment"),
    ("point", GOOD.replace('"l_elbow_pos"]', '{ frame = "l_elbow_pos", xyz = [0, 0] }]'),
     r": pair\[0\]\.model\[1\]\.xyz: expected 3 numbers"),
    ("weight", GOOD + "weight = -1\n", r": pair\[0\]\.weight: must be >= 0"),
    ("axis", "[performer]\nup = \"y\"\n" + GOOD, r": performer\.up: 'y' is not one of"),
    ("sameaxis", "[model]\nup = \"+x\"\n" + GOOD, r": model\.up: up \(\+x\) and forward \(\+x\) must be different axes"),
    ("frame", "[calibration]\nframe = 1.5\n" + GOOD, r": calibration\.frame: expected an integer"),
    ("scale", "[root]\nscale = \"tall\"\n" + GOOD, r": root\.scale: expected a number"),
    ("position", "[root]\nposition = [\"torso_x\"]\n" + GOOD, r": root\.position: expected 3 configuration names"),
    ("translation", "translation = \"sum\"\n" + GOOD, r": translation: 'sum' is not one of: auto, add, replace"),
    ("iters", "[solver]\nmax_iterations = 0\n" + GOOD, r": solver\.max_iterations: must be >= 1"),
    ("syntax", GOOD + "weight = = 1\n", r"\.retarget\.toml:5: invalid TOML"),
]


@pytest.mark.parametrize("name,text,pattern", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_malformed_retarget_files_name_file_and_key(tmp_path, name, text, pattern):
    path = tmp_path / f"bad_{name}.retarget.toml"
    path.write_text(text)
    with pytest.raises(AnimationFileError, match=pattern) as info:
        load_retarget(path)
    assert str(info.value).startswith(str(path) + ":")


BAD_USE = [
    ("joint", GOOD.replace('"LeftForearm"]', '"LeftHand"]'), r": pair\[0\]\.performer\[1\]: unknown joint 'LeftHand'"),
    ("endsite", GOOD.replace('"LeftForearm"]', '"End Site"]'),
     r": pair\[0\]\.performer\[1\]: joint 'LeftUpperArm' has no End Site"),
    ("modelframe", GOOD.replace('"l_elbow_pos"]', '"l_elbow_position"]'),
     r": pair\[0\]\.model\[1\]: unknown frame 'l_elbow_position'"),
    ("rest", "[calibration.rest]\nl_wrist = 1.0\n" + GOOD, r": calibration\.rest\.l_wrist: unknown configuration"),
    ("rootpos", "[root]\nposition = [\"torso_y\", \"\", \"\"]\n" + GOOD,
     r": root\.position\[0\]: 'torso_y' must translate the model along world x"),
    ("rootkin", "[root]\nposition = [\"head_string_x\", \"\", \"\"]\n" + GOOD,
     r": root\.position\[0\]: 'head_string_x' is not a dynamic configuration"),
    ("heading", "[root]\nheading = \"torso_pitch\"\n" + GOOD, r": root\.heading: 'torso_pitch' must turn the model about its up axis"),
    ("calframe", "[calibration]\nframe = 500\n" + GOOD, r": calibration\.frame: frame 500 is not in the clip \(frames 0\.\.120\)"),
    ("free", GOOD + "[free.l_shoulder_pitch]\nweight = 1.0\n",
     r": free\.l_shoulder_pitch: configuration 'l_shoulder_pitch' is retargeted"),
    ("weights", GOOD + "[weights]\nl_knee = 1.0\n", r": weights\.l_knee: configuration 'l_knee' is not retargeted"),
]


@pytest.mark.parametrize("name,text,pattern", BAD_USE, ids=[b[0] for b in BAD_USE])
def test_names_unknown_to_the_clip_or_model_are_located(puppet, name, text, pattern):
    spec = parse_retarget(text, "use.retarget.toml")
    with pytest.raises(AnimationFileError, match=pattern) as info:
        retarget(build_wave_skeleton(), spec, puppet, 0.01, duration=0.1)
    assert str(info.value).startswith("use.retarget.toml: ")


def test_spans_outside_the_clip(puppet):
    clip = build_wave_skeleton()
    with pytest.raises(AnimationFileError, match="past the animation's end at 4 s"):
        retarget(clip, wave_spec(), puppet, 0.01, duration=3.0, start=2.0)
    one = BVH(clip.joints, clip.frame_time, clip.frames[:1])
    with pytest.raises(AnimationFileError, match="the clip has 1 frame"):
        retarget(one, wave_spec(), puppet, 0.01)


def test_a_performer_segment_of_no_length_is_named(puppet):
    """Two joints of the clip at the same point (a zero OFFSET) make a segment with no
    direction: the pair is named (it used to give NaN directions and a result 83-93
    degrees off on the arms)."""
    import dataclasses

    clip = build_wave_skeleton()
    i = clip.joint_index("LeftForearm")
    joints = list(clip.joints)
    joints[i] = dataclasses.replace(joints[i], offset=np.zeros(3))
    flat = BVH(joints, clip.frame_time, clip.frames)
    with pytest.raises(AnimationFileError, match=r": pair\[\d+\]\.performer: joints 'LeftUpperArm' and "
                       r"'LeftForearm' are at the same point"):
        retarget(flat, wave_spec(), puppet, 0.01, duration=0.1)


def test_a_window_starting_just_before_a_frame_starts_at_that_frame():
    """A span starting a hundredth of a frame or less before a frame reads from that frame
    (the README's walk command starts at 0.0083 s, 0.004 of a frame before frame 1, to
    read from frame 1, not from the calibration pose at frame 0); further before, from the
    frame before."""
    from vitraj.animation.resample import SampledAnimation

    times = np.arange(8) / 120
    values = np.column_stack([np.r_[5.0, np.arange(1.0, 8.0)]])  # sample 0 off the line, as a T-pose
    anim = SampledAnimation(times, values, ["x"])
    assert anim.window(0.0083, 0.04).times[0] == pytest.approx(1 / 120)
    assert anim.window(1 / 120 - 0.02 / 120, 0.04).times[0] == 0.0
    np.testing.assert_allclose(anim.window(0.0083, 0.04).evaluate(np.array([1 / 120, 2 / 120]))[:, 0], [1.0, 2.0])
