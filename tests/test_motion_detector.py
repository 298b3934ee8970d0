"""The detector on camera-rate samples (the motion channel's 25 fps): the top of the clonic band is seen."""

import numpy as np
import pytest

from appliance.detect.detector import Detector, Monitor
from appliance.detect.synthetic import stream

ALL = [0, 1, 2, 3, 4, 5]


def first_alarm(events, fps, seed=0):
    m = Monitor()
    for s in stream(120, fps, events, seed=seed, noise_mps=0.01, jitter=0.1):
        for e in m.frame(s):
            if e["event"] == "alarm":
                return e["t"]
    return None


@pytest.mark.parametrize("f_hz", [7.5, 8.0])
def test_a_fast_clonus_at_camera_rate_alarms_within_8_s(f_hz):
    # Clonic jerks start at up to 7-8 Hz; the flow channel samples them at 25 fps. On the 16 Hz grid the
    # band stopped at 7.2 Hz and a steady 7.5 Hz clonus of 0.1 m/s was missed; the camera-rate grid (20 Hz)
    # reaches 8 Hz.
    t = first_alarm([("clonic", 60, 50, f_hz, f_hz, ALL, 0.1)], fps=25)
    assert t is not None and 60 < t <= 68


def test_camera_rate_input_switches_the_grid_and_depth_rate_input_does_not():
    for fps, grid, top in ((25, 20.0, 8.0), (10, 16.0, 4.5)):
        det = Detector()
        obs = [o for s in stream(20, fps, seed=1) if (o := det.update(s)) is not None]
        assert det.fs == grid and obs[-1].resolvable_band_hz[1] == pytest.approx(top, rel=0.02)


def test_quiet_sleep_at_camera_rate_raises_nothing():
    m = Monitor()
    events = [e for s in stream(120, 25, seed=3, noise_mps=0.01, jitter=0.1) for e in m.frame(s)]
    assert not [e for e in events if e["event"] in ("warning", "alarm")]
    assert np.isfinite(m.detector.input_fps()) and m.detector.fs == 20.0
