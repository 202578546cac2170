"""Benchmark: how the discrete optimizer scales with the clip's length, in time and memory.

Long clips are where users meet the optimizer's cost per step and its memory, and
``vitraj optimize`` refuses a run whose estimated peak
(:func:`vitraj.api.run_memory`: :data:`~vitraj.api.BYTES_PER_STEP_AND_STATE2` bytes per
step and squared state dimension) exceeds 80 % of the machine's memory. This benchmark
measures both against the horizon length ``N``:

* ``arm``: the marionette arm (``models/marionette_arm.toml``, 8 states) on the bundled
  wave (``models/waving_arm.anim.toml``, 8 s) played 1, 2, 4, 8 and 16 times in a row
  (800 to 12,800 steps of 0.01 s);
* ``marionette3d``: the 3-D marionette (76 states) on the bundled skeleton clip (4 s;
  ``experiments/mocap_marionette3d.py``'s map and string weights) played 1, 2, 4 and 8
  times (400 to 3,200 steps).

Both clips end where they start (checked: the seam is no larger than the clip's own
largest step), so the repeats are the same motion over and over.

Each case runs in a fresh process as ``vitraj optimize`` does
(:func:`vitraj.pipeline.run_tracking`: every string pulling at least 0.5 N; the arm
within its bundled stand), Newton for a fixed number of iterations. Reported: the
optimizer's mean wall time per iteration after the first (and per step), with the
work those iterations did (line-search backtracks, methods, fallbacks), the process's
peak resident memory during the run above what it held before it (Linux: the peak
``VmHWM`` reset before the run through ``/proc/self/clear_refs``, less ``VmRSS`` then;
elsewhere ``ru_maxrss``), that peak per step and per squared state dimension, and its
ratio to :func:`vitraj.api.run_memory`'s estimate (which is for the run alone, without
the ~100 MB the interpreter and the kernels hold before it).

Run: ``python experiments/bench_scale.py [--iterations 4] [--quick]``; writes
``experiments/results/bench_scale.json``. Figures, not a timed test: the machine is
shared, so compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

ARM_REPEATS = (1, 2, 4, 8, 16)
PUPPET_REPEATS = (1, 2, 4, 8)


def tiled(desired, repeats: int, dt: float):
    """``desired`` played ``repeats`` times in a row (the last sample of each pass is the
    first of the next). Refused unless the clip ends where it starts: its seam no larger
    than its own largest step."""
    seam = float(np.abs(desired.q[-1] - desired.q[0]).max())
    largest = float(np.abs(np.diff(desired.q, axis=0)).max())
    if seam > largest:
        raise ValueError(f"the clip does not end where it starts (seam {seam:.3g} against steps of at most "
                         f"{largest:.3g}): repeating it would add a jump")

    def tile(a):
        if a is None:
            return None
        return np.concatenate([a[:-1]] * repeats + [a[-1:]], axis=0)

    q = tile(desired.q)
    return replace(desired, t=np.arange(len(q)) * dt, q=q, dq=tile(desired.dq), ddq=tile(desired.ddq))


def _status_kib(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def _maxrss_bytes() -> float:
    """``ru_maxrss`` of this process [bytes] (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(peak) * (1.0 if sys.platform == "darwin" else 1024.0)


def memory_start() -> tuple[float, bool]:
    """Reset the peak-RSS mark where Linux allows it; return the resident memory now
    [bytes] and whether the peak was reset (else ``ru_maxrss`` so far is returned)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        now = _status_kib("VmRSS")
        if now is not None:
            return now * 1024.0, True
    except OSError:
        pass
    return _maxrss_bytes(), False


def memory_peak(reset: bool) -> float:
    """Peak resident memory [bytes] since :func:`memory_start` (or ever, without reset)."""
    hwm = _status_kib("VmHWM") if reset else None
    return hwm * 1024.0 if hwm is not None else _maxrss_bytes()


def run_case(case: str, repeats: int, iterations: int) -> dict:
    """One case in this process; returns its row."""
    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.api import BYTES_PER_STEP_AND_STATE2, run_memory
    from vitraj.model.files import load_model
    from vitraj.pipeline import Weights, run_tracking
    from vitraj.playback.stand import load_stand

    dt = 0.01
    models = ROOT / "models"
    if case == "arm":
        model = load_model(models / "marionette_arm.toml")
        base = desired_trajectory(read_animation(models / "waving_arm.anim.toml"),
                                  load_mapping(models / "waving_arm.map.toml"), model, dt)
        stand, weights = load_stand(models / "stand_marionette_arm.toml"), None
    else:
        sys.path.insert(0, str(HERE))
        import mocap_marionette3d as m3

        model = load_model(models / "marionette3d.toml")
        base = desired_trajectory(read_animation(m3.CLIP), load_mapping(m3.MAP), model, dt)
        kaw = m3.string_acceleration_weights(model)
        stand, weights = None, Weights(kinematic_acceleration=dict(zip(model.kinematic_names, kaw)))
    model.kernels().level(3)
    desired = tiled(base, repeats, dt)
    N = len(desired.q) - 1
    before, reset = memory_start()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_tracking(model, desired, dt, stand=stand, weights=weights, max_iter=iterations,
                           schedule="newton", stand_homotopy=False)  # one run per row: its own iterations
    wall = time.perf_counter() - t0
    peak = memory_peak(reset) - before
    history = run.result.history
    times = [h.time for h in history]
    per_iter = float(np.mean(times[1:])) if len(times) > 1 else float(times[0])
    nx = run.system.nx
    estimate = run_memory(model, N)
    return {"case": case, "repeats": repeats, "steps": N, "nx": nx, "iterations": run.result.iterations,
            "s_per_iteration": per_iter, "us_per_step_iteration": per_iter / N * 1e6,
            "run_wall_s": wall, "peak_extra_bytes": peak, "bytes_per_step": peak / N,
            "bytes_per_step_and_state2": peak / (N * nx * nx), "estimate_bytes": estimate,
            "peak_over_estimate": peak / estimate, "model_constant": BYTES_PER_STEP_AND_STATE2,
            "peak_reset": reset, "methods": [h.method for h in history],
            "backtracks": [h.backtracks for h in history], "fallbacks": [list(h.fallbacks) for h in history]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=4, help="Newton iterations per case (default 4)")
    ap.add_argument("--quick", action="store_true", help="the two shortest lengths of each case only")
    ap.add_argument("--one", nargs=2, metavar=("CASE", "REPEATS"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:  # a worker: one case, its row as JSON on the last line
        print(json.dumps(run_case(a.one[0], int(a.one[1]), a.iterations)))
        return 0
    plan = [("arm", r) for r in ARM_REPEATS] + [("marionette3d", r) for r in PUPPET_REPEATS]
    if a.quick:
        plan = [("arm", r) for r in ARM_REPEATS[:2]] + [("marionette3d", r) for r in PUPPET_REPEATS[:2]]
    rows = []
    print(f"{'case':13s} {'steps':>6s} {'nx':>3s} {'s/iter':>8s} {'us/step/iter':>13s} {'backtracks':>10s} "
          f"{'peak MiB':>8s} {'B/step/nx2':>10s} {'peak/estimate':>13s}")
    for case, repeats in plan:
        out = subprocess.run([sys.executable, __file__, "--one", case, str(repeats),
                              "--iterations", str(a.iterations)],
                             capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if out.returncode != 0:
            print(f"{case} x{repeats}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
            return 1
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{row['case']:13s} {row['steps']:6d} {row['nx']:3d} {row['s_per_iteration']:8.3f} "
              f"{row['us_per_step_iteration']:13.1f} {sum(row['backtracks'][1:]):10d} "
              f"{row['peak_extra_bytes'] / 2**20:8.1f} "
              f"{row['bytes_per_step_and_state2']:10.0f} {row['peak_over_estimate']:13.2f}", flush=True)
    summary = {}
    for case in ("arm", "marionette3d"):
        r = [x for x in rows if x["case"] == case]
        if len(r) >= 2:
            per_step = [x["us_per_step_iteration"] for x in r]
            summary[case] = {
                "steps": [r[0]["steps"], r[-1]["steps"]],
                "time_per_step_range_us": [min(per_step), max(per_step)],
                "bytes_per_step_and_state2_range": [min(x["bytes_per_step_and_state2"] for x in r),
                                                    max(x["bytes_per_step_and_state2"] for x in r)],
                "time_per_step_ratio_longest_to_shortest": r[-1]["us_per_step_iteration"] / r[0]["us_per_step_iteration"],
                "memory_per_step_ratio_longest_to_shortest": r[-1]["bytes_per_step"] / r[0]["bytes_per_step"],
                "largest_peak_over_estimate": max(x["peak_over_estimate"] for x in r)}
    for case, s in summary.items():
        print(f"{case}: {s['steps'][0]} to {s['steps'][1]} steps: time per step and iteration "
              f"{s['time_per_step_range_us'][0]:.1f}-{s['time_per_step_range_us'][1]:.1f} us (longest / shortest "
              f"{s['time_per_step_ratio_longest_to_shortest']:.2f}x), memory "
              f"{s['bytes_per_step_and_state2_range'][0]:.0f}-{s['bytes_per_step_and_state2_range'][1]:.0f} bytes per "
              f"step and squared state dimension (longest / shortest {s['memory_per_step_ratio_longest_to_shortest']:.2f}x); "
              f"peak at most {s['largest_peak_over_estimate']:.2f} of the estimate")
    out = {"settings": {"iterations": a.iterations, "dt": 0.01, "quick": a.quick},
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
           "rows": rows, "summary": summary}
    path = HERE / "results" / ("bench_scale_quick.json" if a.quick else "bench_scale.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
