"""Benchmark of the continuous-time optimizer (issue 18 targets, docs/continuous.md).

Prints a table and writes ``experiments/results/bench_continuous.json``:

* per-call cost of the continuous dynamics on the 2-D arm: ``f`` at one point, compiled
  (the ODE sweeps' right-hand side) and in numpy, batched ``f``, ``A, B`` and the
  contracted second derivatives per sample over 801 samples;
* the problems, each from the seed paper's initial trajectory, schedule 2
  quasi-Newton then Newton: ``feasible`` and ``waving`` of
  ``experiments/discrete_vs_continuous.py`` and ``default`` (the problem of
  :func:`vitraj.pipeline.run_tracking_continuous` without constraints, ``vitraj optimize
  --method continuous --stand none --min-tension none``); and ``constrained``, the same
  with the string pulling at >= the default 0.5 N and within the bundled stand (``vitraj optimize
  --method continuous``, Newton from the first iteration, docs/continuous.md section 9):
  iterations, methods,
  ``|Dg.zeta|`` per iteration (the quadratic tail), wall time and where it goes, the
  result's tolerances and estimated cost error, against the targets of the issue
  (waving <= 30 s with Newton in the last iterations, default <= 10 s, feasible <= 3 s;
  measured on main before: 247 s without converging, 45 s, 11 s);
* the sweeps at the converged waving trajectory: evaluations, steps per knot interval,
  time per call, and the stiffness that decides the integrator (largest closed-loop
  eigenvalue of the projection and of the Newton LQ problem times the knot spacing);
* with ``--profile``, the cProfile top of the waving run.

Run: ``python experiments/bench_continuous.py [--problems feasible,waving,default] [--repeat N] [--profile]``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import sys
import time
import timeit
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from discrete_vs_continuous import continuous_setup  # noqa: E402

from vitraj.dynamics import continuous_ode as ode  # noqa: E402
from vitraj.model.files import load_model  # noqa: E402
from vitraj.optimize.pronto import OptimizationWarning  # noqa: E402

TARGETS_S = {"feasible": 3.0, "waving": 30.0, "default": 10.0, "constrained": None}
#: measured on main before this work (issue 18); the constrained problem did not exist
BEFORE = {"feasible": {"wall_s": 11.3, "iterations": 6, "converged": True},
          "waving": {"wall_s": 247.0, "iterations": 40, "converged": False},
          "default": {"wall_s": 45.0, "iterations": 11, "converged": True},
          "constrained": {"wall_s": None, "iterations": None, "converged": None}}
SCHEDULE = [("quasi-newton", 2), ("newton", None)]
MAX_ITER = 60  # as experiments/discrete_vs_continuous.py


def per_call(dyn, x, uc, n=801):
    X, U, Z = np.tile(x, (n, 1)), np.tile(uc, (n, 1)), np.tile(np.ones(dyn.nx), (n, 1))
    reps = 2000
    cd = ode.CompiledDynamics(dyn)
    out = {"f_point_numpy_us": timeit.timeit(lambda: dyn._point.f(x, uc), number=reps) / reps * 1e6}
    if cd.ok:
        out["f_point_compiled_us"] = timeit.timeit(lambda: cd.f(x, uc), number=reps) / reps * 1e6
    for name, fn, r in [("f_batch_us_per_sample", lambda: dyn.f(X, U), 20),
                        ("AB_batch_us_per_sample", lambda: dyn.linearize(X, U), 20),
                        ("second_batch_us_per_sample", lambda: dyn.second_derivatives(X, U, Z), 5)]:
        fn()
        out[name] = timeit.timeit(fn, number=r) / r / n * 1e6
    return out


def default_problem(model, constrained=False):
    """The problem and initial trajectory of ``vitraj optimize --method continuous``
    (``constrained``: with its default constraints; else ``--stand none --min-tension none``),
    built by the pipeline itself so that the benchmark follows its settings."""
    import inspect

    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.optimize.constraints import DEFAULT_MIN_TENSION
    from vitraj.pipeline import consistent_pose, continuous_tracking_problem, run_tracking_continuous
    from vitraj.playback.stand import load_stand

    desired = desired_trajectory(read_animation(ROOT / "models/waving_arm.anim.toml"),
                                 load_mapping(ROOT / "models/waving_arm.map.toml"), model, 0.01)
    stand = load_stand(model.stand_path()) if constrained else None
    prob, _, _ = continuous_tracking_problem(model, desired, stand=stand,
                                             min_tension=DEFAULT_MIN_TENSION if constrained else None)
    max_iter = inspect.signature(run_tracking_continuous).parameters["max_iter"].default
    return prob.dyn, prob, consistent_pose(model, desired.q[0]), max_iter


def setup(name, model):
    if name in ("default", "constrained"):
        return default_problem(model, name == "constrained")
    dyn, prob, q0, _ = continuous_setup(name, model, 1e-7)
    return dyn, prob, q0, MAX_ITER


def run(name, model, profile=False):
    dyn, prob, q0, max_iter = setup(name, model)
    t1 = time.perf_counter()
    eta0 = prob.initial_trajectory(q0)
    t_init = time.perf_counter() - t1
    prof = cProfile.Profile() if profile else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizationWarning)
        if prof:
            prof.enable()
        res = prob.solve(eta0, schedule=SCHEDULE, max_iter=max_iter,
                         atol=1e-9, rtol=1e-10)
        if prof:
            prof.disable()
    newton = [h for h in res.history if h.method == "newton" and h.step > 0]
    out = {"iterations": res.iterations, "converged": res.converged, "message": res.message,
           "methods": "".join({"steepest": "S", "quasi-newton": "Q", "newton": "N"}.get(h.method, "-")
                              for h in res.history),
           "initial_cost": prob.tracking_cost(eta0), "final_cost": prob.tracking_cost(res.trajectory),
           "final_objective": res.cost, "wall_s": res.total_time,
           "initial_trajectory_s": t_init,
           "history": [{"iteration": h.iteration, "method": h.method, "cost": h.cost, "abs_dgz": abs(h.dgz),
                        "step": h.step, "backtracks": h.backtracks, "time_s": h.time,
                        "notes": h.fallbacks} for h in res.history],
           "newton_tail_abs_dgz": [abs(h.dgz) for h in res.history[-6:]],
           "last_iterations_newton": bool(res.history[-1].method in ("newton", "none")
                                          and all(h.method == "newton" for h in res.history[-4:-1])),
           "first_full_newton_iteration": next((h.iteration for h in newton if not h.fallbacks), None),
           "refinements": res.refinements, "accuracy": res.accuracy,
           "split_s": {k: v for k, v in prob.stats.items() if k.endswith("_time")},
           "counts": {k: v for k, v in prob.stats.items() if not k.endswith("_time")},
           "knots": len(res.trajectory.t)}
    if prob.barrier is not None:
        out.update({"feasible": res.feasible, "stages": [st.as_dict() for st in res.stages],
                    "worst_violation_sampled": {k: v for k, v in res.worst_sampled.items() if v > 0},
                    "backtracks": sum(h.backtracks for h in res.history)})
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(15)
        out["profile_top"] = s.getvalue().splitlines()[-22:]
    return out, (dyn, prob, res)


def sweep_report(dyn, prob, res):
    """Timing and stiffness of every sweep at the final trajectory."""
    eta, t = res.trajectory, res.trajectory.t
    lin = prob.linearize(eta)
    out = {}

    def timed(fn, reps=5):
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            r = fn()
        return (time.perf_counter() - t0) / reps * 1e3, r

    ms, gains = timed(lambda: prob._design(eta, lin))
    info = gains.riccati.info
    out["gains_backward_sweep"] = {"ms": ms, "nfev": info.nfev, "steps_per_interval": info.steps / (len(t) - 1)}
    from vitraj.optimize.continuous import Curve
    xi = Curve(t, eta.x, eta.xdot, eta.u, eta.udot)
    alpha, mu = xi.pieces()
    ms, (X, info) = timed(lambda: ode.project(dyn, t, alpha, mu, gains.K_pp, eta.x[0], prob.rtol, prob.atol, 10 ** 8))
    out["projection"] = {"ms": ms, "nfev": info.nfev, "steps_per_interval": info.steps / (len(t) - 1),
                         "rtol": prob.rtol}
    ms, sweep = timed(lambda: prob._newton_sweep(eta, lin, gains), reps=3)
    out["newton_terms_and_backward_sweep"] = {"ms": ms, "theta": sweep.theta, "nfev": sweep.info.nfev,
                                              "steps_per_interval": sweep.info.steps / (len(t) - 1)}
    K_proj = gains.K
    K_newton = sweep.K(t)
    eig = lambda K: float(max(np.abs(np.linalg.eigvals(lin.A[i] - lin.B[i] @ K[i])).max()  # noqa: E731
                              for i in range(len(t))))
    h = float(np.diff(t).max())
    out["stiffness"] = {"max_abs_eig_projection_closed_loop": eig(K_proj),
                        "max_abs_eig_newton_closed_loop": eig(K_newton), "knot_spacing_s": h,
                        "h_times_eig_projection": h * eig(K_proj), "h_times_eig_newton": h * eig(K_newton)}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", default="feasible,waving,default,constrained")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--profile", action="store_true", help="cProfile the waving run")
    ap.add_argument("--out", default=str(HERE / "results" / "bench_continuous.json"))
    args = ap.parse_args(argv)
    model = load_model(ROOT / "models/marionette_arm.toml")
    t0 = time.perf_counter()
    dyn, *_ = continuous_setup("feasible", model, 1e-7)
    setup_s = time.perf_counter() - t0
    from vitraj.pipeline import consistent_pose
    calls = per_call(dyn, dyn.consistent_state(consistent_pose(model, [0.3, 0.6, 0.4, 0.0])), np.zeros(dyn.nuc))
    problems, sweeps = {}, None
    for name in args.problems.split(","):
        runs = []
        for r in range(args.repeat):
            out, last = run(name, model, profile=args.profile and name == "waving" and r == 0)
            runs.append(out)
        best = min(r["wall_s"] for r in runs)
        target = TARGETS_S[name]
        problems[name] = {"runs": runs, "best_wall_s": best, "target_s": target, "before": BEFORE[name],
                          "meets_target": None if target is None else bool(
                              runs[0]["converged"] and best <= target
                              and (name != "waving" or runs[0]["last_iterations_newton"]))}
        if name == "waving":
            sweeps = sweep_report(*last)
    report = {"knots": 801, "T_s": 8.0, "setup_s": setup_s, "backend": dyn.kernels.backend,
              "compiled_sweeps": ode.compiled(dyn), "per_call": calls, "problems": problems,
              "sweeps_at_waving_optimum": sweeps, "machine": platform.platform(), "cpus": os.cpu_count(),
              "python": platform.python_version(), "load_average": os.getloadavg()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1, default=float))

    print(f"continuous dynamics of the 2-D arm ({dyn.kernels.backend} kernels, compiled sweeps: "
          f"{report['compiled_sweeps']}):")
    for k, v in calls.items():
        print(f"  {k:30s} {v:9.2f}")
    print(f"\nload average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus")
    print("  problem  | iters | conv | methods                                  | final cost  | cost error | "
          "wall (s) | target | before (s)")
    for name, p in problems.items():
        r = p["runs"][0]
        acc = r["accuracy"] or {}
        met = "–" if p["meets_target"] is None else "met" if p["meets_target"] else "NOT met"
        before = "–" if p["before"]["wall_s"] is None else f"{p['before']['wall_s']:.0f}"
        print(f"  {name:8s} | {r['iterations']:5d} | {'yes' if r['converged'] else 'no ':3s}  | {r['methods'][:40]:40s} | "
              f"{r['final_cost']:.5e} | {acc.get('cost_error', float('nan')):.1e}    | {p['best_wall_s']:8.2f} | "
              f"{met:6s} | {before}")
    for name, p in problems.items():
        r = p["runs"][0]
        print(f"  {name}: |Dg.zeta| of the last iterations: " + " ".join(f"{d:.1e}" for d in r["newton_tail_abs_dgz"]))
        s = r["split_s"]
        print(f"    time: projection {s['projection_time']:.2f}, gains {s['riccati_time']:.2f}, LQ "
              f"{s['lq_time']:.2f}, linearize {s['linearize_time']:.2f}, Newton terms {s['newton_terms_time']:.2f} s; "
              f"{r['counts']['projections']} projections, {r['counts']['sweeps']} sweeps; {r['message']}")
        if "stages" in r:
            print(f"    barrier: feasible {r['feasible']}, {r['backtracks']} backtracks, stages (eps: end iteration) "
                  + ", ".join(f"{st['epsilon']:g}: {st['end_iteration']}" for st in r["stages"])
                  + f"; violations between the nodes (32 per interval): {r['worst_violation_sampled'] or 'none'}")
    if sweeps:
        print("  sweeps at the waving optimum:", json.dumps(sweeps, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
