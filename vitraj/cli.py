"""The ``vitraj`` command: argument parsing and wiring only.

Exit codes: 0 a result was written (for ``optimize``, ``result.json`` says whether it
converged: non-convergence returns the best admissible trajectory found, with a
warning), 1 the run failed (e.g. the integrator could not converge; for ``optimize``
also a result that violates its constraints, which is written but is not a trajectory
the marionette can do), 2 bad input (usage; model, animation, mapping, stand or problem
files; a start the constraints cannot hold).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from . import __version__


def _say(args, *msg):
    if not getattr(args, "quiet", False):
        print(*msg, flush=True)


class UsageError(ValueError):
    """Options that do not go together (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``PROG: error: MESSAGE (see PROG --help)``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number(kind, test, what):
    def parse(text):
        try:
            value = kind(text)
            ok = bool(np.isfinite(float(value))) and test(value)
        except (ValueError, OverflowError):  # not a number, or an integer past a float's range
            ok = False
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value
    parse.__name__ = what  # argparse names the type in its messages
    return parse


def _min_tension(text):
    return "none" if text.strip().lower() == "none" else nonneg_newtons(text)


positive_seconds = _number(float, lambda v: v > 0, "a positive number of seconds")
nonneg_seconds = _number(float, lambda v: v >= 0, "a non-negative number of seconds")
nonneg_newtons = _number(float, lambda v: v >= 0, "a non-negative number of newtons")
nonneg_int = _number(int, lambda v: v >= 0, "a non-negative integer")

from .optimize.constraints import DEFAULT_MIN_TENSION  # noqa: E402  (the default shown in --help)


def _load(path):
    from .model.files import load_model

    return load_model(path)


def _default(name):
    from .pipeline import models_dir

    return models_dir() / name


def cmd_inspect(args):
    """Describe a model or a BVH clip; ``-q`` reads and checks it but prints nothing, and a
    reader that stops early (``vitraj inspect CLIP.bvh | head``) ends it quietly."""
    if Path(args.model).suffix.lower() == ".bvh":
        from .animation import read_bvh

        lines = read_bvh(args.model).describe()
    else:
        m = _load(args.model)
        lines = [f"model {m.name} ({args.model})",
                 f"  dynamic configurations   ({m.nd}): {', '.join(m.dynamic_names)}",
                 f"  kinematic configurations ({m.nk}): {', '.join(m.kinematic_names) or '-'}",
                 f"  force inputs             ({m.nu}): {', '.join(m.input_names) or '-'}",
                 f"  constraints              ({m.nc}): {', '.join(m.constraint_names) or '-'}",
                 f"  bodies                   ({len(m.bodies)}): {', '.join(b.name for b in m.bodies)}"]
    if getattr(args, "quiet", False):
        return 0
    try:
        print("\n".join(lines), flush=True)
    except BrokenPipeError:  # the reader closed the pipe: nothing more to say, and no traceback at exit
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _kernels_ready(args, m, levels):
    """Generate (or load) the kernel levels a command needs, saying what it does."""
    t0 = time.perf_counter()
    for level in levels:
        m.kernels().level(level, progress=lambda msg: _say(args, f"  {m.name} kernels, {msg}"))
    _say(args, f"model {m.name}: kernels ready ({m.kernels().backend} backend) in {time.perf_counter() - t0:.2f} s")


def _say_strings(args, summary):
    from .dynamics.strings import describe_tension

    for name, st in summary.items():
        _say(args, describe_tension(name, st))


def cmd_simulate(args):
    from .dynamics.strings import string_tensions, tension_summary
    from .dynamics.vi import MidpointVI
    from .log.results import check_output_dir, write_run
    from .pipeline import consistent_pose

    check_output_dir(args.out)
    model_path = args.model or _default("marionette_arm.toml")
    m = _load(model_path)
    q0 = np.zeros(m.nq)
    if args.q0:
        try:
            q0 = np.array([float(x) for x in args.q0.split(",")])
        except ValueError:
            raise UsageError(f"--q0: expected {m.nq} comma-separated numbers, got {args.q0!r}") from None
        if q0.size != m.nq or not np.all(np.isfinite(q0)):
            raise UsageError(f"--q0 needs {m.nq} finite values ({', '.join(m.config_names)}); got {args.q0!r}")
    elif m.name == "marionette_arm":
        q0 = np.array([0.5, 0.3, 0.0, 0.0])  # arm raised a little; strings made taut below
    from .animation.resample import MAX_STEPS

    steps = int(round(args.duration / args.dt))
    if steps < 1:
        raise UsageError(f"--duration {args.duration} s is shorter than one step of --dt {args.dt} s")
    if steps > MAX_STEPS:
        raise UsageError(f"--duration {args.duration:g} s is {steps:.3g} steps of --dt {args.dt:g} s, more than a run "
                         f"takes ({MAX_STEPS:.0e})")
    if abs(steps * args.dt - args.duration) > 1e-9 * max(1.0, args.duration):
        raise UsageError(f"--duration {args.duration:g} s is not a whole number of steps of --dt {args.dt:g} s "
                         f"({args.duration / args.dt:.4g}); e.g. {steps * args.dt:g} s")
    _kernels_ready(args, m, (2,))
    vi = MidpointVI(m, args.dt)
    q0 = consistent_pose(m, q0)
    t1 = time.perf_counter()
    tr = vi.simulate(q0, steps)
    wall = time.perf_counter() - t1
    E = vi.energy(tr)
    tensions = string_tensions(m, tr.q, tr.lam, args.dt, start=vi.start_multipliers(q0, tr.p[0]))
    strings = tension_summary(tensions, args.dt, skip_first=False) if steps >= 1 else {}
    arrays = {"t": tr.t, "dt": args.dt, "q": tr.q, "p": tr.p, "v": tr.v, "u": tr.u, "rho": tr.rho, "lam": tr.lam,
              "config_names": np.array(m.config_names), "kinematic_names": np.array(m.kinematic_names)}
    if tensions:
        arrays["tension"] = np.column_stack(list(tensions.values()))
        arrays["tension_names"] = np.array(list(tensions))
    out = write_run(args.out, arrays,
                    {"command": "simulate", "model": str(model_path), "model_hash": m.hash(), "dt": args.dt,
                     "steps": steps, "wall_time_s": wall, "backend": vi.kernels.backend,
                     "max_constraint_residual": float(vi.constraint_residual(tr).max()),
                     "energy_first_last": [float(E[0]), float(E[-1])], "strings": strings,
                     "version": __version__})
    _say(args, f"simulated {steps} steps of {m.name} in {wall * 1e3:.2f} ms; "
               f"max |h| = {vi.constraint_residual(tr).max():.2e}; energy {E[0]:.4f} -> {E[-1]:.4f} J "
               f"(damped); wrote {out}/result.npz")
    _say_strings(args, strings)
    return 0


#: optimize's flags and the problem keys they set (docs/problem-files.md)
OPTIMIZE_FLAGS = {"model": "model", "animation": "animation.file", "mapping": "animation.mapping",
                  "retarget": "animation.retarget", "method": "method", "dt": "dt", "duration": "animation.duration",
                  "start": "animation.start", "max_iter": "optimizer.max_iter", "stand": "constraints.stand",
                  "min_tension": "constraints.min_tension"}


def _flag(dest):
    return "MODEL" if dest == "model" else "--" + dest.replace("_", "-")


def optimize_problem(args):
    """The problem ``vitraj optimize`` runs: ``--problem FILE`` (default: the shipped
    waving arm, :func:`vitraj.problem.default_problem_path`) with every flag given
    overriding its value; errors in a flag's value name the flag."""
    from .problem import default_problem_path, load_problem

    base = load_problem(args.problem or default_problem_path())
    values, labels = {}, {}
    for dest, key in OPTIMIZE_FLAGS.items():
        v = getattr(args, dest, None)
        if v is None:
            continue
        if dest == "stand" and v.lower() == "none":
            v = "none"
        if dest in ("model", "animation", "mapping", "retarget", "stand") and not str(v).strip():
            raise UsageError(f"{_flag(dest)}: must name a file, got an empty string")
        values[key], labels[key] = v, _flag(dest)
    if args.hold is not None:
        values.update({"initial.pose": "hold", "initial.hold": args.hold})
        labels.update({"initial.pose": "--hold", "initial.hold": "--hold"})
    if getattr(args, "no_homotopy", False):
        values["optimizer.stand_homotopy"], labels["optimizer.stand_homotopy"] = False, "--no-homotopy"
    if args.follow:
        if args.hold is None and base["initial.pose"] != "hold":
            raise UsageError("--follow needs a string-held start (--hold N)")
        values["initial.follow"], labels["initial.follow"] = True, "--follow"
    # options that do not go together, named by their flags
    if (args.animation and Path(args.animation).suffix.lower() == ".bvh" and not (args.mapping or args.retarget)
            and not args.problem):
        raise UsageError("--animation CLIP.bvh needs --retarget FILE (the clip's segment directions onto the model, "
                         "docs/motion-capture.md) or --mapping FILE (its channels onto configurations)")
    if args.retarget and args.mapping:
        raise UsageError("--retarget replaces --mapping: give one of them")
    anim = args.animation or base["animation.file"]
    if args.retarget and Path(anim).suffix.lower() != ".bvh":
        raise UsageError("--retarget needs a BVH clip (--animation CLIP.bvh)")
    method = args.method or base["method"]
    if method != "discrete":
        if args.hold is not None:
            raise UsageError("--hold works with --method discrete")
    return base.with_overrides(values, source="", labels=labels) if values else base


def cmd_optimize(args):
    from .api import run
    from .log.rerun_log import IterationLog
    from .log.results import check_output_dir

    # everything the user gave is checked before the (possibly long) kernel generation
    check_output_dir(args.out)
    problem = optimize_problem(args)
    max_iter = problem["optimizer.max_iter"]
    started = []

    def progress(rec, prob, eta):
        started.append(rec.time)
        # at the iteration limit of this run (a homotopy's extra runs count their own)
        left = sum(started) / len(started) * max(max_iter - rec.iteration - 1, 0)
        fb = _iteration_notes(rec.fallbacks, rec.method)
        _say(args, f"  iter {rec.iteration:3d}  {rec.method:12s}  cost {rec.cost:12.6g}  "
                   f"Dg.z {rec.dgz:11.3e}  step {rec.step:.3g}  backtracks {rec.backtracks}  "
                   f"{rec.time * 1e3:7.1f} ms  (<= {left:.1f} s left){fb}")

    log = IterationLog()
    result = run(problem, observers=[progress, log], say=lambda msg: _say(args, msg))
    out = result.save(args.out, figures=not args.no_figures, history=log)
    meta = result.meta
    homotopy = (meta.get("initial") or {}).get("homotopy")
    in_all = f" ({homotopy['iterations_total']} in all, with the homotopy)" if homotopy else ""
    _say(args, f"{'converged' if result.converged else 'NOT converged'} ({meta['message']}) after "
               f"{meta['iterations']} iterations{in_all} in {meta['optimizer_time_s']:.3f} s of optimizer time; cost "
               f"{meta['initial_cost']:.6g} -> {meta['final_cost']:.6g}; wrote {out}")
    _say_homotopy(args, homotopy)
    _say_strings(args, meta["strings"])
    cons = meta["constraints"]
    if not result.converged and (not cons["rows"] or cons["feasible"]):
        kept = "keeps every constraint but " if cons["rows"] else ""
        hint = "; --max-iter raises the limit" if meta["message"].startswith("maximum number of iterations") else ""
        print(f"warning: the optimizer did not converge ({meta['message']}): the result {kept}is not an optimum, "
              f"and a motion closer to the animation may exist (result.json: converged, message){hint}",
              file=sys.stderr)
    _say_constraints(args, cons, converged=result.converged)
    _say_full_stretch(args, cons)
    if result.replay is not None:
        _say_replay(args, result.replay, floor=cons.get("min_tension_N"), feasible=cons["feasible"])
    if cons["rows"] and not cons["feasible"]:
        worst = ", ".join(f"{k} by {v:.3g}" for k, v in list(cons["worst_violation"].items())[:3])
        print(f"vitraj optimize: error: the result violates its constraints ({worst}): it is not a trajectory "
              f"the marionette can do; see {out / 'result.json'} (constraints)", file=sys.stderr)
        return 1
    return 0


def _say_homotopy(args, homotopy):
    """Say what the homotopy through the stand-free problem did (``initial.homotopy``,
    :func:`vitraj.pipeline.run_tracking`), when the run took one."""
    if not homotopy:
        return

    def state(r):
        return ("converged" if r["converged"] else "not converged") + ("" if r["feasible"] else ", infeasible")

    d = homotopy["direct"]
    if "error" in homotopy:
        _say(args, f"homotopy: within the stand the run ended at tracking cost {d['tracking_cost']:.6g} after "
                   f"{d['iterations']} iterations ({state(d)}); the second attempt failed ({homotopy['error']}), "
                   "so the result above is that run's (result.json: initial.homotopy)")
        return
    f, w = homotopy["without_stand"], homotopy["within_stand"]
    kept = ("kept: the result above" if homotopy["kept"] == "within_stand" else
            "kept the direct run: the homotopy ended " + ("infeasible" if not w["feasible"] else
                                                         "with a higher tracking cost"))
    _say(args, f"homotopy: within the stand the run ended at tracking cost {d['tracking_cost']:.6g} after "
               f"{d['iterations']} iterations ({state(d)}); without the stand {f['tracking_cost']:.6g} after "
               f"{f['iterations']} ({state(f)}); from there within the stand {w['tracking_cost']:.6g} after "
               f"{w['iterations']} ({state(w)}); {kept} (result.json: initial.homotopy)")


def _iteration_notes(notes, method) -> str:
    """The progress line's short account of an iteration's notes
    (:attr:`~vitraj.optimize.pronto.IterationRecord.fallbacks`) for the ``method`` it
    used: another method whose model failed (``fallback from newton``), the method's own
    model made positive definite (``curvature scaled by 0.25``), a barrier stage begun
    (``barrier: eps 10``) and a failed line search; the full notes are in ``result.npz``
    (``history_fallbacks``)."""
    from .optimize.pronto import METHOD_ORDER

    out = []
    for note in notes:
        parts = note.split("; ")
        for part in parts:
            head = part.split(":")[0]
            if head in METHOD_ORDER and head != method:
                item = f"fallback from {head}"
            elif head in ("barrier", "homotopy"):
                item = part
            elif part.startswith("line search failed"):
                item = "line search failed"
            elif part.startswith("dynamics curvature scaled by"):
                item = part[len("dynamics "):]
            else:
                item = None
            if item and item not in out:
                out.append(item)
    return f"  ({'; '.join(out)})" if out else ""


def cmd_sweep(args):
    try:
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        raise UsageError(f"sweeps need Dask distributed and pyarrow ({exc.name} is missing): "
                         "pip install \"vitraj[sweep]\"") from None
    from .sweep import load_sweep, run_sweep

    sweep = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("out") / "sweep" / sweep.name
    quiet = getattr(args, "quiet", False)

    def say(text, end="\n"):
        if not quiet:
            print(text, end=end, flush=True)

    outcome = run_sweep(sweep, out, scheduler=args.scheduler, workers=args.workers, force=args.force,
                        say=say, timeout=args.timeout)
    if outcome.failed:
        print(f"vitraj sweep: error: {outcome.failed} of {len(outcome.rows)} cases failed (results.csv: error; "
              f"{out / 'failed'})", file=sys.stderr)
        return 1
    return 0


def _say_constraints(args, cons, converged=True):
    """Name, per constraint row, the time the result spends at its bound. Of an optimum
    that is what the marionette can do instead of what the animation asks; of a run that
    did not converge it is only what shapes that result (a better motion may exist: the
    hard waves within the stand end at up to 2.3 times the cost IPOPT finds, after the
    homotopy through the stand-free problem, docs/constraints.md §5)."""
    if not cons["active"]:
        return
    by_row = {}
    for r in cons["active"]:
        by_row.setdefault((r["constraint"], r["min_margin"] < 0), []).append(r)
    what = ("the motion there is what the marionette can do, not what the animation asks" if converged else
            "the run did not converge, so the motion there is not necessarily the best the marionette can do")
    for (name, violated), runs in by_row.items():
        total, spans = _spans(runs)
        if violated:  # the error at the end says the result is not a marionette trajectory
            worst = -min(r["min_margin"] for r in runs)
            _say(args, f"violated: {name}, by up to {worst:.3g}, for {total:.2f} s ({spans})")
        else:
            _say(args, f"at its limit: {name} for {total:.2f} s ({spans}); {what}")


def _spans(runs, most=4):
    """The total time [s] of intervals ``runs`` (dicts with ``t_start``, ``t_end``) and
    the first ``most`` of them as text."""
    total = sum(r["t_end"] - r["t_start"] for r in runs)
    spans = ", ".join(f"{r['t_start']:.2f}-{r['t_end']:.2f} s" for r in runs[:most])
    return total, spans + (" ..." if len(runs) > most else "")


def _say_full_stretch(args, cons):
    """Name, per string, where the result holds it at full stretch
    (``constraints.full_stretch``): the chain straight along the string, the model's
    singular configuration, where the optimizer's steps become short."""
    by_string = {}
    for r in cons.get("full_stretch") or []:
        by_string.setdefault(r["string"], []).append(r)
    for name, runs in by_string.items():
        total, spans = _spans(runs)
        closest = min(r["min_slack_m"] for r in runs)
        _say(args, f"at full stretch: string '{name}' within {closest * 1e3:.2g} mm of it for {total:.2f} s "
                   f"({spans}): its hook's chain lies straight along it there, a singular pose where the string "
                   "holds the chain without leverage and the optimizer's steps become short (result.json: "
                   "constraints.full_stretch; docs/constraints.md §5)")


def _say_replay(args, replay, tolerance=0.02, floor=None, feasible=True):
    """Report the replay on a finer step; warn (even with --quiet) when the trajectory is
    further than ``tolerance`` (rad or m) from it, when the replay failed, or when a
    string goes slack on the finer step (tension below 0; the optimizer holds the
    ``floor`` [N] at its own steps, for the step-averaged tension); say (not warn) when
    the strings pull everywhere but less than the floor within a step."""
    if replay.failed:
        print(f"warning: replaying the inputs on a {replay.replay_dt:g} s step failed ({replay.failed}); "
              f"the {replay.dt:g} s trajectory may not be what the marionette does", file=sys.stderr)
        return
    worst = max(replay.max_error, key=replay.max_error.get, default=None)
    if worst is None:
        return
    line = (f"replayed on a {replay.replay_dt:g} s step, the configurations differ by up to "
            f"{replay.worst:.3g} ({worst})")
    if floor is not None and replay.min_tension:
        name, low = min(replay.min_tension.items(), key=lambda kv: kv[1])
        where = (f"the {floor:g} N floor holds for the tension averaged over each {replay.dt:g} s step; "
                 "result.json: discretization.min_tension_N") if feasible else \
            "result.json: discretization.min_tension_N"
        if low < 0:
            print(f"warning: on the {replay.replay_dt:g} s replay the string '{name}' goes slack: its tension "
                  f"falls to {low:.3g} N within a step ({where})", file=sys.stderr)
        elif low < floor - 1e-6:
            _say(args, f"on the {replay.replay_dt:g} s replay every string pulls at every instant, '{name}' "
                       f"with at least {low:.3g} N ({where})")
    growth = replay.start_growth
    if replay.worst > tolerance and growth >= SENSITIVE_GROWTH:
        print(f"warning: {line}, more than {tolerance:g}: the motion is sensitive, a change of 1e-6 in its start "
              f"grows {growth:.2g}-fold over the run, so a smaller --dt reduces this only as dt^2 and the "
              "inputs played open loop drift as much (result.json: discretization)", file=sys.stderr)
    elif replay.worst > tolerance:
        print(f"warning: {line}, more than {tolerance:g}: the time step {replay.dt:g} s is too coarse for "
              "this motion (result.json: discretization); try a smaller --dt", file=sys.stderr)
    else:
        _say(args, line)


#: ``start_growth`` (vitraj.dynamics.replay) from which the replay's warning names the
#: motion's sensitivity rather than the step alone
SENSITIVE_GROWTH = 100.0


def cmd_play(args, rest):
    from .playback.cli import play_main

    return play_main(rest)


def build_parser():
    p = _Parser(prog="vitraj", description="Trajectory optimization for string-driven marionettes.")
    p.add_argument("--version", action="version", version=f"vitraj {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def common(sp):
        sp.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")

    s = sub.add_parser("optimize", help="optimize a marionette to track an animation (default: the waving arm)")
    s.add_argument("model", nargs="?", help="model file (default: the problem's, models/marionette_arm.toml)")
    s.add_argument("--problem", metavar="FILE",
                   help="problem file (.problem.toml; or a result directory, to run its problem again): "
                        "everything that defines the run; the other flags override its values (default: "
                        "models/waving_arm.problem.toml; format: docs/problem-files.md)")
    s.add_argument("--animation", help="keyframe (.anim.toml) or BVH animation (default: the problem's, models/waving_arm.anim.toml)")
    s.add_argument("--mapping", help="mapping file (default: the problem's, models/waving_arm.map.toml)")
    s.add_argument("--method", choices=["discrete", "continuous"], default=None,
                   help="time base of the optimizer (default: the problem's, discrete)")
    s.add_argument("--dt", type=positive_seconds, default=None, help="time step in s (default: the problem's, 0.01)")
    s.add_argument("--duration", type=positive_seconds, default=None,
                   help="seconds of animation to use, a whole number of steps (default: the problem's, all: as many "
                        "whole steps as fit before the animation's end)")
    s.add_argument("--start", type=nonneg_seconds, default=None, metavar="S",
                   help="seconds into the animation, from its first key, where the run starts (default: the "
                        "problem's, the first key)")
    s.add_argument("--retarget", metavar="FILE",
                   help="retarget file (.retarget.toml): follow a BVH clip's segment directions (instead of --mapping)")
    s.add_argument("--hold", type=nonneg_newtons, default=None, metavar="N",
                   help="string-held start: place the strings so that they hold the first pose at rest, "
                        "each pulling at least N newtons")
    s.add_argument("--follow", action="store_true",
                   help="with --hold: the strings' desired origins travel with their hooks across the ground "
                        "(a walking marionette)")
    s.add_argument("--max-iter", type=nonneg_int, default=None, help="iteration limit (default: the problem's, 100)")
    s.add_argument("--stand", metavar="FILE|none",
                   help="stand file: keep the string inputs within its axis limits (at 95%%), so that "
                        "`vitraj play` accepts the result; it must be built for the model and drive every "
                        "string input (default: the problem's, the stand the model file names; "
                        "'none': no stand limits)")
    s.add_argument("--min-tension", type=_min_tension, default=None, metavar="N|none",
                   help=f"keep every string's tension at least N newtons: strings only pull (default: the "
                        f"problem's, {DEFAULT_MIN_TENSION} N; 'none': strings may push)")
    s.add_argument("--no-homotopy", action="store_true",
                   help="when the run within the stand fails, do not try again through the stand-free problem "
                        "(optimizer.stand_homotopy = false)")
    s.add_argument("--out", default="out/optimize", help="output directory (default out/optimize)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    common(s)
    s = sub.add_parser("sweep", help="run a parameter sweep (a .sweep.toml file) on Dask distributed")
    s.add_argument("sweep", help="sweep file (.sweep.toml; format: docs/sweeps.md)")
    s.add_argument("--out", help="sweep directory (default out/sweep/NAME)")
    s.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: an embedded local cluster)")
    s.add_argument("--workers", type=_number(int, lambda v: v >= 1, "a positive integer"), default=None,
                   help="worker processes of the local cluster (default: one per core)")
    s.add_argument("--force", action="store_true", help="run finished cases again (default: skip them)")
    s.add_argument("--timeout", type=positive_seconds, default=30.0, help="seconds to wait for --scheduler (default 30)")
    common(s)
    s = sub.add_parser("simulate", help="simulate a model with its kinematic inputs held")
    s.add_argument("model", nargs="?", help="model file (default: models/marionette_arm.toml)")
    s.add_argument("--dt", type=positive_seconds, default=0.01, help="time step in s (default 0.01)")
    s.add_argument("--duration", type=positive_seconds, default=8.0,
                   help="seconds to simulate, a whole number of steps (default 8)")
    s.add_argument("--q0", help="comma-separated initial configuration")
    s.add_argument("--out", default="out/simulate", help="output directory (default out/simulate)")
    common(s)
    s = sub.add_parser("inspect", help="list a model's configurations, inputs and constraints, "
                                       "or a BVH clip's joints, channels and frames")
    s.add_argument("model", help="model file (.toml) or BVH clip (.bvh)")
    common(s)
    sub.add_parser("play", help="play a result on the marionette stand (see `vitraj play --help`)",
                   add_help=False)
    return p


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """vitraj's own warnings (e.g. RetargetWarning) as one ``warning: ...`` line on stderr,
    as the console's other warnings are; others as Python prints them."""
    if category.__module__.startswith("vitraj."):
        print(f"warning: {message}", file=sys.stderr if file is None else file)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "play":
        return cmd_play(None, argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage errors (one line, printed) and --help / --version
        return exc.code if isinstance(exc.code, int) else 2
    if not args.command:
        parser.print_help()
        return 2
    from .animation.errors import AnimationFileError
    from .dynamics.vi import ConvergenceError, SingularPoseError
    from .log.results import OutputError, ResultReadError
    from .model.model import ModelError
    from .native import UnsafeCacheError
    from .playback.stand import StandFileError
    from .tomlfile import TomlFileError

    bad_input, failed = (), ()
    if args.command in ("optimize", "sweep"):  # their modules only for them (inspect stays quick)
        from .api import NoHeldStartError
        from .pipeline import InfeasibleStartError
        from .problem import ProblemFileError
        from .sweep import SweepDirError

        bad_input, failed = (ProblemFileError, SweepDirError, InfeasibleStartError), (NoHeldStartError,)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            return {"inspect": cmd_inspect, "simulate": cmd_simulate, "optimize": cmd_optimize,
                    "sweep": cmd_sweep}[args.command](args)
    except (ModelError, AnimationFileError, StandFileError, TomlFileError, UsageError, OutputError, ResultReadError,
            SingularPoseError, UnsafeCacheError, FileNotFoundError, *bad_input) as exc:
        print(f"vitraj {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (ConvergenceError, np.linalg.LinAlgError, *failed) as exc:  # a run that failed numerically
        print(f"vitraj {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # a sweep says what it keeps (its message)
        print(f"vitraj {args.command}: interrupted; {str(exc) or 'nothing was written'}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
