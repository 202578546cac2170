"""The 3-D marionette driven by motion capture.

Maps the bundled skeleton clip (models/wave_skeleton.bvh, written by vitraj's own BVH
writer from a keyframed skeleton) onto the 3-D marionette (models/marionette3d.toml)
with models/wave_skeleton_marionette3d.map.toml, optimizes the 20 dynamic and 18
kinematic configurations to track it, and writes the result directory (result.npz,
result.json, figures, recording.rrd) to experiments/results/mocap_marionette3d/.

    python experiments/mocap_marionette3d.py [--duration 2] [--max-iter 30]
"""

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from vitraj.animation import load_mapping, read_animation
from vitraj.animation.mapping import desired_trajectory
from vitraj.log.figures import figure_writers
from vitraj.log.rerun_log import IterationLog, write_recording
from vitraj.log.results import write_run
from vitraj.model.files import load_model
from vitraj.pipeline import run_tracking

HERE = Path(__file__).resolve().parent
MODELS = HERE.parent / "models"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--max-iter", type=int, default=30)
    ap.add_argument("--schedule", default="steepest:3,quasi-newton",
                    help="method:count,... (Newton needs the level-3 kernels, a few minutes to generate)")
    ap.add_argument("--out", default=str(HERE / "results" / "mocap_marionette3d"))
    args = ap.parse_args()
    schedule = []
    for item in args.schedule.split(","):
        name, _, count = item.partition(":")
        schedule.append((name, int(count) if count else None))

    t0 = time.perf_counter()
    model = load_model(MODELS / "marionette3d.toml")
    model.kernels().level(2)
    t_kernels = time.perf_counter() - t0
    anim = read_animation(MODELS / "wave_skeleton.bvh")
    mapping = load_mapping(MODELS / "wave_skeleton_marionette3d.map.toml")
    desired = desired_trajectory(anim, mapping, model, args.dt, duration=args.duration)
    log = IterationLog()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_tracking(model, desired, args.dt, schedule=schedule, max_iter=args.max_iter,
                           observers=[log, lambda r, p, e: print(f"  iter {r.iteration:3d} {r.method:12s} "
                                                                  f"cost {r.cost:12.6g} step {r.step:.3g}")])
    res, sysd = run.result, run.system
    X, U = res.trajectory.X, res.trajectory.U
    q, p, v = sysd.split_state(X)
    u, rho = sysd.split_input(U)
    mapped = np.asarray(desired.mapped)
    err = np.abs(q[:, mapped] - desired.q[:, mapped])
    arrays = {"t": desired.t, "dt": args.dt, "q": q, "p": p, "v": v, "u": u, "rho": rho, "X": X, "U": U,
              "K": res.gains, "lam": res.trajectory.lam, "Xd": run.cost.Xd, "Ud": run.cost.Ud, "qd": desired.q,
              "config_names": np.array(model.config_names), "kinematic_names": np.array(model.kinematic_names),
              "state_names": np.array(sysd.state_names()), "input_names": np.array(sysd.input_names()),
              **{f"history_{k}": val for k, val in res.history_arrays().items()}}
    meta = {"model": str(MODELS / "marionette3d.toml"), "animation": str(MODELS / "wave_skeleton.bvh"),
            "dt": args.dt, "duration": args.duration, "iterations": res.iterations, "converged": res.converged,
            "message": res.message, "initial_cost": float(run.cost.value(run.eta0.X, run.eta0.U)),
            "final_cost": res.cost, "optimizer_time_s": res.total_time, "kernel_time_s": t_kernels,
            "max_mapped_error_rad": float(err.max()), "rms_mapped_error_rad": float(np.sqrt(np.mean(err ** 2))),
            "methods": [h.method for h in res.history]}
    extra = figure_writers(arrays, model, meta)
    extra["recording.rrd"] = lambda path: write_recording(path, arrays, model, history=log, meta=meta)
    out = write_run(args.out, arrays, meta, extra_files=extra)
    print(json.dumps({k: meta[k] for k in ("iterations", "converged", "initial_cost", "final_cost",
                                           "optimizer_time_s", "max_mapped_error_rad", "rms_mapped_error_rad")},
                     indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
