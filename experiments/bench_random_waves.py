"""Benchmark: the main job on gestures keyed at random, as an animator might key them
without thinking of the string.

Each case is a keyframe animation of the plain 2-link arm (``models/waving_arm.map.toml``
conventions): it rests at (0.2, 0.6) rad for 0.4 s, then passes 2-5 keys drawn uniformly
(shoulder -0.3 to 1.6 rad, elbow 0 to 1.6 rad, times between 0.8 s and the end), and
returns to rest at a duration of 3-6 s; Bezier interpolation with automatic handles.
Seed ``s`` of ``numpy.random.default_rng(100 + s)`` makes case ``s``; the files are
written to ``--keep DIR`` if asked. Every case runs as ``vitraj optimize`` does
(``vitraj.pipeline.run_tracking``: dt 0.01 s, every string pulling at least the default 0.5 N, within
the bundled stand ``models/stand_marionette_arm.toml``, at most 100 iterations a run; a run
that fails within the stand is followed by the homotopy through the stand-free problem,
whose runs have 100 each, and the row gives the kept run with ``homotopy``: which run was
kept and the iterations of all, ``initial.homotopy`` of ``result.json``).

Each row: converged, feasible (every constraint row holds), iterations, optimizer time,
tracking cost, the smallest string
tension (every step, step 0's with the impulse its initial momentum holds:
docs/constraints.md eq. 1.1a), and the smallest tension of the replay on a ten times
finer step (the same way) through the curve the stand plays (``vitraj.dynamics.replay``:
the samples' quadratic B-spline) and, for comparison, through the interpolating C2 cubic
spline the stand played before (docs/constraints.md §5). The replays are not timed.
Run: ``python experiments/bench_random_waves.py [--cases 12]``; writes
experiments/results/bench_random_waves.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vitraj.animation import load_mapping, read_animation  # noqa: E402
from vitraj.animation.mapping import desired_trajectory  # noqa: E402
from vitraj.dynamics.replay import replay_finer  # noqa: E402
from vitraj.dynamics.strings import string_tensions, trajectory_tensions  # noqa: E402
from vitraj.dynamics.vi import ConvergenceError, MidpointVI  # noqa: E402
from vitraj.model.files import load_model  # noqa: E402
from vitraj.optimize.constraints import DEFAULT_MIN_TENSION  # noqa: E402
from vitraj.pipeline import run_tracking  # noqa: E402
from vitraj.playback.stand import load_stand  # noqa: E402

MODELS = ROOT / "models"
REST = (0.2, 0.6)


def animation_text(seed: int) -> str:
    """The keyframe file of case ``seed`` (module docstring)."""
    rng = np.random.default_rng(100 + seed)
    duration = float(rng.uniform(3.0, 6.0))
    n = int(rng.integers(5, 9))  # keys per channel, the three rest keys included
    t = np.r_[0.0, 0.4, np.sort(rng.uniform(0.8, duration - 0.4, n - 3)), duration]
    values = {"shoulder": np.r_[REST[0], REST[0], rng.uniform(-0.3, 1.6, n - 3), REST[0]],
              "elbow": np.r_[REST[1], REST[1], rng.uniform(0.0, 1.6, n - 3), REST[1]]}
    lines = ["version = 1", f'name = "random_{seed}"', 'interpolation = "bezier"', 'handles = "auto"', ""]
    for name, v in values.items():
        lines += [f"[channels.{name}]", "keys = ["]
        lines += [f"  {{ time = {ti:.3f}, value = {vi:.3f} }}," for ti, vi in zip(t, v)]
        lines += ["]", ""]
    return "\n".join(lines)


def cubic_replay_min_tension(system, traj, factor=10) -> float:
    """The smallest tension (after the first coarse step) of the replay with the string
    samples through the interpolating not-a-knot cubic spline, the curve played before."""
    m, dt, K = system.model, system.dt, system.K
    fine = MidpointVI(m, dt / factor, tol=system.vi.tol, max_iter=system.vi.max_iter)
    q, p = traj.X[:, :system.nq], traj.X[:, system.nq:system.nq + system.nd]
    t = np.arange(traj.N + 1) * dt
    spline = CubicSpline(t, q[:, K], axis=0)
    t_fine = np.arange(traj.N * factor + 1) * fine.dt
    dq0 = np.zeros(m.nq)
    dq0[K] = spline(0.0, 1)
    u = np.repeat(traj.U[:, :system.nu], factor, axis=0)
    try:
        tr = fine.simulate(q[0], traj.N * factor, rho=spline(t_fine[1:]), u=u, dq0=dq0, p0=p[0])
    except ConvergenceError:
        return float("nan")
    start = fine.start_multipliers(q[0], p[0], dq0[K])  # the impulse p[0] holds
    return float(min(T.min() for T in string_tensions(m, tr.q, tr.lam, fine.dt, start=start).values()))


def run_case(seed, model, stand, keep=None, min_tension=DEFAULT_MIN_TENSION):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(keep or tmp) / f"random_{seed}.anim.toml"
        path.write_text(animation_text(seed))
        anim = read_animation(path)
    dt = 0.01
    desired = desired_trajectory(anim, load_mapping(MODELS / "waving_arm.map.toml"), model, dt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_tracking(model, desired, dt, stand=stand, min_tension=min_tension, max_iter=100)
    res = run.result
    T = min(v.min() for v in trajectory_tensions(run.system, res.trajectory).values())
    replay = replay_finer(run.system, res.trajectory, factor=10)
    return {"seed": seed, "duration_s": desired.N * dt, "converged": bool(res.converged),
            "feasible": bool(getattr(res, "feasible", True)),
            "iterations": res.iterations, "optimizer_time_s": res.total_time,
            "homotopy": run.start.get("homotopy"),  # the three runs when it took one
            "tracking_cost": float(run.problem.tracking_cost(res.trajectory)), "min_tension_N": float(T),
            "replay_min_tension_N": min(replay.min_tension.values(), default=float("nan")),
            "replay_failed": replay.failed,
            "cubic_replay_min_tension_N": cubic_replay_min_tension(run.system, res.trajectory),
            "message": res.message}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=12, help="number of gestures (seeds 0..N-1; default 12)")
    ap.add_argument("--min-tension", type=float, default=DEFAULT_MIN_TENSION,
                    help=f"tension floor [N] (default {DEFAULT_MIN_TENSION}, the main job's)")
    ap.add_argument("--keep", default=None, help="write the animation files to this directory")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_random_waves.json"))
    a = ap.parse_args(argv)
    if a.keep:
        Path(a.keep).mkdir(parents=True, exist_ok=True)
    model = load_model(MODELS / "marionette_arm.toml")
    model.kernels().level(3)
    stand = load_stand(MODELS / "stand_marionette_arm.toml")
    rows = []
    print(f"{'seed':>4s} {'T s':>4s} {'conv':>4s} {'iter':>4s} {'time s':>7s} {'cost':>9s} {'min T':>7s} "
          f"{'replay':>7s} {'cubic':>8s}")
    for seed in range(a.cases):
        t0 = time.perf_counter()
        r = run_case(seed, model, stand, a.keep, a.min_tension)
        r["wall_s"] = time.perf_counter() - t0
        rows.append(r)
        print(f"{seed:4d} {r['duration_s']:4.1f} {'yes' if r['converged'] else 'no':>4s} {r['iterations']:4d} "
              f"{r['optimizer_time_s']:7.2f} {r['tracking_cost']:9.4g} {r['min_tension_N']:7.3f} "
              f"{r['replay_min_tension_N']:7.3f} {r['cubic_replay_min_tension_N']:8.3f}"
              + (f"  homotopy: kept {r['homotopy']['kept']}, {r['homotopy']['iterations_total']} iterations in all"
                 if r["homotopy"] else ""), flush=True)
    conv = [r for r in rows if r["converged"]]
    feasible = sum(r["feasible"] for r in rows)
    summary = {
        "converged": len(conv), "feasible": feasible, "cases": len(rows),
        "iterations_converged": [r["iterations"] for r in conv],
        "worst_replay_min_tension_N": min(r["replay_min_tension_N"] for r in rows),
        "worst_cubic_replay_min_tension_N": min(r["cubic_replay_min_tension_N"] for r in rows),
        "replay_below_zero": sum(r["replay_min_tension_N"] < 0 for r in rows),
        "cubic_replay_below_zero": sum(r["cubic_replay_min_tension_N"] < 0 for r in rows),
    }
    print(f"converged {summary['converged']} of {summary['cases']}, feasible {feasible}; replayed tension below 0: "
          f"{summary['replay_below_zero']} (worst {summary['worst_replay_min_tension_N']:.3f} N), through the "
          f"cubic {summary['cubic_replay_below_zero']} (worst {summary['worst_cubic_replay_min_tension_N']:.3f} N)")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "bench_random_waves", "min_tension_N": a.min_tension, "python": platform.python_version(),
                               "machine": platform.machine(), "cpus": os.cpu_count(), "loadavg": os.getloadavg(),
                               "summary": summary, "cases": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
