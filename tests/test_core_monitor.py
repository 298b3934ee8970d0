"""The per-frame core on synthetic sequences: speeds of a moving box, scale jitter, a bumped camera, faults."""

import math

import numpy as np
import pytest

from appliance.core import CoreMonitor, CoreParams, FrameSignals, calibrate_recording
from appliance.recording import RecordingWriter, open_recording
from tests.test_core_scene import CEILING, FOOT, INTR, look_at, plane_truth, render

FPS = 10.0
FAST = CoreParams(refine_s=0.0)


def box(top, x0=-0.2, x1=0.2, y0=-0.3, y1=0.3):
    return ((x0, y0, 0.5), (x1, y1, top))


def run(mon, frames):
    """frames: iterable of (t, depth) -> (signals list, events list)."""
    sigs, evs = [], []
    for t, z in frames:
        s, ev = mon.step(z, t)
        sigs.append(s)
        evs.extend(ev)
    return sigs, evs


def test_constant_vertical_speed_of_a_rising_box():
    pos, tgt = CEILING
    r_wc = look_at(pos, tgt)
    v = 0.05
    frames = [(i / FPS, render(pos, r_wc, [box(0.62 + v * i / FPS, x0=-0.3, x1=0.3, y0=-0.45, y1=0.45)]))
              for i in range(30)]
    # "surface" pixels: the true vertical speed of the box top (the default "union" also averages the
    # outline sweeping outward as the box's image grows and the still side faces: near v, not exact).
    sigs, evs = run(CoreMonitor(INTR, CoreParams(refine_s=0.0, motion_pixels="surface")), frames)
    union, _ = run(CoreMonitor(INTR, FAST), frames)
    assert [e["event"] for e in evs] == ["calibrated"]
    valid = [s for s in sigs if s.valid and math.isfinite(s.motion_mps)]
    assert len(valid) >= 20
    um = np.array([u.motion_mps for u in union[6:]])
    assert np.median(um) == pytest.approx(v, rel=0.1)
    # ... and spikes where the outline crosses a pixel row (a whole row flips from mattress to box top).
    assert np.all(um < 4 * v)
    for s in valid:
        assert s.motion_mps == pytest.approx(v, rel=0.1)
        assert s.body_height_m == pytest.approx(0.12 + v * s.t, abs=0.003)
        assert s.body_area_m2 == pytest.approx(0.54, rel=0.1)
        assert s.occupied
        # The box spans the middle third of the bed and both sides: regions 2 and 3 rise at v.
        assert s.region_vz[2] == pytest.approx(v, rel=0.1) and s.region_vz[3] == pytest.approx(v, rel=0.1)
        assert s.region_area[2] > 0 and s.region_area[3] > 0
        assert abs(s.plane_residual_m) < 1e-3 and s.scale_correction == pytest.approx(1.0, abs=1e-4)
        assert isinstance(s, FrameSignals) and s.region_vz.shape == (6,)


def test_oscillation_keeps_its_frequency_and_sign_and_side():
    """Signed speeds: the rhythm stays at f (a rectified speed would show 2f), and a one-sided movement
    shows on one side of the bed only."""
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    f, amp = 1.5, 0.01
    ts = np.arange(0, 10.0, 1 / FPS)
    top = 0.65 + amp * np.sin(2 * np.pi * f * ts)
    frames = [(t, render(pos, r_wc, [box(h, x0=0.05, x1=0.42)])) for t, h in zip(ts, top)]
    sigs, _ = run(CoreMonitor(INTR, FAST), frames)
    ok = [i for i, s in enumerate(sigs) if s.valid and math.isfinite(s.motion_mps)]
    assert len(ok) > 80
    vz = np.array([sigs[i].region_vz for i in ok])
    side_energy = [np.sum(vz[:, 0::2] ** 2), np.sum(vz[:, 1::2] ** 2)]
    moving_side = int(np.argmax(side_energy))
    assert min(side_energy) < 0.01 * max(side_energy)
    # The region with the most motion; its signed speed follows d(top)/dt.
    reg = int(np.argmax(np.sum(vz ** 2, axis=0)))
    assert reg % 2 == moving_side
    true_v = np.diff(top)[np.array(ok) - 1] * FPS
    sig = vz[:, reg]
    assert np.corrcoef(sig, true_v)[0, 1] > 0.85   # the default "union" pixels add the outline's sweep
    spec = np.abs(np.fft.rfft(sig - sig.mean()))
    freqs = np.fft.rfftfreq(len(sig), 1 / FPS)
    assert freqs[int(np.argmax(spec))] == pytest.approx(f, abs=0.15)
    amp_meas = np.array([s.motion_mps for s in (sigs[i] for i in ok)])
    assert np.mean(amp_meas) > 0.3 * (2 / np.pi) * 2 * np.pi * f * amp


def test_per_frame_scale_jitter_is_corrected_on_the_mattress():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z0 = render(pos, r_wc, [box(0.7)])
    rng = np.random.default_rng(5)
    jitter = np.clip(rng.normal(0, 0.012, 60), -0.03, 0.03)
    frames = [(i / FPS, z0 * np.float32(1 + e)) for i, e in enumerate(jitter)]
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    assert [e["event"] for e in evs] == ["calibrated"]
    cal_scale = 1 + np.median(jitter[:5])            # the calibration inherits the first frames' scale
    valid = [(i, s) for i, s in enumerate(sigs) if s.valid]
    assert len(valid) > 50
    for i, s in valid:
        assert s.scale_correction == pytest.approx(cal_scale / (1 + jitter[i]), rel=2e-3)
        assert s.plane_residual_m < 0.003
        assert s.body_height_m == pytest.approx(0.2, abs=0.004)
        if math.isfinite(s.motion_mps):
            assert s.motion_mps < 0.01
    # Without the correction the same still box "moves" by centimetres per frame.
    raw, _ = run(CoreMonitor(INTR, CoreParams(refine_s=0.0, scale_correction=False)), frames)
    moving = [s.motion_mps for s in raw if s.valid and math.isfinite(s.motion_mps)]
    assert np.mean(moving) > 5 * np.mean([s.motion_mps for _, s in valid if math.isfinite(s.motion_mps)])


def test_bumped_camera_is_a_fault_then_recalibrated_never_motion():
    pos, tgt = FOOT
    before = look_at(pos, tgt)
    after = look_at(pos, tgt, tilt_deg=3.0, roll_deg=2.0)
    t_bump = 3.0
    z_a = render(pos, before, [box(0.7)])
    z_b = render(pos, after, [box(0.7)])
    frames = [(i / FPS, z_a if i / FPS < t_bump else z_b) for i in range(100)]
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    kinds = [(e["event"], e["kind"]) for e in evs]
    assert kinds == [("calibrated", "bed-plane"), ("fault", "camera-moved"), ("calibrated", "bed-plane"),
                     ("fault_clear", "camera-moved")]
    fault_t, cal_t = evs[1]["t"], evs[2]["t"]
    # Raised on persistent evidence (the whole image shifted, the plane settled at a new pose), and
    # re-calibrated well within 10 s of the knock.
    assert t_bump <= fault_t <= t_bump + 5.0
    assert evs[1]["angle_deg"] == pytest.approx(math.hypot(3, 2), abs=1.0)
    assert evs[2]["reason"] == "camera-moved" and cal_t <= t_bump + 10.0
    for s in sigs:
        # Withheld only from the confirmed move until the new view is calibrated; the frames in between (the
        # knock, until it stands twice against the calibrated view) are analysed.
        assert s.valid == (s.t >= 0.35 and not fault_t <= s.t < cal_t - 1e-9), s.t
        if s.valid and math.isfinite(s.motion_mps):
            # The knock shows as one short movement, far below any alarm path (thrashing: 8 s at 0.08 m/s).
            assert s.motion_mps < (0.2 if t_bump <= s.t < fault_t else 1e-3), s.t
    assert sum(s.valid and math.isfinite(s.motion_mps) and s.motion_mps > 0.02 for s in sigs) <= 3
    assert not math.isfinite(next(s for s in sigs if s.t >= t_bump).motion_mps)   # no speed across the knock
    _, d_after = plane_truth(pos, after)
    last = [s for s in sigs if s.t > cal_t + 0.2]
    assert all(s.valid for s in last)
    assert last[-1].body_height_m == pytest.approx(0.2, abs=0.003)
    assert evs[2]["camera_height_above_bed_m"] == pytest.approx(d_after, abs=0.002)


def test_body_movement_does_not_look_like_a_moved_camera():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    frames = []
    for i in range(80):
        t = i / FPS
        x = -0.35 + 0.5 * min(t, 4.0) / 4.0      # slides across the bed and rises and falls by 10 cm
        frames.append((t, render(pos, r_wc, [box(0.62 + 0.1 * abs(math.sin(t)), x0=x, x1=x + 0.35,
                                                 y0=-0.7, y1=0.1)])))
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    assert [e["event"] for e in evs] == ["calibrated"]
    assert all(s.valid for s in sigs[5:])
    assert max(s.motion_mps for s in sigs[6:]) > 0.05


def test_a_single_glitch_frame_is_invalid_but_not_a_fault():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc, [box(0.7)])
    g = z * np.float32(1.3)
    g[10:70, 20:100] = 0.8
    frames = [(i / FPS, g if i == 20 else z) for i in range(40)]
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    assert [e["event"] for e in evs] == ["calibrated"]
    assert not sigs[20].valid
    assert all(s.valid for s in sigs[22:])


def test_no_plane_fault_then_calibration():
    wall_pos, wall_tgt = (0.0, 0.5, 1.5), (0.0, 1.1, 1.5)
    z_wall = render(wall_pos, look_at(wall_pos, wall_tgt))
    pos, tgt = FOOT
    z_bed = render(pos, look_at(pos, tgt))
    frames = [(i / FPS, z_wall if i < 20 else z_bed) for i in range(45)]
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    assert [(e["event"], e["kind"]) for e in evs] == [("fault", "no-plane"), ("calibrated", "bed-plane"),
                                                      ("fault_clear", "no-plane")]
    assert not any(s.valid for s in sigs[:20])
    assert sigs[-1].valid and not sigs[-1].occupied


def test_refinement_replaces_the_first_frames_plane():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc)
    frames = [(i / FPS, z) for i in range(40)]
    _, evs = run(CoreMonitor(INTR, CoreParams(refine_s=2.0)), frames)
    assert [e.get("reason") for e in evs] == ["initial", "refined"]
    assert evs[1]["frames_averaged"] >= 15
    _, d = plane_truth(pos, r_wc)
    assert evs[1]["camera_height_above_bed_m"] == pytest.approx(d, abs=1e-3)


def test_calibrate_recording_json(tmp_path):
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt, 5.0, -4.0)
    z = render(pos, r_wc, [box(0.7)])
    with RecordingWriter(tmp_path / "rec", INTR, FPS, dtype=np.float32) as w:
        for i in range(30):
            w.append(i / FPS, z)
    rec = open_recording(tmp_path / "rec")
    cal, info = calibrate_recording(rec, CoreParams(refine_s=1.0))
    assert cal and info["refined"] and info["frames_used"] <= 30
    d = cal.to_dict()
    n_true, d_true = plane_truth(pos, r_wc)
    assert d["camera_height_above_bed_m"] == pytest.approx(d_true, abs=1e-3)
    assert np.degrees(np.arccos(np.clip(np.dot(d["plane_normal"], n_true), -1, 1))) < 0.05
    assert d["scale_source"] == "metric" and 0 < d["inlier_ratio"] <= 1 and d["rmse_m"] < 1e-3
    assert abs(d["roll_deg"]) == pytest.approx(4.0, abs=0.5)


def test_parameters_are_validated_by_name():
    with pytest.raises(ValueError, match="`plane_threshold_m`"):
        CoreParams(plane_threshold_m=-1)
    with pytest.raises(ValueError, match="`max_body_height_m`"):
        CoreParams(min_body_height_m=0.5, max_body_height_m=0.4)
    with pytest.raises(ValueError, match="`height_weighting`"):
        CoreParams(height_weighting="volume")
    with pytest.raises(ValueError, match="`depth`"):
        CoreMonitor(INTR).step(np.zeros((10, 10), np.float32), 0.0)


def test_simulated_camera_bump_with_network_noise():
    """End to end on the simulator's noisy depth: a knock of ~5° is a fault and a re-calibration within
    10 s; the frames in between are withheld (the new view is not yet calibrated) and no valid frame shows
    the knock as motion."""
    from appliance.sim import Simulation

    sim = Simulation("camera-bump", seed=2, duration_s=26, fps=10)
    bump = next(e for e in sim.script.events if e["kind"] == "camera-bump")
    mon = CoreMonitor(sim.intrinsics, CoreParams(refine_s=5.0))
    sigs, evs = [], []
    for f in sim.frames():
        s, ev = mon.step(f.depth, f.t)
        sigs.append(s)
        evs.extend(ev)
    kinds = [(e["event"], e["kind"], e.get("reason")) for e in evs]
    assert kinds == [("calibrated", "bed-plane", "initial"), ("calibrated", "bed-plane", "refined"),
                     ("fault", "camera-moved", None), ("calibrated", "bed-plane", "camera-moved"),
                     ("fault_clear", "camera-moved", None), ("calibrated", "bed-plane", "refined")]
    t_fault, t_cal = evs[2]["t"], evs[3]["t"]
    assert bump["start"] < t_fault < bump["start"] + 6.0
    assert t_cal < bump["start"] + 10.0
    assert evs[2]["angle_deg"] > 2.0
    for s in sigs:
        if t_fault + 0.1 <= s.t < t_cal:
            assert not s.valid
        if s.valid and bump["start"] - 0.1 <= s.t < t_fault + 0.1:
            continue                               # the knock itself: a short movement (test above)
        if s.valid and math.isfinite(s.motion_mps):
            assert s.motion_mps < 0.06          # the still sleeper's noise floor is ~0.015 m/s
    assert sum(s.valid for s in sigs if s.t > t_cal) > 0.9 * sum(1 for s in sigs if s.t > t_cal)


def test_zero_negative_and_infinite_depth_are_invalid_pixels():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc, [box(0.7)])
    bad = z.copy()
    bad[::7, ::5] = 0.0
    bad[3::11, 2::9] = -1.0
    bad[5::13, 1::7] = np.inf
    mon = CoreMonitor(INTR, FAST)
    for i in range(8):
        s, _ = mon.step(bad, i / FPS)
    assert s.valid and s.valid_fraction < 0.97
    assert s.body_height_m == pytest.approx(0.2, abs=0.005)
    assert np.all(np.isfinite(s.region_area)) and s.body_area_m2 < 0.4


def test_someone_standing_beside_the_bed_is_reported():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    visitor = ((0.62, -0.3, 0.0), (0.95, 0.1, 1.7))    # a person-sized column beside the bed
    frames = [(i / FPS, render(pos, r_wc, [box(0.7)] + ([visitor] if i >= 20 else []))) for i in range(30)]
    sigs, evs = run(CoreMonitor(INTR, FAST), frames)
    assert [e["event"] for e in evs] == ["calibrated"]
    assert all(s.beside_area_m2 == 0.0 for s in sigs[5:20])
    assert all(s.beside_area_m2 > 0.05 for s in sigs[21:])
    assert all(s.body_height_m == pytest.approx(0.2, abs=0.005) for s in sigs[21:])
