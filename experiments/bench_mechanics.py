"""Benchmark: kernel generation (cold and cached) and evaluation time per call.

Prints a table and writes experiments/results/bench_mechanics.json. Models: the 2-D
marionette arm and (with --full) the 3-D marionette. Cold generation uses a fresh
temporary cache directory.
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def bench(model_file, backend="c"):
    from vitraj.model.files import load_model

    with tempfile.TemporaryDirectory() as cache:
        os.environ["VITRAJ_CACHE"] = cache
        m = load_model(model_file)
        t0 = time.perf_counter()
        m.kernels(backend).level(2)
        cold2 = time.perf_counter() - t0
        t0 = time.perf_counter()
        m.kernels(backend).level(3)
        cold3 = time.perf_counter() - t0
        m2 = load_model(model_file)
        t0 = time.perf_counter()
        k = m2.kernels(backend)
        k.level(2), k.level(3)
        cached = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        q, dq = rng.uniform(-0.3, 0.3, m.nq), rng.uniform(-0.3, 0.3, m.nq)
        Q, DQ = np.tile(q, (1000, 1)), np.tile(dq, (1000, 1))

        def per_call(fn, n):
            fn()
            t = time.perf_counter()
            for _ in range(n):
                fn()
            return (time.perf_counter() - t) / n

        lib = k.lib
        out = np.empty(k.level(2).info["programs"]["lag2"]["size"])
        import ctypes
        dp = ctypes.POINTER(ctypes.c_double)
        qa, dqa = q.copy(), dq.copy()
        raw = lib.lag2 if backend == "c" else None
        if raw is not None:
            raw.argtypes = [dp, dp, dp]
            raw.restype = None
        row = {
            "model": m.name, "nq": m.nq, "backend": backend,
            "cold_generation_level2_s": cold2, "cold_generation_level3_s": cold3,
            "cached_load_s": cached,
            "lag2_single_python_call_us": per_call(lambda: k.lag2(q, dq), 2000) * 1e6,
            "lag2_per_step_1000_us": per_call(lambda: k.lag2(Q, DQ), 20) / 1000 * 1e6,
            "lag3_per_step_1000_us": per_call(lambda: k.lag3(Q, DQ), 5) / 1000 * 1e6,
            "con1_per_step_1000_us": per_call(lambda: k.con1(Q), 20) / 1000 * 1e6,
        }
        if raw is not None:
            a, b, o = qa.ctypes.data_as(dp), dqa.ctypes.data_as(dp), out.ctypes.data_as(dp)
            row["lag2_raw_c_call_us"] = per_call(lambda: raw(a, b, o), 20000) * 1e6
        return row


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--full", action="store_true", help="also the 3-D marionette (slow cold generation)")
    args = ap.parse_args()
    models = [HERE.parent / "models" / "marionette_arm.toml", HERE.parent / "models" / "hung_arm.toml"]
    if args.full:
        models.append(HERE.parent / "models" / "marionette3d.toml")
    rows = [bench(f) for f in models]
    keys = list(rows[0])
    print(" | ".join(f"{k:>14s}" for k in keys))
    for r in rows:
        print(" | ".join(f"{r[k]:14.4g}" if isinstance(r[k], float) else f"{str(r[k]):>14s}" for k in keys))
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "bench_mechanics.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
