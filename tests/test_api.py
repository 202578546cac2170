"""The researcher's API (vitraj.api): the README's example runs, a result re-runs from
its own result.json, the API and a problem file give the same optimum, and a saved
result is what playback and the rerun writer read."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

import vitraj
from tests.builders import write_animation
from vitraj.cli import main

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


def readme_python_block():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1, "the README has one Python example"
    return blocks[0]


def test_readme_example_runs(tmp_path, monkeypatch, capsys):
    """The README's Python block, executed as it is, in a folder where models/ is the
    shipped one."""
    (tmp_path / "models").symlink_to(MODELS)
    monkeypatch.chdir(tmp_path)
    code = readme_python_block()
    assert 8 <= len(code.strip().splitlines()) <= 14
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)
    result, again, default = ns["result"], ns["again"], ns["default"]
    printed = capsys.readouterr().out.split()
    assert printed[0] == "True" and float(printed[1]) == pytest.approx(result.cost)
    # the constraints asked for hold: every string pulls at least 0.2 N
    assert result.converged and result.tensions["string"].min() >= 0.2 - 1e-6
    assert result.meta["weights"]["kinematic_acceleration"] == {"string_x": 0.2, "string_length": 0.2}
    out = tmp_path / "out" / "wave"
    for name in ("result.npz", "result.json", "recording.rrd", "fig4_angles.png"):
        assert (out / name).stat().st_size > 0, name
    for key, value in result.arrays.items():
        np.testing.assert_array_equal(again.arrays[key], value, err_msg=key)
    assert again.meta["final_cost"] == result.cost and again.problem is None  # not made from a problem file
    # the default problem file: the README's default run (17 iterations from the quasi-static
    # start, cost 170.5)
    assert default.converged and default.meta["iterations"] == 17
    assert default.meta["initial"]["start"] == "quasi-static"
    assert default.cost == pytest.approx(170.48, abs=0.01)
    # and its string pulls at every instant of the motion the stand plays: on the replay on
    # a ten times finer step the tension stays above 0 (0.33 N; at the former 0.1 N floor,
    # -0.077 N, and through the cubic spline the stand played before, -2.37 N)
    assert 0.2 < min(default.replay.min_tension.values()) < 0.5
    assert default.meta["problem"]["name"] == "waving_arm"


def short_problem(tmp_path, **extra):
    """A problem file in tmp_path with paths relative to it (one second of the wave)."""
    text = f"""
        version = 1
        name = "short"
        model = "{MODELS / 'marionette_arm.toml'}"
        dt = 0.01
        [animation]
        file = "{MODELS / 'waving_arm.anim.toml'}"
        mapping = "{MODELS / 'waving_arm.map.toml'}"
        duration = 1.0
        [weights]
        configurations = {{ elbow = 5000.0 }}
        kinematic_acceleration = {{ string_x = 0.2, string_length = 0.05 }}
        [optimizer]
        max_iter = 40
    """
    for k, v in extra.items():
        text += f"\n{k}\n{v}\n"
    path = tmp_path / "short.problem.toml"
    path.write_text("\n".join(line.strip() for line in text.splitlines()))
    return path


def test_result_reruns_from_its_own_problem(tmp_path):
    """result.json holds the full resolved problem: running it again (from the result
    directory, its result.json or its problem.toml) gives the same trajectory."""
    first = tmp_path / "first"
    assert main(["optimize", "--problem", str(short_problem(tmp_path)), "--out", str(first), "-q",
                 "--no-figures"]) == 0
    meta = json.loads((first / "result.json").read_text())
    p = meta["problem"]
    assert p["weights"]["configurations"] == {"elbow": 5000.0}
    assert p["constraints"] == {"min_tension": 0.5, "stand": "model", "joint_limits": True}
    assert p["optimizer"]["schedule"] == [["newton"]] and p["barrier"]["epsilon"] == [100.0, 0.01]
    # the weights the run used, per name and per second
    w = meta["weights"]
    assert w["configurations"] == {"shoulder": 1e4, "elbow": 5000.0, "string_x": 1.0, "string_length": 1.0}
    assert w["kinematic_acceleration"] == {"string_x": 0.2, "string_length": 0.05}
    again = tmp_path / "again"
    assert main(["optimize", "--problem", str(first), "--out", str(again), "-q", "--no-figures"]) == 0
    a, b = np.load(first / "result.npz"), np.load(again / "result.npz")
    np.testing.assert_array_equal(a["X"], b["X"])
    np.testing.assert_array_equal(a["U"], b["U"])
    assert json.loads((again / "result.json").read_text())["problem"] == p
    # the problem.toml beside it is the same problem
    from vitraj.problem import load_problem

    assert load_problem(first / "problem.toml").resolved() == p
    assert load_problem(first / "result.json").hash() == meta["problem_hash"]
    # and from Python
    rerun = vitraj.run(vitraj.load_result(first).problem)
    np.testing.assert_array_equal(rerun.X, a["X"])


def test_flags_override_the_problem_file(tmp_path, capsys):
    path = short_problem(tmp_path, **{"[constraints]": 'stand = "none"\nmin_tension = 0.3'})
    out = tmp_path / "o"
    assert main(["optimize", "--problem", str(path), "--dt", "0.02", "--duration", "0.6", "--min-tension", "0.2",
                 "--out", str(out), "-q", "--no-figures"]) == 0
    meta = json.loads((out / "result.json").read_text())
    assert meta["dt"] == 0.02 and meta["problem"]["dt"] == 0.02 and meta["problem"]["animation"]["duration"] == 0.6
    assert meta["problem"]["constraints"] == {"min_tension": 0.2, "stand": "none", "joint_limits": True}
    assert meta["stand"] is None and meta["stand_hash"] is None and np.load(out / "result.npz")["q"].shape == (31, 4)
    # a flag's bad value is named by the flag; a file's by the file and key
    capsys.readouterr()
    (tmp_path / "held").mkdir()
    held = short_problem(tmp_path / "held", **{"[initial]": 'pose = "hold"'})
    assert main(["optimize", "--problem", str(held), "--method", "continuous", "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "short.problem.toml: initial.pose: a string-held start" in err


def test_track_from_arrays_is_the_problem_files_optimum(tmp_path):
    """Desired.from_arrays + track with the same settings as a problem file: the same
    optimum (the API and the problem file are one path)."""
    problem = vitraj.load_problem(short_problem(tmp_path))
    from_file = vitraj.run(problem)
    model = vitraj.load_model(MODELS / "marionette_arm.toml")
    d = from_file.run.desired
    desired = vitraj.Desired.from_arrays(d.t, d.q, dict(zip(d.config_names, d.weights)), model=model)
    result = vitraj.track(model, desired, weights={"configurations": {"elbow": 5000.0},
                                                   "kinematic_acceleration": {"string_x": 0.2,
                                                                              "string_length": 0.05}},
                          max_iter=40)
    np.testing.assert_array_equal(result.X, from_file.X)
    assert result.meta["weights"] == from_file.meta["weights"]
    assert result.meta["constraints"]["rows"] == from_file.meta["constraints"]["rows"]
    with pytest.raises(vitraj.ProblemFileError, match=r"vitraj.track: weights.input: must be >= 0"):
        vitraj.track(model, desired, weights={"input": -1.0})
    with pytest.raises(vitraj.ProblemFileError, match=r"weights.configurations.wrist: no such configuration"):
        vitraj.track(model, desired, weights={"configurations": {"wrist": 1.0}}, max_iter=0)
    with pytest.raises(ValueError, match="differs from the desired trajectory's step"):
        vitraj.track(model, desired, dt=0.02)


def test_saved_result_is_what_playback_and_the_rerun_writer_read(tmp_path):
    """One layout: the keys playback requires are the layout's, a saved result loads in
    playback with the same numbers, and the tensions reach the recording."""
    from tests.test_log_rerun import read_rrd
    from vitraj.log.results import ARRAYS, tension_arrays, tensions_of
    from vitraj.playback.result import load_result as playback_load

    model = vitraj.load_model(MODELS / "marionette_arm.toml")
    desired = vitraj.Desired.from_animation(MODELS / "waving_arm.anim.toml", MODELS / "waving_arm.map.toml",
                                            model, dt=0.01, duration=0.5)
    result = vitraj.track(model, desired, max_iter=3)
    out = result.save(tmp_path / "r", figures=False)
    pb = playback_load(out)
    for key in ("t", "dt", "q", "config_names", "kinematic_names", "X", "U", "K", "state_names", "input_names"):
        assert key in ARRAYS and key in result.arrays, key
    np.testing.assert_array_equal(pb.q, result.q)
    np.testing.assert_array_equal(pb.K, result.K)
    assert pb.input_names == ["string_x", "string_length"] and pb.has_gains
    data = read_rrd(out / "recording.rrd")
    assert data["/strings/string/tension"]["rows"] == len(result.tension)
    # the tension keys round-trip (the 3-D experiment writes them through tension_arrays)
    T = {"a": np.arange(3.0), "b": -np.arange(3.0)}
    back = tensions_of(tension_arrays(T))
    assert list(back) == ["a", "b"] and np.array_equal(back["b"], T["b"])


def test_start_counts_from_the_animations_first_key(tmp_path):
    """``start`` is seconds into the animation, as --start's help says: an animation keyed
    from 2 s to 3 s started 0.5 s in reads its value at 2.5 s (it used to read the absolute
    time 0.5 s, outside the keys, while a start of 0 meant its first key)."""
    from vitraj.model.files import load_model, models_dir

    anim = write_animation(tmp_path / "late.anim.toml", {"shoulder": [(2.0, 0.2), (3.0, 1.2)],
                                                         "elbow": [(2.0, 0.6), (3.0, 0.6)]}, interpolation="linear")
    model = load_model(models_dir() / "marionette_arm.toml")
    mapping = models_dir() / "waving_arm.map.toml"
    later = vitraj.Desired.from_animation(anim, mapping, model, 0.01, duration=0.5, start=0.5)
    first = vitraj.Desired.from_animation(anim, mapping, model, 0.01, duration=0.5)
    shoulder = list(model.config_names).index("shoulder")
    assert first.q[0, shoulder] == pytest.approx(0.2) and later.q[0, shoulder] == pytest.approx(0.7)
    assert later.q[-1, shoulder] == pytest.approx(1.2)


def test_desired_arrays_are_checked_against_the_model():
    """from_arrays takes columns in any order of the model's names (it reorders them) and
    refuses unknown or repeated names, non-finite values, negative weights and a
    mapped of the wrong length, naming the argument; track refuses a Desired made some
    other way that a run cannot use, before optimizing (review of the API: reversed
    columns used to run silently at 60.5 instead of 1e-4, a negative weight gave a
    negative cost, NaN configurations ran the whole optimization to a cost of nan)."""
    from vitraj.model.files import load_model, models_dir

    model = load_model(models_dir() / "marionette_arm.toml")
    t = np.arange(51) * 0.01
    q = np.column_stack([0.2 + 0.1 * t, 0.6 + 0 * t, 1.0 + 0 * t, 2.576 + 0 * t])
    names = list(model.config_names)
    same = vitraj.Desired.from_arrays(t, q, model=model)
    flipped = vitraj.Desired.from_arrays(t, q[:, ::-1], [0.0, 0.0, 1.0, 1.0], model=model, names=names[::-1])
    np.testing.assert_array_equal(flipped.q, same.q)
    np.testing.assert_array_equal(flipped.weights, [1.0, 1.0, 0.0, 0.0])
    bad = [
        (dict(names=["a", "b", "c", "d"]), "names: .* are not the configurations of model 'marionette_arm'"),
        (dict(names=["shoulder", "shoulder", "string_x", "string_length"]), "names a configuration twice"),
        (dict(weights=[-1.0, 1.0, 0.0, 0.0]), r"weights\[0\] \(shoulder\): must be a finite number >= 0"),
        (dict(weights={"shoulder": "big"}), r"weights\['shoulder'\]: expected a number"),
        (dict(mapped=[True, True]), "mapped must have one entry per configuration"),
        (dict(dq=np.full(q.shape, np.nan)), "dq must be finite: nan at row 0, column 'shoulder'"),
    ]
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message):
            vitraj.Desired.from_arrays(t, q, model=model, **kwargs)
    qn = q.copy()
    qn[10, 0] = np.nan
    with pytest.raises(ValueError, match="q must be finite: nan at row 10, column 'shoulder'"):
        vitraj.Desired.from_arrays(t, qn, model=model)
    direct = dict(q=q, dq=same.dq, weights=same.weights, mapped=same.mapped, config_names=tuple(names))
    uneven = t.copy()
    uneven[25:] += 0.05
    for desired, message in [(vitraj.Desired(t=uneven, **direct), r"desired.t must be k \* 0.01 s from 0"),
                             (vitraj.Desired(t=t, **{**direct, "q": qn}), "desired.q must be finite"),
                             (q, "desired must be a vitraj.Desired")]:
        with pytest.raises((ValueError, TypeError), match=message):
            vitraj.track(model, desired, max_iter=2)
    with pytest.raises(ValueError, match="are not model 'pendulum''s configurations"):
        vitraj.track(load_model(models_dir() / "pendulum.toml"), same, max_iter=2)


def test_track_arguments_of_the_wrong_kind_are_named():
    """Arguments that are not what track takes raise TypeError naming them; the problem
    file's list forms of a schedule, a pathlib stand and numpy numbers are accepted."""
    from pathlib import Path

    from vitraj.model.files import load_model, models_dir

    model = load_model(models_dir() / "marionette_arm.toml")
    t = np.arange(51) * 0.01
    q = np.column_stack([0.2 + 0.1 * t, 0.6 + 0 * t, 1.0 + 0 * t, 2.576 + 0 * t])
    desired = vitraj.Desired.from_arrays(t, q, model=model)
    for kwargs, message in [(dict(weights=0.2), "weights must be a dict"),
                            (dict(constraints="none"), "constraints must be a dict"),
                            (dict(schedule=3), "schedule must be a method name or a list"),
                            (dict(constraints={"stand": 3}), r"constraints\['stand'\] must be a stand file's path")]:
        with pytest.raises(TypeError, match=message):
            vitraj.track(model, desired, max_iter=2, **kwargs)
    for kwargs in (dict(schedule=[("steepest", 1), "newton"]), dict(schedule=[("steepest", 1), ("newton",)]),
                   dict(constraints={"stand": Path(models_dir() / "stand_marionette_arm.toml"),
                                     "min_tension": np.float32(0.3)}, max_iter=np.int64(2))):
        kwargs = {"max_iter": 2, **kwargs}
        assert vitraj.track(model, desired, **kwargs).meta["iterations"] <= 2


def test_from_arrays_weights_default_to_a_mapping_files():
    """Desired.from_arrays without weights gives the configurations a mapping file's
    default weights (100 mapped, 0.01 free), so that the bundled wave given as arrays has
    the weights of the same wave mapped from its file (the default was 1 / 1e-4: the same
    ratio, a hundredth of the tracking weight per second)."""
    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.model.files import load_model, models_dir

    model = load_model(models_dir() / "marionette_arm.toml")
    mapped = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01)
    arrays = vitraj.Desired.from_arrays(mapped.t, mapped.q, model=model, mapped=mapped.mapped)
    np.testing.assert_array_equal(arrays.weights, mapped.weights)
    np.testing.assert_array_equal(arrays.weights[mapped.mapped], 100.0)


def test_held_start_below_the_floor_is_named_before_the_run(tmp_path):
    """A hold below the tension floor starts infeasible: before the run the console names
    the strings the start holds below the floor, with their tensions, and the floor that
    would start within it (the hold); a hold at the floor says nothing."""
    runs = {}
    for name, floor in (("over", 9.0), ("within", 0.1)):
        (tmp_path / name).mkdir()
        path = short_problem(tmp_path / name, **{"[initial]": 'pose = "hold"\nhold = 0.1',
                                                  "[constraints]": f'stand = "none"\nmin_tension = {floor}'})
        lines = []
        result = vitraj.run(vitraj.load_problem(path), say=lines.append)
        runs[name] = (result, [line for line in lines if line.startswith("note:")], lines)
    result, notes, _ = runs["over"]
    tension = result.meta["hold"]["tensions_N"]["string"]
    assert 0.1 <= tension < 9.0  # held at the hold, below the floor
    assert notes == [f"note: the start's string pulls {tension:.3g} N, below the 9 N floor (the hold asks for "
                     "0.1 N): the run starts infeasible and must first raise the tension, which may fail; a floor "
                     "of at most the hold (constraints.min_tension, --min-tension: 0.1 N or less) starts within it"]
    result, notes, lines = runs["within"]
    assert result.meta["hold"]["tensions_N"]["string"] >= 0.1 - 1e-9
    assert notes == [] and any(line.startswith("string-held start") for line in lines)
