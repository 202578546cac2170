"""Serial line protocol between the host and the stand firmware.

Framing
-------
Every message is one ASCII line::

    $<body>*<CRC>\\n          body = <seq>,<type>[,<field>]...

* ``$`` starts a frame, ``\\n`` ends it; bytes outside ``$ ... \\n`` are
  garbage and are skipped (the receiver resynchronizes on the next ``$``).
  A ``$`` inside a frame abandons the partial frame.  Frames longer than
  :data:`MAX_FRAME` bytes are dropped.
* ``<CRC>`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
  no final xor) of the body bytes, as 4 upper-case hex digits.  A frame with
  a wrong CRC or an unparsable body is *bad* and is not acted upon.
* ``<seq>`` is a per-direction message counter 0..65535 (wrapping); the
  stand acknowledges by echoing it.
* Integers are decimal; positions are signed motor **counts** in wire (axis)
  order; sensor values are decimal floats in SI units (rad for angles).

Host -> stand
-------------
==========================  ====================================================
``S,<tick>,<c1>,...,<cn>``   set-point for tick ``tick`` (all n axes), reply F
``E``                        enable (only from DISABLED), reply A or N
``D``                        disable (from any state; clears STOPPED), reply A
``X``                        stop: hold present position (latch STOPPED if enabled), reply A
``H``                        heartbeat: feeds the watchdog, reply F
``Q``                        status request, reply F
==========================  ====================================================

Stand -> host
-------------
===========================================================  ==========================
``F,<seq>,<tick>,<state>,<flags>,<n>,<p1>..<pn>[,<s>...]``   feedback answering host
                                                             frame seq: last applied
                                                             tick (-1 if none), state,
                                                             flags, n measured
                                                             positions (counts), then
                                                             sensors
``A,<seq>,<state>,<flags>``                                  acknowledge host frame seq
``N,<seq>,<reason>``                                         refuse host frame seq
===========================================================  ==========================

States: ``D`` disabled (motors unpowered, set-points ignored), ``E`` enabled
(tracking set-points), ``S`` stopped (motors hold position; latched until
``D``).  Flags (bitmask): :data:`FLAG_WATCHDOG` watchdog tripped,
:data:`FLAG_POS_LIMIT` a set-point was clamped to a position limit,
:data:`FLAG_VEL_LIMIT` motion was slowed to a velocity limit,
:data:`FLAG_BAD_FRAME` a bad frame was received since the last feedback.

The stand's watchdog stops the motors (state ``S`` with
:data:`FLAG_WATCHDOG`) when no valid frame arrives for the stand's
``watchdog_timeout`` while enabled; the host therefore sends a set-point
every tick and a heartbeat whenever it waits.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

__all__ = ["MAX_FRAME", "FLAG_WATCHDOG", "FLAG_POS_LIMIT", "FLAG_VEL_LIMIT",
           "FLAG_BAD_FRAME", "STATE_DISABLED", "STATE_ENABLED", "STATE_STOPPED",
           "crc16", "encode", "Frame", "BadFrame", "FrameParser", "Feedback",
           "parse_feedback", "encode_setpoint", "encode_feedback", "ProtocolError"]

MAX_FRAME = 512
FLAG_WATCHDOG = 1
FLAG_POS_LIMIT = 2
FLAG_VEL_LIMIT = 4
FLAG_BAD_FRAME = 8
STATE_DISABLED, STATE_ENABLED, STATE_STOPPED = "D", "E", "S"
_STATES = (STATE_DISABLED, STATE_ENABLED, STATE_STOPPED)


class ProtocolError(ValueError):
    """A well-framed message whose content is invalid."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode(seq: int, kind: str, *fields) -> bytes:
    """Encode one frame.

    Parameters
    ----------
    seq : int
        Message counter (taken modulo 65536).
    kind : str
        One-letter message type.
    *fields
        Fields, converted with ``str``.

    Returns
    -------
    bytes
        ``$<seq>,<kind>,<fields>*<CRC>\\n``
    """
    body = ",".join([str(seq & 0xFFFF), kind, *map(str, fields)]).encode("ascii")
    return b"$" + body + b"*" + b"%04X" % crc16(body) + b"\n"


def encode_setpoint(seq: int, tick: int, counts) -> bytes:
    """Encode an ``S`` frame for ``tick`` with integer ``counts`` (wire order)."""
    return encode(seq, "S", tick, *(int(c) for c in counts))


def encode_feedback(seq: int, ack: int, tick: int, state: str, flags: int, counts,
                    sensors=()) -> bytes:
    """Encode an ``F`` frame (stand side) answering host frame ``ack``."""
    c = [int(x) for x in counts]
    return encode(seq, "F", ack, tick, state, flags, len(c), *c,
                  *(f"{float(s):.7g}" for s in sensors))


@dataclass(frozen=True)
class Frame:
    """A frame with a valid checksum: ``seq``, one-letter ``kind``, ``fields``."""

    seq: int
    kind: str
    fields: tuple[str, ...]


@dataclass(frozen=True)
class BadFrame:
    """Bytes that could not be decoded; ``reason`` says why."""

    reason: str
    raw: bytes


class FrameParser:
    """Incremental decoder of a byte stream into :class:`Frame`/:class:`BadFrame`.

    Attributes
    ----------
    garbage_bytes : int
        Bytes skipped outside frames so far.
    bad_frames : int
        Bad frames so far.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage_bytes = 0
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Frame | BadFrame]:
        """Add received bytes; return the frames completed by them, in order."""
        buf = self._buf
        buf += data
        out: list[Frame | BadFrame] = []
        while True:
            start = buf.find(b"$")
            if start < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.garbage_bytes += start
                del buf[:start]
            end = buf.find(b"\n")
            nxt = buf.find(b"$", 1)
            if nxt >= 0 and (end < 0 or nxt < end):
                out.append(self._bad("unterminated frame", bytes(buf[:nxt])))
                del buf[:nxt]
                continue
            if end < 0:
                if len(buf) > MAX_FRAME:
                    out.append(self._bad("frame too long", bytes(buf)))
                    buf.clear()
                break
            raw = bytes(buf[:end + 1])
            del buf[:end + 1]
            out.append(self._decode(raw))
        return out

    def _bad(self, reason: str, raw: bytes) -> BadFrame:
        self.bad_frames += 1
        return BadFrame(reason, raw)

    def _decode(self, raw: bytes) -> Frame | BadFrame:
        line = raw[1:-1].rstrip(b"\r")
        if len(raw) > MAX_FRAME:
            return self._bad("frame too long", raw)
        star = line.rfind(b"*")
        if star < 0 or len(line) - star != 5:
            return self._bad("no checksum", raw)
        body, crc = line[:star], line[star + 1:]
        try:
            want = int(crc, 16)
        except ValueError:
            return self._bad("checksum not hex", raw)
        if crc16(body) != want:
            return self._bad("checksum mismatch", raw)
        try:
            parts = body.decode("ascii").split(",")
            seq = int(parts[0])
            kind = parts[1]
        except (UnicodeDecodeError, ValueError, IndexError):
            return self._bad("malformed body", raw)
        if len(kind) != 1 or not 0 <= seq <= 0xFFFF:
            return self._bad("malformed header", raw)
        return Frame(seq, kind, tuple(parts[2:]))


@dataclass(frozen=True)
class Feedback:
    """Decoded ``F`` frame.

    Attributes
    ----------
    seq : int
    ack : int
        Sequence number of the host frame this feedback answers.
    tick : int
        Last set-point tick applied by the stand (-1 if none).
    state : str
        ``"D"``, ``"E"`` or ``"S"``.
    flags : int
        Bitmask of ``FLAG_*``.
    counts : tuple of int
        Measured motor positions, counts, wire order.
    sensors : tuple of float
        Extra measured values (e.g. simulated pendulum angles, rad).
    """

    seq: int
    ack: int
    tick: int
    state: str
    flags: int
    counts: tuple[int, ...]
    sensors: tuple[float, ...]


def parse_feedback(frame: Frame) -> Feedback:
    """Decode an ``F`` frame.

    Raises
    ------
    ProtocolError
        If the fields do not form a valid feedback message.
    """
    if frame.kind != "F":
        raise ProtocolError(f"not a feedback frame: {frame.kind!r}")
    f = frame.fields
    try:
        ack, tick, state, flags, n = int(f[0]), int(f[1]), f[2], int(f[3]), int(f[4])
        counts = tuple(int(x) for x in f[5:5 + n])
        sensors = tuple(float(x) for x in f[5 + n:])
    except (ValueError, IndexError) as e:
        raise ProtocolError(f"bad feedback fields {f!r}: {e}") from None
    if state not in _STATES or len(counts) != n:
        raise ProtocolError(f"bad feedback fields {f!r}")
    return Feedback(frame.seq, ack, tick, state, flags, counts, sensors)
