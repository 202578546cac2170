"""Clip tools of the command line: inspecting a BVH clip, --start, spans a clip does not
cover, kinematic retargeting and the string-held start."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vitraj.animation import read_animation, write_bvh
from vitraj.animation.bvh import BVH
from vitraj.animation.skeleton import build_wave_skeleton
from vitraj.cli import main

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


def test_inspect_a_real_clip(capsys):
    assert main(["inspect", str(DATA / "bvh" / "walk.bvh")]) == 0
    out = capsys.readouterr().out
    assert "clip walk.bvh" in out
    assert "joints    31 (1 with 6 channels; rotation orders ZYX)" in out
    assert "channels  96" in out
    assert "frames    344 at 0.0083333 s (120 fps), lasting 2.85832 s" in out
    assert "rest pose height along Y: 25.2174 (file units)" in out
    assert "translation 'add' (detected)" in out and "give the same motion" in out
    assert "      LeftUpLeg  (1.65674 -1.80282 0.62477; Zrotation Yrotation Xrotation)" in out
    assert "LeftToeBase  (0.19704 -0.54136 2.14581; Zrotation Yrotation Xrotation; End Site 0 0 1.11249)" in out


def test_inspect_quiet_prints_nothing_and_a_closed_pipe_ends_quietly(tmp_path, capsys):
    clip = str(DATA / "bvh" / "walk.bvh")
    for path in (clip, str(ROOT / "models" / "marionette3d.toml")):
        assert main(["inspect", "-q", path]) == 0
        assert capsys.readouterr() == ("", "")
    # `vitraj inspect CLIP.bvh | head`: the reader is gone before the clip is described
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([sys.executable, "-m", "vitraj.cli", "inspect", clip], stdout=write,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT)
    finally:
        os.close(write)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


@pytest.mark.parametrize("command", ["inspect", "optimize"])
def test_a_missing_clip_or_a_directory_is_one_line(tmp_path, capsys, command):
    (tmp_path / "d.bvh").mkdir()
    for path, reason in ((tmp_path / "d.bvh", "is a directory"), (tmp_path / "nonexist.bvh", "not found")):
        argv = ["inspect", str(path)] if command == "inspect" else [
            "optimize", "models/marionette3d.toml", "--animation", str(path), "--retarget",
            "models/louise_marionette3d.retarget.toml", "--out", str(tmp_path / "out"), "-q"]
        assert main(argv) == 2
        err = capsys.readouterr().err
        if command == "inspect":  # the reader's own words
            assert err == f"vitraj inspect: error: {path}: {reason}" + (", not a BVH file\n" if "dir" in reason
                                                                         else "\n"), err
        else:  # checked with the run's other files first, naming the flag that gave it
            assert err == f"vitraj optimize: error: --animation: {path}: {reason}" + (
                ", not a file\n" if "dir" in reason else "\n"), err
    assert not (tmp_path / "out").exists()


def test_inspect_tells_the_convention_of_a_clip_written_the_other_way(tmp_path, capsys):
    clip = build_wave_skeleton().converted("replace", every_joint=True, root_offset=(0, 0.6, 0))
    path = write_bvh(clip, tmp_path / "six.bvh")
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "joints    10 (10 with 6 channels" in out
    assert "translation 'replace' (detected): position channels replace the OFFSET; position channels hold" in out


def test_bad_clips_and_spans_are_one_line_errors(tmp_path, capsys):
    clip = build_wave_skeleton()
    write_bvh(BVH(clip.joints, clip.frame_time, clip.frames[:1]), tmp_path / "one.bvh")
    write_bvh(BVH(clip.joints, clip.frame_time, clip.frames[:0]), tmp_path / "none.bvh")
    (tmp_path / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n")
    pose = tmp_path / "pose.anim.toml"  # an animator's single key per channel
    pose.write_text("[channels.shoulder]\nkeys = [{ time = 0.5, value = 0.5 }]\n"
                    "[channels.elbow]\nkeys = [{ time = 0.5, value = 1.2 }]\n")
    base = ["optimize", "--no-figures", "-q", "--out", str(tmp_path / "out")]
    cases = [
        (["--duration", "0"], "argument --duration: expected a positive number of seconds, got '0'"),
        (["--duration", "9"], "--duration: the run (start 0 s, duration 9 s) ends at 9 s, past the "
                              "animation's end at 8 s (waving_arm.anim.toml)"),
        (["--start", "7.5", "--duration", "1"], "ends at 8.5 s, past the animation's end at 8 s"),
        (["--start", "8"], "start 8 s is outside the animation (0 s to 8 s"),
        (["--animation", str(tmp_path / "one.bvh"), "--mapping", "models/wave_skeleton_marionette3d.map.toml",
          "models/marionette3d.toml"], "one.bvh: the clip has 1 frame; a run needs at least 2 frames"),
        (["--animation", str(tmp_path / "none.bvh"), "--mapping", "models/wave_skeleton_marionette3d.map.toml"],
         "none.bvh: the clip has no frames; a run needs at least 2"),
        (["--animation", str(tmp_path / "broken.bvh"), "--mapping", "models/wave_skeleton_marionette3d.map.toml"],
         "broken.bvh:4: OFFSET: 'zero' is not a number"),
        (["--animation", str(tmp_path / "broken.bvh")], "--animation CLIP.bvh needs --retarget FILE"),
        (["--animation", "models/waving_arm.anim.toml", "--retarget", str(DATA / "wave_arm.retarget.toml")],
         "--retarget needs a BVH clip"),
        (["--retarget", str(DATA / "wave_arm.retarget.toml"), "--mapping", "models/waving_arm.map.toml"],
         "--retarget replaces --mapping"),
        (["--method", "continuous", "--hold", "0.1"], "--hold works with --method discrete"),
        (["--follow"], "--follow needs a string-held start (--hold N)"),
        (["--animation", str(pose)], "pose.anim.toml: the animation lasts 0 s (every key is at 0.5 s); a run "
                                     "needs keys at two times at least"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("vitraj optimize: error: ") and message in err, (extra, err)
        assert "Traceback" not in err
    assert not (tmp_path / "out").exists()            # nothing written on bad input
    assert main(["inspect", str(tmp_path / "broken.bvh")]) == 2
    assert "broken.bvh:4: OFFSET: 'zero' is not a number" in capsys.readouterr().err


def test_start_reads_the_animation_from_there(tmp_path):
    out = tmp_path / "late"
    assert main(["optimize", "--start", "4", "--duration", "0.5", "--max-iter", "2", "--no-figures", "-q",
                 "--out", str(out)]) == 0
    r = np.load(out / "result.npz")
    meta = json.loads((out / "result.json").read_text())
    assert meta["start_s"] == 4.0 and r["qd"].shape == (51, 4)
    anim = read_animation(ROOT / "models" / "waving_arm.anim.toml")
    np.testing.assert_allclose(r["qd"][:, 0], anim.evaluate(4.0 + r["t"], channels=["shoulder"])[:, 0], atol=1e-12)


def test_retarget_and_string_held_start_on_the_arm(tmp_path, capsys):
    out = tmp_path / "arm"
    assert main(["optimize", "models/marionette_arm.toml", "--animation", "models/wave_skeleton.bvh",
                 "--retarget", str(DATA / "wave_arm.retarget.toml"), "--hold", "0.2", "--start", "0.5",
                 "--duration", "1.0", "--max-iter", "3", "--no-figures", "--out", str(out),
                 "--stand", "none"]) == 0  # the held start places the origin beyond the stand
    text = capsys.readouterr().out
    assert "retargeted 100 steps" in text and "string-held start: the desired pose is held as it is" in text
    meta = json.loads((out / "result.json").read_text())
    r = np.load(out / "result.npz")
    assert meta["retarget"]["steps"] == 100 and meta["retarget"]["rms_error_deg"] < 2.0
    hold = meta["hold"]
    assert hold["held"] and hold["exact"] and hold["min_tension_N"] >= 0.2
    # the run starts from the held pose: its string placement, the retargeted arm
    np.testing.assert_allclose(r["q"][0], r["qd"][0], atol=1e-9)
    from vitraj.dynamics.vi import static_equilibrium
    from vitraj.model.files import load_model

    q, lam = static_equilibrium(load_model(ROOT / "models" / "marionette_arm.toml"), r["q"][0])
    np.testing.assert_allclose(q, r["q"][0], atol=1e-9)            # at rest in balance
    length = r["q"][0, 3]
    assert -2 * length * lam[0] == pytest.approx(hold["tensions_N"]["string"], rel=1e-6)
    assert meta["mapping"].endswith("wave_arm.retarget.toml")
