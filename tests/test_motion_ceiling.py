"""A camera above the bed: the flow cannot see vertical motion under it, the depth keyframes can."""

import json

import pytest

from appliance.replay import replay_recording
from appliance.sim import simulate


@pytest.mark.slow
def test_thrashing_seen_from_the_ceiling_alarms_with_flow_and_sparse_depth(tmp_path):
    # Ceiling camera pitched 75 deg down: the flow measures no pixel of four of the six regions (rays along
    # the vertical there). Those regions used to report 0 m/s, so the thrashing path saw 2 of 6 regions
    # moving and this seizure only warned; with the keyframes' depth speeds there it alarms.
    rec = simulate("hypermotor", tmp_path / "rec", seed=1003, seconds=75.0, fps=25.0, res=(160, 120),
                   tilt_deg=15.0, placement="ceiling", blanket=False, gray=True)
    truth = json.loads((rec / "truth.json").read_text())
    sz = next(e for e in truth["events"] if e.get("seizure"))
    r = replay_recording(rec, keyframe_fps=3.0, progress=False)
    alarms = [e for e in r.events if e["event"] == "alarm"]
    assert alarms, [(e["t"], e["event"], e.get("kind")) for e in r.events]
    first = alarms[0]
    assert sz["start"] < first["t"] <= sz["start"] + 15.0
    assert first["kind"] == "hypermotor"
