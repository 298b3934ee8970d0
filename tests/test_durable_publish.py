"""Durable before published: the event log holds an event before any output hears of it, and start-up
reconciles the event log with the MQTT outbox and the latch (real files, a real broker)."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance.outputs.eventlog import EventLogOutput, read_events
from appliance.outputs.mqtt import MqttOutput
from appliance.pipeline import Pipeline
from appliance.state import DurableState
from tests.helpers.pipeline import BedScene, FaultySource, ListOutput, MotionAnalyzer
from tests.helpers.pipeline import settings_for as pipeline_settings
from tests.test_mqtt import settings_for
from tools.mosquitto import Broker, Subscriber

ROOT = Path(__file__).resolve().parents[1]


class LogCheckingOutput(ListOutput):
    """Notes, for each event it is handed, whether the event log already held it."""

    def __init__(self, log_path):
        super().__init__("checker")
        self.log_path = log_path
        self.unlogged = []

    def publish(self, event):
        if event["seq"] not in {e.get("seq") for e in read_events(self.log_path)}:
            self.unlogged.append(event["seq"])
        super().publish(event)


def test_every_event_is_in_the_event_log_before_any_output_is_handed_it(tmp_path):
    s = pipeline_settings(tmp_path)
    log = tmp_path / "state" / "events.jsonl"
    check = LogCheckingOutput(log)
    p = Pipeline(s, source=FaultySource(BedScene(seizure=(2.0, 10.0)), speed=4.0),
                 analyzer_factory=MotionAnalyzer, outputs=[check, EventLogOutput(log)], speed=4.0)
    p.start()
    try:
        assert check.wait_for("alarm", timeout=15.0) is not None
    finally:
        p.stop()
    assert len(check.events) >= 2 and check.unlogged == []
    logged = [e["seq"] for e in read_events(log)]
    assert logged == sorted(set(logged))      # each event once, in order


@pytest.fixture
def broker(tmp_path):
    b = Broker(tmp_path / "broker").start()
    yield b
    b.stop()


_FIRST_RUN = """
import os, signal, sys, time
from appliance.config import MqttSettings
from appliance.outputs.eventlog import EventLogOutput
from appliance.outputs.mqtt import MqttOutput
from tests.test_mqtt import alarm_event as _event
from appliance.outputs.base import wall_clock_iso
def alarm_event(seq, **kw):
    return _event(seq, **kw) | {"wall": wall_clock_iso()}
s = MqttSettings(host=sys.argv[1], port=int(sys.argv[2]), topic_prefix=sys.argv[3], discovery_prefix="ha")
out = MqttOutput(s, state_dir=sys.argv[4])
out.start()
log = EventLogOutput(sys.argv[4] + "/events.jsonl")
for seq in (1, 2, 3):
    log.append_now(alarm_event(seq))
    out.publish(alarm_event(seq))
end = time.monotonic() + 10
while len(out.outbox) and time.monotonic() < end:
    time.sleep(0.02)
# Seq 6 reached the event log (the bus's first step); the process dies before the outbox has it. (Seq 5 stands
# for an event logged two hours ago while MQTT was off: never re-sent as new.)
log.append_now(_event(4, kind="stale") | {"seq": 5, "wall": wall_clock_iso(time.time() - 7200)})
log.append_now(alarm_event(6, kind="hypermotor"))
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_an_event_logged_but_killed_before_the_outbox_took_it_is_delivered_after_restart(broker, tmp_path):
    s = settings_for(broker)
    state = tmp_path / "state"
    state.mkdir()
    sub = Subscriber(broker, [f"{s.topic_prefix}/event"], client_id="check")
    time.sleep(0.3)
    run = subprocess.run([sys.executable, "-c", _FIRST_RUN, broker.host, str(broker.port), s.topic_prefix,
                          str(state)], cwd=ROOT, timeout=30, capture_output=True, text=True, check=False)
    assert run.returncode == -signal.SIGKILL, run.stderr[-2000:]
    sub.wait_for(lambda m: len(m) >= 3, timeout=10)
    out = MqttOutput(s, state_dir=state)
    out.start()
    try:
        msgs = sub.wait_for(lambda m: any(json.loads(p)["seq"] == 6 for _, _, p in m), timeout=10)
        six = [json.loads(p) for _, _, p in msgs if json.loads(p)["seq"] == 6]
        assert six[0]["kind"] == "hypermotor" and out.requeued == 1
        assert not any(json.loads(p)["seq"] == 5 for _, _, p in msgs)
    finally:
        out.stop(timeout=2)
        sub.close()


def _log(state, *events):
    state.mkdir(parents=True, exist_ok=True)
    with open(state / "events.jsonl", "a") as fh:
        fh.writelines(json.dumps(e) + "\n" for e in events)


def _ev(seq, event, kind="tonic-clonic", state="ALARM"):
    return {"seq": seq, "event": event, "kind": kind, "state": state, "t": 10.0 + seq, "confidence": 0.9}


def test_the_event_log_decides_when_it_is_newer_than_the_latch_file(tmp_path):
    # Killed after the alarm was logged, before the state writer wrote the latch: the alarm stands.
    a = tmp_path / "a"
    _log(a, _ev(1, "warning", state="WARNING"), _ev(2, "alarm"))
    assert DurableState(a, eventlog=a / "events.jsonl", writer=False).latch["kind"] == "tonic-clonic"
    # Killed after the ack was logged, before the latch file was removed: no alarm stands.
    b = tmp_path / "b"
    _log(b, _ev(2, "alarm"), _ev(3, "ack", kind="tonic-clonic", state="OK"))
    (b / "alarm-latch.json").write_text(json.dumps({"kind": "tonic-clonic", "confidence": 0.9, "since": 12.0,
                                                    "seq": 2}))
    assert DurableState(b, eventlog=b / "events.jsonl", writer=False).latch is None
    # A torn latch file is never overruled by a log that may have lost its last line with it.
    c = tmp_path / "c"
    _log(c, _ev(2, "alarm"), _ev(3, "ack", state="OK"))
    (c / "alarm-latch.json").write_text('{"kind": "hyper')
    assert DurableState(c, eventlog=c / "events.jsonl", writer=False).latch["assumed"]


def test_a_line_cut_short_by_a_full_disk_does_not_swallow_the_next_event(tmp_path):
    import errno
    import os

    from appliance import fsio

    class HalfThenFull(fsio.FileLayer):
        """The disk fills in the middle of one write (half the bytes land, then ENOSPC), once."""

        def __init__(self):
            self.cut = False

        def write(self, fd, data):
            if not self.cut:
                self.cut = True
                os.write(fd, bytes(data[: len(data) // 2]))
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(fd, data)

    with fsio.use(HalfThenFull()):
        log = EventLogOutput(tmp_path / "events.jsonl")
    assert log.append_now({"seq": 1, "event": "alarm"}) is False      # the disk refused it (half written)
    assert log.append_now({"seq": 2, "event": "ack"}) is True
    log._write({"seq": 1, "event": "alarm"})                           # the publish retries the first
    assert sorted(e["seq"] for e in read_events(tmp_path / "events.jsonl")) == [1, 2]
