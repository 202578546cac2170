"""The vitraj command end to end, on short runs."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from tests.builders import write_animation
from vitraj.cli import main


def test_inspect(capsys):
    assert main(["inspect", "models/marionette_arm.toml"]) == 0
    out = capsys.readouterr().out
    assert "shoulder, elbow" in out and "string_x, string_length" in out


def test_simulate_writes_trajectory(tmp_path):
    assert main(["simulate", "--duration", "0.5", "--out", str(tmp_path / "sim"), "-q"]) == 0
    r = np.load(tmp_path / "sim" / "result.npz")
    assert r["q"].shape == (51, 4)
    meta = json.loads((tmp_path / "sim" / "result.json").read_text())
    assert meta["max_constraint_residual"] < 1e-9


def test_optimize_short_clip(tmp_path):
    out = tmp_path / "opt"
    assert main(["optimize", "--duration", "1.0", "--max-iter", "8", "--out", str(out), "-q"]) == 0
    r = np.load(out / "result.npz")
    meta = json.loads((out / "result.json").read_text())
    assert r["X"].shape == (101, 8) and r["U"].shape == (100, 2) and r["K"].shape == (100, 2, 8)
    assert meta["final_cost"] < meta["initial_cost"]
    assert len(r["history_cost"]) == meta["iterations"]
    assert np.all(np.diff(r["history_cost"]) <= 0)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial directory left
    for name in ("fig3_cost.png", "fig4_angles.png", "fig5_strings.png", "fig6_snapshots.png", "recording.rrd"):
        assert (out / name).stat().st_size > 1000, name
    assert (out / "fig3_cost.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # string tensions: array and summary agree; the lowered arm hangs on its string
    assert r["tension"].shape == (100, 1) and list(r["tension_names"]) == ["string"]
    st = meta["strings"]["string"]
    assert st["min_tension_N"] == r["tension"][:, 0].min() and st["max_tension_N"] == r["tension"][:, 0].max()
    assert st["min_tension_N"] > 0 and st["pushing_s"] == 0.0


def test_bad_model_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nname = 'x'\ngravity = [0, -9.8, 0]\n[[frame]]\nname = 'a'\nparent = 'nowhere'\ntype = 'rz'\nconfig = 'a'\n")
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "nowhere" in err


def test_optimize_continuous_short_clip(tmp_path):
    out = tmp_path / "optc"
    # without constraints: 3 iterations of a barrier's first stages raise the tracking cost
    # (tests/test_continuous_barrier.py runs the constrained default)
    assert main(["optimize", "--method", "continuous", "--duration", "0.5", "--max-iter", "3",
                 "--stand", "none", "--min-tension", "none", "--out", str(out), "-q", "--no-figures"]) == 0
    r = np.load(out / "result.npz")
    meta = json.loads((out / "result.json").read_text())
    assert meta["method"] == "continuous" and meta["final_cost"] < meta["initial_cost"]
    assert r["q"].shape == (51, 4) and r["x_c"].shape == (51, 8) and r["u_c"].shape == (51, 2)
    assert r["tension"].shape == (51, 1) and meta["strings"]["string"]["min_tension_N"] > 0
    assert (out / "recording.rrd").stat().st_size > 1000


def test_default_optimize_keeps_strings_pulling_within_the_stand(tmp_path, capsys):
    """With no flags the strings pull (at least 0.1 N) and stay within the stand the model
    file names, so the playback preflight accepts the result; 'none' lifts either."""
    from vitraj.playback.preflight import check_limits, prepare_sequence
    from vitraj.playback.result import load_result
    from vitraj.playback.stand import load_stand

    stand = load_stand("models/stand_marionette_arm.toml")
    out = tmp_path / "held"
    assert main(["optimize", "--duration", "2.5", "--out", str(out), "-q", "--no-figures"]) == 0
    meta = json.loads((out / "result.json").read_text())
    r = np.load(out / "result.npz")
    assert meta["converged"] and meta["constraints"]["feasible"]
    assert meta["stand"].endswith("stand_marionette_arm.toml") and meta["constraints"]["min_tension_N"] == 0.5
    assert meta["stand_hash"] == hashlib.sha256(Path(meta["stand"]).read_bytes()).hexdigest()
    assert r["tension"][:, 0].min() >= 0.5 - 1e-6
    assert prepare_sequence(load_result(out), stand).x.shape == (251, 2)
    assert meta["constraints"]["stages"][-1]["epsilon"] == pytest.approx(0.01)
    assert meta["constraints"]["full_stretch"] == []  # the string keeps its leverage throughout
    assert "homotopy" not in meta["initial"]  # it converged: no second attempt
    # without the limits the raise sends the string origin beyond the carriage's end
    free = tmp_path / "free"
    assert main(["optimize", "--duration", "2.5", "--stand", "none", "--min-tension", "none",
                 "--out", str(free), "-q", "--no-figures"]) == 0
    cols = [2, 3]
    assert check_limits(np.load(free / "result.npz")["X"][:, cols], 0.01, stand)
    assert json.loads((free / "result.json").read_text())["constraints"]["rows"] == []
    floor = tmp_path / "floor"
    assert main(["optimize", "--duration", "1.0", "--min-tension", "0.5", "--out", str(floor), "-q",
                 "--no-figures"]) == 0
    assert np.load(floor / "result.npz")["tension"][:, 0].min() >= 0.5 - 1e-6
    for bad in (["--duration", "0.5", "--stand", str(tmp_path / "missing.toml")],
                ["--method", "continuous", "--duration", "0.5", "--stand", str(tmp_path / "missing.toml")]):
        capsys.readouterr()
        assert main(["optimize", *bad, "--out", str(tmp_path / "c"), "-q"]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_full_stretch_is_named_per_string(capsys):
    """constraints.full_stretch on the console: one line per string with its closest
    approach, total time and intervals; nothing without intervals."""
    import argparse

    from vitraj.cli import _say_full_stretch

    args = argparse.Namespace(quiet=False)
    _say_full_stretch(args, {"full_stretch": []})
    assert capsys.readouterr().out == ""
    runs = [{"string": "string", "t_start": 5.41, "t_end": 5.97, "min_slack_m": 0.00047, "reach_m": 0.5077},
            {"string": "string", "t_start": 0.5, "t_end": 0.52, "min_slack_m": 0.004, "reach_m": 0.5077},
            {"string": "other", "t_start": 1.0, "t_end": 1.1, "min_slack_m": 0.002, "reach_m": 0.34}]
    _say_full_stretch(args, {"full_stretch": runs})
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("at full stretch: string 'string' within 0.47 mm of it for 0.58 s "
                               "(5.41-5.97 s, 0.50-0.52 s): its hook's chain lies straight along it")
    assert lines[1].startswith("at full stretch: string 'other' within 2 mm of it for 0.10 s (1.00-1.10 s)")
    _say_full_stretch(argparse.Namespace(quiet=True), {"full_stretch": runs})
    assert capsys.readouterr().out == ""


def test_the_homotopy_is_told_on_the_console(capsys):
    """initial.homotopy on the console: what each of the three runs reached and which
    result was kept; nothing when the run took none."""
    import argparse

    from vitraj.cli import _say_homotopy

    args = argparse.Namespace(quiet=False)
    _say_homotopy(args, None)
    assert capsys.readouterr().out == ""
    run = {"direct": {"iterations": 35, "converged": False, "feasible": True, "tracking_cost": 59944.7},
           "without_stand": {"iterations": 30, "converged": True, "feasible": True, "tracking_cost": 320.365},
           "within_stand": {"iterations": 100, "converged": False, "feasible": True, "tracking_cost": 2952.24},
           "kept": "within_stand"}
    _say_homotopy(args, run)
    assert capsys.readouterr().out == (
        "homotopy: within the stand the run ended at tracking cost 59944.7 after 35 iterations (not converged); "
        "without the stand 320.365 after 30 (converged); from there within the stand 2952.24 after 100 (not "
        "converged); kept: the result above (result.json: initial.homotopy)\n")
    run["within_stand"]["feasible"], run["kept"] = False, "direct"
    _say_homotopy(args, run)
    out = capsys.readouterr().out
    assert "2952.24 after 100 (not converged, infeasible); kept the direct run: the homotopy ended infeasible" in out
    run["within_stand"]["feasible"], run["within_stand"]["tracking_cost"] = True, 70000.0
    _say_homotopy(args, run)
    assert "kept the direct run: the homotopy ended with a higher tracking cost" in capsys.readouterr().out
    _say_homotopy(args, {"direct": run["direct"], "error": "ValueError: boom", "kept": "direct"})
    assert capsys.readouterr().out == (
        "homotopy: within the stand the run ended at tracking cost 59944.7 after 35 iterations (not converged); "
        "the second attempt failed (ValueError: boom), so the result above is that run's (result.json: "
        "initial.homotopy)\n")


def test_a_run_that_does_not_converge_says_so(tmp_path, capsys):
    """A run stopped before it converged keeps every constraint (exit 0), but it is not
    an optimum: a warning says so even with --quiet, and the limits it sits at are not
    called what the marionette can do."""
    out = tmp_path / "short"
    assert main(["optimize", "--max-iter", "10", "--out", str(out), "--no-figures"]) == 0
    captured = capsys.readouterr()
    meta = json.loads((out / "result.json").read_text())
    assert not meta["converged"] and meta["constraints"]["feasible"]
    warning = [line for line in captured.err.splitlines() if line.startswith("warning: the optimizer did not converge")]
    assert len(warning) == 1 and "--max-iter raises the limit" in warning[0]
    limits = [line for line in captured.out.splitlines() if line.startswith("at its limit:")]
    assert limits and all("not necessarily the best" in line and "can do, not what" not in line for line in limits)
    assert main(["optimize", "--max-iter", "10", "--out", str(out), "--no-figures", "-q"]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and "did not converge" in captured.err


def test_progress_line_names_what_each_iteration_did():
    # the notes exactly as the discrete optimizer writes them (default run, iterations 0,
    # 17 and 24 of `vitraj optimize`; a failed line search that ends a barrier stage; a
    # quasi-Newton iteration after Newton's model failed)
    from vitraj.cli import _iteration_notes

    newton = "newton: Gamma_683 = R + B'PB is not positive definite; dynamics curvature scaled by 0.03125"
    assert _iteration_notes([newton, "kept inside the linearized constraints", "second-order correction (1)"],
                            "newton") == "  (curvature scaled by 0.03125)"
    assert _iteration_notes(["kept inside the linearized constraints"], "newton") == ""
    assert _iteration_notes(["barrier: eps 0.01", newton.replace("0.03125", "0.25")], "newton") == \
        "  (barrier: eps 0.01; curvature scaled by 0.25)"
    assert _iteration_notes(["line search failed; barrier: eps 1"], "newton") == \
        "  (line search failed; barrier: eps 1)"
    failed = "newton: Gamma_k = R_k + B_k^T P_(k+1) B_k is not positive definite at step k=9"
    assert _iteration_notes([failed], "quasi-newton") == "  (fallback from newton)"


def test_a_result_that_violates_its_constraints_is_said_so(tmp_path, capsys):
    """A floor no string reaches: optimize writes the result, names the violated row as
    violated (not "at its limit"), does not claim the floor holds, and exits 1; `vitraj
    play` of that result warns that the marionette cannot do it."""
    out = tmp_path / "infeasible"
    assert main(["optimize", "--duration", "0.5", "--max-iter", "10", "--min-tension", "1e6", "--out", str(out),
                 "--no-figures"]) == 1
    captured = capsys.readouterr()
    assert any(line.startswith("violated: string tension >= 1e+06") for line in captured.out.splitlines())
    assert "at its limit" not in captured.out and "floor holds" not in captured.out
    assert "violates its constraints" in captured.err
    assert main(["play", str(out), "--simulate", "--out", str(tmp_path / "play")]) == 0
    assert "result.json says the result violates its constraints" in capsys.readouterr().err


def test_a_keyframe_channel_the_mapping_does_not_use_is_noted(tmp_path, capsys):
    """A channel of a keyframe file that no mapping entry reads (a typo in either file
    looks like this) is named; the run goes on."""
    anim = write_animation(tmp_path / "extra.anim.toml", {"shoulder": [(0.0, 0.2), (1.0, 0.4)],
                                                          "elbow": [(0.0, 0.6), (1.0, 0.6)],
                                                          "wrist": [(0.0, 0.0), (1.0, 0.1)]})
    assert main(["optimize", "--animation", str(anim), "--duration", "0.5", "--max-iter", "2", "--no-figures",
                 "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "waving_arm.map.toml maps no channel 'wrist' of extra.anim.toml (it maps shoulder, elbow)" in out


def test_no_homotopy_flag_sets_the_problem_key():
    """--no-homotopy is optimizer.stand_homotopy = false in the problem the run records
    (and the default problem keeps it on)."""
    from vitraj.cli import build_parser, optimize_problem

    parser = build_parser()
    on = optimize_problem(parser.parse_args(["optimize"]))
    off = optimize_problem(parser.parse_args(["optimize", "--no-homotopy"]))
    assert on["optimizer.stand_homotopy"] is True and off["optimizer.stand_homotopy"] is False
    assert {k: v for k, v in off.data["optimizer"].items() if k != "stand_homotopy"} == \
        {k: v for k, v in on.data["optimizer"].items() if k != "stand_homotopy"}
