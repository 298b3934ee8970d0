"""Scripted timelines for the alarm state machine (pure, injected clock): latching, ack, auto-clear, mute, faults."""

import pytest

from appliance.detect.alarm import AlarmConfig, Command, Fault, displayed, initial_state, step
from appliance.detect.detector import Observation


def obs(t, level="none", kind=None, moving=False, conf=0.8):
    return Observation(t=t, level=level, kind=kind, confidence=conf if level != "none" else 0.0,
                       features={"rhythmicity": 0.9}, fired=("rhythmicity",) if level != "none" else (),
                       moving=moving)


def run(script, config=None):
    """Apply (now, input) pairs; return the final state and [(t, event, state, kind)]."""
    st = initial_state(config or AlarmConfig(auto_clear_s=60.0, mute_max_s=600.0))
    log = []
    for now, inp in script:
        st, acts = step(st, inp, now)
        log += [(a["t"], a["event"], a["state"], a["kind"]) for a in acts]
    return st, log


def seizure(t0, t1, kind="clonic", warn_for=3.0):
    """Observations every 0.5 s: warning for `warn_for` s, then alarm until t1."""
    out, t = [], t0
    while t < t1:
        out.append((t, obs(t, "warning" if t < t0 + warn_for else "alarm", kind, moving=True)))
        t += 0.5
    return out


def still(t0, t1, moving=False):
    out, t = [], t0
    while t < t1:
        out.append((t, obs(t, moving=moving)))
        t += 0.5
    return out


def test_warning_then_alarm_latches_through_stillness_until_auto_clear():
    st, log = run(still(0, 10) + seizure(10, 70) + still(70, 200))
    assert log[0] == (10.0, "warning", "WARNING", "clonic")
    assert log[1] == (13.0, "alarm", "ALARM", "clonic")
    # Latched: still for 60 s (auto_clear_s) after 70 s, cleared at 130 s, not before.
    assert log[2] == (130.0, "clear", "OK", "clonic")
    assert len(log) == 3 and st.state == "OK"


def test_alarm_event_carries_kind_confidence_and_fired_features():
    st = initial_state()
    st, acts = step(st, obs(5.0, "alarm", "tonic-clonic", moving=True, conf=0.91), 5.0)
    (a,) = acts
    assert a["event"] == "alarm" and a["kind"] == "tonic-clonic" and a["confidence"] == pytest.approx(0.91)
    assert a["features"]["fired"] == ["rhythmicity"] and a["features"]["rhythmicity"] == 0.9
    assert a["state"] == "ALARM" and a["t"] == 5.0


def test_movement_after_seizure_postpones_auto_clear():
    # Stillness interrupted by movement at 100 s restarts the 60 s count.
    script = seizure(10, 70) + still(70, 100) + still(100, 102, moving=True) + still(102, 200)
    _, log = run(script)
    assert log[-1] == (162.0, "clear", "OK", "clonic")


def test_missing_observations_are_not_stillness():
    # Observations stop at 70 s (camera lost); ticks alone never auto-clear the alarm.
    script = seizure(10, 70) + [(t, None) for t in range(70, 400, 5)]
    st, log = run(script)
    assert st.state == "ALARM" and [e[1] for e in log] == ["warning", "alarm"]
    # When observations return, stillness is counted from then on.
    _, log2 = run(script + still(400, 470))
    assert log2[-1] == (460.0, "clear", "OK", "clonic")


def test_ack_clears_and_same_episode_does_not_realarm_but_next_one_does():
    script = seizure(10, 30) + [(30.2, Command("ack", source="bedside"))] + seizure(30.5, 60) \
        + still(60, 62) + seizure(100, 120, kind="hypermotor")
    st, log = run(script)
    assert [e[1:] for e in log] == [("warning", "WARNING", "clonic"), ("alarm", "ALARM", "clonic"),
                                    ("ack", "OK", "clonic"), ("warning", "WARNING", "hypermotor"),
                                    ("alarm", "ALARM", "hypermotor")]
    assert st.state == "ALARM"


def test_warning_clears_when_detector_goes_quiet():
    script = [(1.0, obs(1.0, "warning", "clonic", moving=True)), (2.0, obs(2.0, moving=True))]
    _, log = run(script)
    assert [e[1:] for e in log] == [("warning", "WARNING", "clonic"), ("clear", "OK", "clonic")]


def test_mute_suppresses_detector_expires_and_then_alarms_on_ongoing_seizure():
    script = [(0.0, Command("mute", duration_s=30.0, source="mqtt"))] + seizure(10, 50)
    st, log = run(script)
    assert log[0] == (0.0, "mute", "MUTED", "mute")
    assert log[1] == (30.0, "unmute", "OK", "expired")
    assert log[2] == (30.0, "alarm", "ALARM", "clonic")
    assert st.state == "ALARM"


def test_mute_is_capped_at_mute_max_and_unmute_command_ends_it():
    st, log = run([(0.0, Command("mute", duration_s=10_000.0))])
    assert st.muted_until == 600.0
    st, log = run([(0.0, Command("mute", duration_s=100.0)), (5.0, Command("unmute"))])
    assert log[-1] == (5.0, "unmute", "OK", "command") and st.state == "OK"
    with pytest.raises(ValueError, match="duration_s"):
        run([(0.0, Command("mute", duration_s=-1.0))])


def test_mute_during_alarm_acknowledges_it_first():
    script = seizure(10, 20) + [(20.0, Command("mute", duration_s=60.0))] + seizure(20.5, 40)
    st, log = run(script)
    assert [e[1:] for e in log][-2:] == [("ack", "OK", "clonic"), ("mute", "MUTED", "mute")]
    assert st.state == "MUTED"


def test_fault_never_hides_a_latched_alarm_and_shows_after_it_clears():
    script = seizure(10, 30) + [(31.0, Fault("camera-moved"))] + still(31.5, 32) \
        + [(33.0, Command("ack"))]
    st, log = run(script)
    assert log[2] == (31.0, "fault", "ALARM", "camera-moved")
    assert log[3] == (33.0, "ack", "FAULT", "clonic")
    st, acts = step(st, Fault("camera-moved", active=False), 40.0)
    assert acts[0]["event"] == "fault_clear" and acts[0]["state"] == "OK"


def test_warning_outranks_fault_and_fault_shows_when_nothing_more_urgent():
    script = [(0.0, Fault("bedside-lost")), (1.0, obs(1.0, "warning", "clonic", moving=True)),
              (2.0, obs(2.0))]
    st, log = run(script)
    assert [e[1:3] for e in log] == [("fault", "FAULT"), ("warning", "WARNING"), ("clear", "FAULT")]


def test_fault_during_mute_is_published_and_shows_when_mute_ends():
    script = [(0.0, Command("mute", duration_s=30.0)), (5.0, Fault("camera-lost")), (31.0, None)]
    st, log = run(script)
    assert log[1] == (5.0, "fault", "MUTED", "camera-lost")
    assert log[2] == (31.0, "unmute", "FAULT", "expired")
    assert st.state == "FAULT"


def test_repeated_fault_and_unknown_clear_emit_nothing():
    st, log = run([(0.0, Fault("camera-moved")), (1.0, Fault("camera-moved")),
                   (2.0, Fault("model-error", active=False))])
    assert len(log) == 1 and st.faults == ("camera-moved",)


def test_two_faults_clear_independently():
    st, log = run([(0.0, Fault("camera-moved")), (1.0, Fault("bed-empty")),
                   (2.0, Fault("camera-moved", active=False))])
    assert st.state == "FAULT" and st.faults == ("bed-empty",)


def test_test_command_changes_nothing_but_emits_event():
    st, log = run(seizure(0, 10) + [(10.0, Command("test", source="http"))])
    assert log[-1] == (10.0, "test", "ALARM", "test") and st.state == "ALARM"


def test_unknown_command_and_input_are_rejected():
    st = initial_state()
    with pytest.raises(ValueError, match="command"):
        step(st, Command("snooze"), 0.0)
    with pytest.raises(TypeError):
        step(st, "alarm", 0.0)


def test_displayed_precedence():
    base = initial_state()
    from dataclasses import replace
    assert displayed(replace(base, faults=("x",))) == "FAULT"
    assert displayed(replace(base, faults=("x",), muted_until=5.0)) == "MUTED"
    assert displayed(replace(base, faults=("x",), warning_kind="clonic")) == "WARNING"
    assert displayed(replace(base, faults=("x",), warning_kind="c", alarm_kind="c")) == "ALARM"


def test_alarm_config_from_settings():
    from appliance.config import AlarmSettings
    cfg = AlarmConfig.from_settings(AlarmSettings(auto_clear_s=30.0, mute_max_s=900.0))
    assert cfg.auto_clear_s == 30.0 and cfg.mute_max_s == 900.0
