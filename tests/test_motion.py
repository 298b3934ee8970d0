"""Motion channel: flow recovers known image motion, lifting recovers known vertical speed, light is gated."""

import math

import cv2
import numpy as np
import pytest

from appliance.core import rotation_to_gravity
from appliance.motion import FlowTracker, lift_flow, region_speeds, vertical_sensitivity
from appliance.recording import Intrinsics


def texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.5)
    base = (base - base.min()) / (base.max() - base.min()) * 180 + 40
    return base.astype(np.uint8)


def shifted(img, dx, dy):
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REFLECT)


def test_flow_recovers_a_known_shift_in_pixels_per_second():
    tr = FlowTracker(width=160)
    img = texture(120, 160)
    assert not tr.update(img, 0.0).valid  # first frame: nothing to compare with
    f = tr.update(shifted(img, 1.5, -0.75), 0.04)
    assert f.valid and f.scale == 1.0 and f.texture > 0.5
    inner = f.flow[20:-20, 20:-20]
    # DIS is accurate to about a tenth of a pixel per frame; demand 0.15 px.
    assert np.median(inner[..., 0]) * 0.04 == pytest.approx(1.5, abs=0.15)
    assert np.median(inner[..., 1]) * 0.04 == pytest.approx(-0.75, abs=0.15)


def test_a_thin_limb_jerking_over_a_still_mattress_is_not_averaged_away():
    # A forearm at 2 m is ~6 grid pixels wide. Flow estimated on a coarse pyramid level (OpenCV's presets
    # stop at 1/4 resolution) mixes it with the still surroundings: the "fast" preset recovered 7 % of
    # this motion. The default tracker works on the full grid and must recover most of it.
    rng = np.random.default_rng(4)
    tex = [cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.2) for _ in range(2)]
    bg, limb = [(t - t.min()) / (t.max() - t.min()) * 180 + 40 for t in tex]
    mask = np.zeros((120, 160), np.float32)
    mask[50:56, 40:110] = 1

    def frame(dy):
        m = np.float32([[1, 0, 0], [0, 1, dy]])
        lt = cv2.warpAffine(limb, m, (160, 120), borderMode=cv2.BORDER_REFLECT)
        mk = cv2.warpAffine(mask, m, (160, 120))
        return np.clip(bg * (1 - mk) + lt * mk, 0, 255).astype(np.uint8), mk > 0.5

    tr = FlowTracker(width=160)
    est, true, prev = [], [], 0.0
    for k in range(12):
        dy = 0.4 * math.sin(2 * math.pi * k / 6)  # a 4 Hz jerk of +-0.4 px at 25 fps
        img, inside = frame(dy)
        f = tr.update(img, k * 0.04)
        if f.valid:
            est.append(np.median(f.flow[inside][:, 1]) * 0.04)
            true.append(dy - prev)
        prev = dy
    est, true = np.array(est), np.array(true)
    gain = float(est @ true / (true @ true))
    assert 0.6 <= gain <= 1.2


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="preset"):
        FlowTracker(preset="slow")


def test_still_scene_with_exposure_drift_gives_no_motion():
    tr = FlowTracker(width=160)
    img = texture(120, 160, 1).astype(np.float32)
    for i, g in enumerate([1.0, 1.03, 1.06, 1.09]):  # auto-exposure creeping up 3 % a frame
        f = tr.update(np.clip(img * g, 0, 255).astype(np.uint8), i * 0.04)
    assert f.valid
    assert np.percentile(np.hypot(f.flow[..., 0], f.flow[..., 1]), 95) < 0.2 / 0.04


@pytest.mark.parametrize("gain", [1.6, 0.5])
def test_light_switched_is_gated_not_motion(gain):
    tr = FlowTracker(width=160)
    img = texture(120, 160, 2).astype(np.float32)
    tr.update(img.astype(np.uint8), 0.0)
    f = tr.update(np.clip(img * gain, 0, 255).astype(np.uint8), 0.04)
    assert not f.valid and f.reason == "photometric jump" and np.isnan(f.flow).all()


def test_lamp_switched_on_one_side_is_gated():
    tr = FlowTracker(width=160)
    img = texture(120, 160, 3).astype(np.float32)
    tr.update(img.astype(np.uint8), 0.0)
    ramp = np.linspace(1.0, 2.2, 160, dtype=np.float32)[None, :]  # a lamp on the right: uneven brightening
    f = tr.update(np.clip(img * ramp, 0, 255).astype(np.uint8), 0.04)
    assert not f.valid and f.reason.startswith("photometric")


def test_gap_gives_no_flow():
    tr = FlowTracker(width=160, max_dt_s=0.5)
    img = texture(120, 160)
    tr.update(img, 0.0)
    assert tr.update(img, 2.0).reason.startswith("gap")


def project(P, K):
    return np.stack([K.fx * P[..., 0] / P[..., 2] + K.cx, K.fy * P[..., 1] / P[..., 2] + K.cy], -1)


@pytest.mark.parametrize("pitch_deg", [25.0, 45.0, 65.0])
def test_lifting_recovers_vertical_speed_for_any_tilt(pitch_deg):
    K = Intrinsics.from_fov(160, 120, 70.0)
    a = math.radians(pitch_deg)
    up = np.array([0.0, -math.cos(a), -math.sin(a)])  # camera pitched down by `pitch_deg`
    d = 1.5
    # Points on the bed plane n·p + d = 0 seen through every pixel.
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    z = -d / (rays @ up)
    ok = z > 0
    P = rays * np.where(ok, z, np.nan)[..., None]
    vz_true, dt = 0.05, 0.04
    flow = (project(P + up * vz_true * dt, K) - project(P, K)) / dt
    sens = vertical_sensitivity(np.where(ok, z, np.nan).astype(np.float32), K.fx, K.fy, K.cx, K.cy, up)
    vz, jj = lift_flow(flow.astype(np.float32), sens, min_sensitivity=5.0)
    good = jj > 0
    assert np.count_nonzero(good) > 0.8 * np.count_nonzero(ok)
    assert np.nanmedian(np.abs(vz[good] - vz_true)) < 0.02 * vz_true
    region = np.where(ok, (u > 80).astype(int), -1)
    rvz, motion, cov = region_speeds(flow.astype(np.float32), sens, region, min_sensitivity=5.0)
    assert rvz[:2] == pytest.approx([vz_true, vz_true], rel=0.03) and cov > 0.8
    assert motion == pytest.approx(vz_true, rel=0.03)


def test_overhead_camera_reports_it_cannot_see_vertical_motion():
    K = Intrinsics.from_fov(160, 120, 70.0)
    up = np.array([0.0, 0.0, -1.0])  # looking straight down: vertical motion is along the central ray
    z = np.full((120, 160), 1.5, np.float32)
    sens = vertical_sensitivity(z, K.fx, K.fy, K.cx, K.cy, up)
    centre = np.hypot(*sens[60, 80])
    assert centre < 1.0  # px per metre: invisible at the centre
    flow = np.zeros((120, 160, 2), np.float32)
    region = np.zeros((120, 160), int)
    region[50:70, 70:90] = 0
    region[:50] = -1
    region[70:] = -1
    region[:, :70] = -1
    region[:, 90:] = -1
    _, motion, cov = region_speeds(flow, sens, region, min_sensitivity=20.0)
    assert cov < 0.05 and math.isnan(motion)


def test_regions_the_flow_cannot_see_take_the_depth_keyframes_speed():
    # A camera straight above the bed: the middle of the image sees vertical motion only as a faint zoom,
    # the rim sees it well. Two regions in the middle, two on the rim; the body moves up at 5 cm/s.
    from appliance.motion.lift import fused_speeds, lift_plan

    K = Intrinsics.from_fov(160, 120, 90.0)
    up = np.array([0.0, 0.0, -1.0])
    z = np.full((120, 160), 1.5, np.float32)
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    P = rays * 1.5
    vz_true, dt = 0.05, 0.04
    flow = ((project(P + up * vz_true * dt, K) - project(P, K)) / dt).astype(np.float32)
    sens = vertical_sensitivity(z, K.fx, K.fy, K.cx, K.cy, up)
    region = np.full((120, 160), -1)
    region[55:65, 70:80], region[55:65, 80:90] = 0, 1        # centre: |j| < 20 px/m
    region[:10, :20], region[:10, 140:] = 2, 3               # corners: |j| ~ 50 px/m
    plan = lift_plan(sens, region)
    # The depth keyframes measured 4 cm/s there (coarser in time, but they see along the ray).
    depth_vz = np.array([0.04, 0.04, 0.04, 0.04, 0.0, 0.0])
    rvz, motion, cov, seen = fused_speeds(flow, plan, depth_vz, 0.04)
    assert seen.tolist() == [False, False, True, True, False, False]
    assert rvz[:2] == pytest.approx([0.04, 0.04])             # not "still": the keyframe's speed
    assert rvz[2:4] == pytest.approx([vz_true, vz_true], rel=0.05)
    assert 0.04 < motion < vz_true                             # body mean: half each, by pixel count
    assert cov == pytest.approx(400 / 600)
    # The old 0-for-unseen answer would have called the middle of the body still.
    from appliance.motion.lift import plan_speeds
    assert plan_speeds(flow, plan)[0][:2].tolist() == [0.0, 0.0]
    # A region the tracker did not measure this frame (NaN flow: outside its box) falls back too.
    flow2 = flow.copy()
    flow2[:10, :20] = np.nan
    rvz2, _, _, seen2 = fused_speeds(flow2, plan, depth_vz, 0.04)
    assert not seen2[2] and rvz2[2] == pytest.approx(0.04) and seen2[3]
    # Without any keyframe speed the unseen regions stay unknown (NaN), never a made-up 0.
    rvz3, _, _, _ = fused_speeds(flow, plan, np.full(6, np.nan), float("nan"))
    assert np.isnan(rvz3[:2]).all()


def test_rotation_helper_is_consistent_with_up_vector():
    # The motion channel lifts along the bed normal; the core rotates that normal onto gravity-up.
    n = np.array([0.0, -math.cos(0.7), -math.sin(0.7)])
    assert rotation_to_gravity(n) @ n == pytest.approx([0, -1, 0], abs=1e-9)
