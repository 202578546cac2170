"""IPOPT against vitraj on the problems vitraj fails within the bundled stand: the three
hard waves of ``experiments/waves/`` and two gestures of ``bench_random_waves.py``.

Each problem is the main job's (``vitraj.pipeline``: dt 0.01 s, every string pulling at
least the default floor, within ``models/stand_marionette_arm.toml``), built with the
stand so that the initial trajectory is the one ``vitraj optimize`` starts from. vitraj
solves it (Newton, at most 150 iterations), and when that run stops before converging it
goes on as ``vitraj optimize`` does, through the stand-free problem
(``vitraj.pipeline.stand_free_homotopy``, at most 150 iterations a run; the ``homotopy``
and ``vitraj_optimize_*`` fields); IPOPT solves ``bench_ipopt.py``'s
transcription of the same discrete problem from the same initial trajectory (tolerance
1e-8, MUMPS). Each row: iterations, status, tracking cost and time of each, and the rms
joint errors of each result. docs/constraints.md §5 discusses the result.

Needs the ``bench`` extra (CasADi). Run: ``python experiments/ipopt_hard_waves.py
[--cases straight_arm,overhead,bent_back,random_2,random_11]``; writes
experiments/results/ipopt_hard_waves.json.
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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import bench_random_waves  # noqa: E402
from bench_ipopt import ca, transcribe  # noqa: E402

from vitraj.animation import load_mapping, read_animation  # noqa: E402
from vitraj.animation.mapping import desired_trajectory  # noqa: E402
from vitraj.model.files import load_model  # noqa: E402
from vitraj.optimize.constraints import DEFAULT_MIN_TENSION  # noqa: E402
from vitraj.pipeline import (  # noqa: E402
    homotopy_applies,
    stand_free_homotopy,
    tracking_constraints,
    tracking_optimizer,
    tracking_problem,
)
from vitraj.playback.stand import load_stand  # noqa: E402

MODELS = HERE.parent / "models"


def animation(case: str, tmp: Path):
    if case.startswith("random_"):
        path = tmp / f"{case}.anim.toml"
        path.write_text(bench_random_waves.animation_text(int(case.split("_")[1])))
        return read_animation(path)
    return read_animation(HERE / "waves" / f"{case}.anim.toml")


def run_case(case, model, stand, tmp):
    desired = desired_trajectory(animation(case, tmp), load_mapping(MODELS / "waving_arm.map.toml"), model, 0.01)
    system, cost, eta0, _ = tracking_problem(model, desired, 0.01, min_tension=DEFAULT_MIN_TENSION, stand=stand)
    prob = tracking_optimizer(system, cost, tracking_constraints(system, stand, DEFAULT_MIN_TENSION))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = prob.solve(eta0, schedule="newton", max_iter=150)
        t_v = time.perf_counter() - t0
        homotopy = {}
        if homotopy_applies(res, stand, prob.barrier.constraints):  # what vitraj optimize does next
            hprob, hres = stand_free_homotopy(system, cost, eta0, prob, res, stand, DEFAULT_MIN_TENSION, True,
                                              homotopy, schedule="newton", max_iter=150)
        else:
            hprob, hres = prob, res
    tr = transcribe(prob, eta0)
    solver = ca.nlpsol("ipopt", "ipopt", tr["nlp"], {"print_time": False, "ipopt": {
        "print_level": 0, "tol": 1e-8, "max_iter": 3000, "linear_solver": "mumps"}})
    t0 = time.perf_counter()
    sol = solver(x0=tr["x0"], lbg=tr["lbg"], ubg=tr["ubg"])
    t_i = time.perf_counter() - t0
    stats = solver.stats()
    Xi, Ui, _ = tr["unpack"](sol["x"])
    g = np.asarray(sol["g"]).ravel()
    qd = desired.q[:, :2]
    rms = lambda X: np.sqrt(np.mean((X[:, :2] - qd) ** 2, axis=0)).tolist()  # noqa: E731
    return {"case": case, "vitraj_iterations": res.iterations, "vitraj_converged": bool(res.converged),
            "vitraj_message": res.message, "vitraj_cost": float(prob.tracking_cost(res.trajectory)), "vitraj_s": t_v,
            "vitraj_rms_rad": rms(res.trajectory.X), "homotopy": homotopy.get("homotopy"),
            "vitraj_optimize_cost": float(hprob.tracking_cost(hres.trajectory)),
            "vitraj_optimize_converged": bool(hres.converged), "vitraj_optimize_s": float(hres.total_time),
            "vitraj_optimize_rms_rad": rms(hres.trajectory.X), "ipopt_iterations": int(stats["iter_count"]),
            "ipopt_status": str(stats["return_status"]), "ipopt_cost": float(cost.value(Xi, Ui)), "ipopt_s": t_i,
            "ipopt_rms_rad": rms(Xi), "ipopt_worst_inequality": float(g[tr["n_eq"]:].min()),
            "ipopt_worst_equality": float(np.abs(g[:tr["n_eq"]]).max())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="straight_arm,overhead,bent_back,random_2,random_11")
    ap.add_argument("--out", default=str(HERE / "results" / "ipopt_hard_waves.json"))
    a = ap.parse_args(argv)
    model = load_model(MODELS / "marionette_arm.toml")
    model.kernels().level(3)
    stand = load_stand(MODELS / "stand_marionette_arm.toml")
    rows = []
    print(f"{'case':12s} {'vitraj it':>9s} {'conv':>4s} {'cost':>9s} {'s':>5s} | {'homotopy':>9s} {'conv':>4s} "
          f"{'s':>5s} | {'IPOPT it':>8s} {'status':18s} {'cost':>9s} {'s':>6s} | rms shoulder vitraj / homotopy / "
          "IPOPT")
    with tempfile.TemporaryDirectory() as tmp:
        for case in a.cases.split(","):
            r = run_case(case, model, stand, Path(tmp))
            rows.append(r)
            print(f"{case:12s} {r['vitraj_iterations']:9d} {'yes' if r['vitraj_converged'] else 'no':>4s} "
                  f"{r['vitraj_cost']:9.5g} {r['vitraj_s']:5.1f} | {r['vitraj_optimize_cost']:9.5g} "
                  f"{'yes' if r['vitraj_optimize_converged'] else 'no':>4s} {r['vitraj_optimize_s']:5.1f} | "
                  f"{r['ipopt_iterations']:8d} {r['ipopt_status'][:18]:18s} {r['ipopt_cost']:9.5g} {r['ipopt_s']:6.1f} | "
                  f"{r['vitraj_rms_rad'][0]:.2f} / {r['vitraj_optimize_rms_rad'][0]:.2f} / {r['ipopt_rms_rad'][0]:.2f}",
                  flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "ipopt_hard_waves", "python": platform.python_version(),
                               "cpus": os.cpu_count(), "loadavg": os.getloadavg(),
                               "min_tension_N": DEFAULT_MIN_TENSION, "cases": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
