"""MQTT output against a real Mosquitto: delivery to an independent subscriber, TLS, passwords, ACL, commands."""

import json
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from appliance.config import MqttSettings
from appliance.errors import OutputError
from appliance.outputs.mqtt import MAX_COMMAND_BYTES, CommandRejected, MqttOutput, parse_command
from tests.helpers import wait_until
from tools.mosquitto import Broker, Subscriber, cleanup_env, make_certificates, mosquitto_pub

ROOT = Path(__file__).resolve().parents[1]



def settings_for(broker, prefix=None, **kw):
    base = {"host": broker.host, "port": broker.port, "topic_prefix": prefix or f"test/{uuid.uuid4().hex[:8]}",
            "discovery_prefix": "ha", "heartbeat_s": 0.5, "reconnect_min_s": 0.1, "reconnect_max_s": 0.5,
            "keepalive_s": 5}
    base.update(kw)
    return MqttSettings(**base)


def alarm_event(seq, event="alarm", state="ALARM", kind="tonic-clonic", confidence=0.93):
    return {"seq": seq, "t": 100.0 + seq, "wall": "2026-12-13T03:12:44.120Z", "event": event, "state": state,
            "kind": kind, "confidence": confidence, "features": {"motion_rms": 0.12}, "source": "detector"}


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certificates(tmp_path_factory.mktemp("certs"))


@pytest.fixture
def output_factory(tmp_path):
    made = []

    def make(settings, on_command=None, **kw):
        out = MqttOutput(settings, on_command, state_dir=tmp_path / f"state{len(made)}", **kw)
        made.append(out)
        out.start()
        return out

    yield make
    for out in made:
        out.stop(timeout=2)


def _payloads(msgs, topic):
    return [json.loads(p) for t, _, p in msgs if t == topic]


def test_alarm_reaches_independent_subscriber_and_state_is_retained(broker, output_factory, tmp_path):
    s = settings_for(broker)
    sub = Subscriber(broker, [f"{s.topic_prefix}/event", f"{s.topic_prefix}/state"], client_id="live")
    time.sleep(0.3)
    out = output_factory(s)
    out.publish(alarm_event(7))
    msgs = sub.wait_for(lambda m: len(_payloads(m, f"{s.topic_prefix}/state")) >= 1)
    sub.close()
    event = _payloads(msgs, f"{s.topic_prefix}/event")[0]
    assert (event["event"], event["kind"], event["seq"], event["t"]) == ("alarm", "tonic-clonic", 7, 107.0)
    assert event["confidence"] == pytest.approx(0.93)
    # A subscriber that arrives later (a phone waking up) gets the retained state and availability at once.
    late = Subscriber(broker, [f"{s.topic_prefix}/state", f"{s.topic_prefix}/availability"], client_id="late")
    msgs = late.wait_for(lambda m: len(m) >= 2)
    late.close()
    retained = {t: (r, p) for t, r, p in msgs}
    r, state = retained[f"{s.topic_prefix}/state"]
    assert r is True
    state = json.loads(state)
    assert state["state"] == "ALARM" and state["seq"] == 7 and state["kind"] == "tonic-clonic"
    assert state["since"] == "2026-12-13T03:12:44.120Z" and state["health"]["ok"] is True
    assert retained[f"{s.topic_prefix}/availability"] == (True, "online")
    wait_until(lambda: out.health().pending == 0, what="outbox drained after PUBACK")
    assert out.health().ok and out.delivered >= 2


def test_heartbeat_is_periodic(broker, output_factory):
    s = settings_for(broker, heartbeat_s=0.2)
    sub = Subscriber(broker, [f"{s.topic_prefix}/heartbeat"], client_id="hb")
    time.sleep(0.3)
    output_factory(s).publish(alarm_event(1, "clear", "OK", ""))
    msgs = sub.wait_for(lambda m: len(m) >= 3, timeout=5)
    sub.close()
    beats = [json.loads(p) for _, _, p in msgs]
    assert all({"wall", "seq", "state", "pending", "uptime_s"} <= set(b) for b in beats)
    assert beats[-1]["seq"] == 1


def test_tls_with_password_file(tmp_path, certs, output_factory):
    broker = Broker(tmp_path / "tls", users={"appliance": "s3cret-pw", "phone": "phone-pw"}, tls=certs).start()
    try:
        pw = tmp_path / "mqtt.pw"
        pw.write_text("s3cret-pw\n")
        s = settings_for(broker, username="appliance", password_file=str(pw), tls_ca_file=str(certs["ca"]))
        sub = Subscriber(broker, [f"{s.topic_prefix}/event"], user="phone", client_id="tls-sub")
        time.sleep(0.3)
        out = output_factory(s)
        out.publish(alarm_event(3))
        msgs = sub.wait_for(lambda m: len(m) >= 1)
        sub.close()
        assert json.loads(msgs[0][2])["seq"] == 3
        assert out.health().ok and "connected" in out.health().detail
    finally:
        broker.stop()


def test_mutual_tls_client_certificate(tmp_path, certs, output_factory):
    broker = Broker(tmp_path / "mtls", tls=certs, require_client_cert=True).start()
    try:
        s = settings_for(broker, tls_ca_file=str(certs["ca"]), tls_cert_file=str(certs["client_cert"]),
                         tls_key_file=str(certs["client_key"]))
        out = output_factory(s)
        out.publish(alarm_event(1))
        wait_until(lambda: out.health().ok and out.health().pending == 0, what="delivery over mutual TLS")
        # Without a client certificate the same broker refuses the handshake.
        s2 = settings_for(broker, tls_ca_file=str(certs["ca"]))
        out2 = output_factory(s2)
        out2.publish(alarm_event(1))
        wait_until(lambda: out2.health().detail.startswith("broker unreachable"), what="refused handshake")
        h = out2.health()
        assert not h.ok and h.detail.startswith("broker unreachable") and h.pending == 2
    finally:
        broker.stop()


def test_untrusted_server_certificate_is_unreachable(tmp_path, certs, output_factory):
    broker = Broker(tmp_path / "tls2", tls=certs).start()
    try:
        out = output_factory(settings_for(broker, tls_ca_file=str(certs["other_ca"])))
        out.publish(alarm_event(1))
        wait_until(lambda: "certificate" in out.health().detail.lower(), what="TLS failure detail")
        h = out.health()
        assert not h.ok and h.detail.startswith("broker unreachable") and h.pending == 2
    finally:
        broker.stop()


@pytest.mark.parametrize("username,password", [("appliance", "wrong-password"), ("", None)])
def test_bad_credentials_are_not_authorised(tmp_path, output_factory, username, password):
    broker = Broker(tmp_path / "auth", users={"appliance": "right-password"}).start()
    try:
        kw = {}
        if username:
            pw = tmp_path / "pw"
            pw.write_text(password)
            kw = {"username": username, "password_file": str(pw)}
        out = output_factory(settings_for(broker, **kw))
        out.publish(alarm_event(1))
        wait_until(lambda: out.health().detail.startswith("not authorised"), what="refusal detail")
        h = out.health()
        assert not h.ok and h.pending == 2   # kept for when the credentials are fixed
    finally:
        broker.stop()


def test_no_broker_is_unreachable_and_keeps_events(tmp_path, output_factory):
    from tools.mosquitto import free_port
    out = output_factory(MqttSettings(host="127.0.0.1", port=free_port(), topic_prefix="x/y",
                                      reconnect_min_s=0.1, reconnect_max_s=0.3))
    out.publish(alarm_event(1))
    wait_until(lambda: out.health().detail.startswith("broker unreachable"), what="unreachable detail")
    assert not out.health().ok and out.health().pending == 2


def test_missing_password_file_is_a_config_error(tmp_path):
    s = MqttSettings(username="u", password_file=str(tmp_path / "nope"))
    out = MqttOutput(s, state_dir=tmp_path)
    with pytest.raises(OutputError, match=r"mqtt.password_file: cannot read .*nope"):
        out.start()
    with pytest.raises(OutputError, match="mqtt.topic_prefix"):
        MqttOutput(MqttSettings(topic_prefix="a/#"), state_dir=tmp_path)


def test_clean_stop_says_stopped_and_a_killed_daemon_leaves_offline(broker, tmp_path):
    prefix = "test/avail"
    s = settings_for(broker, prefix)
    out = MqttOutput(s, state_dir=tmp_path / "a")
    out.start()
    wait_until(lambda: out.health().ok, what="connect")
    out.stop()
    sub = Subscriber(broker, [f"{prefix}/availability"], client_id="a1")
    msgs = sub.wait_for(lambda m: len(m) >= 1)
    sub.close()
    assert msgs[0][1:] == (True, "stopped")
    # A daemon that dies without a word: the broker publishes the last will.
    code = (f"import sys,time; sys.path.insert(0, {str(ROOT)!r})\n"
            "from appliance.config import MqttSettings\nfrom appliance.outputs.mqtt import MqttOutput\n"
            f"o = MqttOutput(MqttSettings(host={broker.host!r}, port={broker.port}, topic_prefix={prefix!r}),"
            f" state_dir={str(tmp_path / 'b')!r})\n"
            "o.start()\nwhile not o.health().ok: time.sleep(0.02)\nprint('up', flush=True)\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=cleanup_env())
    assert proc.stdout.readline().strip() == b"up"
    sub = Subscriber(broker, [f"{prefix}/availability"], client_id="a2")
    sub.wait_for(lambda m: m and m[-1][2] == "online")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    msgs = sub.wait_for(lambda m: m[-1][2] == "offline", timeout=10)
    sub.close()
    assert msgs[-1][2] == "offline"


# ---------------------------------------------------------------------------------------------- commands
def test_commands_are_applied_once_and_bad_ones_rejected(broker, output_factory):
    s = settings_for(broker)
    p = s.topic_prefix
    # A retained command (left by a misconfigured client) would replay on every reconnect: refused, cleared.
    assert mosquitto_pub(broker, f"{p}/cmd/mute", '{"duration_s": 60}', retain=True).returncode == 0
    results = Subscriber(broker, [f"{s.topic_prefix}/cmd_result"], client_id="res")
    time.sleep(0.3)
    got = []
    out = output_factory(s, got.append)
    wait_until(lambda: out.health().ok, what="connect")
    good = [("ack", '{"id":"c1","by":"mum"}'), ("ack", '{"id":"c1","by":"mum"}'),   # QoS 1 redelivery
            ("mute", '{"duration_s": 600, "id": "c2"}'), ("mute", "300"), ("test", "PRESS"), ("unmute", "{}")]
    bad = [("mute", "{}"), ("mute", '{"duration_s": -5}'), ("mute", '{"duration_s": 1e9}'),
           ("mute", '{"duration_s": "NaN"}'), ("ack", '{"duration": 5}'), ("ack", "not json"),
           ("ack", "[1,2]"), ("reboot", "{}"), ("ack", '{"id": "bad id with spaces"}')]
    for name, payload in good + bad:
        assert mosquitto_pub(broker, f"{p}/cmd/{name}", payload).returncode == 0
    assert mosquitto_pub(broker, f"{p}/cmd/ack", b"\xff\xfe\x00").returncode == 0
    assert mosquitto_pub(broker, f"{p}/cmd/ack", "x" * (MAX_COMMAND_BYTES + 1)).returncode == 0
    n_bad = len(bad) + 3
    msgs = results.wait_for(lambda m: len(m) >= 5 + n_bad)
    results.close()
    assert [c["cmd"] for c in got] == ["ack", "mute", "mute", "test", "unmute"]
    assert got[0] == {"cmd": "ack", "source": "mqtt", "id": "c1", "by": "mum"}
    assert got[1]["duration_s"] == 600.0 and got[2]["duration_s"] == 300.0
    verdicts = [json.loads(x) for _, _, x in msgs]
    rejected = [v for v in verdicts if v["event"] == "command_rejected"]
    assert len(rejected) == n_bad and out.commands_rejected == n_bad
    errors = " | ".join(v["error"] for v in rejected)
    for fragment in ("needs `duration_s`", "not JSON", "unknown key", "unknown command", "not UTF-8",
                     f"at most {MAX_COMMAND_BYTES}", "retained command refused", "JSON object"):
        assert fragment in errors
    leftover = Subscriber(broker, [f"{p}/cmd/#"], client_id="leftover")
    time.sleep(0.5)
    assert leftover.messages() == []
    leftover.close()
    # Still alive and delivering after all that.
    out.publish(alarm_event(9))
    wait_until(lambda: out.health().ok and out.health().pending == 0, what="delivery after bad commands")


def test_on_command_failure_is_reported_not_fatal(broker, output_factory):
    s = settings_for(broker)

    def boom(cmd):
        raise RuntimeError("pipeline busy")

    out = output_factory(s, boom)
    wait_until(lambda: out.health().ok, what="connect")
    results = Subscriber(broker, [f"{s.topic_prefix}/cmd_result"], client_id="res2")
    time.sleep(0.3)
    mosquitto_pub(broker, f"{s.topic_prefix}/cmd/ack", "PRESS")
    msgs = results.wait_for(lambda m: len(m) >= 1)
    results.close()
    assert "not applied: pipeline busy" in json.loads(msgs[0][2])["error"]
    out.publish(alarm_event(2))
    wait_until(lambda: out.health().pending == 0, what="delivery after callback failure")


def test_broker_acl_decides_who_may_command(tmp_path, output_factory):
    prefix = "home/kid"
    acl = (f"user appliance\ntopic readwrite {prefix}/#\ntopic readwrite ha/#\n\n"
           f"user carer\ntopic write {prefix}/cmd/#\ntopic read {prefix}/#\n\n"
           f"user guest\ntopic read {prefix}/#\n")
    broker = Broker(tmp_path / "acl", users={"appliance": "a-pw", "carer": "c-pw", "guest": "g-pw"},
                    acl=acl).start()
    try:
        pw = tmp_path / "pw"
        pw.write_text("a-pw")
        got = []
        out = output_factory(settings_for(broker, prefix, username="appliance", password_file=str(pw)),
                             got.append)
        wait_until(lambda: out.health().ok, what="connect")
        mosquitto_pub(broker, f"{prefix}/cmd/mute", '{"duration_s":60,"by":"guest"}', user="guest")
        mosquitto_pub(broker, f"{prefix}/cmd/ack", '{"by":"carer"}', user="carer")
        wait_until(lambda: got, what="carer's ack")
        time.sleep(0.5)
        assert got == [{"cmd": "ack", "source": "mqtt", "by": "carer"}]
    finally:
        broker.stop()


def test_publish_refused_by_acl_is_not_delivered_and_is_kept(tmp_path, output_factory):
    # MQTT 5 lets the broker say "not authorised" in the PUBACK; the event must stay queued, not vanish.
    prefix = "home/locked"
    acl = f"user appliance\ntopic read {prefix}/#\ntopic readwrite ha/#\n"
    broker = Broker(tmp_path / "acl2", users={"appliance": "a-pw"}, acl=acl).start()
    try:
        pw = tmp_path / "pw"
        pw.write_text("a-pw")
        out = output_factory(settings_for(broker, prefix, username="appliance", password_file=str(pw)))
        wait_until(lambda: "connected" in out.health().detail, what="connect")
        out.publish(alarm_event(1))
        wait_until(lambda: out.health().detail.startswith("not authorised"), what="refusal noticed")
        h = out.health()
        assert not h.ok and "ACL" in h.detail and h.pending == 2 and out.delivered == 0
    finally:
        broker.stop()


@pytest.mark.parametrize("name,payload,expected", [
    ("ack", b"{}", {"cmd": "ack", "source": "mqtt"}),
    ("ack", b"PRESS", {"cmd": "ack", "source": "mqtt"}),
    ("test", b'  {"id": "t-1"}\n', {"cmd": "test", "source": "mqtt", "id": "t-1"}),
    ("mute", b"90.5", {"cmd": "mute", "source": "mqtt", "duration_s": 90.5}),
    ("mute", b'{"duration_s": 86400}', {"cmd": "mute", "source": "mqtt", "duration_s": 86400.0}),
])
def test_parse_command_accepts(name, payload, expected):
    assert parse_command(name, payload) == expected


@pytest.mark.parametrize("name,payload,retained,message", [
    ("mute", b'{"duration_s": 0}', False, "must be a number > 0"),
    ("mute", b'{"duration_s": true}', False, "must be a number"),
    ("mute", b'{"duration_s": 86401}', False, "<= 86400"),
    ("ack", b'{"duration_s": 5}', False, "unknown key"),
    ("ack", b"5", False, "JSON object"),
    ("ack", b'{"by": "' + b"x" * 80 + b'"}', False, "`by`"),
    ("ack", b"{}", True, "retained"),
    ("ack", b"", False, "empty payload"),
    ("ACK", b"", False, "unknown command"),
    ("ack", b"{" * (MAX_COMMAND_BYTES + 1), False, "bytes"),
])
def test_parse_command_rejects(name, payload, retained, message):
    with pytest.raises(CommandRejected, match=re.escape(message)):
        parse_command(name, payload, retained)
