"""Hardware playback of optimized discrete input sequences on a marionette stand.

Modules, one concept each:

* :mod:`~vitraj.playback.stand` - stand file schema, validation, metres <-> counts
  (the package's unit and sign conventions are stated there);
* :mod:`~vitraj.playback.result` - defensive loader of ``result.npz``;
* :mod:`~vitraj.playback.preflight` - limit check, resampling, ramps;
* :mod:`~vitraj.playback.protocol` - serial line protocol (framing, CRC);
* :mod:`~vitraj.playback.transport` - host side of the protocol over pyserial;
* :mod:`~vitraj.playback.simstand` - simulated stand firmware on a pty;
* :mod:`~vitraj.playback.realtime` - fixed-rate loop, jitter statistics;
* :mod:`~vitraj.playback.closedloop` - optional gains ``u = U + K (X - xhat)``;
* :mod:`~vitraj.playback.recording` - flushed recording, npz, rerun observer;
* :mod:`~vitraj.playback.player` - the playback session and safe shutdown;
* :mod:`~vitraj.playback.plot` - run against the optimized trajectory;
* :mod:`~vitraj.playback.cli` - ``vitraj play`` (:func:`play_main`).
"""

from .player import PlaybackOutcome, play
from .preflight import PreflightError, build_plan, prepare_sequence
from .result import PlaybackResult, ResultFileError, load_result
from .stand import Stand, StandFileError, load_stand

__all__ = ["play", "PlaybackOutcome", "load_stand", "Stand", "StandFileError",
           "load_result", "PlaybackResult", "ResultFileError", "prepare_sequence",
           "build_plan", "PreflightError"]
