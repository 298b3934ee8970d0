"""The breathing estimator on synthetic `FrameSignals`: known sinusoidal and irregular breathing recovered at
5-30 fps, the stop of breathing seen, and the reasons when there is no estimate."""

import dataclasses
import math

import numpy as np
import pytest

from appliance.breathing import QUALITY_OK, BreathEstimate, BreathingEstimator
from appliance.core.signals import FrameSignals

# In the fast set (README, "Contributing"): every test once, at its cheapest rates; the full run has them all.
FAST = pytest.mark.fast

AREA = np.array([0.05, 0.05, 0.15, 0.15, 0.10, 0.10])
# How much of the chest's rise each region's mean shows (feet, middle: abdomen, head end: chest).
GAIN = np.array([0.0, 0.0, 0.6, 0.6, 1.0, 1.0])


def sample(t, vz, motion=0.002, valid=True, occupied=True):
    return FrameSignals(t=t, valid=valid, occupied=occupied, body_height_m=0.2, motion_mps=motion,
                        body_area_m2=float(AREA.sum()), region_vz=np.asarray(vz, float),
                        region_height=np.full(6, 0.1), region_area=AREA.copy() if occupied else np.zeros(6),
                        plane_residual_m=0.002,
                        valid_fraction=1.0, scale_correction=1.0)


class Chest:
    """Chest rise p2p(t) * (0.5 - 0.5 cos(phase(t))) with a rate that may drift; speeds by finite difference."""

    def __init__(self, rate_bpm, p2p_m, drift=0.0, jitter=0.0, seed=0):
        rng = np.random.default_rng(seed)
        self.dt = 0.01
        n = 40000
        tt = np.arange(n) * self.dt
        self.rate = rate_bpm / 60.0 * (1 + drift * np.sin(2 * np.pi * tt / 47.0))
        # Breath-to-breath irregularity: the rate wanders (smoothed noise) by `jitter`.
        w = np.convolve(rng.standard_normal(n), np.ones(300) / 300, "same") * math.sqrt(300)
        self.rate = self.rate * (1 + jitter * np.clip(w, -2.5, 2.5))
        self.p2p = p2p_m * (1 + 0.5 * drift * np.cos(2 * np.pi * tt / 31.0))
        self.phase = 2 * np.pi * np.cumsum(self.rate) * self.dt
        self.t = tt
        self.stop = math.inf

    def height(self, t):
        h = np.interp(t, self.t, self.p2p * (0.5 - 0.5 * np.cos(self.phase)))
        if t >= self.stop:
            h = np.interp(self.stop, self.t, self.p2p * (0.5 - 0.5 * np.cos(self.phase)))
        return h

    def mean_rate_bpm(self, t0, t1):
        sl = (self.t >= t0) & (self.t <= t1)
        return 60.0 * float(self.rate[sl].mean())


def feed(chest, fps, duration, noise_mps=0.0005, seed=1, gain=GAIN, est=None, start=0.0):
    """Feed the estimator irregularly timed samples of `chest` (+ white speed noise); returns the estimates."""
    rng = np.random.default_rng(seed)
    est = est or BreathingEstimator()
    out = []
    t_prev, h_prev = None, None
    k = 0
    while True:
        t = start + k / fps + rng.uniform(-0.15, 0.15) / fps
        k += 1
        if t > start + duration:
            break
        if rng.random() < 0.01:
            continue                      # a dropped frame
        h = chest.height(t)
        if t_prev is None:
            vz = np.zeros(6)
        else:
            vz = gain * (h - h_prev) / (t - t_prev) + rng.normal(0, noise_mps, 6)
        t_prev, h_prev = t, h
        e = est.update(sample(t, vz))
        if e is not None:
            out.append(e)
    return out


@pytest.mark.parametrize("fps", [pytest.param(5, marks=FAST), 10, 15, 30])
@pytest.mark.parametrize("rate", [8.0, 15.0, 30.0, 50.0])
def test_sinusoidal_breathing_rate_and_amplitude_recovered(fps, rate):
    chest = Chest(rate, 0.008)
    est = feed(chest, fps, 90.0)
    assert all(isinstance(e, BreathEstimate) for e in est)
    # One estimate per second of pipeline time.
    ts = [e.t for e in est]
    assert len(ts) >= 88 and max(np.diff(ts)) < 1.3
    late = [e for e in est if e.t >= 40.0]
    assert all(e.quality >= QUALITY_OK and e.reason is None and e.breathing for e in late), \
        [(e.t, e.quality, e.reason, e.breathing) for e in late if not e.breathing or e.quality < QUALITY_OK]
    err = [abs(e.rate_bpm - rate) for e in late]
    assert np.median(err) <= 0.5 and max(err) <= 1.0, err
    # The amplitude is the strongest region's (the chest's) peak-to-trough rise: 8 mm.
    amps = [e.amp_mm for e in late]
    assert 6.8 <= np.median(amps) <= 8.6, amps


@pytest.mark.parametrize("fps", [pytest.param(5, marks=FAST), 12, 25])
def test_irregular_breathing_rate_follows_the_windowed_true_rate(fps):
    chest = Chest(14.0, 0.006, drift=0.15, jitter=0.08, seed=fps)
    est = feed(chest, fps, 240.0, noise_mps=0.001, seed=fps)
    late = [e for e in est if e.t >= 40.0]
    good = [e for e in late if e.quality >= QUALITY_OK]
    assert len(good) >= 0.8 * len(late)
    err = np.array([abs(e.rate_bpm - chest.mean_rate_bpm(e.t - 30.0, e.t)) for e in good])
    assert np.median(err) <= 1.0 and np.percentile(err, 90) <= 2.0, (np.median(err), np.percentile(err, 90))


@pytest.mark.parametrize("fps", [pytest.param(5, marks=FAST), 10, 30])
def test_breathing_stops_is_seen_with_the_last_breath_time(fps):
    chest = Chest(15.0, 0.008)
    chest.stop = 60.0
    est = feed(chest, fps, 110.0, noise_mps=0.001)
    before = [e for e in est if 35.0 <= e.t < 60.0]
    assert all(e.breathing for e in before)
    after = [e for e in est if e.t >= 75.0]
    assert all(e.breathing is False for e in after), [(e.t, e.breathing) for e in after if e.breathing]
    # What the apnoea watch counts from: the last breath, within a breath period of the true stop.
    lasts = {round(e.last_breath_t, 1) for e in after}
    assert len(lasts) == 1 and 55.0 <= lasts.pop() <= 64.0


@FAST
def test_opposite_phase_chest_and_abdomen_still_count_as_breathing_motion():
    # Obstructive apnoea (paradoxical motion) moves the torso: motion cannot tell it from breathing.
    chest = Chest(12.0, 0.008)
    est = feed(chest, 10, 80.0, gain=np.array([0, 0, -0.8, -0.8, 1.0, 1.0]))
    late = [e for e in est if e.t >= 40.0]
    assert all(e.breathing and e.quality >= QUALITY_OK for e in late)
    assert max(abs(e.rate_bpm - 12.0) for e in late) <= 1.0


@FAST
def test_warming_up_moving_out_of_bed_and_invalid_frames_reasons():
    est = BreathingEstimator()
    chest = Chest(15.0, 0.008)
    first = feed(chest, 10, 5.0, est=est)
    assert all(e.reason == "warming-up" and e.breathing is None and e.quality == 0.0 for e in first)
    feed(chest, 10, 55.0, est=est, start=5.0)
    assert est.last.breathing and est.last.quality >= QUALITY_OK
    # Movement: body speed far above the minute's floor (judged on the last second's median: from 0.5 s on).
    out = [est.update(sample(60.0 + i / 10, np.full(6, 0.2), motion=0.3)) for i in range(1, 40)]
    out = [e for e in out if e is not None and e.t > 60.8]
    assert out and all(e.reason == "moving" and e.breathing is None and e.rate_bpm is None for e in out)
    # Nobody in the bed.
    out = [est.update(sample(64.0 + i / 10, np.zeros(6), occupied=False)) for i in range(1, 30)]
    out = [e for e in out if e is not None and e.t > 65.5]
    assert out and all(e.reason == "out-of-bed" and e.breathing is None for e in out)
    # A run of invalid frames longer than a glitch.
    out = [est.update(sample(67.0 + i / 10, np.full(6, np.nan), valid=False)) for i in range(1, 30)]
    out = [e for e in out if e is not None]
    assert out and all(e.reason == "invalid-frames" and e.breathing is None for e in out)


@FAST
def test_a_single_glitch_frame_does_not_restart_the_window():
    # Bug: one invalid frame (the core's periodic re-check, a garbage frame) restarted the still stretch,
    # so breathing that stopped just before it was counted from the glitch: a late apnoea alarm.
    chest = Chest(15.0, 0.008)
    chest.stop = 50.0
    est = BreathingEstimator()
    feed(chest, 10, 55.0, est=est)
    est.update(sample(55.05, np.full(6, np.nan), valid=False))
    est.update(sample(55.15, np.full(6, np.nan)))        # the frame after: no speed yet
    out = feed(chest, 10, 30.0, est=est, start=55.2)
    last = out[-1]
    assert last.breathing is False and last.last_breath_t < 55.0, last


@FAST
def test_a_body_below_the_cores_occupancy_area_still_breathes():
    # A child (or a body the depth flattens under a duvet) covers less than the core's 0.2 m2 occupancy area:
    # its torso is still there to watch; 'out-of-bed' only when the body is (nearly) gone.
    chest = Chest(30.0, 0.005)
    est = BreathingEstimator()
    rng = np.random.default_rng(3)
    small = np.array([0.0, 0.0, 0.04, 0.04, 0.03, 0.03])
    h_prev = None
    for k in range(600):
        t = k / 10
        h = chest.height(t)
        vz = np.zeros(6) if h_prev is None else GAIN * (h - h_prev) / 0.1 + rng.normal(0, 0.0005, 6)
        h_prev = h
        s = dataclasses.replace(sample(t, vz, occupied=False), region_area=small)
        est.update(s)
    e = est.last
    assert e.reason is None and e.breathing and abs(e.rate_bpm - 30.0) <= 1.0, e


@FAST
def test_the_written_out_filter_is_scipys_and_scipy_is_not_imported():
    import subprocess
    import sys

    from scipy.signal import butter, sosfiltfilt

    from appliance.breathing.estimator import DEFAULT_SOS, _sos_zi, filtfilt
    sos = butter(2, [0.1, 1.2], btype="band", fs=5.0, output="sos")
    assert np.allclose(sos, DEFAULT_SOS, rtol=0, atol=1e-15)
    x = np.random.default_rng(0).standard_normal((150, 6)).cumsum(axis=0)
    assert np.allclose(filtfilt(DEFAULT_SOS, _sos_zi(DEFAULT_SOS), x, 15), sosfiltfilt(sos, x, axis=0, padlen=15),
                       rtol=0, atol=1e-10)
    # The daemon does not load scipy for the estimator (~70 MB of RSS, bench/breathing_cost.py).
    code = ("import sys, appliance.analysis, appliance.breathing; b = appliance.breathing.BreathingEstimator(); "
            "print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out



def _sigh_then(rate_bpm, p2p_m, t_sigh, factor, pause_s, after):
    """Heights (t, h) of raised-cosine breaths of `p2p_m`; the first breath from `t_sigh` is a sigh (`factor`
    x deeper, 1.4 x longer, then a pause of `pause_s`), the breaths after it `after` x the depth before."""
    period = 60.0 / rate_bpm
    tt = np.arange(0.0, 200.0, 0.01)
    h = np.zeros_like(tt)
    s, sighed = 0.0, False
    while s < tt[-1]:
        if not sighed and s >= t_sigh:
            dur, depth, gap, sighed = 1.4 * period, factor * p2p_m, pause_s, True
        else:
            dur, depth, gap = period, p2p_m * (after if sighed else 1.0), 0.0
        m = (tt >= s) & (tt < s + dur)
        h[m] = depth * (0.5 - 0.5 * np.cos(2 * np.pi * (tt[m] - s) / dur))
        s += dur + gap
    return tt, h


@FAST
def test_a_sigh_does_not_raise_the_breath_size_that_later_breaths_are_judged_by():
    # The sleeper shifts (60-61.5 s: movement restarts the still stretch) and sighs as she settles: 3 x
    # deeper, longer, then an 8 s pause, so the first short windows after the movement hold little but the
    # sigh. A hypopnoea follows (breaths at 30 % of the depth before, the simulator's 25-35 %): breathing
    # goes on, so no apnoea, and breathing is seen once the windows hold the shallow breaths.
    tt, hh = _sigh_then(12.0, 0.004, 63.5, 3.0, 8.0, 0.3)
    rng = np.random.default_rng(2)
    est, out, t_prev, h_prev = BreathingEstimator(), [], None, None
    for k in range(180 * 8):
        t = k / 8 + rng.uniform(-0.15, 0.15) / 8
        h = float(np.interp(t, tt, hh))
        vz = np.zeros(6) if t_prev is None else GAIN * (h - h_prev) / (t - t_prev) + rng.normal(0, 0.0005, 6)
        t_prev, h_prev = t, h
        e = est.update(sample(t, vz, motion=0.05 if 60.0 <= t < 61.5 else 0.002))
        if e is not None:
            out.append(e)
    assert all(e.breathing for e in out if 40.0 <= e.t < 60.0)
    apnoea = [(round(e.t), round(e.last_breath_t, 1)) for e in out if e.breathing is False
              and e.t - e.last_breath_t >= 20.0]
    assert not apnoea
    late = [e for e in out if e.t >= 110.0]
    assert late and all(e.breathing for e in late), [(round(e.t), e.breathing) for e in late if not e.breathing]
