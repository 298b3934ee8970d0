"""Property-based fuzzing of the bedside decoders: never a crash, never a false message, host == firmware."""

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge import framing as F
from firmware_bridge import messages as M
from firmware_bridge.unit import proto as P

FUZZ = settings(derandomize=True, max_examples=600, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _field_strategy(mtype, field):
    if field in ("session", "boot_id"):
        return st.integers(1, 0xFFFFFFFF)
    # Probe the declared range check for the smallest and largest accepted values.
    check = dict(M.SPECS[mtype][2])[field]
    hi = 0xFFFFFFFF if field in ("event_seq", "uptime_ms") else (0xFFFF if field == "failsafe_ds" else 255)
    lo = next(v for v in range(hi + 1) if check(v))
    top = next(v for v in range(hi, -1, -1) if check(v)) if hi <= 0xFFFF else hi
    return st.integers(lo, top)


@st.composite
def messages(draw, mtype=None):
    mtype = draw(st.sampled_from(sorted(M.SPECS))) if mtype is None else mtype
    fields = {f: draw(_field_strategy(mtype, f)) for f, _ in M.SPECS[mtype][2]}
    if mtype == M.H_CONFIG and draw(st.booleans()):
        fields.update(pattern_id=draw(st.integers(1, 5)), freq_hz=draw(st.integers(200, 8000)),
                      pattern_steps=tuple(draw(st.lists(st.tuples(st.integers(1, M.STEP_MAX_MS),
                                                                   st.integers(0, M.STEP_MAX_MS)),
                                                        min_size=1, max_size=8))))
    if mtype & M.RELIABLE or mtype & ~M.FROM_UNIT == M.H_ACK:
        seq = draw(st.integers(1, 255))
    elif mtype & ~M.FROM_UNIT == M.H_NAK:
        seq = draw(st.integers(0, 255))
    else:
        seq = 0
    return M.Message(mtype, seq, **fields)


def _decode_stream(data, expect_from):
    """Every message the host-side reader accepts from `data`, cross-checked against the firmware checker."""
    reader = F.FrameReader()
    frames = reader.feed(data)
    # The firmware's checker, run over the same bytes, must find exactly the same frames.
    buf, fw_frames = bytes(data), []
    while buf:
        n = P.check_frame(buf)
        if n == P.NEED_MORE:
            break
        if n == P.DISCARD:
            buf = buf[P.discard_length(buf):]
            continue
        fw_frames.append(P.decode_frame(buf[:n]))
        buf = buf[n:]
    assert [(s, t, bytes(p)) for s, t, p in frames] == [(s, t, bytes(p)) for s, t, p in fw_frames]
    out = []
    for seq, mtype, payload in frames:
        msg = M.decode(seq, mtype, payload, expect_from=expect_from)
        if expect_from == "host":
            fw = P.decode_host(seq, mtype, payload)
            assert isinstance(fw, int) == (not msg), (msg, fw)
        if msg:
            out.append(msg)
    return out


@FUZZ
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_crash_and_both_checkers_agree(data):
    for expect in ("host", "unit"):
        for msg in _decode_stream(data, expect):
            assert M.encode(msg)          # whatever was accepted is a well-formed message


@FUZZ
@given(messages())
def test_every_valid_message_round_trips_on_both_codecs(msg):
    wire = M.encode(msg)
    assert len(wire) <= F.MAX_WIRE and 0 not in wire[:-1]
    assert _decode_stream(b"\x00" + wire, msg.sender) == [msg]
    if msg.sender == "unit":
        names = [f for f, _ in M.SPECS[msg.mtype][2]]
        assert P.encode_unit(msg.seq, msg.mtype, *[msg.fields[k] for k in names]) == wire


_MUTATION = st.tuples(st.sampled_from(("flip", "drop", "dup", "insert", "replace")), st.integers(0, 10 ** 6),
                      st.integers(0, 255))


def _mutate(data, ops):
    data = bytearray(data)
    for kind, pos, value in ops:
        if not data:
            break
        i = pos % len(data)
        if kind == "flip":
            data[i] ^= 1 << (value % 8)
        elif kind == "drop":
            del data[i]
        elif kind == "dup":
            data.insert(i, data[i])
        elif kind == "insert":
            data.insert(i, value)
        else:
            data[i] = value
    return bytes(data)


@FUZZ
@given(st.lists(messages(), min_size=1, max_size=4), st.lists(_MUTATION, min_size=1, max_size=6))
def test_corrupted_streams_never_yield_a_message_that_was_not_sent(sent, ops):
    for sender in ("host", "unit"):
        batch = [m for m in sent if m.sender == sender]
        if not batch:
            continue
        clean = b"".join(b"\x00" + M.encode(m) for m in batch)
        dirty = _mutate(clean, ops)
        got = _decode_stream(dirty, sender)
        for msg in got:
            assert msg in batch, (msg, dirty.hex())
        assert len(got) <= len(batch) + len(ops)


@FUZZ
@given(messages(), st.integers(0, 10 ** 6), st.integers(1, 4))
def test_any_burst_up_to_32_bits_inside_a_frame_is_caught(msg, pos, nbytes):
    wire = M.encode(msg)
    raw = bytearray(F.cobs_decode(wire[:-1]))
    start = pos % len(raw)
    for k in range(start, min(start + nbytes, len(raw))):
        raw[k] ^= 0xA5
    # Corrupt the frame itself (before COBS), re-stuff it: only the CRC stands between this and a false frame.
    assert F.check_frame(F.cobs_encode(bytes(raw)) + b"\x00") == F.DISCARD
