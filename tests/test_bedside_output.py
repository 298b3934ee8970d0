"""BedsideOutput: alarm-bus events -> unit over a real pty; the unit's buttons -> on_command exactly once."""

import time

import pytest

from appliance.config import BedsideSettings
from appliance.outputs.base import Output
from appliance.outputs.bedside import BedsideOutput, event_to_messages
from firmware_bridge import messages as M
from firmware_bridge.ptyrelay import PtyRelay
from firmware_bridge.unitproc import UnitProcess
from tests.helpers import wait_for

pytestmark = pytest.mark.timeout(90)



@pytest.mark.parametrize("event, expect", [
    ({"event": "alarm", "seq": 5, "kind": "tonic-clonic"}, (M.H_ALARM, dict(level=2, kind=1, event_seq=5))),
    ({"event": "warning", "seq": 6, "kind": "hypermotor"}, (M.H_ALARM, dict(level=1, kind=2, event_seq=6))),
    ({"event": "alarm", "seq": 7, "kind": "something-new"}, (M.H_ALARM, dict(level=2, kind=0, event_seq=7))),
    ({"event": "ack", "seq": 8}, (M.H_CLEAR, dict(target=1, reason=2, event_seq=8))),
    ({"event": "mute", "seq": 9}, (M.H_CLEAR, dict(target=1, reason=3, event_seq=9))),
    ({"event": "clear", "seq": 10}, (M.H_CLEAR, dict(target=1, reason=1, event_seq=10))),
    ({"event": "fault", "seq": 11, "kind": "camera-lost"}, (M.H_FAULT, dict(kind=1, event_seq=11))),
    ({"event": "fault_clear", "seq": 12}, (M.H_CLEAR, dict(target=2, reason=1, event_seq=12))),
    ({"event": "test", "seq": 13}, (M.H_TEST, dict(pattern=2, duration_ds=30, event_seq=13))),
    ({"event": "unmute", "seq": 14, "state": "ALARM", "kind": "tonic-clonic"},
     (M.H_ALARM, dict(level=2, kind=1, event_seq=14))),
    ({"event": "unmute", "seq": 15, "state": "OK"}, None),
    ({"event": "calibrated", "seq": 16}, None),
])
def test_event_mapping(event, expect):
    got = event_to_messages(event, M)
    assert got == ([] if expect is None else [expect])
    for mtype, fields in got:
        M.encode(M.Message(mtype, 1, **fields))       # every mapped message is encodable


@pytest.fixture
def rig(tmp_path):
    relay = PtyRelay(str(tmp_path / "nocturne-bedside"), seed=3).start()
    unit = UnitProcess(relay.unit_path)
    assert unit.wait_for("READY", 10)
    commands = []
    out = BedsideOutput(BedsideSettings(enabled=True, port=relay.link_path, link_lost_s=2.0, volume=60),
                        on_command=commands.append)
    yield relay, unit, out, commands
    out.stop()
    unit.stop()
    relay.stop()


def test_alarm_to_unit_and_buttons_to_on_command_once(rig):
    relay, unit, out, commands = rig
    assert isinstance(out, Output) and out.name == "bedside"
    assert not out.health().ok                                    # not started
    out.start()
    assert wait_for(lambda: out.health().ok, 5), out.health()
    assert unit.wait_for("BUZZER", 2, pattern="off", volume="60")  # CONFIG arrived with the handshake
    mark = unit.mark()
    t0 = time.monotonic()
    out.publish({"seq": 31, "event": "alarm", "state": "ALARM", "kind": "tonic-clonic", "source": "detector"})
    sound = unit.wait_for("STATE", 2, since=mark, pattern="alarm", event_seq="31")
    assert sound is not None and sound.t - t0 < 0.2
    unit.command("press ack")
    assert wait_for(lambda: len(commands) == 1, 3)
    time.sleep(1.0)
    assert len(commands) == 1
    cmd = commands[0]
    assert (cmd["cmd"], cmd["source"], cmd["action"], cmd["alarm_seq"]) == ("ack", "bedside", "press", 31)
    assert unit.find("STATE", since=mark, pattern="off")
    # The pipeline applies the ack and publishes it: the unit is told too (already quiet: stays quiet).
    out.publish({"seq": 32, "event": "ack", "state": "OK", "kind": "tonic-clonic", "source": "bedside"})
    # Mute button with a warning sounding: a mute command with the configured duration.
    mark = unit.mark()
    out.publish({"seq": 33, "event": "warning", "state": "WARNING", "kind": "hypermotor"})
    assert unit.wait_for("STATE", 2, since=mark, pattern="warning", event_seq="33")
    unit.command("press mute")
    assert wait_for(lambda: len(commands) == 2, 3)
    assert commands[1]["cmd"] == "mute" and commands[1]["duration_s"] == 1800.0
    assert commands[1]["alarm_seq"] == 33
    assert out.health().pending == 0


def test_alarm_from_another_output_ack_silences_unit(rig):
    relay, unit, out, commands = rig
    out.start()
    assert wait_for(lambda: out.health().ok, 5)
    mark = unit.mark()
    out.publish({"seq": 40, "event": "alarm", "state": "ALARM", "kind": "tonic-clonic"})
    assert unit.wait_for("STATE", 2, since=mark, pattern="alarm")
    out.publish({"seq": 41, "event": "ack", "state": "OK", "kind": "tonic-clonic", "source": "mqtt"})
    assert unit.wait_for("STATE", 2, since=mark, pattern="off")
    assert commands == []                         # an ack that came from MQTT is not echoed back as a command


def test_health_follows_the_unit_and_a_rebooted_unit_gets_the_alarm_again(rig):
    relay, unit, out, commands = rig
    out.start()
    assert wait_for(lambda: out.health().ok, 5)
    out.publish({"seq": 50, "event": "fault", "state": "FAULT", "kind": "camera-lost"})
    out.publish({"seq": 51, "event": "alarm", "state": "ALARM", "kind": "tonic-clonic"})
    assert unit.wait_for("STATE", 2, pattern="alarm", event_seq="51")
    unit.proc.kill()
    unit.proc.wait(5)
    assert wait_for(lambda: not out.health().ok, 4), "link loss not reported"
    assert "silent" in out.health().detail
    fresh = UnitProcess(relay.unit_path)
    try:
        assert wait_for(lambda: out.health().ok, 6), out.health()
        # Resync: the new unit sounds the unacknowledged alarm, and knows about the fault.
        assert fresh.wait_for("STATE", 3, pattern="alarm", event_seq="51")
        assert fresh.wait_for("LED", 3, name="amber", state="on")
        out.publish({"seq": 52, "event": "clear", "state": "FAULT", "kind": "tonic-clonic"})
        assert fresh.wait_for("STATE", 3, pattern="fault")
    finally:
        fresh.stop()


def test_unplugged_at_start_reports_not_ok_and_recovers(rig):
    relay, unit, out, commands = rig
    relay.unplug()
    out.start()
    time.sleep(0.5)
    h = out.health()
    assert not h.ok and "cannot open" in h.detail and relay.link_path in h.detail
    out.publish({"seq": 60, "event": "alarm", "state": "ALARM", "kind": "tonic-clonic"})
    assert out.health().pending >= 1
    relay.replug()
    assert wait_for(lambda: out.health().ok, 8), out.health()
    assert unit.wait_for("STATE", 3, pattern="alarm", event_seq="60")


@pytest.mark.parametrize("kw, key", [(dict(heartbeat_s=3.0), "failsafe_s"), (dict(link_lost_s=1.0), "link_lost_s")])
def test_timings_that_would_flap_are_refused(kw, key):
    from appliance.errors import ConfigError
    with pytest.raises(ConfigError, match="bedside." + key):
        BedsideOutput(BedsideSettings(enabled=True, **kw))
