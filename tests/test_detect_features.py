"""Detector features and front end on synthetic signal streams: frequencies, extent, rates, gaps, tonic rise."""

import numpy as np
import pytest

from appliance.detect.detector import Detector, DetectorConfig, Monitor
from appliance.detect.features import resolvable_band, window_features
from appliance.detect.synthetic import stream

FS = 16.0
N = 64


def sines(freq, regions, amp=0.2, seed=0, noise=0.005):
    rng = np.random.default_rng(seed)
    t = np.arange(N) / FS
    vz = noise * rng.standard_normal((N, 6))
    for r in regions:
        vz[:, r] += amp * np.sin(2 * np.pi * freq * t + 0.3 * r)
    return vz


def feats(vz, band=(1.0, 7.2), **kw):
    return window_features(vz, np.full((N, 6), 0.1), np.abs(vz).mean(axis=1), FS, band, **kw)


@pytest.mark.parametrize("freq", [1.3, 2.0, 3.5, 5.0, 6.5])
def test_known_frequency_is_recovered(freq):
    f = feats(sines(freq, range(6)))
    assert f["freq_hz"] == pytest.approx(freq, rel=0.06)
    assert f["rhythmicity"] > 0.8 and f["n_rhythmic"] == 6 and f["band_ratio"] > 0.9


def test_noise_and_single_jerk_are_not_rhythmic():
    rng = np.random.default_rng(3)
    assert feats(0.1 * rng.standard_normal((N, 6)))["rhythmicity"] < 0.4
    vz = sines(3.0, [], noise=0.003)
    vz[30:33, :2] += np.array([0.4, 0.0, -0.4])[:, None]          # one 0.2 s jerk
    assert feats(vz)["rhythmicity"] < 0.4


def test_bilateral_versus_one_side_versus_one_region():
    both = feats(sines(3.0, [2, 3, 4, 5]))
    assert both["bilateral"] == 1 and both["sides"] == 2 and both["n_rows"] == 2
    assert both["side_coherence"] > 0.9                            # both sides jerk together
    one_side = feats(sines(3.0, [0, 2, 4]))
    assert one_side["bilateral"] == 0 and one_side["sides"] == 1 and one_side["n_rows"] == 3
    scratch = feats(sines(3.5, [4], amp=0.15))
    assert scratch["n_rhythmic"] == 1 and scratch["top_share"] > 0.95 and scratch["bilateral"] == 0


def test_anti_phase_sides_still_pool_their_rhythm():
    t = np.arange(N) / FS
    vz = np.zeros((N, 6))
    vz[:, 0] = 0.2 * np.sin(2 * np.pi * 3 * t)
    vz[:, 1] = -vz[:, 0]
    f = feats(vz)
    assert f["rhythmicity"] > 0.8 and f["bilateral"] == 1 and f["side_coherence"] > 0.9


def test_regions_carrying_keyframe_speeds_count_as_moving_but_not_as_rhythm():
    # A ceiling camera's flow sees regions 4, 5 jerking at 3 Hz; regions 0-3 carry the depth keyframes'
    # speed, a 3-fps staircase of large irregular motion (thrashing seen along the ray).
    rng = np.random.default_rng(7)
    vz = sines(3.0, [4, 5])
    stair = np.repeat(0.3 * rng.standard_normal((N // 5 + 1, 4)), 5, axis=0)[:N]
    vz[:, :4] = stair
    seen = np.array([False, False, False, False, True, True])
    f = feats(vz, rhythm_regions=seen)
    silent = vz.copy()
    silent[:, :4] = 0.0
    clean = feats(silent)
    # Rhythm as if the unseen regions were silent: the staircase neither dilutes nor fakes it.
    for k in ("rhythmicity", "freq_hz", "n_rhythmic", "n_active", "bilateral", "band_rms_mps"):
        assert f[k] == pytest.approx(clean[k], rel=1e-6, abs=1e-9), k
    # ... but the body moves there: all six regions count for the thrashing path.
    assert f["n_moving"] == 6 and clean["n_moving"] == 2
    # The noise floor learns every region's own band RMS (the staircase's too).
    assert (f["_band_rms"][:4] > 0.05).all()
    # Without the mask the staircase takes part in the rhythm and dilutes it.
    assert feats(vz)["rhythmicity"] < f["rhythmicity"]


def test_tonic_elevation_over_baseline():
    h = np.full((N, 6), 0.1)
    h[:, 2:4] += 0.05
    vz = sines(3.0, [], noise=0.002)
    f = window_features(vz, h, np.abs(vz).mean(axis=1), FS, (1.0, 4.5), height_baseline=np.full(6, 0.1))
    assert f["torso_elevation_m"] == pytest.approx(0.05, abs=1e-9)
    assert f["elevation_m"] == pytest.approx(0.05, abs=1e-9)
    assert np.isnan(feats(vz)["torso_elevation_m"])                # no baseline, no claim


def test_resolvable_band_follows_nyquist():
    assert resolvable_band(5.0) == pytest.approx((1.0, 2.25))
    assert resolvable_band(10.0) == pytest.approx((1.0, 4.5))
    assert resolvable_band(30.0) == pytest.approx((1.0, 7.2))      # the 16 Hz grid limits it
    assert resolvable_band(2.0)[1] > 1.0
    with pytest.raises(ValueError, match="input_fps"):
        resolvable_band(0.0)


def test_window_shape_is_validated():
    with pytest.raises(ValueError, match="vz"):
        window_features(np.zeros((64, 5)), np.zeros((64, 5)), np.zeros(64), FS, (1, 4))


def _freqs(fps, freq, jitter=0.0, drop=0.0):
    det = Detector()
    out = []
    for s in stream(30, fps, [("sine", 0, 30, freq, range(6), 0.2)], seed=2, jitter=jitter, drop=drop):
        o = det.update(s)
        if o is not None:
            out.append(o)
    return out


@pytest.mark.parametrize("fps,freq", [(5, 1.5), (10, 3.0), (30, 6.0), (12, 4.5)])
def test_front_end_recovers_frequency_at_any_rate(fps, freq):
    out = _freqs(fps, freq)
    assert len(out) >= 50                                          # 2 Hz steps after the first window
    med = float(np.median([o.features["freq_hz"] for o in out]))
    assert med == pytest.approx(freq, rel=0.06)
    _, hi = out[-1].resolvable_band_hz
    # Depth-rate input: 16 Hz grid, band top 0.45 x min(fps, 16); camera rate (>= 18 fps): 20 Hz grid, 8 Hz.
    assert hi == pytest.approx(min(0.45 * fps, 8.0 if fps >= 18 else 7.2), rel=0.02) and freq <= hi
    assert out[-1].input_fps == pytest.approx(fps, rel=0.02)


def test_front_end_handles_irregular_timestamps_and_dropped_frames():
    out = _freqs(10, 2.5, jitter=0.2, drop=0.15)
    med = float(np.median([o.features["freq_hz"] for o in out]))
    assert med == pytest.approx(2.5, rel=0.08)
    assert np.median([o.features["rhythmicity"] for o in out]) > 0.6


def test_gap_restarts_the_window():
    det = Detector(DetectorConfig(max_gap_s=1.0))
    times = []
    for s in stream(40, 10, [("invalid", 10, 3)], seed=0):
        if det.update(s) is not None:
            times.append(s.t)
    times = np.array(times)
    assert times[0] == pytest.approx(4.0, abs=0.15)                # first full window
    # Nothing from the invalid stretch until a fresh 4 s window has filled after it.
    assert not ((times > 10.0) & (times < 16.9)).any()
    assert times[times > 13].min() == pytest.approx(17.0, abs=0.15)


def test_duplicate_and_backwards_frames_are_ignored():
    det = Detector()
    sig = stream(10, 10, seed=0)
    for s in sig:
        det.update(s)
        det.update(s)                                              # duplicate timestamp
    assert det.input_fps() == pytest.approx(10.0, rel=0.01)


def test_bed_empty_fault_after_configured_time():
    m = Monitor(DetectorConfig(bed_empty_after_s=30.0))
    events = []
    for s in stream(100, 10, [("empty", 20, 50)], seed=0):
        events += m.frame(s)
    assert [(e["event"], e["kind"]) for e in events] == [("fault", "bed-empty"), ("fault_clear", "bed-empty")]
    assert events[0]["t"] == pytest.approx(50.0, abs=0.2) and events[1]["t"] == pytest.approx(70.0, abs=0.2)


def test_config_from_settings_routes_fields():
    from appliance.config import DetectorSettings
    cfg = DetectorConfig.from_settings(DetectorSettings(bed_empty_after_s=60.0, window_s=5.0, rhythm_min=0.5,
                                                        alarm_multi_s=12.0))
    assert cfg.bed_empty_after_s == 60.0 and cfg.window_s == 5.0
    assert cfg.rules.rhythm_min == 0.5 and cfg.rules.alarm_multi_s == 12.0


def test_contradictory_durations_are_a_config_error():
    from appliance.config import DetectorSettings
    from appliance.errors import ConfigError
    with pytest.raises(ConfigError, match=r"\[detector\].*alarm_strong_s"):
        DetectorConfig.from_settings(DetectorSettings(warn_s=30.0, alarm_strong_s=5.0))


def test_every_detector_setting_reaches_the_detector():
    # Each [detector] key is a field of the front end or of the rules, and a changed value arrives there
    # (a key the config documents but the detector ignores would be a silent no-op for the technician).
    from dataclasses import fields, replace

    from appliance.config import DetectorSettings
    from appliance.core.monitor import CoreParams
    from appliance.errors import ConfigError
    from appliance.detect.classifier import ClassifierConfig

    base = DetectorSettings()
    front = {f.name for f in fields(DetectorConfig)} - {"rules"}
    rules = {f.name for f in fields(ClassifierConfig)}
    core = {f.name for f in fields(CoreParams)}       # e.g. min_body_height_m: the core's body mask
    for f in fields(DetectorSettings):
        assert f.name in front | rules | core, f"[detector] {f.name} is used by neither detector nor core"
        if f.name not in front | rules:
            continue
        v = getattr(base, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        changed = replace(base, **{f.name: type(v)(v * 1.5 + 1)})
        try:
            cfg = DetectorConfig.from_settings(changed)
        except ConfigError:   # a value that breaks an ordering rule (tested above)
            continue
        got = getattr(cfg, f.name) if f.name in front else getattr(cfg.rules, f.name)
        assert got == getattr(changed, f.name), f.name
