"""The outbox replays only what it can publish: whole-entry checksum, header checks on load, set-aside entries
reported, and no state of the outbox directory can make start-up fail (real files, a real broker)."""

import json
import os
import time
import zlib

import pytest

from appliance.outputs.mqtt import MqttOutput
from appliance.outputs.outbox import Outbox
from tests.helpers import wait_until
from tests.test_mqtt import alarm_event, settings_for
from tools.mosquitto import Broker, Subscriber


def _legacy_entry(directory, n, topic, payload, qos=1, retain=False, key=""):
    """An entry as the previous version wrote it: its checksum covers the payload only."""
    body = {"n": n, "topic": topic, "qos": qos, "retain": retain, "key": key, "payload": payload,
            "crc32": zlib.crc32(payload.encode("utf-8"))}
    (directory / f"{n:012d}.msg").write_text(json.dumps(body, separators=(",", ":")) + "\n")


@pytest.fixture
def broker(tmp_path):
    b = Broker(tmp_path / "broker").start()
    yield b
    b.stop()


def test_an_unpublishable_entry_is_set_aside_and_every_later_alarm_goes_out(broker, tmp_path):
    s = settings_for(broker)
    box = tmp_path / "state" / "mqtt-outbox"
    box.mkdir(parents=True)
    ev_topic = f"{s.topic_prefix}/event"
    # One flipped bit in a header the old checksum did not cover (qos 1 -> 3), a topic with a wildcard,
    # then good events behind them.
    _legacy_entry(box, 1, ev_topic, json.dumps(alarm_event(1)), qos=3)
    _legacy_entry(box, 2, f"{s.topic_prefix}/#", json.dumps(alarm_event(2)))
    for n in range(3, 9):
        _legacy_entry(box, n, ev_topic, json.dumps(alarm_event(n)))
    sub = Subscriber(broker, [ev_topic], client_id="check")
    time.sleep(0.3)
    out = MqttOutput(s, state_dir=tmp_path / "state")
    out.start()
    try:
        out.publish(alarm_event(9))
        msgs = sub.wait_for(lambda m: len(m) >= 7, timeout=10)
        seqs = [json.loads(p)["seq"] for t, _, p in msgs if t == ev_topic]
        assert seqs == [3, 4, 5, 6, 7, 8, 9]
        aside = sorted(p.name for p in (box / "corrupt").iterdir())
        assert aside == ["000000000001.msg", "000000000002.msg"]
        wait_until(lambda: len(out.outbox) == 0, 5, "outbox drained")
        h = out.health()
        assert not h.ok and "set aside" in h.detail and "qos 3" in " ".join(out.outbox.problems)
    finally:
        out.stop(timeout=2)
        sub.close()


def test_a_damaged_header_fails_the_whole_entry_checksum(tmp_path):
    ob = Outbox(tmp_path / "ob")
    e = ob.append("a/event", '{"seq": 1}')
    path = tmp_path / "ob" / f"{e.n:012d}.msg"
    raw = path.read_text()
    path.write_text(raw.replace('"retain":false', '"retain":true'))   # a flipped header, payload intact
    again = Outbox(tmp_path / "ob")
    assert again.entries() == [] and again.set_aside == 1
    assert "checksum" in again.problems[0]


def test_no_state_of_the_outbox_directory_makes_start_up_fail(tmp_path):
    d = tmp_path / "ob"
    d.mkdir()
    (d / "corrupt").write_text("a file where the set-aside directory belongs")
    (d / "000000000001.msg").write_bytes(b'{"n":1,"topic":"a/b","qos":1,"ret')        # torn (full disk)
    (d / "000000000002.msg").write_text('{"n":2,"topic":"a/b","qos":1,"retain":false,"key":"",'
                                        '"payload":5,"crc32":0}')                      # numeric payload
    (d / "000000000003.msg").write_text("[1, 2, 3]")                                    # list-shaped
    (d / "000000000004.msg").write_text("[" * 5000 + "]" * 5000)                        # deep nesting
    os.mkfifo(d / "000000000005.msg")                                                   # would hang a read
    (d / "000000000006.msg").write_bytes(b"\xff\xfe not utf-8")
    (d / "000000000007.msg").write_text("")                                             # empty
    ob = Outbox(d)
    assert ob.entries() == [] and ob.set_aside == 7
    e = ob.append("a/b", "{}")                        # and it still works
    assert e.durable and Outbox(d).entries()[0].payload == "{}"


def test_an_outbox_that_is_a_file_keeps_messages_in_memory_and_says_so(tmp_path):
    (tmp_path / "ob").write_text("not a directory")
    ob = Outbox(tmp_path / "ob")
    e = ob.append("a/b", "{}")
    assert not e.durable and ob.error and len(ob) == 1
