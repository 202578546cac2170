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
* :mod:`~vitraj.playback.synthetic` - smooth synthetic result files for tests;
* :mod:`~vitraj.playback.cli` - ``vitraj play`` (:func:`play_main`).

The names below are imported lazily, so that starting the simulated stand
(``python -m vitraj.playback.simstand``) does not pay for scipy and pyserial.
"""

import importlib

_EXPORTS = {
    "play": "player", "PlaybackOutcome": "player",
    "load_stand": "stand", "Stand": "stand", "StandFileError": "stand",
    "load_result": "result", "PlaybackResult": "result", "ResultFileError": "result",
    "prepare_sequence": "preflight", "build_plan": "preflight", "PreflightError": "preflight",
    "play_main": "cli",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
