"""The classifier's rules (conditions, evidence_rate, decide) and the detector's vetoes, noise-floor cap and
auto-clear, as behaviour that must hold whatever the thresholds: a whole-body bilateral rhythm is clonic, one
limb is not; a caregiver beside the bed vetoes; a seizure on a noisy night still alarms; stillness clears.

Feature windows are written by hand (named like `features.window_features`'s output); streams come from
`appliance.detect.synthetic` (known rhythms on the per-frame signals the core emits).
"""

import dataclasses
import math

import pytest

from appliance.detect import synthetic
from appliance.detect.classifier import ClassifierConfig, conditions, decide, evidence_rate
from appliance.detect.detector import DetectorConfig, Monitor

CFG = ClassifierConfig()
ALL = list(range(6))


def window(**kw):
    """A whole-body clonic window: rhythmic, bilateral, 5 of 6 regions, 3 Hz, well above the noise."""
    f = {"snr": 6.0, "peak_snr": 7.0, "band_rms_mps": 0.08, "rhythmicity": 0.8, "n_rhythmic": 5,
         "n_body_regions": 6, "bilateral": 1, "freq_hz": 3.0, "motion_floor_mps": 0.005, "motion_mps": 0.05,
         "n_moving": 5, "n_active": 5, "torso_elevation_m": 0.0}
    f.update(kw)
    return f


QUIET = {"snr": 0.8, "peak_snr": 1.0, "band_rms_mps": 0.004, "rhythmicity": 0.15, "n_rhythmic": 0, "bilateral": 0,
             "motion_mps": 0.004, "n_moving": 0, "n_active": 0}


# ------------------------------------------------------------------------------------------ conditions


def test_whole_body_bilateral_fast_rhythm_is_clonic_and_strong():
    c = conditions(window(), CFG)
    assert c["clonic"] and c["strong"] and c["convulsive"] and c["moving"] and not c["tonic"]


def test_quiet_sleep_fires_nothing():
    c = conditions(window(**QUIET), CFG)
    assert not any(c.values()), c


@pytest.mark.parametrize("change,what", [
    ({"n_rhythmic": 1}, "one region (scratching)"),
    ({"bilateral": 0}, "one side only"),
    ({"snr": 1.2}, "rhythm at the noise floor"),
    ({"rhythmicity": 0.2}, "not rhythmic (a roll-over)"),
    ({"band_rms_mps": 0.01, "snr": float("nan")}, "too weak"),
])
def test_what_is_not_clonic(change, what):
    assert not conditions(window(**change), CFG)["clonic"], what


def test_one_region_rhythm_is_the_single_path_only():
    c = conditions(window(n_rhythmic=1), CFG)
    assert c["single"] and not c["clonic"] and c["convulsive"]


def test_slow_bilateral_rhythm_is_clonic_but_not_strong():
    c = conditions(window(freq_hz=1.5), CFG)       # coughing speed
    assert c["clonic"] and not c["strong"]


def test_violent_whole_body_motion_is_hypermotor_and_a_small_one_is_not():
    assert conditions(window(**QUIET) | {"motion_mps": 0.2, "n_moving": 5}, CFG)["hyper"]
    assert not conditions(window(**QUIET) | {"motion_mps": 0.2, "n_moving": 1}, CFG)["hyper"]
    # Thrashing is measured against the night's own motion floor.
    assert not conditions(window(**QUIET) | {"motion_mps": 0.2, "n_moving": 5, "motion_floor_mps": 0.1}, CFG)["hyper"]


def test_torso_held_risen_and_still_is_tonic():
    c = conditions(window(**QUIET) | {"torso_elevation_m": 0.05, "motion_mps": 0.01}, CFG)
    assert c["tonic"] and not c["convulsive"]
    assert not conditions(window(**QUIET) | {"torso_elevation_m": 0.5, "motion_mps": 0.01}, CFG)["tonic"]  # sat up


# --------------------------------------------------------------------------------------- evidence_rate


def test_evidence_rate_orders_the_paths_and_none_accumulates_nothing():
    strong = evidence_rate(conditions(window(), CFG), CFG)
    clonic = evidence_rate(conditions(window(freq_hz=1.5), CFG), CFG)
    single = evidence_rate(conditions(window(n_rhythmic=1), CFG), CFG)
    assert strong > clonic > single > 0
    assert evidence_rate(conditions(window(**QUIET), CFG), CFG) == 0
    # Each path alone alarms after its configured duration.
    assert math.isclose(1 / strong, CFG.alarm_strong_s) and math.isclose(1 / single, CFG.alarm_single_s)
    # A recent tonic phase (boost < 1) shortens the rhythmic paths.
    assert evidence_rate(conditions(window(), CFG), CFG, boost=0.5) == pytest.approx(2 * strong)


# --------------------------------------------------------------------------------------------- decide


def test_decide_levels_follow_duration_and_evidence():
    f = window()
    assert decide(f, {"convulsive": 0.0}, CFG) == ("none", None, 0.0, ())
    assert decide(f, {"convulsive": CFG.warn_s / 2, "strong": 1.0, "clonic": 1.0}, CFG, evidence=0.2)[0] == "none"
    level, kind, conf, fired = decide(f, {"convulsive": CFG.warn_s, "strong": 2.0, "clonic": 2.0}, CFG,
                                      evidence=0.5)
    assert level == "warning" and kind == "clonic" and 0 < conf <= 1
    level, kind, conf, fired = decide(f, {"convulsive": 5.0, "strong": 5.0, "clonic": 5.0}, CFG, evidence=1.0)
    assert level == "alarm" and kind == "clonic" and "path:strong" in fired and "bilateral" in fired


def test_decide_names_tonic_clonic_after_a_recent_tonic_phase_only():
    sus = {"convulsive": 5.0, "strong": 5.0, "clonic": 5.0}
    assert decide(window(), sus, CFG, since_tonic_s=5.0, evidence=1.0)[1] == "tonic-clonic"
    assert decide(window(), sus, CFG, since_tonic_s=CFG.tonic_window_s + 1, evidence=1.0)[1] == "clonic"


def test_decide_names_hypermotor_when_thrashing_dominates():
    f = window(**QUIET) | {"motion_mps": 0.2, "n_moving": 5, "n_active": 5}
    level, kind, _conf, fired = decide(f, {"convulsive": 9.0, "hyper": 9.0}, CFG, evidence=1.0)
    assert (level, kind) == ("alarm", "hypermotor") and "path:hyper" in fired


def test_confidence_grows_with_the_evidence():
    weak = decide(window(rhythmicity=0.5, n_rhythmic=2, snr=2.5), {"convulsive": 3.0, "clonic": 3.0}, CFG,
                  evidence=1.0)[2]
    strong = decide(window(), {"convulsive": 20.0, "clonic": 20.0, "strong": 20.0}, CFG, evidence=1.0)[2]
    assert 0 < weak < strong <= 1


# ------------------------------------------------------------------------------ the detector end to end


def _events(signals, detector_config=None):
    m = Monitor(detector_config)
    out = []
    for s in signals:
        out += m.frame(s)
    return out


def _first(events, name):
    return next((e for e in events if e["event"] == name), None)


SEIZURE = synthetic.stream(90, 10, [("clonic", 20, 40, 3.5, 2.0, ALL, 0.08)])


def test_a_whole_body_seizure_alarms_within_its_first_seconds():
    alarm = _first(_events(SEIZURE), "alarm")
    assert alarm is not None and alarm["kind"] == "clonic" and 20 < alarm["t"] < 30


def test_a_caregiver_beside_the_bed_outside_the_mattress_vetoes():
    # Someone standing beside the bed (beside_area_m2: new, large, outside the mattress footprint) while
    # the bed shows rhythmic motion: they are there and see it; the monitor must not sound.
    signals = [dataclasses.replace(s, beside_area_m2=0.3) if 15 <= s.t < 70 else s for s in SEIZURE]
    assert _first(_events(signals), "alarm") is None


def test_a_patient_rising_off_the_mattress_during_the_seizure_is_not_vetoed():
    # The body itself rises 0.35 m (thrashing up off the mattress, sitting up in a seizure) while the
    # rhythm goes on and nobody stands beside the bed.
    signals = [dataclasses.replace(s, body_height_m=s.body_height_m + 0.35, region_height=s.region_height + 0.35)
               if 18 <= s.t < 60 else s for s in SEIZURE]
    alarm = _first(_events(signals), "alarm")
    assert alarm is not None and alarm["t"] < 40


def test_a_seizure_the_core_reads_as_an_empty_bed_still_alarms():
    # A child under a duvet, or a bed rectangle fitted too narrow, leaves less body than the core's occupancy
    # area (0.2 m2): `occupied` is False while the body's regions jerk. The signals are valid; the detector
    # analyses them (before, it dropped every unoccupied frame and the seizure went unseen).
    small = [dataclasses.replace(s, occupied=False, body_area_m2=0.15) for s in SEIZURE]
    alarm = _first(_events(small), "alarm")
    assert alarm is not None and 20 < alarm["t"] < 30


def test_a_noisy_night_is_capped_so_a_seizure_still_alarms():
    # 150 s of heavy depth noise (0.12 m/s per region) teach a noise floor far above a seizure's band
    # power; the cap on the floor (floor_max_mps) keeps the seizure detectable. Without the cap it is not.
    noisy = synthetic.stream(200, 10, [("clonic", 150, 40, 3.5, 2.0, ALL, 0.15)], noise_mps=0.12)
    capped = _first(_events(noisy), "alarm")
    assert capped is not None and 150 < capped["t"] < 195
    assert _first(_events(noisy, DetectorConfig(floor_max_mps=1e9)), "alarm") is None


def test_an_alarm_clears_itself_after_observed_stillness_and_not_while_moving():
    from appliance.detect.alarm import AlarmConfig

    auto = AlarmConfig().auto_clear_s
    quiet_after = synthetic.stream(60 + auto + 40, 10, [("clonic", 20, 40, 3.5, 2.0, ALL, 0.08)])
    ev = _events(quiet_after)
    alarm, clear = _first(ev, "alarm"), _first(ev, "clear")
    assert alarm is not None and clear is not None
    assert 60 + auto <= clear["t"] <= 60 + auto + 15, (alarm["t"], clear["t"])
    assert clear["features"]["still_s"] >= auto
    # A seizure that goes on past auto_clear_s keeps the alarm.
    long = synthetic.stream(20 + auto + 30, 10, [("clonic", 20, auto + 30, 3.5, 2.0, ALL, 0.08)])
    ev = _events(long)
    assert _first(ev, "alarm") is not None and _first(ev, "clear") is None


# ------------------------------------------------------------------------------ sustained and band-power paths


def test_sustained_vigorous_motion_alarms_only_after_it_outlasts_sleep_movements():
    # Several regions moving hard but without a rhythm the 4 s window can name: 'active' holds, the path
    # alone needs alarm_active_s, longer than any roll-over or scratching fit.
    f = window(rhythmicity=0.1, n_rhythmic=0, bilateral=0, snr=1.5, peak_snr=1.8, motion_mps=0.05, n_moving=3)
    c = conditions(f, CFG)
    assert c["active"] and not (c["clonic"] or c["single"] or c["hyper"])
    assert evidence_rate(c, CFG) == pytest.approx(1.0 / CFG.alarm_active_s)
    assert CFG.alarm_active_s > 20.0
    # One region only, or a caregiver beside the bed: not the sustained path.
    assert not conditions(dict(f, n_moving=1, n_active=1), CFG)["active"]
    assert not conditions(f, CFG, caregiver=True)["active"]


def test_band_power_counts_a_rhythm_that_goes_on_not_a_burst_that_ended():
    base = window(rhythmicity=0.2, n_rhythmic=0, bilateral=0, snr=1.6, peak_snr=2.0, motion_mps=0.01, n_moving=0,
                  power_ratio=20.0, n_power=4, power_balance=0.8)
    assert conditions(base, CFG)["power"]
    assert evidence_rate(conditions(base, CFG), CFG) == pytest.approx(1.0 / CFG.alarm_power_s)
    # The same power from one movement's burst in one half of the 10 s window, or with the last 4 s back at
    # the noise floor: the movement is over.
    assert not conditions(dict(base, power_balance=0.05), CFG)["power"]
    assert not conditions(dict(base, snr=0.9), CFG)["power"]
    # In one region only (a scratching arm), or below the ratio: no.
    assert not conditions(dict(base, n_power=1), CFG)["power"]
    assert not conditions(dict(base, power_ratio=2.0), CFG)["power"]

