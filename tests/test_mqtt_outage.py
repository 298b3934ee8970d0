"""Nothing lost: broker killed mid-alarm and restarted, publisher SIGKILLed while the broker is down, outbox on disk."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from appliance.config import MqttSettings
from appliance.outputs.mqtt import MqttOutput
from appliance.outputs.outbox import Outbox
from tests.helpers import wait_until
from tools.mosquitto import Broker, Subscriber, cleanup_env

EVENTS_DURING_OUTAGE = [("ack", "OK", "tonic-clonic"), ("warning", "WARNING", "hypermotor"),
                        ("alarm", "ALARM", "hypermotor"), ("mute", "MUTED", "hypermotor"),
                        ("unmute", "ALARM", "hypermotor"), ("clear", "OK", "")]



def event(seq, name="alarm", state="ALARM", kind="tonic-clonic"):
    return {"seq": seq, "t": 1000.0 + seq, "event": name, "state": state, "kind": kind,
            "confidence": 0.9 if name == "alarm" else None, "source": "detector"}


def seqs(msgs, topic, live_only=False):
    # live_only: skip the broker's retained replays (a re-subscribing phone gets the retained state again).
    return [json.loads(p)["seq"] for t, r, p in msgs if t == topic and not (live_only and r)]


def check_complete(sub, prefix, n):
    """Every event 1..n exactly once and in order; states strictly increasing and ending at n."""
    msgs = sub.wait_for(lambda m: n in seqs(m, f"{prefix}/event") and n in seqs(m, f"{prefix}/state"),
                        timeout=40)
    ev = seqs(msgs, f"{prefix}/event")
    st = seqs(msgs, f"{prefix}/state", live_only=True)
    assert ev == list(range(1, n + 1)), f"events lost, duplicated or reordered: {ev}"
    assert st == sorted(set(st)) and st[-1] == n, f"state sequence not strictly increasing: {st}"


def persistent_subscriber(broker, prefix, name):
    # The carer's phone: a persistent session, so messages are queued for it while it reconnects too.
    sub = Subscriber(broker, [f"{prefix}/event", f"{prefix}/state"], client_id=name, persistent=True)
    wait_until(lambda: f"Sending CONNACK to {name}" in broker.log.read_text(errors="replace"), 10, "sub up")
    time.sleep(0.2)
    broker.save()
    return sub


def run_outage(tmp_path, outage_s):
    prefix = "home/outage"
    broker = Broker(tmp_path / "broker", persistence=True).start()
    out = None
    sub = persistent_subscriber(broker, prefix, "carer-phone")
    try:
        out = MqttOutput(MqttSettings(host=broker.host, port=broker.port, topic_prefix=prefix, discovery=False,
                                      reconnect_min_s=0.2, reconnect_max_s=2.0, keepalive_s=5),
                         state_dir=tmp_path / "state")
        out.start()
        wait_until(lambda: out.health().ok, 10, "connect")
        out.publish(event(1))
        sub.wait_for(lambda m: 1 in seqs(m, f"{prefix}/event"))
        broker.kill()                       # mid-alarm
        out.publish(event(2, "alarm", "ALARM", "tonic-clonic"))   # raised while the socket is dying
        wait_until(lambda: not out.health().ok, 10, "outage noticed")
        assert out.health().detail.startswith("broker unreachable")
        for i, (name, state, kind) in enumerate(EVENTS_DURING_OUTAGE, start=3):
            out.publish(event(i, name, state, kind))
        n = 2 + len(EVENTS_DURING_OUTAGE)
        assert out.health().pending >= 2 * (n - 1)
        time.sleep(outage_s)
        broker.start()
        check_complete(sub, prefix, n)
        wait_until(lambda: out.health().ok and out.health().pending == 0, 20, "outbox drained")
        late = Subscriber(broker, [f"{prefix}/state"], client_id="late")
        msgs = late.wait_for(lambda m: len(m) >= 1)
        late.close()
        assert msgs[0][1] is True and json.loads(msgs[0][2])["seq"] == n
        assert json.loads(msgs[0][2])["state"] == "OK"
    finally:
        sub.close()
        if out:
            out.stop(timeout=1)
        broker.stop()


def test_broker_killed_during_alarm_and_restarted(tmp_path):
    run_outage(tmp_path, outage_s=2.0)


@pytest.mark.slow
def test_broker_killed_during_alarm_and_restarted_30s_later(tmp_path):
    run_outage(tmp_path, outage_s=30.0)


class Child:
    """A publisher process (tools.mosquitto.publisher_main) we can SIGKILL."""

    def __init__(self, broker, prefix, state_dir):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tools.mosquitto", "--host", broker.host, "--port", str(broker.port),
             "--prefix", prefix, "--state-dir", str(state_dir)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=cleanup_env(), text=True)
        assert self.proc.stdout.readline().strip() == "ready"

    def ask(self, obj):
        self.proc.stdin.write(json.dumps(obj) + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def health(self):
        return json.loads(self.ask({"op": "health"}))


def test_publisher_sigkilled_while_broker_down_delivers_after_restart(tmp_path):
    prefix = "home/crash"
    broker = Broker(tmp_path / "broker", persistence=True).start()
    sub = persistent_subscriber(broker, prefix, "carer-phone-2")
    state_dir = tmp_path / "state"
    first = second = None
    try:
        first = Child(broker, prefix, state_dir)
        wait_until(lambda: first.health()["ok"], 10, "child connected")
        assert first.ask({"op": "publish", "event": event(1)}) == "accepted 1"
        sub.wait_for(lambda m: 1 in seqs(m, f"{prefix}/event"))
        broker.kill()
        wait_until(lambda: not first.health()["ok"], 10, "child noticed the outage")
        n = 1 + len(EVENTS_DURING_OUTAGE)
        for i, (name, state, kind) in enumerate(EVENTS_DURING_OUTAGE, start=2):
            assert first.ask({"op": "publish", "event": event(i, name, state, kind)}) == f"accepted {i}"
        first.proc.send_signal(signal.SIGKILL)     # power cut / OOM kill: no chance to flush anything
        first.proc.wait(timeout=10)
        assert len(list(state_dir.glob("mqtt-outbox/*.msg"))) >= n - 1
        broker.start()
        second = Child(broker, prefix, state_dir)
        assert second.ask({"op": "drain", "timeout": 30}) == "pending 0"
        check_complete(sub, prefix, n)
        assert second.ask({"op": "stop"}) == "stopped"
    finally:
        for child in (first, second):
            if child and child.proc.poll() is None:
                child.proc.kill()
                child.proc.wait(timeout=5)
        sub.close()
        broker.stop()


# ------------------------------------------------------------------------------------------- outbox unit
def test_outbox_keeps_order_across_reopen_and_ignores_torn_writes(tmp_path):
    box = Outbox(tmp_path / "ob")
    entries = [box.append("t/e", json.dumps({"seq": i}), retain=False) for i in range(5)]
    state = box.append("t/s", "{}", retain=True, key="state")
    assert [e.n for e in entries] == [1, 2, 3, 4, 5] and state.n == 6
    assert box.superseded(state) == []
    assert box.remove(2) and not box.remove(2)
    box.sync()
    # A crash between the temporary write and its rename leaves a .tmp: never accepted, so never sent.
    (tmp_path / "ob" / ".000000000099.tmp").write_text("{partial")
    # A file damaged on disk is moved aside, not sent and not fatal.
    (tmp_path / "ob" / "000000000050.msg").write_text('{"n": 50, "topic": "t/e", "payload": "x", "crc32": 1}')
    again = Outbox(tmp_path / "ob")
    assert [e.n for e in again.entries()] == [1, 3, 4, 5, 6]
    assert [json.loads(e.payload).get("seq") for e in again.entries()] == [0, 2, 3, 4, None]
    assert again.entries()[-1].retain and again.entries()[-1].key == "state"
    assert not (tmp_path / "ob" / ".000000000099.tmp").exists()
    assert (tmp_path / "ob" / "corrupt" / "000000000050.msg").exists()
    assert again.append("t/e", "{}").n == 7      # numbering continues after the newest survivor
    s2 = again.append("t/s", "{}", key="state")
    assert [e.n for e in again.superseded(s2)] == [6]


def test_outbox_entry_delivered_during_its_write_leaves_no_file(tmp_path):
    box = Outbox(tmp_path / "ob")
    # The sender gets the entries before the fsync; if the PUBACK wins the race the file is never kept.
    entries = box.append_many([("t/e", "{}", 1, False, ""), ("t/s", "{}", 1, True, "state")],
                              on_queued=lambda es: box.remove(es[0].n))
    assert [e.n for e in box.entries()] == [entries[1].n]
    assert sorted(p.name for p in (tmp_path / "ob").iterdir()) == [f"{entries[1].n:012d}.msg"]


def test_outbox_write_failure_keeps_the_message_in_memory(tmp_path):
    box = Outbox(tmp_path / "ob")
    os.chmod(tmp_path / "ob", 0o500)
    try:
        if os.access(tmp_path / "ob", os.W_OK):
            # root ignores permission bits: make the directory vanish under it instead
            os.chmod(tmp_path / "ob", 0o700)
            (tmp_path / "ob").rename(tmp_path / "gone")
        e = box.append("t/e", '{"seq": 1}')
        assert not e.durable and "failed" in box.error
        assert len(box) == 1 and box.entries()[0].payload == '{"seq": 1}'
        assert box.remove(e.n)
    finally:
        for p in (tmp_path / "ob", tmp_path / "gone"):
            if p.exists():
                os.chmod(p, 0o700)
