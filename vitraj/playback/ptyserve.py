"""Serve a simulated stand on a pseudo-terminal: the process loop both simulators share.

:func:`serve` opens a pty, publishes its slave (printing ``PORT <path>`` on
stdout, the path optionally a stable symbolic link), and then runs the
device's firmware until SIGTERM: bytes from the host go to
``device.respond(data, now)``, whose reply bytes go back; the physics advances
at ``physics_rate``; a motion sample is logged every 20 ms.  SIGINT is
ignored (a Ctrl-C meant for the host must not stop the stand before the
host's stop arrives).  The process also ends ``linger`` seconds after its
parent died, or after ``max_lifetime`` seconds.  When ``device.vanished()``
turns true the pty is closed (the port disappears); with a link and
``replug_after`` a new pty appears under the same link that many seconds
later.  At the end the device's summary is logged as ``exit`` and printed on
stdout as ``EXIT <json>``.

The device provides ``respond(data, now) -> bytes``, ``step(dt, now)``,
``sample() -> dict``, ``vanished() -> bool``, ``emit(ev, **kw)`` and
``summary() -> dict``.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import sys
import termios
import time
import tty
from pathlib import Path

__all__ = ["open_pty", "publish", "serve", "print_exit"]


def open_pty() -> tuple[int, int, str]:
    """A raw pty: (master fd, non-blocking; slave fd; slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def publish(link: Path, target: str) -> None:
    """Point ``link`` at ``target`` atomically (the link never dangles)."""
    tmp = link.with_name(f".{link.name}.{os.getpid()}")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


def print_exit(summary: dict) -> None:
    """Print the exit summary on stdout (the launcher reads it if the log failed)."""
    try:
        sys.stdout.write("EXIT " + json.dumps(summary) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def serve(device, physics_rate: float, *, parent_pid: int | None = None, linger: float = 1.0,
          max_lifetime: float = 600.0, link: Path | None = None,
          replug_after: float | None = None, rt_priority: int | None = None) -> dict:
    """Run ``device`` on a pty until SIGTERM (see the module docstring); return its summary."""
    if rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (OSError, AttributeError):
            pass
    master, slave, name = open_pty()
    if link is not None:
        publish(link, name)
    stop = {"flag": False}

    def _term(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    port = str(link) if link is not None else name
    device.emit("start", port=port, pty=name, pid=os.getpid())
    sys.stdout.write(f"PORT {port}\n")
    sys.stdout.flush()
    dt = 1.0 / physics_rate
    t_start = time.monotonic()
    next_phys = next_m = t_start
    orphan_since = vanished_at = None
    while not stop["flag"]:
        now = time.monotonic()
        try:
            ready, _, _ = select.select([master] if master >= 0 else [], [], [],
                                        max(0.0, next_phys - now))
        except InterruptedError:
            continue
        now = time.monotonic()
        # the physics first, so that a reply reports the state at the time it is read
        # (after a scheduling stall of this process, not the state from before it)
        if now >= next_phys:
            n = min(int((now - next_phys) / dt) + 1, 50)
            for _ in range(n):
                device.step(dt, now)
            next_phys += n * dt
            if next_phys < now:
                next_phys = now + dt
        if ready:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                data = b""
            except OSError as e:
                if e.errno != errno.EIO:
                    raise
                data = b""  # no slave open at the moment
                time.sleep(0.001)
            if data:
                replies = device.respond(data, now)
                if replies and master >= 0:
                    try:
                        os.write(master, replies)
                    except OSError:
                        device.emit("tx_dropped", n=len(replies))
                if device.vanished() and vanished_at is None:
                    os.close(master)
                    os.close(slave)
                    master = -1
                    if link is not None:
                        link.unlink(missing_ok=True)
                    vanished_at = now
                    device.emit("vanished")
        if (vanished_at is not None and master < 0 and link is not None
                and replug_after is not None and now - vanished_at >= replug_after):
            master, slave, name = open_pty()
            publish(link, name)
            device.emit("replugged", pty=name)
        if now >= next_m:
            device.emit("m", **device.sample())
            next_m += 0.02
        if parent_pid is not None and orphan_since is None and os.getppid() != parent_pid:
            orphan_since = now
            device.emit("orphaned")
        if orphan_since is not None and now - orphan_since > linger:
            break
        if now - t_start > max_lifetime:
            break
    summary = device.summary()
    device.emit("exit", **summary)
    print_exit(summary)
    if link is not None:
        link.unlink(missing_ok=True)
    return summary
