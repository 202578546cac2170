"""Problem files (vitraj.problem): schema, defaults, overrides, located errors, the
TOML round trip and the hash."""

import json
import textwrap
from pathlib import Path

import pytest

from vitraj.cli import main
from vitraj.problem import (
    DEFAULTS,
    Problem,
    ProblemFileError,
    default_problem_path,
    load_problem,
    problem_keys,
    to_toml,
)
from vitraj.tomlfile import parse_toml

MODELS = Path(__file__).resolve().parents[1] / "models"

TOP = f"""model = "{MODELS / 'marionette_arm.toml'}"
"""
ANIM = f"""[animation]
file = "{MODELS / 'waving_arm.anim.toml'}"
mapping = "{MODELS / 'waving_arm.map.toml'}"
"""
HEAD = "version = 1\n" + TOP + ANIM


def test_default_problem_resolves_every_default():
    p = load_problem(default_problem_path())
    d = p.resolved()
    assert set(d) == set(DEFAULTS)
    for table, defaults in DEFAULTS.items():
        if isinstance(defaults, dict):
            assert set(d[table]) == set(defaults), table
    assert d["model"] == str(MODELS / "marionette_arm.toml")           # relative to the file's folder
    assert d["constraints"] == {"min_tension": 0.5, "stand": "model", "joint_limits": True}
    assert d["optimizer"]["schedule"] == [["newton"]]                     # constrained: Newton throughout
    # the continuous method: the same constraints, its own schedule
    c = p.with_overrides({"method": "continuous"}).resolved()
    assert c["constraints"] == {"min_tension": 0.5, "stand": "model", "joint_limits": True}
    assert c["optimizer"]["schedule"] == [["quasi-newton", 2], ["newton"]]
    free = p.with_overrides({"constraints.min_tension": "none", "constraints.stand": "none",
                             "constraints.joint_limits": False})
    assert free["optimizer.schedule"] == [["steepest", 4], ["newton"]]      # the seed paper's
    assert "weights.tracking_rate" in problem_keys() and "animation.duration" in problem_keys()


def test_paths_are_absolute_whatever_the_file_was_called(monkeypatch):
    """A problem read through a relative path records absolute paths (a sweep's workers
    and a re-run from another folder find the same files), and its hash is the same."""
    monkeypatch.chdir(MODELS.parent)
    p = load_problem("models/waving_arm.problem.toml")
    assert p["model"] == str(MODELS / "marionette_arm.toml") and Path(p["animation.file"]).is_absolute()
    assert p.hash() == load_problem(default_problem_path()).hash()
    q = p.with_overrides({"animation.mapping": "models/waving_arm.map.toml"})
    assert q["animation.mapping"] == str(MODELS / "waving_arm.map.toml")


def test_toml_round_trip_and_hash(tmp_path):
    p = load_problem(default_problem_path()).with_overrides(
        {"weights.configurations": {"elbow": 123.5}, "weights.kinematic_velocity": {"string_x": 0.5},
         "optimizer.schedule": [["quasi-newton", 3], ["newton"]], "barrier.epsilon": [100.0, 1e-3],
         "description": 'quotes " and \\ backslashes'})
    text = p.to_toml()
    again = Problem.from_dict(parse_toml(text, "x"))
    assert again.resolved() == p.resolved() and again.hash() == p.hash()
    assert json.loads(p.canonical_json()) == p.resolved()
    # the hash follows the content of the files the problem names
    anim = tmp_path / "a.anim.toml"
    anim.write_text((MODELS / "waving_arm.anim.toml").read_text())
    q = p.with_overrides({"animation.file": str(anim)})
    h = q.hash()
    assert h != p.hash()
    anim.write_text(anim.read_text() + "\n# a comment changes the file\n")
    assert q.hash() != h
    assert to_toml({"a": 1.0, "b": [1e-5, float("inf")], "t": {"x": True}}) == \
        'a = 1.0\nb = [1e-05, inf]\n\n[t]\nx = true\n'


BAD = [  # (id, top-level lines, table lines, message)
    ("unknown top key", "speed = 1\n", "", "bad.problem.toml: speed: unknown key"),
    ("unknown table key", "", "[weights]\ninputs = 1.0\n", "bad.problem.toml: weights.inputs: unknown key"),
    ("version", "version = 2\n", "", "bad.problem.toml: version: unsupported version 2"),
    ("dt", "dt = 0\n", "", "bad.problem.toml: dt: must be > 0"),
    ("method", 'method = "magic"\n', "", "bad.problem.toml: method: 'magic' is not one of: discrete, continuous"),
    ("negative weight", "", "[weights]\ninput = -1\n", "bad.problem.toml: weights.input: must be >= 0"),
    ("table weight", "", '[weights]\nkinematic_acceleration = { string_x = "a" }\n',
     "bad.problem.toml: weights.kinematic_acceleration.string_x: expected a number"),
    ("config weight", "", "[weights.configurations]\nelbow = true\n",
     "bad.problem.toml: weights.configurations.elbow: expected a number, got True"),
    ("schedule", "", '[optimizer]\nschedule = [["newton"], ["steepest", 3]]\n',
     "bad.problem.toml: optimizer.schedule[0]: only the last entry may leave out its iteration count"),
    ("schedule method", "", '[optimizer]\nschedule = [["fast", 3], ["newton"]]\n',
     "bad.problem.toml: optimizer.schedule[0][0]: 'fast' is not one of"),
    ("max_iter", "", "[optimizer]\nmax_iter = 2.5\n", "bad.problem.toml: optimizer.max_iter: expected an integer"),
    ("epsilon", "", "[barrier]\nepsilon = [0.01, 1000.0]\n",
     "bad.problem.toml: barrier.epsilon: expected [initial, final]"),
    ("shrink", "", "[barrier]\nshrink = 1.5\n", "bad.problem.toml: barrier.shrink: must lie in (0, 1)"),
    ("min tension", "", "[constraints]\nmin_tension = -0.1\n",
     "bad.problem.toml: constraints.min_tension: must be >= 0"),
    ("continuous hold", 'method = "continuous"\n', '[initial]\npose = "hold"\n',
     "bad.problem.toml: initial.pose: a string-held start (\"hold\") works with method = \"discrete\""),
    ("pose", "", '[initial]\npose = "held"\n',
     "bad.problem.toml: initial.pose: 'held' is not one of: auto, desired, hold"),
    ("follow", "", '[initial]\nfollow = true\n',
     "bad.problem.toml: initial.follow: string origins follow their hooks from a string-held start"),
    ("follow type", "", '[initial]\npose = "hold"\nfollow = "yes"\n', "bad.problem.toml: initial.follow: expected"),
    ("table", "weights = 3\n", "", "bad.problem.toml: weights: expected a table, got 3"),
    ("syntax", "dt = = 1\n", "", "bad.problem.toml:2: invalid TOML"),
]


@pytest.mark.parametrize("top,tables,message", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_problem_files_are_located(tmp_path, top, tables, message):
    path = tmp_path / "bad.problem.toml"
    path.write_text(TOP + top + ANIM + tables)
    with pytest.raises(ProblemFileError) as info:
        load_problem(path)
    assert str(info.value).startswith(str(tmp_path)) and message in str(info.value), str(info.value)
    assert "\n" not in str(info.value)


def test_missing_and_conflicting_inputs(tmp_path):
    path = tmp_path / "p.problem.toml"
    path.write_text('version = 1\n[animation]\nfile = "a.anim.toml"\nmapping = "m.map.toml"\n')
    with pytest.raises(ProblemFileError, match=r"p.problem.toml: model: missing required value"):
        load_problem(path)
    path.write_text(HEAD + f'retarget = "{MODELS / "walk_marionette3d.retarget.toml"}"\n')
    with pytest.raises(ProblemFileError, match=r"animation.retarget: a retarget file replaces the mapping"):
        load_problem(path)
    # an override of the mapping by a retarget file drops the mapping
    bvh = load_problem(default_problem_path()).with_overrides(
        {"animation.file": str(MODELS / "wave_skeleton.bvh"),
         "animation.retarget": str(MODELS / "walk_marionette3d.retarget.toml")})
    assert bvh["animation.mapping"] is None and bvh["animation.retarget"].endswith("walk_marionette3d.retarget.toml")
    with pytest.raises(ProblemFileError, match=r"^--retarget: retargeting needs a BVH clip"):
        load_problem(default_problem_path()).with_overrides(
            {"animation.retarget": "x.retarget.toml"}, source="", labels={"animation.retarget": "--retarget"})


def test_run_time_checks_are_located(tmp_path, capsys):
    """Names only the model can check (weights per configuration or string) are
    reported with the problem file and key; the CLI prints one line, exit status 2."""
    path = tmp_path / "w.problem.toml"
    path.write_text(HEAD + "[weights]\nkinematic_velocity = { string_z = 1.0 }\n")
    code = main(["optimize", "--problem", str(path), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert f"{path}: weights.kinematic_velocity.string_z: no such name (expected one of: string_x, string_length)" \
        in err
    path.write_text(HEAD + "duration = 0.01\n")
    assert main(["optimize", "--problem", str(path), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert "animation.duration: the desired trajectory has 1 step(s)" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    bad = tmp_path / "broken.problem.toml"
    bad.write_text(textwrap.dedent("""\
        version = 1
        [animation
    """))
    assert main(["optimize", "--problem", str(bad), "--out", str(tmp_path / "o"), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vitraj optimize: error: ") and "broken.problem.toml:2: invalid TOML" in err


def test_shipped_motion_capture_problems_follow_their_hooks():
    """experiments/problems/*.problem.toml (the real clips as experiments/mocap_real.py
    runs them) load, ask for a following string-held start, and that reaches
    hold_start: with follow the free origins of the run's desired trajectory travel
    with the walking performer (the run's desired trajectory, max_iter 0)."""
    import numpy as np

    import vitraj

    root = MODELS.parent
    for clip in ("walk", "louise"):
        p = load_problem(root / "experiments" / "problems" / f"{clip}_marionette3d.problem.toml")
        assert p["initial.pose"] == "hold" and p["initial.follow"] is True and p["constraints.min_tension"] == 0.1
    p = load_problem(root / "experiments" / "problems" / "walk_marionette3d.problem.toml")
    moved = {}
    for follow in (True, False):
        res = vitraj.run(p.with_overrides({"optimizer.max_iter": 0, "animation.duration": 0.5,
                                           "initial.follow": follow}))
        q = res.run.desired.q
        model = res.run.model
        ox = [model.config_names.index(n) for n in ("head_string_x", "back_string_x")]
        moved[follow] = float(np.ptp(q[:, ox], axis=0).max())
    assert moved[False] == 0.0 and moved[True] > 0.1     # the walk travels 0.8 m/s: 0.4 m in 0.5 s


def test_an_error_inside_a_list_value_names_who_gave_the_list():
    """An error at an index of an overridden list value (``optimizer.schedule[0][0]``)
    names the override's source and label, not the base problem file."""
    with pytest.raises(ProblemFileError) as info:
        load_problem(default_problem_path()).with_overrides(
            {"optimizer.schedule": [["fly", 3]]}, source="s.sweep.toml", labels={"optimizer.schedule": "axis[0]"})
    assert str(info.value).startswith("s.sweep.toml: axis[0][0][0]: 'fly' is not one of"), str(info.value)
