"""Line protocol: framing, checksum, resynchronization."""

import pytest

from vitraj.playback import protocol as P


def test_crc_check_value():
    assert P.crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE reference


def test_encode_exact_bytes():
    body = b"7,S,42,100,-5"
    assert P.encode_setpoint(7, 42, [100, -5]) == b"$" + body + b"*%04X\n" % P.crc16(body)


def test_roundtrip_feedback_in_arbitrary_chunks():
    stream = (P.encode_feedback(1, 33, 10, "E", 4, [1, -2, 3], [0.25])
              + P.encode(2, "A", 9, "D", 0))
    parser = P.FrameParser()
    frames = []
    for i in range(len(stream)):  # one byte at a time
        frames += parser.feed(stream[i:i + 1])
    assert [f.kind for f in frames] == ["F", "A"]
    fb = P.parse_feedback(frames[0])
    assert (fb.ack, fb.tick, fb.state, fb.flags, fb.counts, fb.sensors) == (33, 10, "E", 4, (1, -2, 3),
                                                                            (0.25,))
    assert frames[1].fields == ("9", "D", "0")
    assert parser.bad_frames == 0 and parser.garbage_bytes == 0


def test_garbage_and_bad_checksum_are_rejected_and_resynced():
    good = P.encode(5, "H")
    flipped = bytearray(P.encode(6, "Q"))
    flipped[-2] = ord("0") if flipped[-2] != ord("0") else ord("1")
    stream = b"\x00\xffnoise" + bytes(flipped) + b"$12,S,1" + good + b"$" + b"x" * 600 + good
    parser = P.FrameParser()
    out = parser.feed(stream)
    kinds = [type(f).__name__ if isinstance(f, P.BadFrame) else f.kind for f in out]
    reasons = [f.reason for f in out if isinstance(f, P.BadFrame)]
    assert kinds == ["BadFrame", "BadFrame", "H", "BadFrame", "H"]
    assert reasons == ["checksum mismatch", "unterminated frame", "unterminated frame"]
    assert parser.garbage_bytes == 7
    assert parser.bad_frames == 3
    # a frame that never ends is dropped once it exceeds MAX_FRAME
    p2 = P.FrameParser()
    assert p2.feed(b"$" + b"x" * 100) == []
    out = p2.feed(b"x" * P.MAX_FRAME)
    assert [f.reason for f in out] == ["frame too long"]
    assert [f.kind for f in p2.feed(good)] == ["H"]


def test_parse_feedback_rejects_inconsistent_fields():
    fr = P.Frame(1, "F", ("0", "3", "E", "0", "3", "1", "2"))  # says 3 positions, has 2
    with pytest.raises(P.ProtocolError):
        P.parse_feedback(fr)
    with pytest.raises(P.ProtocolError):
        P.parse_feedback(P.Frame(1, "F", ("0", "3", "Z", "0", "1", "1")))
