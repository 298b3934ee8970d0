"""An event the broker will not take (larger than its Maximum Packet Size) cannot block every later one: it is
set aside (a fault) and sent again without its features; before, the connection flapped forever and nothing
behind it was delivered (a real Mosquitto with max_packet_size)."""

import json
import time

from appliance.outputs.mqtt import MqttOutput
from tests.helpers import wait_until
from tests.test_mqtt import alarm_event, settings_for
from tools.mosquitto import Broker, Subscriber


def test_an_event_too_large_for_the_broker_is_sent_without_features_and_blocks_nothing(tmp_path):
    b = Broker(tmp_path / "broker")
    b.conf.write_text(b.conf.read_text() + "max_packet_size 2000\n")
    b.start()
    s = settings_for(b)
    sub = Subscriber(b, [f"{s.topic_prefix}/event"], client_id="check")
    time.sleep(0.3)
    out = MqttOutput(s, state_dir=tmp_path / "state")
    out.start()
    try:
        big = alarm_event(1)
        big["features"] = {"note": "y" * 5000}
        out.publish(big)
        out.publish(alarm_event(2, kind="hypermotor"))
        msgs = sub.wait_for(lambda m: len(m) >= 2, timeout=10)
        got = {json.loads(p)["seq"]: json.loads(p) for _, _, p in msgs}
        assert got[2]["kind"] == "hypermotor"
        assert got[1]["truncated"] and got[1]["features"] == {} and got[1]["event"] == "alarm"
        wait_until(lambda: len(out.outbox) == 0, 5, "outbox drained")
        h = out.health()
        assert not h.ok and "set aside" in h.detail and "at most 2000" in h.detail
    finally:
        out.stop(timeout=2)
        sub.close()
        b.stop()
