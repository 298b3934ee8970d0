"""The firmware core at its limits, on the simulated-clock HAL: retransmit exhaustion and the pending-press queue."""

from firmware_bridge import messages as M
from firmware_bridge.unit import firmware as FW
from tests.test_bedside_firmware import Bench


def _press(b, name="ack"):
    b.hal.pins[name].level = 1
    b.run(100)
    b.hal.pins[name].level = 0
    b.run(100)


def _keep_host_alive(b, ms, every=500):
    for _ in range(ms // every):
        b.host(M.H_HEARTBEAT)
        b.run(every)


def test_unacknowledged_press_is_reported_exhausted_once_and_still_retried_until_acked():
    b = Bench()
    b.hello()
    _press(b)
    _keep_host_alive(b, 3000)          # a host that heartbeats but never acknowledges the press
    errors = [r for r in b.hal.reports if r[1] == "ERROR" and r[2].startswith("retransmit-exhausted")]
    assert len(errors) == 1 and ("tries=%d" % FW.RETRANSMIT_TRIES) in errors[0][2], b.hal.reports
    assert b.unit.counters["exhausted"] == 1
    sends = b.sent("BUTTON")
    assert len({m.seq for m in sends}) == 1
    tries = len(sends) // FW.COPIES
    # 5 tries by ~1.1 s (RTO 100, 200, 400, 400 ms), then every RTO_MAX_MS: ~10 tries in 3.2 s.
    assert tries >= FW.RETRANSMIT_TRIES + 3, tries
    assert not b.unit.failsafe
    b.host(M.H_ACK, seq=sends[0].seq)
    b.run(50)
    assert b.unit.pending == []
    n = len(b.sent("BUTTON"))
    _keep_host_alive(b, 2000)
    assert len(b.sent("BUTTON")) == n                 # acknowledged: no more tries


def test_pending_presses_beyond_the_queue_drop_the_oldest_and_the_rest_arrive_in_order():
    b = Bench()
    # No host yet: every press waits. The three oldest are MUTE presses, the rest ACK: which ones arrive
    # tells which were dropped (a SEQ is given at first transmission, PROTOCOL.md, so SEQs cannot).
    for i in range(FW.MAX_PENDING + 3):
        _press(b, "mute" if i < 3 else "ack")
    assert b.sent("BUTTON") == [] and len(b.unit.pending) == FW.MAX_PENDING
    b.hello()
    delivered, seqs = [], []
    for _ in range(FW.MAX_PENDING + 2):
        b.run(20)
        fresh = [m for m in b.sent("BUTTON") if m.seq not in seqs]
        if not fresh:
            break
        seqs.append(fresh[0].seq)
        delivered.append(fresh[0].fields["button"] if hasattr(fresh[0], "fields") else fresh[0].button)
        b.host(M.H_ACK, seq=fresh[0].seq)
        b.run(5)
    # The newest MAX_PENDING presses (all ACK) arrived, in order, under consecutive SEQs; the MUTEs were dropped.
    assert delivered == [M.BUTTON_ACK] * FW.MAX_PENDING, delivered
    assert seqs == list(range(seqs[0], seqs[0] + FW.MAX_PENDING)), seqs
    assert b.unit.pending == []
