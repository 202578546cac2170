"""Fixed-rate scheduling on absolute monotonic deadlines.

Tick ``j`` is due at ``t0 + j * period`` on ``time.monotonic()``; deadlines
never drift with the work done per tick.  The *lateness* (jitter) of a tick is
its wake-up time minus its deadline (>= 0 s).  A tick whose lateness exceeds
``miss_threshold`` (default one period: the next tick was already due) is a
*deadline miss*; ``max_consecutive`` misses in a row raise
:class:`DeadlineMissError`.  A late loop does not skip ticks: it runs the
overdue ones back to back until it is on schedule again.

Waiting sleeps until ``spin`` seconds before the deadline, then busy-waits,
trading CPU for wake-up precision: ``time.sleep`` can overshoot by a
millisecond or more on a loaded or virtualized machine.  The default spin,
``min(1 ms, period / 4)``, costs up to a quarter of one core.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["DeadlineMissError", "TimingStats", "RateLoop", "timing_stats"]


class DeadlineMissError(RuntimeError):
    """Too many consecutive deadline misses."""


@dataclass(frozen=True)
class TimingStats:
    """Jitter and deadline-miss statistics of a run (times in seconds).

    Attributes
    ----------
    rate : float
        Loop rate, Hz.
    ticks : int
        Ticks run.
    mean, p50, p99, max : float
        Statistics of the lateness, s.
    misses : int
        Deadline misses.
    max_consecutive_misses : int
        Longest run of consecutive misses.
    """

    rate: float
    ticks: int
    mean: float
    p50: float
    p99: float
    max: float
    misses: int
    max_consecutive_misses: int

    def as_dict(self) -> dict:
        """Plain-dict form (for JSON)."""
        return asdict(self)


def timing_stats(lateness, rate: float, miss_threshold: float | None = None) -> TimingStats:
    """Compute :class:`TimingStats` from per-tick lateness values (s)."""
    late = np.asarray(lateness, dtype=float)
    thr = 1.0 / rate if miss_threshold is None else miss_threshold
    miss = late > thr
    run = best = 0
    for m in miss:
        run = run + 1 if m else 0
        best = max(best, run)
    if late.size == 0:
        return TimingStats(rate, 0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    return TimingStats(rate, int(late.size), float(late.mean()), float(np.percentile(late, 50)),
                       float(np.percentile(late, 99)), float(late.max()), int(miss.sum()), best)


class RateLoop:
    """Fixed-rate loop on absolute monotonic deadlines.

    Parameters
    ----------
    rate : float
        Ticks per second, Hz.
    max_consecutive : int
        Consecutive misses that raise :class:`DeadlineMissError`.
    miss_threshold : float, optional
        Lateness (s) above which a tick is a miss (default one period).
    spin : float, optional
        Busy-wait window before each deadline, s (default ``min(1e-3, period / 4)``).

    Examples
    --------
    >>> loop = RateLoop(100.0)
    >>> t0 = loop.start()              # the clock's time of tick 0, s
    >>> late = [loop.wait(j) for j in range(3)]   # each tick's lateness, s
    >>> all(x >= 0 for x in late)
    True
    """

    def __init__(self, rate: float, max_consecutive: int = 5,
                 miss_threshold: float | None = None, spin: float | None = None):
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.max_consecutive = int(max_consecutive)
        self.miss_threshold = self.period if miss_threshold is None else float(miss_threshold)
        self.spin = min(1e-3, self.period / 4) if spin is None else float(spin)
        self.t0 = 0.0
        self.lateness: list[float] = []
        self.misses = 0
        self.consecutive = 0

    def start(self, t0: float | None = None) -> float:
        """Set the time of tick 0 (default: now); return it."""
        self.t0 = time.monotonic() if t0 is None else float(t0)
        return self.t0

    def deadline(self, j: int) -> float:
        """Absolute monotonic deadline of tick ``j``, s."""
        return self.t0 + j * self.period

    def wait(self, j: int) -> float:
        """Block until tick ``j`` is due; return its lateness, s.

        Raises
        ------
        DeadlineMissError
            When this tick makes ``max_consecutive`` consecutive misses.
        """
        d = self.t0 + j * self.period
        now = time.monotonic()
        rem = d - now - self.spin
        if rem > 0:
            time.sleep(rem)
        while (now := time.monotonic()) < d:
            pass
        late = now - d
        self.lateness.append(late)
        if late > self.miss_threshold:
            self.misses += 1
            self.consecutive += 1
            if self.consecutive >= self.max_consecutive:
                raise DeadlineMissError(f"{self.consecutive} consecutive deadline misses at "
                                        f"tick {j} (last late by {late * 1e3:.2f} ms, "
                                        f"threshold {self.miss_threshold * 1e3:.2f} ms)")
        else:
            self.consecutive = 0
        return late

    def stats(self) -> TimingStats:
        """Statistics of the ticks run so far."""
        return timing_stats(self.lateness, self.rate, self.miss_threshold)
