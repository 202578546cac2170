"""The playback session: preflight, handshake, real-time loop, safe shutdown.

:func:`play` runs one playback of a result on a stand through a
:class:`~vitraj.playback.driver.StandDriver` (the stand file's ``transport``:
vitraj's line protocol or Dynamixel servos):

1. :func:`~vitraj.playback.preflight.prepare_sequence` (limits, resampling) and
   the command rate against the stand's watchdog - before the port is opened,
   so a refused sequence sends no byte.
2. Open the port, query the present position (disable first if the stand is
   not disabled), build the plan with ramps, enable.
3. Real-time loop at the command rate (:class:`~vitraj.playback.realtime.RateLoop`):
   each tick sends a set-point, records it, then collects and records the
   feedback that has arrived, and checks the link:

   * a feedback state other than enabled (stand stopped itself) -> fault;
   * a tick outside the range sent so far, or older than ``feedback_timeout``
     -> fault;
   * a different number of positions or sensor values than at the handshake
     -> fault;
   * ``|measured - expected(tick)|`` above an axis's ``tracking_tolerance``,
     with the expected position from the drives' modelled lag
     (:mod:`vitraj.playback.tracking`, docs/playback.md) -> fault;
   * no valid reply for ``feedback_timeout`` -> fault (stand not answering);
   * ``max_bad_frames`` consecutive corrupt replies -> fault;
   * ``max_consecutive_misses`` deadline misses -> fault;
   * a recording that cannot be written (disk full) -> fault;
   * a port error -> fault; Ctrl-C (SIGINT) or SIGTERM -> interrupted (held back
     while a set-point is sent and recorded, so the recording holds every set-point
     the stand received).

4. Shutdown, always (``finally``), with SIGINT ignored, and *before anything
   else is written*: after a fault or an interrupt stop then disable; after
   a completed run (which ends with the ramp-out) disable.  Disable is sent
   even when stop failed.  Only then are the fault, the shutdown's
   acknowledgements and the end line recorded, each write allowed to fail;
   a dead port leaves the stand to its own watchdog.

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

from .closedloop import ClosedLoop, Estimator
from .driver import DriverFault, StandDriver, open_driver
from .preflight import Plan, PreflightError, build_plan, prepare_sequence
from .protocol import STATE_DISABLED, STATE_ENABLED
from .realtime import DeadlineMissError, RateLoop, TimingStats
from .recording import Recorder, RecordingError, recording_to_npz
from .result import PlaybackResult
from .stand import RateError, Stand, check_rate
from .tracking import LagModel
from .transport import TransportError

__all__ = ["PlaybackFault", "PlaybackOutcome", "play", "EXIT_CODES"]

EXIT_CODES = {"completed": 0, "refused": 3, "aborted": 4, "interrupted": 130}
#: The shutdown's account when the port could not be opened.
NEVER_OPENED = "port never opened, nothing was sent"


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
        The stand acknowledged the final stop/disable, or the port was never
        opened (``port_opened`` false: nothing was sent).
    port_opened : bool
        The driver opened the port (before that, not a byte is sent).
    shutdown : list of str
        What the shutdown did.
    recording_errors : list of str
        Writes of the recording that failed (empty when it is complete).
    tracking_margin : float or None
        Largest ``|measured - expected| / tracking_tolerance`` over the run.
    """

    status: str
    reason: str = ""
    stats: TimingStats | None = None
    ticks_sent: int = 0
    recording: Path | None = None
    recording_npz: Path | None = None
    plan: Plan | None = None
    safe: bool = False
    port_opened: bool = False
    shutdown: list = field(default_factory=list)
    recording_errors: list = field(default_factory=list)
    tracking_margin: float | None = None

    @property
    def exit_code(self) -> int:
        """Process exit code for the CLI."""
        return EXIT_CODES[self.status]


#: signals held back while one set-point is sent and recorded (delivered right after)
_DEFERRED = {signal.SIGINT, signal.SIGTERM}

class _Interrupted(BaseException):
    pass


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
        Names of the stand's extra feedback values (default: the driver's,
        e.g. the Dynamixel servos' velocity and current, else the simulator's
        pendulum names from the stand file).
    rt_priority : int, optional
        Run the loop under ``SCHED_FIFO`` with this priority (1-99) if the
        OS permits (recorded as an event either way); the garbage collector
        is always paused during the loop.

    Returns
    -------
    PlaybackOutcome
        Stand, link, recording and real-time faults end as ``aborted``; a
        sequence, plan or rate refused by the preflight ends as ``refused``
        with the report as ``reason``; Ctrl-C or SIGTERM ends as
        ``interrupted``.  In every case the stand has been sent stop/disable
        if it had been enabled.
    """
    say = log or (lambda *_: None)
    out = Path(out_dir)
    rate = stand.command_rate if rate is None else float(rate)
    old_sched = None
    gc_was_enabled = gc.isenabled()
    # -- 1. preflight: nothing is opened or sent before this passes --------
    try:
        check_rate(stand, rate)
        seq = prepare_sequence(result, stand, rate)
        if closed_loop and not result.has_gains:
            raise PreflightError(f"{result.path or 'result'}: K: --closed-loop needs X, U, K, "
                                 "state_names and input_names in the result")
    except (PreflightError, RateError) as e:
        say(str(e))
        return PlaybackOutcome("refused", str(e))
    say(f"preflight ok: {len(seq.x)} set-points at {rate:g} Hz")

    try:
        out.mkdir(parents=True, exist_ok=True)
        rec = Recorder(out / "recording.jsonl")
    except (OSError, RecordingError) as e:
        return PlaybackOutcome("aborted", f"recording: {e}")
    outcome = PlaybackOutcome("aborted", recording=rec.path)
    driver: StandDriver | None = None
    loop: RateLoop | None = None
    enabled = False
    main_thread = threading.current_thread() is threading.main_thread()
    defer = main_thread and hasattr(signal, "pthread_sigmask")
    old_term = None

    def _on_term(signum, frame):  # noqa: ARG001
        raise _Interrupted(signal.Signals(signum).name)

    if main_thread:
        old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        # -- 2. handshake and plan -----------------------------------------
        driver = open_driver(stand, port)
        outcome.port_opened = True
        rec.event("open", port=port, transport=stand.transport)
        fb0 = driver.status()
        if len(fb0.counts) != stand.n_axes:
            raise PlaybackFault(f"stand reports {len(fb0.counts)} axes, stand file has "
                                f"{stand.n_axes}")
        sensor_names = _sensor_names(sensor_names, driver, stand, len(fb0.sensors))
        if fb0.state != STATE_DISABLED:
            if not driver.disable():
                raise PlaybackFault("stand did not acknowledge disable before start")
            fb0 = driver.status()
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
        enabled = True  # from here on the shutdown stops and disables, whatever enable did
        driver.enable()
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
        driver.last_rx = max(driver.last_rx, t0)
        rec.header(axis_names=stand.axis_names, drives=stand.drives, sensor_names=sensor_names,
                   h=plan.h, rate=rate, n_ticks=plan.n_ticks, play_start=plan.play_start,
                   t_result0=float(result.t[0]), t_mono0=t0, port=port,
                   result=str(result.path), stand=str(stand.path), closed_loop=closed_loop,
                   transport=stand.transport, drive_time_constant=stand.drive_time_constant)
        lag = LagModel(present, stand.drive_time_constant, plan.n_ticks)
        tol = stand.tracking_tolerance
        worst = 0.0
        n_sensors = len(sensor_names)
        fb_tick, fb_x, fb_s = -1, present, np.zeros(n_sensors)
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
            # a set-point the stand received is in the recording: Ctrl-C and SIGTERM
            # wait (blocked, then delivered) until it is both sent and recorded
            if defer:
                signal.pthread_sigmask(signal.SIG_BLOCK, _DEFERRED)
            try:
                driver.send_setpoint(j, counts)
                lag.sent(j, now, x)
                outcome.ticks_sent = j + 1
                rec.cmd(j, now, late, plan.phase[j], x, counts, **extra)
            finally:
                if defer:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, _DEFERRED)
            for fb in driver.poll():
                if len(fb.counts) != stand.n_axes:
                    rec.event("bad_feedback", t_mono=fb.t, tick=fb.tick, counts=list(fb.counts),
                              sensors=list(fb.sensors))
                    raise PlaybackFault(f"stand reported {len(fb.counts)} positions at tick "
                                        f"{fb.tick}, expected {stand.n_axes} (one per axis)")
                x_fb = stand.to_metres(fb.counts)
                ok_tick = 0 <= fb.tick <= j
                rec.feedback(fb.t, fb.tick, fb.state, fb.flags, x_fb, fb.sensors,
                             lag.expected(fb.tick) if ok_tick else None)
                if fb.state != STATE_ENABLED:
                    raise PlaybackFault(f"stand left the enabled state: state {fb.state} "
                                        f"({fb.detail or 'stopped'}, flags {fb.flags}) at tick {fb.tick}")
                if len(fb.sensors) != n_sensors:
                    raise PlaybackFault(f"stand reported {len(fb.sensors)} sensor values at tick "
                                        f"{fb.tick}, expected {n_sensors} ({', '.join(sensor_names) or 'none'}) "
                                        "as at the handshake")
                if not ok_tick:
                    raise PlaybackFault(f"stand reported tick {fb.tick}, outside the range sent so "
                                        f"far (0..{j})")
                if (j - fb.tick) * plan.h > stand.feedback_timeout:
                    raise PlaybackFault(f"stand is {j - fb.tick} ticks behind: it reported tick "
                                        f"{fb.tick} at tick {j} (feedback_timeout "
                                        f"{stand.feedback_timeout:g} s)")
                fb_tick, fb_x, fb_s = fb.tick, x_fb, np.asarray(fb.sensors, dtype=float)
                expect = lag.expected(fb.tick)
                err = np.abs(x_fb - expect)
                worst = max(worst, float(np.max(err / tol)))
                outcome.tracking_margin = worst
                bad = np.flatnonzero(err > tol)
                if bad.size:
                    i = int(bad[0])
                    raise PlaybackFault(
                        f"tracking error on axis {stand.axes[i].name}: measured {x_fb[i]:.5f} m, "
                        f"expected {expect[i]:.5f} m (set-point lagged by the drive's "
                        f"{stand.drive_time_constant:g} s time constant), "
                        f"|error| {err[i]:.5f} m > {tol[i]:g} m at tick {fb.tick}")
            if driver.consecutive_bad >= stand.max_bad_frames:
                raise PlaybackFault(f"{driver.consecutive_bad} consecutive bad frames from the stand "
                                    f"(last: {driver.last_bad or '?'})")
            silent = time.monotonic() - driver.last_rx
            if silent > stand.feedback_timeout:
                note = driver.health()
                raise PlaybackFault(f"stand not answering: no valid frame for {silent:.3f} s "
                                    f"(feedback_timeout {stand.feedback_timeout:g} s) at tick {j}"
                                    + (f"; {note}" if note else ""))
        outcome.status = "completed"
    except PlaybackFault as e:
        outcome.status, outcome.reason = "aborted", str(e)
    except DriverFault as e:
        outcome.status, outcome.reason = "aborted", str(e)
    except DeadlineMissError as e:
        outcome.status, outcome.reason = "aborted", f"real-time: {e}"
    except TransportError as e:
        outcome.status, outcome.reason = "aborted", f"port: {e}"
    except RecordingError as e:
        outcome.status, outcome.reason = "aborted", f"recording: {e}"
    except KeyboardInterrupt:
        outcome.status, outcome.reason = "interrupted", "by SIGINT (Ctrl-C)"
    except _Interrupted as e:
        outcome.status, outcome.reason = "interrupted", f"by {e}"
    except Exception as e:  # noqa: BLE001 - any other fault must still stop the stand
        outcome.status, outcome.reason = "aborted", f"internal error: {type(e).__name__}: {e}"
    finally:
        old_int = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
        try:
            # leave SCHED_FIFO first: a driver that busy-waits for replies at real-time
            # priority can use up the kernel's real-time budget and stall the stand's
            # (or its simulator's) real-time processes
            if old_sched is not None:
                _restore_sched(old_sched)
            # -- 4. stop the stand first: nothing is written before this ------
            done = _shutdown(driver, outcome, stopped=outcome.status != "completed",
                             enabled=enabled)
            if gc_was_enabled:
                gc.enable()
            outcome.stats = loop.stats() if loop is not None else None
            if driver is not None:
                driver.close()
            # -- then write what can be written ---------------------------
            _finish_recording(rec, outcome, done)
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, old_int)
                signal.signal(signal.SIGTERM, old_term)
    say(f"{outcome.status}{': ' + outcome.reason if outcome.reason else ''}")
    return outcome


def _sensor_names(given, driver: StandDriver, stand: Stand, n_reported: int) -> list[str]:
    """Names of the stand's extra feedback values, checked against the handshake."""
    if given is not None:
        names, src = list(given), "the caller names"
    elif driver.sensor_names is not None:
        names, src = list(driver.sensor_names), "the driver names"
    else:
        names, src = [p.name for p in stand.simulator.pendulums], "the stand file names"
        if not names:  # a stand that reports values the stand file does not name
            return [f"sensor{i}" for i in range(n_reported)]
    if len(names) != n_reported:
        raise PlaybackFault(f"stand reports {n_reported} sensor values, {src} {len(names)} "
                            f"({', '.join(names) or 'none'})")
    return names


def _shutdown(driver: StandDriver | None, outcome: PlaybackOutcome, stopped: bool,
              enabled: bool) -> list[tuple]:
    """Stop (after a fault) and disable the stand, writing nothing.

    Sets ``outcome.shutdown`` and ``outcome.safe`` (the final disable was
    acknowledged: every drive is without power, even if the stop before it
    failed); returns the events to record, ``(t_mono, cmd, acked, error)`` each.
    """
    events: list[tuple] = []
    if driver is None:  # the drivers send nothing before they have opened the port
        outcome.shutdown.append(NEVER_OPENED)
        outcome.safe = not enabled
        return events
    ok = False
    for kind in (("X", "D") if stopped else ("D",)):
        t = time.monotonic()
        try:
            acked = driver.stop() if kind == "X" else driver.disable()
        except TransportError as e:
            outcome.shutdown.append(f"{kind}: port failed ({e})")
            events.append((t, kind, False, str(e)))
            ok = False
            continue  # still try to disable: a driver may reopen the port
        except Exception as e:  # noqa: BLE001 - a failing stop must not skip the disable
            outcome.shutdown.append(f"{kind}: failed ({type(e).__name__}: {e})")
            events.append((t, kind, False, f"{type(e).__name__}: {e}"))
            ok = False
            continue
        outcome.shutdown.append(f"{kind}: {'acknowledged' if acked else 'not acknowledged'}")
        events.append((t, kind, bool(acked), None))
        ok = bool(acked) if kind == "D" else ok
    outcome.safe = ok
    return events


def _finish_recording(rec: Recorder, outcome: PlaybackOutcome, shutdown_events) -> None:
    """Record the fault, the shutdown and the end line; convert to npz. Never raises."""
    def attempt(what, fn, *a, **kw):
        try:
            fn(*a, **kw)
        except Exception as e:  # noqa: BLE001 - the stand is already safe; keep going
            outcome.recording_errors.append(f"{what}: {e}")

    if rec.error is not None:
        outcome.recording_errors.append(str(rec.error))
    if outcome.status != "completed" or outcome.reason:
        attempt("fault event", rec.event, "fault", status=outcome.status, reason=outcome.reason,
                ticks_sent=outcome.ticks_sent)
    for t, cmd, acked, error in shutdown_events:
        info = {"cmd": cmd, "acked": acked}
        if error is not None:
            info["error"] = error
        attempt("shutdown event", rec.event, "shutdown", t_mono=t, **info)
    attempt("end line", rec.end, outcome.status, outcome.reason,
            outcome.stats.as_dict() if outcome.stats else None)
    rec.close()
    if rec.error is not None and str(rec.error) not in outcome.recording_errors:
        outcome.recording_errors.append(str(rec.error))
    try:
        outcome.recording_npz = recording_to_npz(rec.path)
    except Exception as e:  # noqa: BLE001
        outcome.recording_errors.append(f"recording.npz: {type(e).__name__}: {e}")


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
