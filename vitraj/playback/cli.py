"""Command line: ``vitraj play RESULT --stand STAND (--port DEV | --simulate) ...``.

:func:`play_main` implements the subcommand (also ``python -m vitraj.playback``)::

    vitraj play RESULT --stand STAND (--port DEV | --simulate)
                [--closed-loop] [--dry-run] [--out DIR] [--quiet]
                [--rate HZ] [--no-rerun] [--no-plot] [--rt-priority N] [--max-misses K]

``--simulate`` plays on the simulated stand (a separate process on a pty,
same serial path as a real port).  ``--dry-run`` runs the preflight and
rehearses the whole playback on the simulated stand; the port named by
``--port`` is never opened.  Outputs in ``--out`` (default
``out/playback/<timestamp>``): ``recording.jsonl`` (flushed per line),
``recording.npz``, ``playback.rrd`` (rerun, ``playback_time`` timeline),
``playback.png`` (run against the optimized trajectory), ``summary.json`` and,
for simulated runs, ``simstand.jsonl`` (the simulator's log).

Exit codes: 0 completed, 2 usage or unreadable input, 3 refused by preflight,
4 aborted by a fault, 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

__all__ = ["build_parser", "play_main"]


def build_parser(prog: str = "vitraj play") -> argparse.ArgumentParser:
    """The argument parser of the ``play`` subcommand."""
    ap = argparse.ArgumentParser(prog=prog, description="Play an optimized trajectory "
                                 "(result.npz) on a marionette stand.")
    ap.add_argument("result", help="result.npz written by the optimizer")
    ap.add_argument("--stand", required=True, help="stand file (TOML, see models/stand_*.toml)")
    tgt = ap.add_mutually_exclusive_group(required=True)
    tgt.add_argument("--port", help="serial device of the stand, e.g. /dev/ttyUSB0")
    tgt.add_argument("--simulate", action="store_true", help="play on the simulated stand")
    ap.add_argument("--closed-loop", action="store_true",
                    help="apply the result's gains u = U + K (X - xhat)")
    ap.add_argument("--dry-run", action="store_true",
                    help="preflight and rehearse on the simulated stand; never open --port")
    ap.add_argument("--out", help="output directory (default out/playback/<timestamp>)")
    ap.add_argument("--quiet", action="store_true", help="print only errors")
    ap.add_argument("--rate", type=float, help="command rate, Hz (default: the stand's)")
    ap.add_argument("--no-rerun", action="store_true", help="do not write playback.rrd")
    ap.add_argument("--no-plot", action="store_true", help="do not write playback.png")
    ap.add_argument("--rt-priority", type=int, metavar="N",
                    help="run the real-time loop under SCHED_FIFO priority N, if permitted")
    ap.add_argument("--max-misses", type=int, metavar="K",
                    help="abort after K consecutive deadline misses (default: the stand's "
                         "max_consecutive_misses)")
    return ap


def play_main(argv: list[str] | None = None) -> int:
    """Run the ``play`` subcommand; return the exit code.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after ``play`` (default ``sys.argv[1:]``).
    """
    from .player import play
    from .result import ResultFileError, load_result
    from .simstand import SimulatedStand
    from .stand import StandFileError, load_stand

    a = build_parser().parse_args(argv)
    say = (lambda *_: None) if a.quiet else (lambda *m: print(*m, flush=True))
    try:
        stand = load_stand(a.stand)
        result = load_result(a.result)
    except (StandFileError, ResultFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.max_misses is not None:
        if a.max_misses < 1:
            print("error: --max-misses must be >= 1", file=sys.stderr)
            return 2
        stand = dataclasses.replace(stand, max_consecutive_misses=a.max_misses)
    out = Path(a.out) if a.out else Path("out/playback") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    sim = None
    if a.simulate or a.dry_run:
        if a.dry_run and a.port:
            say(f"dry run: {a.port} is not opened; rehearsing on the simulated stand")
        sim = SimulatedStand(a.stand, out / "simstand.jsonl", parent_pid=os.getpid())
        port = sim.start()
        say(f"simulated stand on {port}")
    else:
        port = a.port
    try:
        oc = play(result, stand, port, out, rate=a.rate, closed_loop=a.closed_loop, log=say,
                  rt_priority=a.rt_priority)
    finally:
        if sim is not None:
            sim.stop()
    if oc.status == "refused":
        print(f"refused: {oc.reason}", file=sys.stderr)
    summary = {"status": oc.status, "reason": oc.reason, "ticks_sent": oc.ticks_sent,
               "safe": oc.safe, "shutdown": oc.shutdown,
               "stats": oc.stats.as_dict() if oc.stats else None,
               "port": port, "simulated": sim is not None}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if oc.recording_npz is not None and oc.ticks_sent:
        if not a.no_plot:
            from .plot import plot_run
            say(f"plot: {plot_run(oc.recording_npz, result, out / 'playback.png')}")
        if not a.no_rerun:
            try:
                from .recording import RerunObserver, replay
                import numpy as np
                z = np.load(oc.recording_npz)
                shift = float(z["play_start"]) * float(z["h"]) - result.t[0]
                ref = (result.t + shift, result.kinematic(stand.drives))
                replay(oc.recording, [RerunObserver(out / "playback.rrd", reference=ref)])
                say(f"rerun: {out / 'playback.rrd'}")
            except Exception as e:  # noqa: BLE001 - logging must not change the outcome
                print(f"warning: rerun logging failed: {e}", file=sys.stderr)
    if oc.stats is not None:
        s = oc.stats
        say(f"timing at {s.rate:g} Hz: {s.ticks} ticks, lateness mean {s.mean * 1e3:.3f} ms, "
            f"p50 {s.p50 * 1e3:.3f} ms, p99 {s.p99 * 1e3:.3f} ms, max {s.max * 1e3:.3f} ms, "
            f"{s.misses} deadline misses")
    if oc.status not in ("completed", "refused"):
        print(f"{oc.status}: {oc.reason}; stand {'safe (acknowledged)' if oc.safe else 'NOT confirmed safe'}: "
              f"{'; '.join(oc.shutdown)}", file=sys.stderr)
    say(f"outputs in {out}")
    return oc.exit_code


if __name__ == "__main__":
    sys.exit(play_main())
