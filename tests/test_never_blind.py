"""Never blind: under harsh monocular-depth errors, a seizure shaking the bed and a thick duvet, the core keeps
analysing every usable frame and raises 'camera-moved' only when the camera moved.

Recordings are drawn bedrooms (`room="random"`) at depth-error envelope level 1.5 (beyond the envelope);
before this rule a suspect frame (median |mattress height| > 3 cm for 1 s) was withheld and re-calibration
waited for two agreeing fits: every seizure recording raised 'camera-moved', one was blind 72 % of the time.
"""

import math

import numpy as np
import pytest

from appliance.core import CoreMonitor
from appliance.sim import Simulation


def run_core(sim):
    mon = CoreMonitor(sim.intrinsics)
    sigs, events, doubted_valid = [], [], 0
    for f in sim.frames():
        s, ev = mon.step(f.depth, f.t)
        sigs.append(s)
        events += ev
        doubted_valid += int(mon.in_doubt and s.valid)
    return mon, sigs, events, doubted_valid


def withheld_share(sigs):
    """Share of frames after the first valid one that the core withheld from the detector."""
    first = next(i for i, s in enumerate(sigs) if s.valid)
    rest = sigs[first:]
    return sum(not s.valid for s in rest) / len(rest)


@pytest.mark.parametrize("scenario,seed", [("hypermotor", 11), ("gtcs", 12), ("clonic", 13)])
def test_no_camera_moved_and_no_blindness_in_seizures_beyond_the_envelope(scenario, seed):
    sim = Simulation(scenario, seed=seed, duration_s=75.0, fps=8.0, room="random", noise_level=1.5, blanket=True)
    mon, sigs, events, _ = run_core(sim)
    kinds = [(e["event"], e["kind"]) for e in events]
    assert ("fault", "camera-moved") not in kinds and ("fault", "no-plane") not in kinds
    assert mon.calibration is not None
    assert withheld_share(sigs) <= 0.01


def test_a_doubted_frame_still_reaches_the_detector():
    """Depth flicker beyond the envelope puts the plane in doubt; those frames are analysed all the same."""
    sim = Simulation("quiet", seed=21, duration_s=40.0, fps=8.0, room="random", noise_level=1.5)
    mon, sigs, events, doubted_valid = run_core(sim)
    assert doubted_valid > 0, "the recording never put the plane in doubt: the test shows nothing"
    assert ("fault", "camera-moved") not in [(e["event"], e["kind"]) for e in events]
    assert withheld_share(sigs) <= 0.01


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_a_real_bump_in_a_drawn_bedroom_is_followed_within_10_s(seed):
    """A knock of 2-6 deg: when the image shifted, 'camera-moved' within 6 s and a re-calibration within 10 s
    of the knock; when it did not (a knock that mostly rolls a wide lens), the plane is re-fitted once it
    settles, or it stayed within the moved-camera tolerance of the truth. Never a long blindness."""
    sim = Simulation("camera-bump", seed=seed, duration_s=45.0, fps=8.0, room="random", noise_level=1.0)
    bump = next(e for e in sim.script.events if e["kind"] == "camera-bump")
    mon, sigs, events, _ = run_core(sim)
    moved = [e for e in events if e["event"] == "fault" and e["kind"] == "camera-moved"]
    assert len(moved) <= 1 and all(bump["start"] <= e["t"] <= bump["start"] + 6.0 for e in moved)
    recal = [e for e in events if e["event"] == "calibrated" and e["t"] >= bump["start"]
             and e.get("reason") in ("camera-moved", "refresh")]
    if moved:
        assert recal and recal[0]["t"] <= bump["start"] + 10.0
    truth = sim.camera_segments[-1]
    assert mon.calibration is not None
    ang = math.degrees(math.acos(min(1.0, float(np.dot(mon.calibration.normal, truth["plane_normal"])))))
    assert ang <= mon.params.moved_angle_deg + 0.5
    after = [s for s in sigs if s.t > (recal[0]["t"] if recal else bump["start"]) + 0.5]
    assert sum(s.valid for s in after) >= 0.99 * len(after)
    moving = [s for s in sigs if s.valid and math.isfinite(s.motion_mps) and s.motion_mps > 0.08]
    assert len(moving) <= 0.02 * len(sigs)   # the knock is at most a short movement, never a long one
