"""Console observers for the optimizers: a verbose iteration table and a progress line.

Observers are callables ``observer(record, problem, eta)`` (see
:mod:`vitraj.optimize.pronto`); the optimizers know nothing else about output.
"""

from __future__ import annotations

import sys
import time


class TablePrinter:
    """Print one table row per iteration: cost, Dg.zeta, method, step, backtracks, time,
    and any fallbacks taken.

    Parameters
    ----------
    stream : file-like, default ``sys.stdout``
    """

    header = f"{'iter':>4s}  {'method':12s} {'cost':>14s} {'Dg.zeta':>11s} {'step':>8s} {'bt':>3s} {'ms':>8s}"

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self._printed_header = False

    def __call__(self, record, problem=None, eta=None):
        if not self._printed_header:
            print(self.header, file=self.stream)
            self._printed_header = True
        line = (f"{record.iteration:4d}  {record.method:12s} {record.cost:14.8g} {record.dgz:11.3e} "
                f"{record.step:8.3g} {record.backtracks:3d} {1e3 * record.time:8.2f}")
        if record.fallbacks:
            line += "  (fallback: " + "; ".join(record.fallbacks) + ")"
        print(line, file=self.stream, flush=True)


class ProgressLine:
    """A one-line progress display rewritten in place: iteration out of the limit,
    cost, Dg.zeta and an estimate of the time left (at the iteration limit).

    Parameters
    ----------
    max_iter : int
    stream : file-like, default ``sys.stderr``
    """

    def __init__(self, max_iter, stream=None):
        self.max_iter = max(1, int(max_iter))
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def __call__(self, record, problem=None, eta=None):
        done = record.iteration + 1
        elapsed = time.perf_counter() - self.t0
        left = elapsed / done * (self.max_iter - done)
        self.stream.write(f"\r  iteration {done}/{self.max_iter}  cost {record.cost:.6g}  "
                          f"Dg.z {record.dgz:.2e}  {record.method}  ~{left:.1f} s left at most   ")
        self.stream.flush()

    def close(self):
        self.stream.write("\n")
        self.stream.flush()
