"""Benchmark: real-time playback jitter against the simulated stand over a pty.

For each command rate (100 Hz, 500 Hz) and scheduling policy (default, and
SCHED_FIFO when the OS permits it), plays a synthetic 3 s sequence (plus ramps)
on ``models/stand_bench.toml``'s simulated stand and reports

* host wake-up lateness against the absolute deadlines (mean, p50, p99, max)
  and deadline misses (lateness > one period), from the player's statistics;
* set-point inter-arrival jitter at the stand (std and max |interval - period|),
  from the simulator's log.

Usage: ``python experiments/bench_playback.py [--duration S] [--repeats N]``.
Writes ``experiments/results/bench_playback.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vitraj.playback.player import play  # noqa: E402
from vitraj.playback.result import load_result  # noqa: E402
from vitraj.playback.simstand import SimulatedStand, read_events  # noqa: E402
from vitraj.playback.stand import load_stand  # noqa: E402
from vitraj.playback.synthetic import write_synthetic_result  # noqa: E402

STAND = ROOT / "models" / "stand_bench.toml"


def fifo_permitted() -> bool:
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        os.sched_setscheduler(0, *old)
        return True
    except (OSError, AttributeError):
        return False


def run_once(rate: float, duration: float, rt: int | None, work: Path) -> dict:
    stand = load_stand(STAND)
    res = load_result(write_synthetic_result(work / "result.npz", duration=duration, dt=0.01))
    log = work / f"sim_{int(rate)}_{rt}.jsonl"
    if log.exists():
        log.unlink()
    sim = SimulatedStand(STAND, log, rt_priority=None if rt is None else rt + 1)
    port = sim.start()
    try:
        oc = play(res, stand, port, work / f"out_{int(rate)}_{rt}", rate=rate, rt_priority=rt)
    finally:
        sim.stop()
    if oc.status != "completed":
        raise RuntimeError(f"{rate} Hz: {oc.status}: {oc.reason}")
    rx = np.array([e["t"] for e in read_events(log) if e["ev"] == "rx" and e.get("kind") == "S"])
    dev = np.diff(rx) - 1.0 / rate
    s = oc.stats
    return dict(rate=rate, policy="SCHED_FIFO" if rt is not None else "default",
                ticks=s.ticks, mean_ms=s.mean * 1e3, p50_ms=s.p50 * 1e3, p99_ms=s.p99 * 1e3,
                max_ms=s.max * 1e3, misses=s.misses, max_consecutive_misses=s.max_consecutive_misses,
                arrival_std_ms=float(dev.std() * 1e3), arrival_maxdev_ms=float(np.abs(dev).max() * 1e3))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="sequence length, s")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_playback.json"))
    a = ap.parse_args(argv)
    policies = [None] + ([50] if fifo_permitted() else [])
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        for rate in (100.0, 500.0):
            for rt in policies:
                for _ in range(a.repeats):
                    rows.append(run_once(rate, a.duration, rt, Path(d)))
    hdr = (f"{'rate':>6} {'policy':>10} {'ticks':>6} {'mean':>7} {'p50':>7} {'p99':>7} {'max':>7}"
           f" {'miss':>5} {'arr.std':>8} {'arr.max':>8}")
    print("host lateness vs absolute deadline and stand arrival jitter, ms")
    print(hdr)
    for r in rows:
        print(f"{r['rate']:>6.0f} {r['policy']:>10} {r['ticks']:>6d} {r['mean_ms']:>7.3f} "
              f"{r['p50_ms']:>7.3f} {r['p99_ms']:>7.3f} {r['max_ms']:>7.3f} {r['misses']:>5d} "
              f"{r['arrival_std_ms']:>8.3f} {r['arrival_maxdev_ms']:>8.3f}")
    meta = dict(date=time.strftime("%Y-%m-%dT%H:%M:%S%z"), python=platform.python_version(),
                machine=platform.machine(), cpus=os.cpu_count(), loadavg_start=load0,
                loadavg_end=os.getloadavg(), duration_s=a.duration, stand=str(STAND.relative_to(ROOT)),
                note="host lateness = wake-up time minus absolute deadline; miss = lateness > period")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"meta": meta, "runs": rows}, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
