"""Bedside protocol framing and codec: golden vectors both ways, on the host codec and on the firmware's."""

import json
import zlib
from pathlib import Path

import pytest

from firmware_bridge import framing as F
from firmware_bridge import link as L
from firmware_bridge import messages as M
from firmware_bridge.unit import firmware as FW
from firmware_bridge.unit import proto as P

VECTORS = json.loads((Path(F.__file__).parent / "vectors.json").read_text())


def test_crc_is_crc32_iso_hdlc_on_both_sides():
    assert VECTORS["crc"]["check"] == "0xCBF43926"
    assert F.crc32(b"123456789") == P.crc32(b"123456789") == 0xCBF43926
    data = bytes(range(256)) * 3
    assert P.crc32(data) == F.crc32(data) == zlib.crc32(data)


@pytest.mark.parametrize("case", VECTORS["cobs"], ids=lambda c: c["raw_hex"] or "empty")
def test_cobs_vectors(case):
    raw, enc = bytes.fromhex(case["raw_hex"]), bytes.fromhex(case["encoded_hex"])
    assert F.cobs_encode(raw) == P.cobs_encode(raw) == enc
    assert F.cobs_decode(enc) == P.cobs_decode(enc) == raw
    assert 0 not in enc


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"])
def test_golden_frames_host_codec(case):
    msg = M.Message.from_dict(case["message"])
    wire = bytes.fromhex(case["wire_hex"])
    assert M.encode(msg) == wire
    assert F.check_frame(wire) == len(wire)
    seq, mtype, payload = F.decode_frame(wire)
    assert F.cobs_decode(wire[:-1]) == bytes.fromhex(case["raw_hex"])
    got = M.decode(seq, mtype, payload, expect_from=msg.sender)
    assert got == msg and got.to_dict() == case["message"]
    # The wrong direction never accepts it (echo, loop-back cable).
    other = "host" if msg.sender == "unit" else "unit"
    assert not M.decode(seq, mtype, payload, expect_from=other)


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"])
def test_golden_frames_firmware_codec(case):
    wire = bytes.fromhex(case["wire_hex"])
    m = case["message"]
    assert P.check_frame(wire) == len(wire)
    seq, mtype, payload = P.decode_frame(wire)
    assert seq == m["seq"]
    if m["from"] == "host":
        res = P.decode_host(seq, mtype, payload)
        assert not isinstance(res, int), res
        values, extra = res
        names = [f for f, _ in M.SPECS[mtype][2]]
        assert dict(zip(names, values)) == {k: m[k] for k in names}
        if "pattern_id" in m:
            assert extra == (m["pattern_id"], m["freq_hz"], [tuple(s) for s in m["pattern_steps"]])
    else:
        # The firmware must produce exactly these bytes for its own messages.
        names = [f for f, _ in M.SPECS[mtype][2]]
        assert P.encode_unit(seq, mtype, *[m[k] for k in names]) == wire
        assert P.decode_host(seq, mtype, payload) == P.NAK_UNKNOWN_TYPE


@pytest.mark.parametrize("case", VECTORS["discard"], ids=lambda c: c["name"])
def test_discard_vectors(case):
    wire = bytes.fromhex(case["wire_hex"])
    assert F.check_frame(wire) == F.DISCARD
    assert P.check_frame(wire) == P.DISCARD
    assert F.FrameReader().feed(wire) == []


@pytest.mark.parametrize("case", VECTORS["reject"], ids=lambda c: c["name"])
def test_reject_vectors(case):
    wire = bytes.fromhex(case["wire_hex"])
    n = F.check_frame(wire)
    assert n == len(wire) == P.check_frame(wire)       # the CRC is fine ...
    seq, mtype, payload = F.decode_frame(wire)
    expect_from = "host" if case["receiver"] == "unit" else "unit"
    res = M.decode(seq, mtype, payload, expect_from=expect_from)
    assert not res and res.reason == case["reason"]     # ... the message is not
    # A NAK only where §2.3 allows one: a reliable type of the peer's range, SEQ != 0.
    assert M.nak_for(mtype, seq, res.reason, case["receiver"]) == case["nak"]
    if case["receiver"] == "unit":
        assert P.decode_host(seq, mtype, payload) == case["reason"]
        assert (P.nak_for(mtype, seq, case["reason"]) or None) == case["nak"]


@pytest.mark.parametrize("case", VECTORS["streams"], ids=lambda c: c["name"])
def test_stream_vectors_any_chunking(case):
    wire = bytes.fromhex(case["wire_hex"])
    expect = [M.Message.from_dict(d) for d in case["messages"]]
    for chunk in (1, 2, 5, 64, len(wire)):
        reader = F.FrameReader()
        frames = []
        for i in range(0, len(wire), chunk):
            frames += reader.feed(wire[i:i + chunk])
        got = [M.decode(s, t, p, expect_from="host") for s, t, p in frames]
        assert got == expect, chunk


def test_need_more_then_frame():
    wire = M.encode(M.Message(M.H_ALARM, 3, level=2, kind=1, event_seq=7))
    for k in range(len(wire)):
        assert F.check_frame(wire[:k]) == F.NEED_MORE == P.check_frame(wire[:k])
    assert F.check_frame(wire + b"\x01\x02") == len(wire)


def test_overflow_without_delimiter_is_discarded():
    junk = b"\x01" * F.MAX_WIRE
    assert F.check_frame(junk[:-1]) == F.NEED_MORE
    assert F.check_frame(junk) == F.DISCARD == P.check_frame(junk)
    reader = F.FrameReader()
    assert reader.feed(junk) == [] and len(reader.buf) == 0


def test_encode_refuses_out_of_range_fields():
    with pytest.raises(ValueError, match="level"):
        M.encode(M.Message(M.H_ALARM, 1, level=9, kind=0, event_seq=1))
    with pytest.raises(ValueError, match="sequence"):
        M.encode(M.Message(M.H_ALARM, 0, level=2, kind=0, event_seq=1))
    with pytest.raises(ValueError, match="at most 57"):
        F.encode_frame(1, M.H_ALARM, bytes(58))


def test_constants_have_the_same_names_and_values_on_both_sides():
    names = [n for n in dir(P) if n.isupper() and not n.startswith("_")]
    host = {**vars(F), **vars(M)}
    shared = [n for n in names if n in host]
    assert len(shared) >= 40
    for n in shared:
        assert getattr(P, n) == host[n], n
    for n in ("RETRANSMIT_TRIES", "COPIES"):
        assert getattr(FW, n) == getattr(L, n)
    assert FW.PATTERN_NAMES == M.PATTERN_NAMES
    assert (P.N_ALARM_KINDS, P.N_FAULT_KINDS) == (len(M.ALARM_KINDS), len(M.FAULT_KINDS))
    # Every host->unit type the host knows, the firmware knows, and vice versa.
    assert set(P.HOST_SPECS) == {t for t in M.SPECS if not t & M.FROM_UNIT}
    assert set(P.UNIT_FORMATS) == {t for t in M.SPECS if t & M.FROM_UNIT}
    assert all(P.UNIT_FORMATS[t] == M.SPECS[t][1] for t in P.UNIT_FORMATS)


def test_vectors_file_is_what_the_generator_writes():
    from firmware_bridge import vectors
    assert vectors.build() == VECTORS


def test_dump_tool_turns_a_capture_back_into_messages(tmp_path):
    from firmware_bridge import dump
    case = VECTORS["streams"][0]
    lines = dump.describe(bytes.fromhex(case["wire_hex"]))
    assert "discarded 4 bytes: 1337ff00" in lines[0]
    assert sum("host ALARM" in ln for ln in lines) == 1 and sum("host HEARTBEAT" in ln for ln in lines) == 1
    path = tmp_path / "capture.hex"
    path.write_text(case["wire_hex"])
    assert dump.main([str(path), "--hex"]) == 0
    assert dump.main([str(tmp_path / "missing.bin")]) == 65
