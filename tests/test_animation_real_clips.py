"""The real motion-capture clips in tests/data/bvh/ (not written by this project; source
and licence in tests/data/bvh/SOURCES.md): the files are the published ones, read as
they are, and the shipped retarget files put them on the 3-D marionette."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import read_bvh
from vitraj.animation.retarget import load_retarget, retarget
from vitraj.model.files import load_model

DATA = Path(__file__).resolve().parent / "data" / "bvh"
MODELS = Path(__file__).resolve().parents[1] / "models"

SHA256 = {"louise.bvh": "bfc135b672a0cdcf6bc103bb858c718fd195b9b2c5d7a383e2a28710ae74b315",
          "walk.bvh": "cf56db43157acc3d200b3d4215523f54d354a8926bea67e1f6c8031bd335ba7e"}


@pytest.mark.parametrize("name", sorted(SHA256))
def test_files_are_the_published_ones(name):
    assert hashlib.sha256((DATA / name).read_bytes()).hexdigest() == SHA256[name]
    sources = (DATA / "SOURCES.md").read_text()
    assert SHA256[name] in sources and "Apache License 2.0" in sources
    licence = (DATA / "LICENSE-Apache-2.0.txt").read_text()
    assert "Apache License" in licence[:200] and "Version 2.0, January 2004" in licence[:200]


def test_louise_facts_checked_by_hand():
    # read off the file with a text editor: 18 ROOT/JOINT lines, "Frames:    2998",
    # "Frame Time:    0.010000", the first MOTION line starts "12.629708    91.979866
    # -4.717263    4.440490    -1.427120    171.625992", the 101st "11.620431 ... 172.125717";
    # CRLF line ends; every joint has ZXY rotation channels, the root also positions
    b = read_bvh(DATA / "louise.bvh")
    assert b"\r\n" in (DATA / "louise.bvh").read_bytes()[:200]
    assert len(b.joints) == 18 and b.n_channels == 57
    assert b.n_frames == 2998 and b.frame_time == 0.01 and b.duration == pytest.approx(29.97)
    assert b.joint_names[:4] == ["Hips", "Chest", "Neck", "Head"] and b.joint_names[-1] == "RightAnkle"
    assert all(j.rotation_order == "ZXY" for j in b.joints)
    assert b.joints[0].channels[:3] == ("Xposition", "Yposition", "Zposition")
    assert b.channel("Hips.Xposition")[0] == 12.629708 and b.channel("Hips.Yrotation")[0] == 171.625992
    assert b.channel("Hips.Xposition")[100] == 11.620431 and b.channel("Hips.Yrotation")[100] == 172.125717
    np.testing.assert_array_equal(b.joint("LeftElbow").offset, [25.298601, 0.0, 0.0])
    np.testing.assert_array_equal(b.joint("LeftAnkle").end_site, [0.0, -4.666667, 15.866669])
    # zero pose: a T-pose; its height runs from the toes' End Site to the head's
    assert b.rest_height() == pytest.approx(30.833075 + 23.115997 + 10.266666 + 15.866669
                                            + 43.871983 + 44.48835 + 4.666667, abs=1e-6)
    assert b.translation == "add" and b.detection.ambiguous          # root OFFSET 0
    # the hips stand 92 cm high at the start, facing -z (the root turned 171.6 deg about y)
    assert b.joint_positions(0)[0, 1] == pytest.approx(91.979866)


def test_walk_facts_checked_by_hand():
    # 31 ROOT/JOINT lines; "Frames: 344", "Frame Time: .0083333"; frame 0 (a calibration
    # pose) "10.4194 16.7048 -30.1003 0 0 0 0 0 0 -21 0 0 ...", frame 1 "10.4194 16.7048
    # -30.1003 -3.0091 -9.8219 -2.4897 ..."; ZYX rotation channels; mixed line ends
    raw = (DATA / "walk.bvh").read_bytes()
    assert b"\r\n" in raw and raw.count(b"\n") > raw.count(b"\r\n")
    b = read_bvh(DATA / "walk.bvh")
    assert len(b.joints) == 31 and b.n_channels == 96
    assert b.n_frames == 344 and b.frame_time == 0.0083333
    assert all(j.rotation_order == "ZYX" for j in b.joints)
    assert b.channel("LeftUpLeg.Zrotation")[0] == -21.0 and b.channel("RightUpLeg.Zrotation")[0] == 21.0
    np.testing.assert_array_equal(b.frames[1, :6], [10.4194, 16.7048, -30.1003, -3.0091, -9.8219, -2.4897])
    assert b.joint("LThumb").parent == b.joint_index("LeftHand")
    # the walk: 59.6 units forward (+z) in 2.85 s
    P = b.joint_positions()[:, 0]
    assert P[-1, 2] - P[1, 2] == pytest.approx(59.5541, abs=1e-4)


@pytest.fixture(scope="module")
def puppet():
    return load_model(MODELS / "marionette3d.toml")


@pytest.mark.parametrize("name,start,calibration", [
    ("louise", 10.0, {"left upper arm": 0.0, "left thigh": 0.0, "spine": 0.0}),
    ("walk", 1 / 120, {"left upper arm": 0.0, "left thigh": 20.0, "right shin": 20.0}),
])
def test_shipped_retarget_files_on_the_real_clips(puppet, name, start, calibration):
    spec = load_retarget(MODELS / f"{name}_marionette3d.retarget.toml")
    clip = read_bvh(DATA / f"{name}.bvh", translation=spec.translation)
    r = retarget(clip, spec, puppet, 0.01, duration=0.5, start=start)
    for pair, deg in calibration.items():          # as the files' comments say
        assert r.calibration_deg[pair] == pytest.approx(deg, abs=0.1), pair
    assert r.model_height == 0.88 and r.scale == pytest.approx(0.88 / clip.rest_height())
    assert r.rms_error_deg < 6.0 and r.errors_deg.max() < 25.0
    assert r.desired.N == 50 and r.desired.mapped.sum() == puppet.nd
    # the root follows its displacement and heading from step 0: it starts near rest
    # (the pelvis pair also turns it)
    assert r.desired["torso_z"][0] == pytest.approx(0.4, abs=1e-3) and abs(r.desired["torso_yaw"][0]) < 0.1


def _without_frame_0(path, tmp_path):
    """The clip file with its first frame line deleted (``Frames:`` one less): the same
    file as the performer would have written it from frame 1 on."""
    lines = path.read_text().splitlines(keepends=True)
    m = next(i for i, s in enumerate(lines) if s.strip() == "MOTION")
    n = int(lines[m + 1].split(":")[1])
    lines[m + 1] = f"Frames: {n - 1}\n"
    out = tmp_path / f"{path.stem}_from1.bvh"
    out.write_text("".join(lines[:m + 3] + lines[m + 4:]))
    return out


def test_frames_before_the_start_do_not_shape_the_retargeted_motion(puppet, tmp_path):
    """The walk's frame 0 is a T-pose; a run from frame 1 (t = 1/120 s) retargets as the
    clip with frame 0 deleted does from 0 s. Through one spline over the whole clip the
    T-pose bent the first steps: r_shoulder_roll -0.0356 against -0.0203 at step 1 and
    a desired rate of -6.1 against 0.23 rad/s at t = 0."""
    spec = load_retarget(MODELS / "walk_marionette3d.retarget.toml")
    full = read_bvh(DATA / "walk.bvh", translation=spec.translation)
    cut = read_bvh(_without_frame_0(DATA / "walk.bvh", tmp_path), translation=spec.translation)
    np.testing.assert_array_equal(cut.frames, full.frames[1:])
    a = retarget(full, spec, puppet, 0.01, duration=0.5, start=1 / 120)
    b = retarget(cut, spec, puppet, 0.01, duration=0.5, start=0.0)
    # the frame time is 0.0083333 s, so 1/120 s is 3.3e-8 s past frame 1: the runs differ only by that
    np.testing.assert_allclose(a.desired.q, b.desired.q, atol=1e-6)
    np.testing.assert_allclose(a.desired.dq, b.desired.dq, atol=1e-3)
    assert a.desired["r_shoulder_roll"][1] == pytest.approx(-0.0203, abs=1e-4)
    assert abs(a.desired.dq[0, list(puppet.config_names).index("r_shoulder_roll")]) < 0.5


def test_frames_before_the_start_do_not_shape_a_channel_map(tmp_path):
    """The mapping path: the walk's right arm channels mapped straight onto the puppet's
    shoulder, read from frame 1 of the clip and from the clip with frame 0 deleted."""
    from vitraj.animation import desired_trajectory, parse_mapping, read_animation

    mapping = parse_mapping('[[map]]\nchannel = "RightArm.Zrotation"\nconfig = "r_shoulder_roll"\n'
                            '[[map]]\nchannel = "RightArm.Xrotation"\nconfig = "r_shoulder_pitch"\n')
    names = ["r_shoulder_roll", "r_shoulder_pitch"]
    a = desired_trajectory(read_animation(DATA / "walk.bvh"), mapping, names, 0.01, duration=0.5, start=1 / 120)
    b = desired_trajectory(read_animation(_without_frame_0(DATA / "walk.bvh", tmp_path)), mapping, names, 0.01,
                           duration=0.5, start=0.0)
    np.testing.assert_allclose(a.q, b.q, atol=1e-6)
    np.testing.assert_allclose(a.dq, b.dq, atol=1e-3)
    np.testing.assert_allclose(a.ddq, b.ddq, atol=0.5)
    # the file's own values at frame 1 (degrees), and the rate between frames 1 and 2
    walk = read_bvh(DATA / "walk.bvh")
    assert a.q[0, 0] == pytest.approx(np.deg2rad(walk.channel("RightArm.Zrotation")[1]), abs=1e-6)


def test_louise_head_stays_on_the_branch_near_rest_whatever_the_start(puppet):
    """A head direction on the yaw-pitch neck fits (yaw, pitch) and (yaw + pi, -pitch).
    From 0 s the warm start used to drift onto the far twin (neck_yaw 3.95 rad at 7 s,
    then 2.40 ... 1.91, -0.29 at 8.05-8.09 s: a 2.2 rad jump in one step) while the run
    from 7 s kept the near one; now both give the same head from 7 s on, and the one
    switch left (6.11 s, where the head's sideways tilt makes both twins about as far
    from rest) is warned about, naming the joint, the time and the size."""
    from vitraj.animation import RetargetWarning
    from vitraj.animation.retarget import JUMP_RAD

    spec = load_retarget(MODELS / "louise_marionette3d.retarget.toml")
    clip = read_bvh(DATA / "louise.bvh", translation=spec.translation)
    with pytest.warns(RetargetWarning) as caught:
        full = retarget(clip, spec, puppet, 0.01, duration=9.0, start=0.0)
    late = retarget(clip, spec, puppet, 0.01, duration=2.0, start=7.0)
    assert not late.warnings
    for name in ("neck_yaw", "neck_pitch", "l_shoulder_roll", "r_knee"):
        np.testing.assert_allclose(full.desired[name][700:], late.desired[name], atol=0.01, err_msg=name)
    yaw = full.desired["neck_yaw"]
    assert abs(yaw[700]) < 1.0 and yaw[809] == pytest.approx(-0.289, abs=0.01)
    assert np.abs(np.diff(yaw[700:])).max() < 0.2            # was 2.2 at 8.09 s
    # the warning: the one jump left, at 6.11 s, by 3.06 rad
    steps = np.abs(np.diff(yaw))
    assert np.flatnonzero(steps > JUMP_RAD).tolist() == [611]
    said = [str(w.message) for w in caught]
    assert said == full.warnings and len(said) == 2
    assert said[0].startswith("louise.bvh: retargeted neck_yaw jumps by 3.06 rad (175 deg) in one step at 6.11 s")
    assert "neck_pitch jumps by 0.86 rad" in said[1]
    assert full.summary()["warnings"] == said


@pytest.mark.parametrize("edit,pairs", [
    (('forward = "+z"', 'forward = "-z"'),
     ["pelvis", "left upper arm", "left forearm", "right upper arm", "right forearm"]),
    (('performer = ["LeftKnee", "LeftAnkle"]', 'performer = ["LeftAnkle", "LeftKnee"]'), ["left shin"]),
])
def test_a_calibration_near_a_half_turn_is_warned_about(puppet, tmp_path, edit, pairs):
    """A wrong performer.forward sign, or a pair's joints swapped, ran silently: the
    calibrations took 180 deg and the hips and knees bent backwards."""
    from vitraj.animation import RetargetWarning

    text = (MODELS / "louise_marionette3d.retarget.toml").read_text()
    assert text.count(edit[0]) == 1
    path = tmp_path / "edited.retarget.toml"
    path.write_text(text.replace(*edit))
    spec = load_retarget(path)
    clip = read_bvh(DATA / "louise.bvh", translation=spec.translation)
    with pytest.warns(RetargetWarning) as caught:
        r = retarget(clip, spec, puppet, 0.01, duration=0.1, start=10.0)
    said = [str(w.message) for w in caught if "calibration" in str(w.message)]
    assert [name for name in r.pair_names if any(f"pair {name!r}" in m for m in said)] == pairs
    for name in pairs:
        assert r.calibration_deg[name] == pytest.approx(180.0, abs=1.0)
    assert all("performer.forward = " in m and ".performer) is likely wrong" in m and str(path) in m for m in said)
    assert said[0].startswith("louise.bvh: pair ")


def test_walk_heading_is_what_the_retarget_file_says():
    """models/walk_marionette3d.retarget.toml's comment: heading -10.4 to +7.6 deg over
    frames 1-343, -9.8 deg at frame 1 (it said "within 6 deg")."""
    from vitraj.animation.retarget import _twist_angle

    b = read_bvh(DATA / "walk.bvh")
    H = np.degrees(np.unwrap(_twist_angle(b.world_transforms()[:, 0, :3, :3], np.array([0.0, 1.0, 0.0]))))
    assert H[0] == 0.0 and H[1] == pytest.approx(-9.8, abs=0.05)
    assert H[1:].min() == pytest.approx(-10.4, abs=0.05) and H[1:].max() == pytest.approx(7.6, abs=0.05)
    assert (H[1:] - H[1]).min() == pytest.approx(-0.6, abs=0.05)
    assert (H[1:] - H[1]).max() == pytest.approx(17.3, abs=0.05)
    text = (MODELS / "walk_marionette3d.retarget.toml").read_text()
    assert "-10.4 to +7.6 deg" in text and "-0.6 to +17.3 deg" in text
