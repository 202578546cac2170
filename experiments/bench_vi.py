"""Benchmark: midpoint VI simulation and linearization.

Prints a table and writes experiments/results/bench_vi.json:

* simulation steps per second (C runtime, 1000 steps, dt = 0.01, string inputs moving
  sinusoidally from a consistent pose);
* linearization time per step along that trajectory: first derivatives (A_k, B_k) and
  second derivatives contracted with an adjoint (z.f_XX, z.f_XU, z.f_UU);

for the 2-D marionette arm, the string-hung 2-link arm and the 3-D marionette, plus a
scaling series: an n-link planar chain hung from strings at both ends,
n = 2, 4, 8, 16, 32, with cold kernel generation time (level 2: simulation and first
derivatives; level 3 for the second derivatives, up to ``--max-n3``), time per step,
linearization time, and the exponent fitted to each against n (log-log least squares).

Kernels are generated into ``$VITRAJ_CACHE`` (use a fresh directory for cold numbers).
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from vitraj.dynamics.discrete import DiscreteSystem
from vitraj.dynamics.vi import ConvergenceError, MidpointVI, static_equilibrium
from vitraj.model.files import load_model
from vitraj.model.library import hung_chain
from vitraj.pipeline import consistent_pose

HERE = Path(__file__).resolve().parent
MODELS = HERE.parent / "models"

# standing with bent limbs (straight limbs under vertical strings are a singular pose)
STANDING_3D = {"torso_z": 0.4, "l_elbow": -0.3, "r_elbow": -0.3, "l_knee": 0.2, "r_knee": 0.2,
               "l_shoulder_roll": 0.1, "r_shoulder_roll": -0.1, "neck_pitch": 0.1, "head_string_x": 0.0, "head_string_y": 0.0,
               "l_hand_string_x": 0.0, "l_hand_string_y": 0.13, "r_hand_string_x": 0.0, "r_hand_string_y": -0.13,
               "l_knee_string_x": 0.03, "l_knee_string_y": 0.06, "r_knee_string_x": 0.03, "r_knee_string_y": -0.06,
               "back_string_x": -0.05, "back_string_y": 0.0}


def start_pose(model):
    q = np.zeros(model.nq)
    names = model.config_names
    if model.name == "marionette3d":
        for k, v in STANDING_3D.items():
            q[names.index(k)] = v
    elif model.name == "marionette_arm":
        q[:] = [0.4, 0.3, 0.5, 0.0]
    elif model.name == "hung_arm":  # the file's consistent pose: arm horizontal, strings vertical
        for n, v in {"y": 1.0, "shoulder": np.pi / 2, "hand_string_x": 0.5077}.items():
            q[names.index(n)] = v
    elif "right_x" in names:  # hung chain: string origins a little closer than the ends, so it sags
        n_links = sum(1 for n in names if n.startswith("theta"))
        q[names.index("right_x")] = 0.9 * 0.2 * n_links
    q = consistent_pose(model, q)
    if "right_x" in names:
        return q  # chains: released from the straight pose, they sag and swing
    try:  # start at rest in static equilibrium, so small string motions stay nearby
        q, _ = static_equilibrium(model, q)
    except ConvergenceError:
        pass
    return q


def string_inputs(model, q0, steps, dt, amplitude=None):
    """All strings moved together (a swaying control bar and a common length change):
    independent motions of strings tied to one rigid body fight each other and soon ask
    for an unreachable geometry."""
    t = np.arange(1, steps + 1) * dt
    K = model.kinematic_indices
    names = [model.config_names[i] for i in K]
    if amplitude is None:  # chains swing freely with their strings held
        amplitude = 0.0 if "right_x" in names else 0.02
    sway = np.array([1.0 if n.endswith("_x") else 0.5 if n.endswith("_y") else 0.0 for n in names])
    length = np.array([1.0 if "length" in n else 0.0 for n in names])
    s = np.sin(2 * np.pi * 0.5 * t)[:, None]
    return q0[K] + amplitude * s * (sway + 0.5 * length)


def time_it(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_model(model, steps=1000, dt=0.01, second=True, lin_steps=None):
    row = {"model": model.name, "nq": model.nq, "nd": model.nd, "nk": model.nk, "nc": model.nc}
    k = model.kernels("c")
    t0 = time.perf_counter()
    k.level(2)
    row["generation_level2_s"] = time.perf_counter() - t0
    vi = MidpointVI(model, dt, tol=1e-10)
    q0 = start_pose(model)
    rho = string_inputs(model, q0, steps, dt)
    try:
        vi.simulate(q0, steps, rho=rho)
    except ConvergenceError as exc:  # e.g. a long chain whipping: time the steps it can take
        row["simulated_steps"] = exc.step
        steps = exc.step
        rho = rho[:steps]
    wall, tr = time_it(lambda: vi.simulate(q0, steps, rho=rho))
    row["steps_per_s"] = steps / wall
    row["max_constraint_residual"] = float(vi.constraint_residual(tr).max())
    sysd = DiscreteSystem(vi)
    traj = sysd.from_trajectory(tr)
    if lin_steps:
        from vitraj.dynamics.discrete import DiscreteTrajectory
        traj = DiscreteTrajectory(traj.X[:lin_steps + 1], traj.U[:lin_steps], traj.lam[:lin_steps])
    n_lin = traj.N
    wall, lin = time_it(lambda: sysd.linearize_full(traj))
    row["linearize_ms_per_step"] = 1e3 * wall / n_lin
    if second:
        t0 = time.perf_counter()
        k.level(3)
        row["generation_level3_s"] = time.perf_counter() - t0
        Z = np.random.default_rng(0).normal(size=(n_lin, sysd.nx))
        wall, _ = time_it(lambda: sysd.second_derivatives(lin, Z), repeat=2)
        row["second_derivatives_ms_per_step"] = 1e3 * wall / n_lin
    return row


def fit_exponent(ns, ys):
    ns, ys = np.asarray(ns, float), np.asarray(ys, float)
    ok = np.isfinite(ys) & (ys > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(ns[ok]), np.log(ys[ok]), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chains", type=int, nargs="*", default=[2, 4, 8, 16, 32])
    ap.add_argument("--max-n3", type=int, default=8, help="largest chain with second derivatives")
    ap.add_argument("--skip-3d", action="store_true")
    ap.add_argument("--fresh-cache", action="store_true", help="generate into a new temporary cache")
    args = ap.parse_args()
    if args.fresh_cache:
        os.environ["VITRAJ_CACHE"] = tempfile.mkdtemp(prefix="vitraj-bench-")
    rows = []
    files = ["marionette_arm.toml", "hung_arm.toml"] + ([] if args.skip_3d else ["marionette3d.toml"])
    for f in files:
        m = load_model(MODELS / f)
        rows.append(bench_model(m, lin_steps=200 if m.name == "marionette3d" else None))
        print(rows[-1], flush=True)
    chain_rows = []
    for n in args.chains:
        r = bench_model(hung_chain(n), second=n <= args.max_n3, lin_steps=200)
        r["n"] = n
        chain_rows.append(r)
        print(r, flush=True)
    ns = [r["n"] for r in chain_rows]
    fits = {key: fit_exponent(ns, [r.get(key, np.nan) if key != "steps_per_s" else 1 / r[key] for r in chain_rows])
            for key in ["generation_level2_s", "steps_per_s", "linearize_ms_per_step",
                        "generation_level3_s", "second_derivatives_ms_per_step"]}
    fits["time_per_step (1/steps_per_s)"] = fits.pop("steps_per_s")
    cols = ["model", "nq", "generation_level2_s", "generation_level3_s", "steps_per_s",
            "linearize_ms_per_step", "second_derivatives_ms_per_step", "max_constraint_residual"]
    print()
    print(" | ".join(f"{c:>14.14s}" for c in cols))
    for r in rows + chain_rows:
        print(" | ".join(f"{r[c]:14.4g}" if isinstance(r.get(c), float) else f"{str(r.get(c, '-')):>14.14s}"
                         for c in cols))
    print("\nfitted exponents against n (chain):")
    for k_, v in fits.items():
        print(f"  {k_:40s} {v:6.2f}")
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "bench_vi.json").write_text(json.dumps({"models": rows, "chains": chain_rows,
                                                                "exponents": fits}, indent=1))


if __name__ == "__main__":
    main()
