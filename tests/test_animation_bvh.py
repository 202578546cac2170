"""BVH reading, writing, rotation orders and kinematics (vitraj.animation.bvh)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vitraj.animation import (
    BVH,
    AnimationFileError,
    BVHJoint,
    euler_matrix,
    format_bvh,
    parse_bvh,
    read_bvh,
    resample,
    write_bvh,
)
from vitraj.animation.skeleton import build_wave_skeleton

MODELS = Path(__file__).resolve().parents[1] / "models"

SAMPLE = """\
HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.9 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0.0 0.3 0.0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0.0 0.2 0.0
    }
  }
  JOINT Leg {
    OFFSET 0.1 0.0 0.0
    CHANNELS 4 Yrotation Xposition Zrotation Xrotation
    End Site { OFFSET 0 -0.8 0 }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0.1 0.0 0.2  10 20 30   5 -15 25   40 0.05 -30 12
0.2 0.0 0.1  -10 0 45   0 0 0      -170 0 0 0

0.3 0.1 0.0  0 0 0      90 10 -20  175 -0.05 10 -12
"""


def random_clip(rng, n_frames=7):
    joints = [
        BVHJoint("root", rng.normal(size=3), ("Xposition", "Yposition", "Zposition",
                                               "Zrotation", "Xrotation", "Yrotation")),
        BVHJoint("a", rng.normal(size=3), ("Xrotation", "Yrotation", "Zrotation"), 0),
        BVHJoint("b", rng.normal(size=3), ("Yrotation", "Zrotation"), 1,
                 end_site=rng.normal(size=3)),
        BVHJoint("c", rng.normal(size=3), (), 0, end_site=rng.normal(size=3)),
        BVHJoint("d", rng.normal(size=3), ("Zposition", "Yrotation", "Xposition", "Xrotation",
                                           "Yposition", "Zrotation"), 0),
    ]
    nch = sum(len(j.channels) for j in joints)
    return BVH(joints, 1 / 120, rng.uniform(-180, 180, size=(n_frames, nch)))


# ------------------------------------------------------------------ parsing
def test_parse_structure_and_motion():
    b = parse_bvh(SAMPLE, "sample.bvh")
    assert b.joint_names == ["Hips", "Chest", "Leg"]
    assert [j.parent for j in b.joints] == [None, 0, 0]
    assert b.joint("Chest").rotation_order == "XYZ"
    assert b.joint("Hips").rotation_order == "ZXY"
    assert b.joint("Leg").rotation_order == "YZX"
    assert b.joint("Leg").channels == ("Yrotation", "Xposition", "Zrotation", "Xrotation")
    np.testing.assert_array_equal(b.joint("Hips").offset, [0, 0.9, 0])
    np.testing.assert_array_equal(b.joint("Chest").end_site, [0, 0.2, 0])
    np.testing.assert_array_equal(b.joint("Leg").end_site, [0, -0.8, 0])
    assert b.joint("Hips").end_site is None
    assert b.n_frames == 3 and b.n_channels == 13 and b.frame_time == 0.04
    assert b.duration == pytest.approx(0.08)
    assert b.channel_names[6:9] == ["Chest.Xrotation", "Chest.Yrotation", "Chest.Zrotation"]
    np.testing.assert_array_equal(b.channel("Leg.Yrotation"), [40, -170, 175])
    np.testing.assert_array_equal(b.frames[1], [0.2, 0, 0.1, -10, 0, 45, 0, 0, 0, -170, 0, 0, 0])
    assert b.children("Hips") == ["Chest", "Leg"]


def test_round_trip_preserves_everything(tmp_path):
    rng = np.random.default_rng(1)
    clip = random_clip(rng)
    path = write_bvh(clip, tmp_path / "clip.bvh")
    back = read_bvh(path)
    assert back.joint_names == clip.joint_names
    for a, b in zip(clip.joints, back.joints):
        assert (a.name, a.parent, a.channels) == (b.name, b.parent, b.channels)
        np.testing.assert_allclose(b.offset, a.offset, atol=1e-6)
        assert (a.end_site is None) == (b.end_site is None)
        if a.end_site is not None:
            np.testing.assert_allclose(b.end_site, a.end_site, atol=1e-6)
    assert back.frame_time == clip.frame_time
    assert back.frames.shape == clip.frames.shape
    np.testing.assert_allclose(back.frames, clip.frames, atol=1e-6, rtol=0)
    # writing what was read gives the same text, and reading it again the same clip
    assert format_bvh(back) == path.read_text()
    assert parse_bvh(format_bvh(back)) == back
    # the hand-written sample survives too
    s = parse_bvh(SAMPLE)
    assert parse_bvh(format_bvh(s)) == s


def test_zero_frames_round_trip():
    clip = random_clip(np.random.default_rng(2), n_frames=0)
    back = parse_bvh(format_bvh(clip))
    assert back.n_frames == 0 and back.frames.shape == (0, clip.n_channels)


# ---------------------------------------------------------------- rotations
@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_matrix_matches_scipy_intrinsic(order):
    rng = np.random.default_rng(3)
    ang = rng.uniform(-180, 180, size=(10, 3))
    ref = Rotation.from_euler(order, ang, degrees=True).as_matrix()
    np.testing.assert_allclose(euler_matrix(order, ang), ref, atol=1e-12)
    np.testing.assert_allclose(euler_matrix(order, np.deg2rad(ang), degrees=False), ref,
                               atol=1e-12)


def test_channel_order_gives_the_joint_rotation():
    b = parse_bvh(SAMPLE)
    # Hips: ZXY channels (10, 20, 30) = (z, x, y); Chest: XYZ channels (5, -15, 25)
    np.testing.assert_allclose(b.local_rotation("Hips", 0),
                               Rotation.from_euler("ZXY", [10, 20, 30], degrees=True).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(b.local_rotation("Chest", 0),
                               Rotation.from_euler("XYZ", [5, -15, 25], degrees=True).as_matrix(),
                               atol=1e-12)
    # the same numbers in a different order are a different rotation
    assert not np.allclose(b.local_rotation("Chest", 0),
                           Rotation.from_euler("ZXY", [25, 5, -15], degrees=True).as_matrix())
    # Leg: rotation channels Y, Z, X interleaved with a position channel
    Rleg = Rotation.from_euler("YZX", [[40, -30, 12], [-170, 0, 0], [175, 10, -12]],
                               degrees=True).as_matrix()
    np.testing.assert_allclose(b.local_rotation("Leg"), Rleg, atol=1e-12)
    np.testing.assert_allclose(b.local_translation("Leg"),
                               [[0.15, 0, 0], [0.1, 0, 0], [0.05, 0, 0]], atol=1e-15)


def test_forward_kinematics_against_scipy():
    b = parse_bvh(SAMPLE)
    for f in range(b.n_frames):
        hip_R = Rotation.from_euler("ZXY", b.frames[f, 3:6], degrees=True)
        hip_p = np.array([0, 0.9, 0]) + b.frames[f, 0:3]
        chest_R = hip_R * Rotation.from_euler("XYZ", b.frames[f, 6:9], degrees=True)
        chest_p = hip_p + hip_R.apply([0, 0.3, 0])
        leg_v = b.frames[f, 9:13]
        leg_R = hip_R * Rotation.from_euler("YZX", leg_v[[0, 2, 3]], degrees=True)
        leg_p = hip_p + hip_R.apply([0.1 + leg_v[1], 0, 0])
        P = b.joint_positions(f)
        np.testing.assert_allclose(P, [hip_p, chest_p, leg_p], atol=1e-12)
        W = b.world_transforms(f)
        np.testing.assert_allclose(W[2, :3, :3], leg_R.as_matrix(), atol=1e-12)
        ends = b.end_site_positions(f)
        np.testing.assert_allclose(ends["Chest"], chest_p + chest_R.apply([0, 0.2, 0]), atol=1e-12)
        np.testing.assert_allclose(ends["Leg"], leg_p + leg_R.apply([0, -0.8, 0]), atol=1e-12)
    assert b.joint_positions().shape == (3, 3, 3)


# ----------------------------------------------------- selection/animation
def test_channel_selection_and_animation():
    b = parse_bvh(SAMPLE)
    assert b.select("*.Zrotation") == ["Hips.Zrotation", "Chest.Zrotation", "Leg.Zrotation"]
    assert b.select(["Leg.*", "Hips.Xposition"]) == ["Hips.Xposition", "Leg.Yrotation",
                                                       "Leg.Xposition", "Leg.Zrotation",
                                                       "Leg.Xrotation"]
    with pytest.raises(KeyError, match="matches no channel"):
        b.select("Arm.*")
    a = b.to_animation(["Leg.Yrotation", "Leg.Xposition"], interpolation="linear")
    assert a.channel_names == ("Leg.Yrotation", "Leg.Xposition")
    v = a.evaluate(b.times)
    # radians, unwrapped: 40 -> -170 degrees is a +150 step (to 190), 190 -> 175 a -15 one
    np.testing.assert_allclose(v[:, 0], np.deg2rad([40, 190, 175]), atol=1e-12)
    np.testing.assert_allclose(v[:, 1], [0.05, 0, -0.05], atol=1e-15)
    raw = b.to_animation("Leg.Yrotation", radians=False, unwrap=False).evaluate(b.times)
    np.testing.assert_allclose(raw[:, 0], [40, -170, 175])
    r = resample(a, 0.02)
    assert r.N == 4
    np.testing.assert_allclose(r.values[1], (v[0] + v[1]) / 2)
    np.testing.assert_allclose(r.rates[0], (v[1] - v[0]) / 0.04)


# ------------------------------------------------------------ shipped clip
def test_shipped_wave_skeleton_is_the_generators_output():
    path = MODELS / "wave_skeleton.bvh"
    assert path.read_text() == format_bvh(build_wave_skeleton())
    b = read_bvh(path)
    assert b.n_frames == 121 and b.frame_time == pytest.approx(1 / 30)
    assert b.duration == pytest.approx(4.0)
    root = b.joints[0]
    assert root.name == "Torso" and len(root.channels) == 6 and root.rotation_order == "ZXY"
    assert set(b.joint_names) == {"Torso", "Head", "LeftUpperArm", "LeftForearm",
                                  "RightUpperArm", "RightForearm", "LeftThigh", "LeftShin",
                                  "RightThigh", "RightShin"}
    assert all(j.rotation_order == "ZXY" and len(j.channels) == 3 for j in b.joints[1:])
    # the left arm waves in front of the body, in its sagittal plane (the marionette's
    # elbow is a pitch joint); the hand is in front of the shoulder at rest (forearm
    # lifted), rises to about shoulder height while waving, and the clip ends as it starts
    hand = b.end_site_positions()["LeftForearm"]
    shoulder = b.joint_positions()[:, b.joint_index("LeftUpperArm")]
    rel = hand - shoulder
    np.testing.assert_allclose(rel[-1], rel[0], atol=1e-9)
    assert rel[0, 1] < -0.4 and rel[0, 2] > 0.2
    assert -0.1 < rel[:, 1].max() < 0.0 and rel[:, 2].max() > 0.3
    assert np.abs(rel[:, 0]).max() < 0.01          # only the torso's roll takes it out of plane
    left_x = [c for c in b.channel_names if c.startswith(("LeftUpperArm.", "LeftForearm."))]
    values = b.to_animation(left_x).evaluate(b.times)
    moving = {c for c, col in zip(left_x, values.T) if np.ptp(col) > 1e-9}
    assert moving == {"LeftUpperArm.Xrotation", "LeftForearm.Xrotation"}
    # the right arm and the legs hold the rest pose: their hands and feet move only with the torso
    rhand = b.end_site_positions()["RightForearm"] - b.joint_positions()[:, b.joint_index("RightUpperArm")]
    assert np.ptp(rhand[:, 1]) < 1e-3
    feet = np.stack([b.end_site_positions()[n] for n in ("LeftShin", "RightShin")])
    assert np.ptp(feet[..., 1]) < 0.01 and np.ptp(feet[..., 2]) < 1e-9


# ------------------------------------------------------------------ errors
def _replace(old, new, count=1):
    assert old in SAMPLE
    return SAMPLE.replace(old, new, count)


BAD_BVH = [
    ("noheader", "ROOT Hips\n{\n}\n", 1, "expected 'HIERARCHY'"),
    ("offset", _replace("OFFSET 0.0 0.3 0.0", "OFFSET 0.0 abc 0.0"), 8, "'abc' is not a number"),
    ("offset3", _replace("OFFSET 0.0 0.3 0.0", "OFFSET 0.0 0.3"), 8, "OFFSET needs 3 numbers"),
    ("channel", _replace("Xrotation Yrotation Zrotation", "Xrotation Yrot Zrotation"), 9,
     "unknown channel 'Yrot'"),
    ("count", _replace("CHANNELS 3 Xrotation", "CHANNELS 4 Xrotation"), 9,
     "CHANNELS declares 4 channels but lists 3"),
    ("repeat", _replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Xrotation"), 9,
     "repeated channel"),
    ("brace", _replace("  JOINT Chest\n  {", "  JOINT Chest\n  OFFSET"), 7, "expected '{'"),
    ("values", _replace("0.2 0.0 0.1  -10 0 45", "0.2 0.0 0.1  -10 0"), 25,
     "frame 1 has 12 values, expected 13"),
    ("nan", _replace("0.3 0.1 0.0", "0.3 x 0.0"), 27, "frame 2, value 2: 'x' is not a number"),
    ("fewer", _replace("Frames: 3", "Frames: 4"), 27, "declares 4 frames but the file has 3"),
    ("more", _replace("Frames: 3", "Frames: 2"), 27, "more frame lines than the 2 declared"),
    # a count the lines do not back is named before anything is allocated (was a MemoryError)
    ("huge", _replace("Frames: 3", "Frames: 999999999999"), 27,
     "'Frames:' declares 999999999999 frames but the file has 3 frame lines"),
    ("aftermotion", _replace("}\nMOTION", "} MOTION Frames: 3"), 20, "unexpected text after MOTION"),
    ("frametime", _replace("Frame Time: 0.04", "Frame Time: -0.04"), 23, "frame time must be > 0"),
    ("frames", _replace("Frames: 3", "Frames: three"), 22, "'three' is not an integer"),
    ("nomotion", SAMPLE.split("MOTION")[0], 20, "missing MOTION section"),
    ("eof", "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 0\n", 5,
     "unexpected end of file, expected '}' closing joint 'Hips'"),
    ("dupname", _replace("JOINT Leg", "JOINT Chest"), 15, "duplicate joint name 'Chest'"),
    ("stray", _replace("  JOINT Leg", "  JIONT Leg"), 15, "expected JOINT, End Site or '}'"),
]


@pytest.mark.parametrize("name,text,line,reason", BAD_BVH, ids=[b[0] for b in BAD_BVH])
def test_malformed_bvh_names_file_line_and_reason(tmp_path, name, text, line, reason):
    path = tmp_path / f"bad_{name}.bvh"
    path.write_text(text)
    with pytest.raises(AnimationFileError) as info:
        read_bvh(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: "), msg
    assert reason in msg, msg
    assert info.value.line == line and info.value.path == str(path)
    assert isinstance(info.value, ValueError)


def test_tolerant_layout_crlf_tabs_braces_and_names():
    text = ("HIERARCHY\r\nROOT Left Hip {\r\n\tOFFSET\t0 0 0\r\n\tCHANNELS 1 Zrotation\r\n"
            "\tEnd Site {OFFSET 1 0 0}\r\n}\r\nMOTION\r\nFrames:\t2\r\nFrame Time:0.5\r\n"
            "90\r\n\r\n-90\r\n\r\n")
    b = parse_bvh(text)
    assert b.joint_names == ["Left Hip"] and b.channel_names == ["Left Hip.Zrotation"]
    assert b.frame_time == 0.5
    np.testing.assert_allclose(b.end_site_positions()["Left Hip"], [[0, 1, 0], [0, -1, 0]],
                               atol=1e-12)
    assert parse_bvh(format_bvh(b)) == b
    with pytest.raises(AnimationFileError, match=r"^<string>:10: frame 0 has 2 values"):
        parse_bvh(text.replace("90\r\n\r\n-90", "90 1\r\n\r\n-90"))


def test_motion_after_the_closing_brace_on_one_line():
    """``} MOTION`` (the hierarchy's last brace and MOTION on one line) reads as the
    two-line layout does (it was a TypeError)."""
    text = _replace("}\nMOTION", "} MOTION")
    assert parse_bvh(text) == parse_bvh(SAMPLE)


def test_missing_file_and_directory_are_named(tmp_path):
    with pytest.raises(AnimationFileError, match=r"nope\.bvh: not found$"):
        read_bvh(tmp_path / "nope.bvh")
    (tmp_path / "d.bvh").mkdir()
    with pytest.raises(AnimationFileError, match=r"d\.bvh: is a directory, not a BVH file$"):
        read_bvh(tmp_path / "d.bvh")


def test_byte_order_mark_and_latin1_text(tmp_path):
    """A byte-order mark (Windows editors) is dropped, and a Latin-1 file (older
    exporters) keeps its joint names: both read as the UTF-8 text does (the mark used to
    fail on 'HIERARCHY', and Latin-1 names came out as replacement characters)."""
    ref = parse_bvh(SAMPLE)
    bom = tmp_path / "bom.bvh"
    bom.write_bytes(b"\xef\xbb\xbf" + SAMPLE.encode())
    got = read_bvh(bom)
    assert [j.name for j in got.joints] == [j.name for j in ref.joints]
    np.testing.assert_array_equal(got.frames, ref.frames)
    latin = tmp_path / "latin1.bvh"
    latin.write_bytes(SAMPLE.replace("Chest", "Obér").encode("latin-1"))
    assert [j.name for j in read_bvh(latin).joints][1] == "Obér"
