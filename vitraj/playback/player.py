"""The playback session: preflight, handshake, real-time loop, safe shutdown.

:func:`play` runs one playback of a result on a stand over a serial port:

1. :func:`~vitraj.playback.preflight.prepare_sequence` (limits, resampling) -
   before the port is opened, so a refused sequence sends no byte.
2. Open the port, ``Q`` for the present position (disable first if the stand
   is not disabled), build the plan with ramps, ``E`` (enable).
3. Real-time loop at the command rate (:class:`~vitraj.playback.realtime.RateLoop`):
   each tick sends a set-point, records it, then drains and records the
   feedback that has arrived, and checks the link:

   * a feedback state other than enabled (stand stopped itself) -> fault;
   * ``|measured - commanded(tick)|`` above an axis's ``tracking_tolerance`` -> fault;
   * no valid frame for ``feedback_timeout`` -> fault (stand not answering);
   * ``max_bad_frames`` consecutive corrupt frames -> fault;
   * ``max_consecutive_misses`` deadline misses -> fault;
   * a port error -> fault; Ctrl-C (SIGINT) or SIGTERM -> interrupted.

4. Shutdown, always (``finally``), with SIGINT ignored: after a fault or an
   interrupt ``X`` (stop) then ``D`` (disable); after a completed run (which
   ends with the ramp-out) ``D``.  Each is retried once and its
   acknowledgement recorded; if the port is dead the stand's own watchdog
   stops the motors.

Exit statuses: ``completed``, ``refused`` (preflight), ``aborted`` (fault),
``interrupted``.
"""

from __future__ import annotations

import gc
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import protocol as P
from .closedloop import ClosedLoop, Estimator
from .preflight import Plan, PreflightError, build_plan, prepare_sequence
from .realtime import DeadlineMissError, RateLoop, TimingStats
from .recording import Recorder, recording_to_npz
from .result import PlaybackResult
from .stand import Stand
from .transport import StandLink, TransportError

__all__ = ["PlaybackFault", "PlaybackOutcome", "play", "EXIT_CODES"]

EXIT_CODES = {"completed": 0, "refused": 3, "aborted": 4, "interrupted": 130}


class PlaybackFault(RuntimeError):
    """A condition that aborts the playback (the stand is then stopped)."""


@dataclass
class PlaybackOutcome:
    """Result of :func:`play`.

    Attributes
    ----------
    status : str
        ``completed``, ``refused``, ``aborted`` or ``interrupted``.
    reason : str
        Human-readable cause (empty when completed).
    stats : TimingStats or None
        Loop timing.
    ticks_sent : int
        Set-points sent.
    recording : pathlib.Path or None
        ``recording.jsonl``.
    recording_npz : pathlib.Path or None
    plan : Plan or None
    safe : bool
        The stand acknowledged the final stop/disable.
    shutdown : list of str
        What the shutdown did.
    """

    status: str
    reason: str = ""
    stats: TimingStats | None = None
    ticks_sent: int = 0
    recording: Path | None = None
    recording_npz: Path | None = None
    plan: Plan | None = None
    safe: bool = False
    shutdown: list = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """Process exit code for the CLI."""
        return EXIT_CODES[self.status]


class _Interrupted(BaseException):
    pass


def _fb(fr: P.Frame) -> P.Feedback:
    return P.parse_feedback(fr)


def _query(link: StandLink, tries: int = 3, timeout: float = 0.3) -> P.Feedback:
    err = None
    for _ in range(tries):
        try:
            return _fb(link.request("Q", timeout=timeout))
        except (TimeoutError, P.ProtocolError) as e:
            err = e
    raise PlaybackFault(f"stand does not answer status requests on {link.port} ({err})")


def _command(link: StandLink, kind: str, tries: int = 2, timeout: float = 0.25) -> P.Frame | None:
    for _ in range(tries):
        try:
            return link.request(kind, timeout=timeout)
        except TimeoutError:
            continue
    return None


def play(result: PlaybackResult, stand: Stand, port: str, out_dir, *,
         rate: float | None = None, closed_loop: bool = False,
         estimator: Estimator | None = None, log=None,
         sensor_names: list[str] | None = None,
         rt_priority: int | None = None) -> PlaybackOutcome:
    """Play ``result`` on the stand at ``port``, recording into ``out_dir``.

    Parameters
    ----------
    result : PlaybackResult
    stand : Stand
    port : str
        Serial device (a pty slave for the simulated stand).
    out_dir : str or pathlib.Path
        Receives ``recording.jsonl`` and ``recording.npz``.
    rate : float, optional
        Command rate, Hz (default: the stand's).
    closed_loop : bool
        Apply the result's gains (needs X, U, K) with ``estimator``.
    estimator : callable, optional
        See :mod:`vitraj.playback.closedloop`.
    log : callable, optional
        Progress messages (e.g. ``print``); silent if None.
    sensor_names : list of str, optional
        Names of the stand's extra feedback values (default: the simulator's
        pendulum names from the stand file).
    rt_priority : int, optional
        Run the loop under ``SCHED_FIFO`` with this priority (1-99) if the
        OS permits (recorded as an event either way); the garbage collector
        is always paused during the loop.

    Returns
    -------
    PlaybackOutcome
        Stand, link and real-time faults end as ``aborted``; a sequence or
        plan refused by the preflight ends as ``refused`` with the report as
        ``reason``; Ctrl-C or SIGTERM ends as ``interrupted``.  In every
        case the stand has been sent stop/disable if it had been enabled.
    """
    say = log or (lambda *_: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rate = stand.command_rate if rate is None else float(rate)
    if sensor_names is None:
        sensor_names = [p.name for p in stand.simulator.pendulums]
    old_sched = None
    gc_was_enabled = gc.isenabled()
    # -- 1. preflight: nothing is opened or sent before this passes --------
    try:
        seq = prepare_sequence(result, stand, rate)
        if closed_loop and not result.has_gains:
            raise PreflightError(f"{result.path or 'result'}: K: --closed-loop needs X, U, K, "
                                 "state_names and input_names in the result")
    except PreflightError as e:
        say(str(e))
        return PlaybackOutcome("refused", str(e))
    say(f"preflight ok: {len(seq.x)} set-points at {rate:g} Hz")

    rec = Recorder(out / "recording.jsonl")
    outcome = PlaybackOutcome("aborted", recording=rec.path)
    link: StandLink | None = None
    loop: RateLoop | None = None
    enabled = False
    main_thread = threading.current_thread() is threading.main_thread()
    old_term = None

    def _on_term(signum, frame):  # noqa: ARG001
        raise _Interrupted(f"signal {signum}")

    if main_thread:
        old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        # -- 2. handshake and plan -----------------------------------------
        link = StandLink(port, stand.baud)
        rec.event("open", port=port)
        fb0 = _query(link)
        if len(fb0.counts) != stand.n_axes:
            raise PlaybackFault(f"stand reports {len(fb0.counts)} axes, stand file has "
                                f"{stand.n_axes}")
        if fb0.state != P.STATE_DISABLED:
            if _command(link, "D") is None:
                raise PlaybackFault("stand did not acknowledge disable before start")
            fb0 = _query(link)
        present = stand.to_metres(fb0.counts)
        rec.event("present", x=[float(v) for v in present], state=fb0.state)
        try:
            plan = build_plan(seq, stand, present)
        except PreflightError as e:
            outcome.status, outcome.reason = "refused", str(e)
            say(str(e))
            return outcome
        outcome.plan = plan
        cl = ClosedLoop(result, stand, plan, estimator, sensor_names) if closed_loop else None
        # collect garbage now, not between enable and the first set-point: a full
        # collection of a large heap can outlast the stand's watchdog
        gc.collect()
        ack = _command(link, "E")
        if ack is None or ack.kind != "A":
            raise PlaybackFault(f"stand refused enable: {ack.fields if ack else 'no reply'}")
        enabled = True
        say(f"enabled; playing {plan.n_ticks} ticks ({plan.duration:.2f} s incl. ramps)")

        # -- 3. real-time loop ---------------------------------------------
        loop = RateLoop(rate, stand.max_consecutive_misses)
        if rt_priority is not None:
            old_sched = _set_fifo(rt_priority, rec)
        gc_was_enabled = gc.isenabled()
        gc.disable()
        t0 = loop.start(time.monotonic() + 0.005)
        # silence is counted from the start of the loop: the stand has just answered
        # the enable command
        link.last_rx = max(link.last_rx, t0)
        rec.header(axis_names=stand.axis_names, drives=stand.drives, sensor_names=sensor_names,
                   h=plan.h, rate=rate, n_ticks=plan.n_ticks, play_start=plan.play_start,
                   t_result0=float(result.t[0]), t_mono0=t0, port=port,
                   result=str(result.path), stand=str(stand.path), closed_loop=closed_loop)
        sent = np.zeros_like(plan.x)
        tol = stand.tracking_tolerance
        fb_tick, fb_x, fb_s = -1, present, np.zeros(len(sensor_names))
        M = plan.n_ticks
        for j in range(M):
            late = loop.wait(j)
            now = time.monotonic()
            extra = {}
            if cl is None:
                x = plan.x[j]
            else:
                x, new = cl.setpoint(j, now - t0, fb_tick, fb_x, fb_s)
                if new is not None:
                    extra = {"k": new[0], "xhat": new[1], "du": new[2]}
            counts = stand.to_counts(x)
            link.send_setpoint(j, counts)
            sent[j] = x
            outcome.ticks_sent = j + 1
            rec.cmd(j, now, late, plan.phase[j], x, counts, **extra)
            for fr in link.poll():
                if fr.kind == "N":
                    raise PlaybackFault(f"stand refused a message: {','.join(fr.fields)}")
                if fr.kind != "F":
                    continue
                try:
                    fb = _fb(fr)
                except P.ProtocolError as e:
                    raise PlaybackFault(f"bad feedback: {e}") from None
                fb_tick, fb_x, fb_s = fb.tick, stand.to_metres(fb.counts), fb.sensors
                rec.feedback(link.last_rx, fb.tick, fb.state, fb.flags, fb_x, fb_s)
                if fb.state != P.STATE_ENABLED:
                    why = "watchdog" if fb.flags & P.FLAG_WATCHDOG else "stand stop"
                    raise PlaybackFault(f"stand left the enabled state: state {fb.state} "
                                        f"({why}, flags {fb.flags}) at tick {fb.tick}")
                if 0 <= fb.tick < M:
                    err = np.abs(fb_x - sent[fb.tick])
                    bad = np.flatnonzero(err > tol)
                    if bad.size:
                        i = int(bad[0])
                        raise PlaybackFault(
                            f"tracking error on axis {stand.axes[i].name}: "
                            f"|{fb_x[i]:.5f} - {sent[fb.tick][i]:.5f}| = {err[i]:.5f} m > "
                            f"{tol[i]:g} m at tick {fb.tick}")
            if link.consecutive_bad >= stand.max_bad_frames:
                raise PlaybackFault(f"{link.consecutive_bad} consecutive bad frames from the stand "
                                    f"(last: {link.last_bad.reason if link.last_bad else '?'})")
            silent = time.monotonic() - link.last_rx
            if silent > stand.feedback_timeout:
                raise PlaybackFault(f"stand not answering: no valid frame for {silent:.3f} s "
                                    f"(feedback_timeout {stand.feedback_timeout:g} s) at tick {j}")
        outcome.status = "completed"
    except PlaybackFault as e:
        outcome.status, outcome.reason = "aborted", str(e)
    except DeadlineMissError as e:
        outcome.status, outcome.reason = "aborted", f"real-time: {e}"
    except TransportError as e:
        outcome.status, outcome.reason = "aborted", f"port: {e}"
    except (KeyboardInterrupt, _Interrupted) as e:
        outcome.status, outcome.reason = "interrupted", f"interrupted ({e or 'SIGINT'})"
    except Exception as e:  # noqa: BLE001 - any other fault must still stop the stand
        outcome.status, outcome.reason = "aborted", f"internal error: {type(e).__name__}: {e}"
    finally:
        old_int = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
        if gc_was_enabled:
            gc.enable()
        if old_sched is not None:
            _restore_sched(old_sched)
        try:
            if outcome.status != "completed" or outcome.reason:
                rec.event("fault", status=outcome.status, reason=outcome.reason,
                          ticks_sent=outcome.ticks_sent)
            outcome.safe = _shutdown(link, rec, outcome, stopped=outcome.status != "completed",
                                     enabled=enabled)
            outcome.stats = loop.stats() if loop is not None else None
            rec.end(outcome.status, outcome.reason,
                    outcome.stats.as_dict() if outcome.stats else None)
            rec.close()
            if link is not None:
                link.close()
            outcome.recording_npz = recording_to_npz(rec.path)
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, old_int)
                signal.signal(signal.SIGTERM, old_term)
    say(f"{outcome.status}{': ' + outcome.reason if outcome.reason else ''}")
    return outcome


def _shutdown(link: StandLink | None, rec: Recorder, outcome: PlaybackOutcome,
              stopped: bool, enabled: bool) -> bool:
    """Stop (after a fault) and disable the stand; True if acknowledged."""
    if link is None:
        outcome.shutdown.append("port never opened")
        return not enabled
    ok = True
    for kind in (("X", "D") if stopped else ("D",)):
        try:
            rep = _command(link, kind)
        except TransportError as e:
            outcome.shutdown.append(f"{kind}: port failed ({e})")
            rec.event("shutdown", cmd=kind, acked=False, error=str(e))
            return False
        acked = rep is not None and rep.kind == "A"
        outcome.shutdown.append(f"{kind}: {'acknowledged' if acked else 'not acknowledged'}")
        rec.event("shutdown", cmd=kind, acked=acked)
        ok = ok and acked
    return ok


def _set_fifo(priority: int, rec: Recorder):
    """Switch the calling thread to SCHED_FIFO; return the old policy or None."""
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as e:
        rec.event("rt_priority", ok=False, error=str(e))
        return None
    rec.event("rt_priority", ok=True, priority=int(priority))
    return old


def _restore_sched(old) -> None:
    try:
        os.sched_setscheduler(0, old[0], old[1])
    except (OSError, AttributeError, ValueError):
        pass
