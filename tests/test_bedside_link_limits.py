"""The host link's retransmit exhaustion against the real firmware over real ptys: named, loud, and not given up."""

import os
import signal
import time

import pytest

from firmware_bridge import messages as M
from firmware_bridge.link import RETRANSMIT_TRIES
from tests.helpers import wait_for as wait_until  # returns the value (truthy) or the last falsy one
from tests.test_bedside_link import rig  # noqa: F401 (the fixture)

pytestmark = pytest.mark.timeout(60)


def test_an_unacknowledged_alarm_degrades_the_link_by_name_and_is_delivered_once_the_unit_answers(rig):  # noqa: F811
    relay, unit, make_link = rig
    link = make_link()
    assert wait_until(lambda: link.status().up, 5), link.status()
    os.kill(unit.proc.pid, signal.SIGSTOP)          # the unit hangs: no ACK, no heartbeat
    try:
        t0 = time.monotonic()
        link.send(M.H_ALARM, tag=7, level=M.LEVEL_ALARM, kind=1, event_seq=7)
        # 5 tries at RTO 0.1, 0.2, 0.4, 0.4 s: exhausted after ~1.1 s, well before the link counts as lost.
        assert wait_until(lambda: link.status().counters.get("retransmit_exhausted") == 1, 4), link.status()
        st = link.status()
        assert time.monotonic() - t0 < link.link_lost_s
        assert not st.up and "did not acknowledge ALARM" in st.detail and f"after {RETRANSMIT_TRIES} tries" \
            in st.detail, st
        assert link.delivered == [] and st.pending == 1
        tries = st.counters["retransmits"]
        assert wait_until(lambda: link.status().counters["retransmits"] > tries, 2)   # it keeps trying
    finally:
        os.kill(unit.proc.pid, signal.SIGCONT)
    assert wait_until(lambda: link.delivered == [7], 5), link.status()
    assert unit.wait_for("BUZZER", 5, pattern="alarm")
    assert wait_until(lambda: link.status().up, 5), link.status()
    time.sleep(1.0)
    assert link.delivered == [7] and link.status().counters["retransmit_exhausted"] == 1
    assert len(unit.find("BUZZER", pattern="alarm")) == 1     # the retransmitted copies applied once
