"""Benchmark of the continuous-time optimizer (issue target: the 8 s marionette-arm
problem converges in under 30 s on this machine).

Prints a table and writes ``experiments/results/bench_continuous.json``:

* per-call cost of the continuous dynamics on the 2-D arm: ``f`` at one point (the
  integrators' path), batched ``f``, ``A, B`` and the contracted second derivatives per
  sample over 801 samples;
* the 8 s tracking problem of ``experiments/discrete_vs_continuous.py`` (feasible
  reference by default), solved from the seed paper's initial trajectory: iterations,
  methods, wall time and where it goes (projection, Riccati gains, LQ descent,
  linearization, Newton terms).

Run: ``python experiments/bench_continuous.py [--problem feasible|waving] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import timeit
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from discrete_vs_continuous import continuous_setup  # noqa: E402
from vitraj.model.files import load_model  # noqa: E402
from vitraj.optimize.pronto import OptimizationWarning  # noqa: E402


def per_call(dyn, x, uc, n=801):
    X, U, Z = np.tile(x, (n, 1)), np.tile(uc, (n, 1)), np.tile(np.ones(dyn.nx), (n, 1))
    reps = 2000
    out = {"f_point_us": timeit.timeit(lambda: dyn.f(x, uc), number=reps) / reps * 1e6}
    for name, fn, r in [("f_batch_us_per_sample", lambda: dyn.f(X, U), 20),
                        ("AB_batch_us_per_sample", lambda: dyn.linearize(X, U), 20),
                        ("second_batch_us_per_sample", lambda: dyn.second_derivatives(X, U, Z), 5)]:
        fn()
        out[name] = timeit.timeit(fn, number=r) / r / n * 1e6
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--problem", choices=("feasible", "waving"), default="feasible")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--max-iter", type=int, default=40)
    ap.add_argument("--out", default=str(HERE / "results" / "bench_continuous.json"))
    args = ap.parse_args(argv)
    model = load_model(HERE.parent / "models/marionette_arm.toml")
    t0 = time.perf_counter()
    dyn, prob, q0, _ = continuous_setup(args.problem, model, 1e-7)
    setup = time.perf_counter() - t0
    x = dyn.consistent_state(q0)
    calls = per_call(dyn, x, np.zeros(dyn.nuc))
    runs = []
    for r in range(args.repeat):
        dyn, prob, q0, _ = continuous_setup(args.problem, model, 1e-7)
        t1 = time.perf_counter()
        eta0 = prob.initial_trajectory(q0)
        t_init = time.perf_counter() - t1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizationWarning)
            res = prob.solve(eta0, schedule=[("quasi-newton", 2), ("newton", None)], max_iter=args.max_iter,
                             atol=1e-9, rtol=1e-10)
        runs.append({"iterations": res.iterations, "converged": res.converged, "message": res.message,
                     "methods": [h.method for h in res.history], "initial_cost": prob.cost(eta0),
                     "final_cost": res.cost, "wall_s": res.total_time, "initial_trajectory_s": t_init,
                     "split_s": {k: v for k, v in prob.stats.items() if k.endswith("_time")},
                     "projections": prob.stats["projections"],
                     "per_iteration_s": [h.time for h in res.history]})
    best = min(r["wall_s"] for r in runs)
    report = {"problem": args.problem, "T_s": 8.0, "knots": len(prob.knots), "setup_s": setup,
              "backend": dyn.kernels.backend, "per_call": calls, "runs": runs, "best_wall_s": best,
              "target_s": 30.0, "meets_target": bool(runs[0]["converged"] and best < 30.0),
              "machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
              "load_average": os.getloadavg()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"continuous dynamics of the 2-D arm ({dyn.kernels.backend} kernels):")
    for k, v in calls.items():
        print(f"  {k:30s} {v:9.2f}")
    print(f"\n8 s {args.problem} problem, {len(prob.knots)} knots (load average {os.getloadavg()[0]:.2f}):")
    print("  run | iters | converged | final cost | wall (s) | projection | gains | LQ | Newton terms")
    for i, r in enumerate(runs):
        s = r["split_s"]
        print(f"  {i:3d} | {r['iterations']:5d} | {str(r['converged']):9s} | {r['final_cost']:10.3e} | "
              f"{r['wall_s']:8.2f} | {s['projection_time']:10.2f} | {s['riccati_time']:5.2f} | "
              f"{s['lq_time']:5.2f} | {s['newton_terms_time']:.2f}")
    print(f"target: converged in < 30 s -> {'met' if report['meets_target'] else 'NOT met'} (best {best:.2f} s)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
