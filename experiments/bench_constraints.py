"""Benchmark: the constrained optimizer (strings only pull, stand limits) on the bundled
wave and on hard waves keyed without the string in mind.

Prints a table and writes experiments/results/bench_constraints.json. Cases (the
marionette arm, dt 0.01, the pipeline's weights unless said, ``vitraj.pipeline.run_tracking``):

* ``default``: the bundled wave (``models/waving_arm.anim.toml``), every string pulling
  (T >= 0.5 N, the default floor) within the bundled stand: the main job. Target (issue 11): <= 20
  iterations and <= 0.5 s of optimizer time on 2 cores.
* ``default, free``: the same without constraints (the run before issue 11), for scale.
* three hard waves of ``experiments/waves/`` (the straight-arm wave vitraj bundled
  before, one raising the upper arm above the horizontal, one resting in a pose no
  string holds), strings pulling (the default floor), no stand. Target: each converges with
  min tension >= T_min - 1e-6 in <= 100 iterations and <= 2 s.
* the same hard waves with the string acceleration weight raised (``--acc``, default
  3e-3 instead of 1e-3): smoother string motion.
* the same hard waves within the bundled stand (as the main job plays them).

Each row: converged, iterations, barrier stages, optimizer time, tracking cost, rms joint
errors, the smallest string tension (every step, step 0's with its start impulse, docs/constraints.md
eq. 1.1a), the smallest tension of the replay on a
ten times finer step through the curve the stand plays (``vitraj.dynamics.replay``, not
timed; docs/constraints.md §5), preflight violations on the bundled stand, and the
worst constraint violation. Run: ``python experiments/bench_constraints.py``; ``--quick``
runs only the default case.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vitraj.animation import load_mapping, read_animation  # noqa: E402
from vitraj.animation.mapping import desired_trajectory  # noqa: E402
from vitraj.dynamics.replay import replay_finer  # noqa: E402
from vitraj.dynamics.strings import trajectory_tensions  # noqa: E402
from vitraj.model.files import load_model  # noqa: E402
from vitraj.optimize.constraints import DEFAULT_MIN_TENSION  # noqa: E402
from vitraj.pipeline import run_tracking  # noqa: E402
from vitraj.playback.preflight import check_limits  # noqa: E402
from vitraj.playback.stand import load_stand  # noqa: E402

MODELS = ROOT / "models"
WAVES = ROOT / "experiments" / "waves"


def run_case(name, anim, stand, min_tension, acc=1e-3, dt=0.01, max_iter=150):
    model = load_model(MODELS / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(anim), load_mapping(MODELS / "waving_arm.map.toml"), model, dt)
    model.kernels().level(3)
    from vitraj import pipeline

    kw = {}
    if acc != 1e-3:  # the pipeline's default weight otherwise
        orig = pipeline.tracking_problem

        def tracking_problem(*a, **k):
            k.setdefault("kinematic_acceleration_weight", acc)
            return orig(*a, **k)

        kw["patched"] = tracking_problem
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if "patched" in kw:
            pipeline.tracking_problem = kw["patched"]
        try:
            run = run_tracking(model, desired, dt, stand=stand, min_tension=min_tension, max_iter=max_iter)
        finally:
            if "patched" in kw:
                pipeline.tracking_problem = orig
    wall = time.perf_counter() - t0
    res = run.result
    X = res.trajectory.X
    T = trajectory_tensions(run.system, res.trajectory)["string"]
    bundled = load_stand(MODELS / "stand_marionette_arm.toml")
    cols = [model.config_index(a.drives) for a in bundled.axes]
    barrier = run.problem.barrier
    worst = barrier.worst(res.trajectory) if barrier is not None else {}
    replay = replay_finer(run.system, res.trajectory, factor=10)  # outside the timing
    return {
        "case": name, "animation": str(Path(anim).relative_to(ROOT)), "stand": stand is not None,
        "min_tension_N": min_tension, "acceleration_weight": acc, "converged": bool(res.converged),
        "feasible": bool(getattr(res, "feasible", True)), "iterations": res.iterations,
        "homotopy": run.start.get("homotopy"),  # the three runs when it took one
        "stages": len(getattr(res, "stages", [])), "optimizer_time_s": res.total_time, "wall_s": wall,
        "tracking_cost": float(run.problem.tracking_cost(res.trajectory)),
        "rms_rad": np.sqrt(np.mean((X[:, :2] - desired.q[:, :2]) ** 2, axis=0)).tolist(),
        "min_tension_found_N": float(T.min()), "preflight_violations": len(check_limits(X[:, cols], dt, bundled)),
        "worst_violation": max(worst.values(), default=0.0), "message": res.message,
        "fallback_iterations": sum(1 for h in res.history if h.fallbacks),
        "replay_min_tension_N": replay.min_tension.get("string", float("nan")),
        "replay_failed": replay.failed,
    }


def _homotopy_text(h) -> str:
    """The table's account of a homotopy (``initial.homotopy``): the kept run and the
    iterations of all three; empty when the run took none."""
    return "" if not h else f"{h['kept']}, {h['iterations_total']} in all"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the default case")
    ap.add_argument("--acc", type=float, default=3e-3, help="raised string acceleration weight (default 3e-3)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_constraints.json"))
    a = ap.parse_args(argv)
    stand = load_stand(MODELS / "stand_marionette_arm.toml")
    cases = [("default", MODELS / "waving_arm.anim.toml", stand, DEFAULT_MIN_TENSION, 1e-3),
             ("default, free", MODELS / "waving_arm.anim.toml", None, None, 1e-3)]
    if not a.quick:
        for w in ("straight_arm", "overhead", "bent_back"):
            cases.append((f"{w}", WAVES / f"{w}.anim.toml", None, DEFAULT_MIN_TENSION, 1e-3))
        for w in ("straight_arm", "overhead", "bent_back"):
            cases.append((f"{w}, acc {a.acc:g}", WAVES / f"{w}.anim.toml", None, DEFAULT_MIN_TENSION, a.acc))
        for w in ("straight_arm", "overhead", "bent_back"):
            cases.append((f"{w}, stand", WAVES / f"{w}.anim.toml", stand, DEFAULT_MIN_TENSION, 1e-3))
    rows = []
    print(f"{'case':26s} {'conv':>4s} {'iter':>4s} {'stg':>3s} {'time s':>7s} {'cost':>10s} "
          f"{'rms rad':>13s} {'min T N':>8s} {'replay':>8s} {'prefl':>5s} {'viol':>7s}  homotopy (kept, iterations)")
    for name, anim, st, tmin, acc in cases:
        r = run_case(name, anim, st, tmin, acc)
        rows.append(r)
        print(f"{name:26s} {'yes' if r['converged'] else 'no':>4s} {r['iterations']:4d} {r['stages']:3d} "
              f"{r['optimizer_time_s']:7.2f} {r['tracking_cost']:10.4g} "
              f"{r['rms_rad'][0]:6.3f}/{r['rms_rad'][1]:6.3f} {r['min_tension_found_N']:8.3f} "
              f"{r['replay_min_tension_N']:8.3f} "
              f"{r['preflight_violations']:5d} {r['worst_violation']:7.3g}  {_homotopy_text(r['homotopy'])}", flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "bench_constraints", "python": platform.python_version(),
                               "machine": platform.machine(), "cpus": os.cpu_count(),
                               "loadavg": os.getloadavg(), "cases": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
