"""Bed choice among the room's planes, calibration, heights of known objects, residuals and backgrounds."""

import math

import numpy as np
import pytest

from appliance.core import (
    BedCalibration,
    FailedFit,
    angle_between_deg,
    bed_coordinates,
    bed_geometry,
    body_mask,
    calibrate,
    height_map,
    median_depth,
    rotation_to_gravity,
    spatial_residual,
    temporal_residual,
    update_background,
)
from tests.test_core_scene import CEILING, FOOT, INTR, SIDE, look_at, plane_truth, render

BOX = ((-0.2, -0.3, 0.5), (0.2, 0.3, 0.7))      # a 40 x 60 cm box, 20 cm tall, on the mattress


@pytest.mark.parametrize("mount,tilt,roll", [
    (FOOT, 0, 0), (FOOT, 15, 0), (FOOT, -15, 10), (FOOT, 30, -30),
    (SIDE, 0, 0), (SIDE, -15, 10), (SIDE, 30, -30),
    (CEILING, 0, 0), (CEILING, 15, 0), (CEILING, -15, 10), (CEILING, 30, -30)])
def test_calibration_picks_the_bed_not_the_floor_or_a_wall(mount, tilt, roll):
    pos, tgt = mount
    r_wc = look_at(pos, tgt, tilt, roll)
    z = render(pos, r_wc, boxes=[BOX])
    cal = calibrate(z, INTR, rng=0)
    assert isinstance(cal, BedCalibration), cal
    n, d = plane_truth(pos, r_wc)
    assert angle_between_deg(cal.normal, n) < 0.05
    assert abs(cal.d - d) < 0.001
    assert cal.camera_height_above_bed_m == pytest.approx(d, abs=0.001)
    np.testing.assert_allclose(cal.R @ cal.normal, [0, -1, 0], atol=1e-12)
    assert cal.scale_source == "metric" and cal.depth_scale == 1.0
    # The mattress rectangle: 0.92 m wide; its length is cut only by the image border.
    assert abs(2 * cal.rect.half_width - 0.92) < 0.04
    assert 2 * cal.rect.half_length < 2.05


def test_tilt_and_roll_reported_for_a_known_pose():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt, 10, 12)
    cal = calibrate(render(pos, r_wc), INTR, rng=0)
    pitch_down = math.degrees(math.atan2(pos[2] - tgt[2], math.hypot(tgt[0] - pos[0], tgt[1] - pos[1]))) + 10
    assert cal.tilt_deg == pytest.approx(90 - pitch_down, abs=0.2)
    assert abs(cal.roll_deg) == pytest.approx(12, abs=1.0)
    d = cal.to_dict()
    for key in ("plane_normal", "tilt_deg", "roll_deg", "camera_height_above_bed_m", "inlier_ratio", "rmse_m",
                "scale_source"):
        assert key in d
    assert d["bed"]["width_m"] == pytest.approx(0.92, abs=0.04)


def test_ceiling_camera_whole_bed_rectangle():
    pos, tgt = CEILING
    r_wc = look_at(pos, tgt)
    cal = calibrate(render(pos, r_wc), INTR, rng=0)
    assert 2 * cal.rect.half_length == pytest.approx(2.0, abs=0.05)
    assert 2 * cal.rect.half_width == pytest.approx(0.92, abs=0.04)
    # Centre of the mattress top in the camera frame: world (0, 0, 0.5).
    want = r_wc @ (np.array([0.0, 0.0, 0.5]) - np.array(pos))
    np.testing.assert_allclose(cal.rect.centre, want, atol=0.03)
    assert abs(abs(cal.rect.e_len @ (r_wc @ [0, 1, 0])) - 1) < 1e-3


def test_technician_distance_sets_the_scale_of_relative_depth():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc)
    n, d = plane_truth(pos, r_wc)
    v, u = round(INTR.cy), round(INTR.cx)
    centre_dist = float(-d / n[2])            # where the optical axis meets the mattress
    cal = calibrate(z * np.float32(1.25), INTR, camera_to_mattress_m=centre_dist, rng=0)
    assert cal.scale_source == f"distance:{centre_dist:g}"
    assert cal.depth_scale == pytest.approx(1 / 1.25, rel=1e-4)
    assert cal.d == pytest.approx(d, rel=1e-4)
    assert angle_between_deg(cal.normal, n) < 0.05
    assert z[v, u] == pytest.approx(centre_dist, rel=0.01)


def test_a_scene_of_walls_only_has_no_bed():
    # Looking horizontally at the head wall from close by: one vertical plane fills the image.
    pos, tgt = (0.0, 0.5, 1.5), (0.0, 1.1, 1.5)
    res = calibrate(render(pos, look_at(pos, tgt)), INTR, rng=0)
    assert isinstance(res, FailedFit) and not res
    assert res.reason
    with pytest.raises(ValueError, match="`plane_threshold_m`"):
        calibrate(np.ones((120, 160), np.float32), INTR, plane_threshold_m=0)


def test_too_few_valid_pixels_is_a_failed_fit():
    z = np.full((120, 160), np.nan, np.float32)
    assert isinstance(calibrate(z, INTR), FailedFit)


def test_median_depth_ignores_a_glitch_frame_and_invalid_pixels():
    pos, tgt = FOOT
    z = render(pos, look_at(pos, tgt))
    frames = np.stack([z, z, z * 1.4, z, z.copy()])
    frames[1, :10] = 0.0
    m = median_depth(frames)
    np.testing.assert_allclose(m, z, rtol=1e-6)


def _geom_for(pos, r_wc, boxes=()):
    z0 = render(pos, r_wc)
    cal = calibrate(z0, INTR, rng=0)
    return cal, bed_geometry(cal, INTR)


@pytest.mark.parametrize("tilt,roll", [(0, 0), (20, 0), (-10, 25)])
def test_height_of_a_known_box_on_the_bed(tilt, roll):
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt, tilt, roll)
    cal, g = _geom_for(pos, r_wc)
    z = render(pos, r_wc, boxes=[BOX])
    h = height_map(z, g)
    # Every pixel's height equals the world height above the mattress top (exact geometry).
    p = z[..., None] * np.dstack([(np.arange(160)[None, :] - INTR.cx) / INTR.fx * np.ones((120, 1)),
                                  (np.arange(120)[:, None] - INTR.cy) / INTR.fy * np.ones((1, 160)),
                                  np.ones((120, 160))])
    world_z = (p @ r_wc) [..., 2] + pos[2]
    np.testing.assert_allclose(h, world_z - 0.5, atol=2e-4)
    s_len, s_wid = bed_coordinates(z, g)
    area = z * z * g.area_coef
    body = body_mask(h, s_len, s_wid, g, area)
    top = body & (np.abs(h - 0.2) < 0.005)
    assert np.count_nonzero(top) > 50
    assert np.quantile(h[body], 0.95) == pytest.approx(0.2, abs=0.003)
    # The box footprint seen from above: its top face is 0.24 m²; the visible sides add nothing on the plane.
    assert float(area[top].sum()) == pytest.approx(0.24, rel=0.08)
    # Gravity-aligned (eq. 8): in R·p the "up" axis is -y, and -y + d is the height above the bed.
    q = p[body] @ rotation_to_gravity(cal.normal).T
    np.testing.assert_allclose(-q[:, 1] + cal.d, h[body], atol=2e-5)


def test_body_mask_ignores_things_off_the_bed_and_the_headboard():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    _, g = _geom_for(pos, r_wc)
    night_stand = ((0.6, 0.55, 0.0), (1.05, 0.98, 0.55))
    headboard = ((-0.5, 1.0, 0.0), (0.5, 1.06, 0.95))
    z = render(pos, r_wc, boxes=[night_stand, headboard])
    h = height_map(z, g)
    s_len, s_wid = bed_coordinates(z, g)
    assert not np.any(body_mask(h, s_len, s_wid, g, z * z * g.area_coef))


def test_spatial_residual_is_positive_on_the_body_with_the_right_sign():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    _, g = _geom_for(pos, r_wc)
    z = render(pos, r_wc, boxes=[BOX])
    h = height_map(z, g)
    res = spatial_residual(h, 6.0)
    s_len, s_wid = bed_coordinates(z, g)
    body = body_mask(h, s_len, s_wid, g, z * z * g.area_coef)
    assert np.nanmedian(res[body]) > 0.05
    # Eq. 10 as printed, on depth, would keep the wrong side: the body is NEARER, so D - D_smooth < 0 there.
    import cv2
    dz = z - cv2.GaussianBlur(z, (0, 0), 6.0)
    assert np.median(dz[body]) < 0
    with pytest.raises(ValueError, match="`sigma_px`"):
        spatial_residual(h, 0)


def test_temporal_background_follows_still_pixels_only():
    h0 = np.zeros((4, 4), np.float32)
    bg = update_background(None, h0, 0.0)
    still = h0 + np.float32(0.01)
    moving = h0.copy()
    moving[0, 0] = 0.2
    moving[1, 1] = np.nan
    for _ in range(600):        # 60 s at 10 fps, tau 60 s
        bg = update_background(bg, np.where(moving > 0.1, moving, still), 0.1, tau_s=60.0)
    assert bg[2, 2] == pytest.approx(0.01 * (1 - math.exp(-1)), rel=0.02)
    assert bg[0, 0] == 0.0       # a moving pixel is not absorbed into the background
    res = temporal_residual(moving, bg)
    assert res[0, 0] == pytest.approx(0.2) and np.isnan(res[1, 1])


@pytest.mark.parametrize("placement,hfov,pitch,roll,blanket", [
    ("foot", 70, 0, 0, True), ("side", 100, 0, 20, True), ("corner", 100, 10, -10, False),
    ("ceiling", 70, -15, 0, True), ("corner", 70, 10, -10, True)])
def test_calibration_on_noisy_simulated_depth_with_blanket(placement, hfov, pitch, roll, blanket):
    """The simulator's monocular-network noise (scale jitter, ~1 cm smooth error field, edge smear) and a
    blanket over most of the mattress: the bed is still found and level (the floor's normal)."""
    from appliance.sim import Simulation

    sim = Simulation("quiet", seed=5, duration_s=1, fps=10, placement=placement, tilt_deg=pitch, roll_deg=roll,
                     blanket=blanket, hfov_deg=hfov)
    frames = [f.depth for f in sim.frames()][:5]
    cal = calibrate(median_depth(frames), sim.intrinsics, rng=0)
    assert isinstance(cal, BedCalibration), cal
    n, d = sim.camera0.bed_plane(sim.room.mattress_top)
    assert angle_between_deg(cal.normal, n) < 1.0
    assert abs(cal.d - d) / d < 0.05          # the first frames' scale jitter and the blanket's thickness
    assert cal.normal_source == "floor"


def test_a_plane_slicing_above_the_mattress_is_not_taken_for_the_bed(tmp_path):
    # A drawn bedroom (side camera, duvet) at envelope level 0.5: the depth noise makes a plane 10 deg off
    # the mattress, 0.38 m above it, through body, duvet and wall; it paired with the mattress as its "floor"
    # and was taken for the bed (flat region 0.03 m²), so the body was never seen in the whole recording.
    # The same frames at level 0 calibrate right; with the rule, level 0.5 does too.
    import json

    from appliance import sim
    from appliance.core.monitor import calibrate_recording
    from appliance.recording import open_recording
    out = sim.simulate_levels("gtcs", {0.5: tmp_path / "L0.5"}, room="random", seed=2004, seconds=4.0, fps=7.5,
                              res=(160, 120), placement="side", blanket=True)
    truth = json.loads((out[0.5] / "truth.json").read_text())["camera_height_above_bed_m"]
    cal, _info = calibrate_recording(open_recording(out[0.5]))
    assert cal, cal
    assert abs(cal.d - truth) < 0.05, (cal.d, truth)
    assert cal.inlier_ratio > 0.1
