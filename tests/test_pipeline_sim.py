"""The real daemon (real Analyzer) on the simulated bedroom: a seizure raises the alarm, and its clip replays to it."""

from appliance import config
from appliance.capture import sim_source
from appliance.clips import list_clips
from appliance.daemon import Pipeline
from appliance.recording import open_recording
from appliance.replay import replay_recording
from tests.helpers.pipeline import ListOutput


def test_simulated_seizure_alarms_and_its_clip_replays_to_the_same_alarm(tmp_path):
    s = config.from_dict({"general": {"state_dir": str(tmp_path / "state")}, "http": {"enabled": False},
                          "camera": {"fps": 10.0}, "clips": {"pre_s": 30.0, "post_s": 10.0}}, source="<test>")
    speed = 50.0   # as fast as the CPU allows: lossless, like `nocturne demo`
    src = sim_source(s, speed=speed, scenario="gtcs", seed=0, duration_s=55.0, seizure_at_s=10.0)
    out = ListOutput()
    p = Pipeline(s, source=src, outputs=[out], speed=speed, lossless=True)
    summary = p.run_until_finished(timeout_s=300.0)
    assert p.finished.is_set(), "the simulated night did not end"
    assert summary["alarms"] and summary["drops"] == {"frame": 0, "core": 0}
    events = [e["event"] for e in out.events]
    assert events[0] == "calibrated" and "alarm" in events, out.events
    alarm = next(e for e in out.events if e["event"] == "alarm")
    # The kind is named, but not asserted exactly: the classifier's labels are unreliable (docs/detector.md), and
    # since the whole-bed rectangle this GTCS is named "clonic" (its tonic phase is short and lying still).
    assert 10.0 < alarm["t"] < 55.0 and alarm["kind"] in ("tonic-clonic", "clonic", "hypermotor")
    assert 0 < alarm["confidence"] <= 1
    assert p.frame_q.drops.total + p.core_q.drops.total == 0   # lossless: the source waited for the stages
    assert p.stages["analysis"].rate.total == p.frame_q.puts.total
    clips = list_clips(tmp_path / "state" / "clips")
    clip = None
    for c in clips:   # the clip that holds the alarm (a later warning may start another)
        rec = open_recording(c["path"])
        if rec.t[0] <= alarm["t"] <= rec.t[-1]:
            clip = c
            break
    assert clip is not None, [c["name"] for c in clips]
    assert rec.streams == ()
    assert clip["meta"]["trigger"]["event"] in ("warning", "alarm")
    replayed = replay_recording(clip["path"], s).events
    alarms = [e for e in replayed if e["event"] == "alarm"]
    # The clip starts pre_s before the first warning, so the detector's window lacks the night before the
    # onset; the alarm is reproduced (same episode, close in time), its kind may be named from less context.
    assert alarms, [(e["event"], e.get("kind")) for e in replayed]
    print("live alarm", alarm["t"], alarm["kind"], "clip replay alarm", alarms[0]["t"], alarms[0]["kind"])
    assert abs(alarms[0]["t"] - alarm["t"]) < 15.0
