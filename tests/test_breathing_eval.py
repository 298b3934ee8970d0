"""The breathing bench: its scoring on hand-built truth, estimates and events with known answers (fast), and
its stage 1 through the daemon's Analyzer on a rendered recording."""

import json
import math

import numpy as np
import pytest

from bench import breathing_eval as be
from bench import breathing_suite as suite

def _truth(dur=600, rate=15.0, apnoea=(), events=(), scenario="apnoea-central"):
    """A truth dict: `rate` everywhere except inside central apnoeas / pauses (null there)."""
    rates = []
    for k in range(dur + 1):
        off = any(a["start"] <= k < a["end"] and a["kind"] in ("central", "pause") for a in apnoea)
        rates.append([k, None if off else rate])
    return {"scenario": scenario, "events": list(events),
            "breathing": {"rate_bpm": rates, "amp_mm": [[k, 0.0 if r is None else 5.0] for k, r in rates],
                          "apnoea": list(apnoea), "posture": [[0, dur, "prone"]]}}


def _est(ts, rate, quality=0.9):
    return [{"t": t + 0.37, "rate_bpm": rate, "amp_mm": 5.0, "quality": quality, "reason": None, "breathing": True}
            for t in ts]


@pytest.mark.fast
def test_rate_error_and_coverage_over_quiet_seconds():
    tr = _truth(dur=600, rate=15.0)
    quiet = be.quiet_seconds(tr, window_s=30, warmup_s=60)
    assert quiet[0] == 60 and quiet[-1] == 600 and len(quiet) == 541
    # Every second estimated at 16.5: error 1.5 everywhere; all covered.
    errs, n, cov = be.score_rate(tr, _est(range(600), 16.5))
    assert n == 541 and cov == 541 and np.median(errs) == pytest.approx(1.5) and len(errs) == 541
    # Every other second of poor quality: half the quiet time covered (the other second falls back to the
    # previous second's estimate only when its own is missing, not when it is poor).
    est = [e for i, e in enumerate(_est(range(600), 14.0)) if i % 2] + \
        [{**e, "quality": 0.3} for i, e in enumerate(_est(range(600), 14.0)) if not i % 2]
    errs, n, cov = be.score_rate(tr, est)
    assert cov == 270 or cov == 271
    assert all(e == pytest.approx(1.0) for e in errs)
    # No rate (quality high but rate None) counts as not covered.
    errs, n, cov = be.score_rate(tr, [{**e, "rate_bpm": None} for e in _est(range(600), 15.0)])
    assert cov == 0 and errs == []


@pytest.mark.fast
def test_events_and_apnoeas_are_not_quiet_and_the_reference_rate_is_the_window_mean():
    ap = [{"start": 200.0, "end": 230.0, "kind": "central", "postictal": False},
          {"start": 400.0, "end": 405.0, "kind": "pause", "postictal": False}]
    sz = [{"kind": "tonic-clonic", "start": 100.0, "end": 150.0, "seizure": True}]
    tr = _truth(600, 12.0, ap, sz)
    q = set(be.quiet_seconds(tr, window_s=30, warmup_s=60).tolist())
    assert 94 in q and 95 not in q and 179 not in q and 180 in q       # seizure: 5 s before .. 30 s after
    assert 194 in q and 195 not in q and 259 not in q and 260 in q     # central apnoea likewise
    assert 402 in q                                                   # a normal pause is quiet sleep
    ref = be.reference_rates(tr, window_s=30)
    assert ref[402] == pytest.approx(12.0)                           # the pause's seconds have no rate
    assert 214 in ref and 220 not in ref                             # less than half the window breathing
    # A rate that changes: the reference is the mean over the window.
    tr2 = _truth(100, 10.0)
    for r in tr2["breathing"]["rate_bpm"][50:]:
        r[1] = 20.0
    ref2 = be.reference_rates(tr2, window_s=30)
    assert ref2[64] == pytest.approx((15 * 20.0 + 15 * 10.0) / 30)


@pytest.mark.fast
def test_apnoea_alarms_latency_false_alarms_and_their_place():
    ap = [{"start": 100.0, "end": 130.0, "kind": "central", "postictal": True},
          {"start": 200.0, "end": 215.0, "kind": "central", "postictal": False},
          {"start": 300.0, "end": 340.0, "kind": "hypopnoea", "postictal": False},
          {"start": 400.0, "end": 425.0, "kind": "central", "postictal": False}]
    ev = [{"event": "alarm", "kind": "apnoea", "t": 121.5},
          {"event": "alarm", "kind": "tonic-clonic", "t": 60.0},            # not an apnoea alarm
          {"event": "warning", "kind": "apnoea", "t": 205.0},               # a warning is not an alarm
          {"event": "alarm", "kind": "apnoea", "t": 330.0},                 # false, in the hypopnoea
          {"event": "alarm", "kind": "apnoea", "t": 500.0}]                 # false, elsewhere
    s = be.score_apnoea(_truth(600, 15.0, ap), ev)
    assert [(a["start"], a["latency"]) for a in s["long"]] == [(100.0, 21.5), (400.0, None)]
    assert [(a["start"], a["latency"]) for a in s["short"]] == [(200.0, None)]
    assert [(f["t"], f["where"]) for f in s["false"]] == [(330.0, "hypopnoea"), (500.0, "other")]
    # An alarm after the match window does not belong to the apnoea.
    s = be.score_apnoea(_truth(600, 15.0, ap[:1]), [{"event": "alarm", "kind": "apnoea", "t": 141.0}])
    assert s["long"][0]["latency"] is None and len(s["false"]) == 1


@pytest.mark.fast
def test_summary_per_night_and_per_group():
    case_n = {"name": "n", "placement": "foot", "child": False, "duvet": "none"}
    night = _truth(3660, 15.0, scenario="quiet-breathing")           # 3600 quiet seconds + 1 = 1 h
    r_n = be.score_recording(case_n, night, _est(range(3660), 15.5),
                             [{"event": "alarm", "kind": "apnoea", "t": 1000.0},
                              {"event": "warning", "kind": "breathing-not-seen", "t": 900.0}])
    case_a = {"name": "a", "placement": "side", "child": True, "duvet": "chest"}
    ap = [{"start": 100.0, "end": 150.0, "kind": "central", "postictal": False}]
    r_a = be.score_recording(case_a, _truth(300, 30.0, ap), _est(range(300), 29.0),
                             [{"event": "alarm", "kind": "apnoea", "t": 118.0}])
    s = be.summarise([r_n, r_a])
    assert s["false_night"] == 1 and s["night_h"] == pytest.approx(3601 / 3600)
    assert s["false_per_night"] == pytest.approx(8.0 * 3600 / 3601)
    assert s["apnoea_alarmed"] == (1, 1) and s["latency_med"] == pytest.approx(18.0)
    assert s["rate_med"] == pytest.approx(0.5) and s["warnings"] == 1
    # The child's 156 quiet seconds (60-94, 180-300) at error 1.0 are 4 % of the errors: p90 stays 0.5.
    assert s["rate_n"] == 3601 + 156 and s["rate_p90"] == pytest.approx(0.5)
    fig = be.evaluate([(0.5, case_n, night, _est(range(3660), 15.5), [], np.zeros((3, 0))),
                       (0.5, case_a, _truth(300, 30.0, ap), _est(range(300), 29.0), [], np.zeros((3, 0)))])
    g = fig["0.5"]["ours"]
    assert set(g["placement"]) == {"foot", "side"} and g["sleeper"]["child"]["rate_med"] == pytest.approx(1.0)
    assert g["posture"]["prone"]["recordings"] == 2
    md = be.markdown({k: {x: y for x, y in v.items() if x != "detail"} for k, v in fig.items()}, "held-out")
    assert "| 0.5 | 2 | 0.50 / 0.50 |" in md and "by placement" in md and "by posture" in md


@pytest.mark.fast
def test_baseline_finds_a_sinusoid_and_has_no_gate():
    fs, f0 = 6.0, 0.3                         # 18 breaths/min
    t = np.arange(0, 120, 1 / fs)
    h = 0.2 + 0.004 * np.sin(2 * math.pi * f0 * t) + 0.001 * t / 120        # + a slow drift
    ok = np.ones(t.size)
    ok[(t > 60) & (t < 63)] = 0                # a short invalid stretch is bridged
    est = be.baseline_estimates(np.array([t, ok, h]), window_s=30)
    assert est[0]["t"] == 30.0 and len(est) == 90
    assert all(abs(e["rate_bpm"] - 18.0) < 0.5 for e in est)
    assert all(e["quality"] == 1.0 for e in est)
    # Pure noise still gets a rate (no gate): the baseline never says "cannot see".
    rng = np.random.default_rng(0)
    est = be.baseline_estimates(np.array([t, ok, 0.2 + 0.001 * rng.standard_normal(t.size)]), window_s=30)
    assert len(est) == 90 and all(6.0 <= e["rate_bpm"] <= 72.0 for e in est)


@pytest.mark.fast
def test_suite_seeds_splits_and_coverage_of_conditions():
    tune, held = suite.cases(("tune",)), suite.cases(("held-out",))
    assert all(3000 <= c["seed"] < 7000 for c in tune) and all(c["seed"] >= 7000 for c in held)
    assert not {c["seed"] for c in tune} & {c["seed"] for c in held}
    for cs in (tune, held):
        assert {c["placement"] for c in cs} == set(suite.PLACEMENTS)
        assert {c["posture"] for c in cs} == {"supine", "left", "right", "prone"}
        assert {c["child"] for c in cs} == {True, False} and {c["duvet"] for c in cs} == set(suite.DUVETS)
        assert {c["scenario"] for c in cs} == {"quiet-breathing", *suite.EVENT_SCENARIOS}
        # Each posture appears in the quiet nights, where coverage is measured.
        assert {c["posture"] for c in cs if c["group"] == "night"} == {"supine", "left", "right", "prone"}


def test_analyse_runs_the_daemons_analyzer_and_the_baseline_reads_the_rendered_breathing(tmp_path):
    from appliance.sim import simulate
    out = simulate("quiet-breathing", tmp_path / "rec", seed=5, seconds=120, fps=6, res=(80, 60), placement="foot",
                   posture="supine", blanket=False, room={"height_m": 1.7}, noise_level=0.0)
    truth = json.loads((out / "truth.json").read_text())
    res = be.analyse(out)
    est = res["estimates"]
    # One estimate a second of pipeline time, with the contract's fields.
    assert len(est) >= 110 and all(b["t"] - a["t"] == pytest.approx(1.0, abs=0.25) for a, b in zip(est, est[1:]))
    assert set(est[0]) == {"t", "rate_bpm", "amp_mm", "quality", "reason", "breathing"}
    base = res["baseline"]
    t = np.array(truth["frames"]["t"])
    assert base.shape == (3, t.size) and np.allclose(base[0], t)
    # Clean depth, a still adult on the back: the naive FFT finds the truth rate most of the time.
    ref = be.reference_rates(truth)
    errs = [abs(e["rate_bpm"] - ref[int(e["t"])]) for e in be.baseline_estimates(base) if int(e["t"]) in ref]
    assert len(errs) > 60 and np.median(errs) < 1.5


def test_the_two_rate_suite_is_the_same_cases_seen_at_camera_rate():
    depth, tr = suite.cases(("tune", "held-out")), suite.cases(("tune", "held-out"), "two-rate")
    assert len(tr) == len(depth)
    for d, c in zip(depth, tr):
        # Same seed, bedroom, sleeper and breathing; only the camera changes.
        assert {k: c[k] for k in ("seed", "scenario", "placement", "posture", "room", "split")} == \
            {k: d[k] for k in ("seed", "scenario", "placement", "posture", "room", "split")}
        assert c["name"] == d["name"].replace(f"{d['split']}-", f"{d['split']}-tr-", 1) != d["name"]
        assert c["gray"] and c["keyframe_fps"] == 3.0 and c["fps"] in suite.TWO_RATE_FPS and c["light_events"]
    assert len({c["name"] for c in tr} | {c["name"] for c in depth}) == 2 * len(depth)
    with pytest.raises(ValueError, match="two-rate"):
        suite.cases(("tune",), "stereo")


def test_analyse_two_rate_takes_a_sample_per_camera_frame_and_depth_at_keyframes(tmp_path):
    from appliance.sim import simulate
    out = simulate("quiet-breathing", tmp_path / "rec", seed=5, seconds=20, fps=20, res=(160, 120), placement="foot",
                   posture="supine", blanket=False, room={"height_m": 1.7}, noise_level=0.0, gray=True)
    res = be.analyse(out, keyframe_fps=3.0)
    rows = res["rows"]
    # Every grey frame after the first calibration gives the detector a camera-rate sample from the flow.
    flow_rows = [r for r in rows if r.region_flow is not None]
    assert len(flow_rows) > 0.8 * 20 * 20 * 0.6
    assert len(res["estimates"]) >= 15
