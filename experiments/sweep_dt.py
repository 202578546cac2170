"""Physical cost units, measured: the same problem file at dt 0.04 ... 0.0025 and in
continuous time (``models/waving_arm_dt.sweep.toml``, run on Dask; issue 15 item 3).

Two variants of the default problem (the 8 s wave): *constrained* (strings pull at
least the default 0.5 N, within the stand: the default) and *free* (no constraints, no weight on
the dynamic rates, so that the continuous method solves exactly the same problem).
For each discrete result the table gives its tracking cost ``J(dt)`` (per-second
weights: docs/units.md) and the cost of its inputs replayed on a ten times finer step
(``replay_cost``, vitraj.api.replay_cost). The analysis estimates the limit
``J(0)`` by Richardson extrapolation of the two finest steps with the observed order
``p`` (from the three finest), the discretization error ``J(dt) - J(0)`` of each step,
and compares ``J(0)`` with the continuous optimum of the same file, an independent
reference (for the constrained variant the continuous method holds the constraints at
its quadrature nodes: docs/continuous.md, section 9).

    python experiments/sweep_dt.py [--workers N] [--out DIR] [--resume]

Writes ``experiments/results/sweep_dt.json`` (and the sweep directory, by default
``out/sweep/waving_arm_dt``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vitraj.sweep import load_sweep, run_sweep  # noqa: E402

SWEEP = ROOT / "models" / "waving_arm_dt.sweep.toml"


def analyse(rows):
    out = {}
    for variant, tension in (("constrained", "auto"), ("free", "none")):
        rs = [r for r in rows if r["constraints.min_tension"] == tension and r["status"] == "ok"]
        disc = sorted((r for r in rs if r["method"] == "discrete"), key=lambda r: -r["dt"])
        cont = [r for r in rs if r["method"] == "continuous"]
        J = {r["dt"]: r["cost"] for r in disc}
        dts = sorted(J, reverse=True)
        h1, h2, h3 = dts[-3:]
        p = math.log((J[h1] - J[h2]) / (J[h2] - J[h3])) / math.log(h1 / h2)
        limit = J[h3] + (J[h3] - J[h2]) / ((h2 / h3) ** p - 1)
        v = {"order": p, "limit": limit, "steps": []}
        for r in disc:
            v["steps"].append({"dt": r["dt"], "cost": r["cost"], "replay_cost": r["replay_cost"],
                               "replay_error": r["cost"] - r["replay_cost"] if r["replay_cost"] is not None else None,
                               "error_vs_limit": r["cost"] - limit, "relative_error": (r["cost"] - limit) / limit,
                               "iterations": r["iterations"], "converged": r["converged"],
                               "optimizer_time_s": r["optimizer_time_s"], "rms_error": r["rms_error"],
                               "replay_worst": r["replay_worst"]})
        if cont:
            c = cont[0]
            v["continuous"] = {"cost": c["cost"], "iterations": c["iterations"], "converged": c["converged"],
                               "optimizer_time_s": c["optimizer_time_s"],
                               "note": "the same constraints, at the quadrature nodes" if variant == "constrained"
                               else "the same problem"}
            v["limit_minus_continuous"] = limit - c["cost"]
        out[variant] = v
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "out" / "sweep" / "waving_arm_dt"))
    ap.add_argument("--resume", action="store_true",
                    help="keep the cases a previous run of --out finished (default: run every case again, so "
                         "that the results are the current code's)")
    args = ap.parse_args()
    outcome = run_sweep(load_sweep(SWEEP), args.out, workers=args.workers, say=print, force=not args.resume)
    result = analyse(outcome.rows)
    for variant, v in result.items():
        print(f"\n{variant}: observed order {v['order']:.2f}, extrapolated J(0) = {v['limit']:.3f}"
              + (f"; continuous {v['continuous']['cost']:.3f} ({v['continuous']['note']})" if "continuous" in v else ""))
        print(f"{'dt':>8} {'J(dt)':>10} {'J - J(0)':>9} {'rel':>7} {'replay J':>10} {'J - replay':>10} {'iter':>5}")
        for s in v["steps"]:
            print(f"{s['dt']:8.4f} {s['cost']:10.4f} {s['error_vs_limit']:9.4f} {100 * s['relative_error']:6.2f}% "
                  f"{s['replay_cost']:10.4f} {s['replay_error']:10.4f} {s['iterations']:5d}")
    path = ROOT / "experiments" / "results" / "sweep_dt.json"
    path.write_text(json.dumps({"experiment": "sweep_dt", "sweep": str(SWEEP.relative_to(ROOT)), **result,
                                "rows": outcome.rows}, indent=1, default=str) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
