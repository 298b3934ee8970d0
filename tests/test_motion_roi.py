"""Flow inside the bed region only: same motion inside, NaN outside, a smaller computed box, light still gated."""

import math

import cv2
import numpy as np
import pytest

from appliance.motion import FlowTracker
from appliance.motion.flow import MIN_BOX, roi_box

H, W = 120, 160


def texture(seed, sigma=1.5):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), sigma)
    return (t - t.min()) / (t.max() - t.min()) * 180 + 40


BG, PATCH = texture(5), texture(6)


def frame(dx, dy, at=(50, 80, 70, 100)):
    """The background with a textured 30x30 patch shifted by (dx, dy) grid px, and where the patch is."""
    y0, y1, x0, x1 = at
    mask = np.zeros((H, W), np.float32)
    mask[y0:y1, x0:x1] = 1
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    p = cv2.warpAffine(PATCH, m, (W, H), borderMode=cv2.BORDER_REFLECT)
    mk = cv2.warpAffine(mask, m, (W, H))
    return np.clip(BG * (1 - mk) + p * mk, 0, 255).astype(np.uint8), mk > 0.99


def bed(y0=35, y1=95, x0=50, x1=120):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def run(roi, at=(50, 80, 70, 100), n=10):
    """Median flow on the patch (px/frame) per valid frame of a circular jerk, and the last field."""
    tr = FlowTracker(width=W)
    tr.set_roi(roi)
    est, true, prev, f = [], [], (0.0, 0.0), None
    for k in range(n):
        d = (0.6 * math.sin(2 * math.pi * k / 5), 0.4 * math.cos(2 * math.pi * k / 5))
        img, inside = frame(*d, at=at)
        f = tr.update(img, k * 0.04)
        if f.valid:
            est.append(np.median(f.flow[inside], axis=0) * 0.04)
            true.append((d[0] - prev[0], d[1] - prev[1]))
        prev = d
    return np.array(est), np.array(true), f, tr


def test_motion_inside_the_roi_is_measured_as_without_it():
    whole, true, _, _ = run(None)
    inroi, _, f, tr = run(bed())
    assert len(whole) == len(inroi) == 9
    # Both are DIS estimates of the same motion; they differ only through DIS's pyramid depth (its coarsest
    # level follows the image size) and the gain median's pixel set, and the patch lies > 10 px inside the
    # box, clear of the box-edge patches. DIS is accurate to ~0.1 px/frame; demand half of that between them.
    np.testing.assert_allclose(inroi, whole, atol=0.05)
    np.testing.assert_allclose(inroi, true, atol=0.1)
    assert f.valid and f.scale == 1.0 and tr.box == (25, 105, 40, 130)


def test_flow_outside_the_box_is_nan_and_motion_there_does_not_leak_in():
    # The patch jerks at the left edge, outside the bed box; the bed itself is still.
    est, _, f, tr = run(bed(35, 95, 80, 150), at=(45, 75, 5, 35))
    y0, y1, x0, x1 = tr.box
    assert (y0, y1, x0, x1) == (25, 105, 70, 160)
    assert f.valid
    outside = np.ones((H, W), bool)
    outside[y0:y1, x0:x1] = False
    assert np.isnan(f.flow[outside]).all()
    assert np.isfinite(f.flow[y0:y1, x0:x1]).all()
    assert np.isnan(est).all()     # every patch pixel is outside the box
    inner = f.flow[y0 + 10:y1 - 10, x0 + 10:x1 - 10]   # the still bed, away from the box edge
    assert np.percentile(np.hypot(inner[..., 0], inner[..., 1]), 95) * 0.04 < 0.05


def test_the_computed_box_is_the_roi_bounding_box_plus_margin():
    tr = FlowTracker(width=W, roi_margin=10)
    roi = bed(40, 70, 60, 100)
    tr.set_roi(roi)
    img, _ = frame(0, 0)
    tr.update(img, 0.0)
    f = tr.update(frame(0.3, 0)[0], 0.04)
    assert tr.box == (30, 80, 50, 110)
    # The cost path: DIS, Sobel and the warp ran on 50 x 60 grid pixels, 16 % of the 120 x 160 grid.
    y0, y1, x0, x1 = tr.box
    assert (y1 - y0) * (x1 - x0) / (H * W) == pytest.approx(0.156, abs=0.001)
    assert np.count_nonzero(np.isfinite(f.flow[..., 0])) == (y1 - y0) * (x1 - x0)
    tr.set_roi(None)     # the whole grid again
    f = tr.update(frame(0.6, 0)[0], 0.08)
    assert tr.box == (0, H, 0, W) and np.isfinite(f.flow).all()


def test_roi_box_clips_to_the_grid_and_keeps_a_minimum_size():
    m = np.zeros((H, W), bool)
    m[0:5, 150:160] = True                       # a corner: clipped, then grown to MIN_BOX
    y0, y1, x0, x1 = roi_box(m, 10)
    assert (y0, x1) == (0, W) and y1 - y0 >= MIN_BOX and x1 - x0 >= MIN_BOX
    m[:] = False
    m[60, 80] = True                             # one pixel, no margin: the minimum box around it
    y0, y1, x0, x1 = roi_box(m, 0)
    assert (y1 - y0, x1 - x0) == (MIN_BOX, MIN_BOX) and y0 <= 60 < y1 and x0 <= 80 < x1
    assert roi_box(np.zeros((H, W), bool), 10) is None
    assert roi_box(np.ones((H, W), bool), 10) == (0, H, 0, W)


def test_an_empty_roi_gives_no_flow():
    tr = FlowTracker(width=W)
    tr.set_roi(np.zeros((H, W), bool))
    img, _ = frame(0, 0)
    tr.update(img, 0.0)
    f = tr.update(img, 0.04)
    assert not f.valid and f.reason == "empty region" and np.isnan(f.flow).all()


def test_a_roi_of_another_grid_is_ignored():
    tr = FlowTracker(width=W)
    tr.set_roi(np.ones((60, 80), bool))   # e.g. set for another camera size: the whole grid is used
    img, _ = frame(0, 0)
    tr.update(img, 0.0)
    f = tr.update(frame(0.5, 0)[0], 0.04)
    assert f.valid and tr.box == (0, H, 0, W) and np.isfinite(f.flow).all()


@pytest.mark.parametrize("gain", [1.6, 0.5])
def test_light_switched_is_gated_with_a_roi(gain):
    tr = FlowTracker(width=W)
    tr.set_roi(bed())
    img, _ = frame(0, 0)
    tr.update(img, 0.0)
    f = tr.update(np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8), 0.04)
    assert not f.valid and f.reason == "photometric jump" and np.isnan(f.flow).all()


def test_lamp_on_the_bed_is_gated_and_light_off_the_bed_is_not():
    img, _ = frame(0, 0)
    roi = bed(35, 95, 30, 90)
    ramp = np.linspace(1.0, 2.2, 60, dtype=np.float32)[None, :]
    lit_bed = img.astype(np.float32)
    lit_bed[:, 30:90] *= ramp                      # a lamp brightening the bed unevenly
    tr = FlowTracker(width=W)
    tr.set_roi(roi)
    tr.update(img, 0.0)
    f = tr.update(np.clip(lit_bed, 0, 255).astype(np.uint8), 0.04)
    assert not f.valid and f.reason.startswith("photometric")
    # Headlights on the wall right of the bed box (x >= 100 with the 10-px margin): not looked at at all.
    lit_wall = img.astype(np.float32)
    lit_wall[:, 112:] *= 2.5
    lit_wall = np.clip(lit_wall, 0, 255).astype(np.uint8)
    tr = FlowTracker(width=W)
    tr.set_roi(roi)
    tr.update(img, 0.0)
    f = tr.update(lit_wall, 0.04)
    assert tr.box[3] <= 112 and f.valid and f.gain == pytest.approx(1.0, abs=0.02)
    inner = f.flow[45:85, 40:80]
    assert np.percentile(np.hypot(inner[..., 0], inner[..., 1]), 95) * 0.04 < 0.05


# ------------------------------------------------------------------------- replay hands the daemon's ROI over


@pytest.fixture(scope="module")
def quiet_gray(tmp_path_factory):
    from appliance.sim import simulate

    return simulate("quiet", tmp_path_factory.mktemp("roi") / "rec", seed=3, seconds=6.0, fps=10.0, gray=True,
                    placement="side", blanket=False)


def _replayed_fields(rec_path, crop_to_bed):
    from appliance import config
    from appliance.analysis import Analyzer
    from appliance.recording import open_recording
    from appliance.replay import _depth_steps, keyframe_indices

    s = config.from_dict({"depth": {"crop_to_bed": crop_to_bed}}, source="<test>")
    rec = open_recording(rec_path)
    an = Analyzer(s, rec.intrinsics)
    out = []
    for t, depth, field in _depth_steps(rec, keyframe_indices(rec.t, 3.0), True, an):
        an.process(t, depth, motion=field)
        out.append((field, an.bed_box_points(s.depth.crop_above_bed_m)))
    return rec, out


def test_replay_gives_the_tracker_the_bed_outline_the_daemon_gives_it(quiet_gray):
    from appliance.core.bedcrop import outline_mask, project_outline

    rec, out = _replayed_fields(quiet_gray, True)
    calibrated = [i for i, (_, pts) in enumerate(out) if pts is not None]
    assert calibrated and calibrated[0] < len(out) - 10, "the quiet scene must calibrate early"
    first_box = next(i for i, (f, _) in enumerate(out) if f.valid and np.isnan(f.flow).any())
    assert first_box > calibrated[0]                 # the box follows the calibration, never before it
    assert all(np.isfinite(f.flow).all() for f, _ in out[:calibrated[0] + 1] if f.valid)
    # The box is the daemon's: the bed box projected as the daemon's analysis stage does, on the tracker's grid.
    f, pts = out[-1]
    mask = outline_mask(project_outline(pts, rec.intrinsics, 0.1), f.scale, f.flow.shape[:2])
    y0, y1, x0, x1 = roi_box(mask, 10)
    finite = np.isfinite(f.flow[..., 0])
    # Inside the box, flow everywhere but in the blocks without structure above the noise (FlowTracker's
    # `snr_min`: blocks of 8 px); outside it, none.
    inside = finite[y0:y1, x0:x1]
    assert f.valid and inside.any() and not finite.sum() - inside.sum()
    assert finite.mean() < 0.95


def _block_aligned(nan):
    """Whether a (h, w) NaN mask is a union of whole 8x8 blocks from the grid's origin (no crop box edge)."""
    h, w = nan.shape
    for y in range(0, h, 8):
        for x in range(0, w, 8):
            b = nan[y:y + 8, x:x + 8]
            if b.any() and not b.all():
                return False
    return True


def test_replay_without_the_bed_crop_keeps_the_whole_grid(quiet_gray):
    # Flow on the whole grid: NaN only in whole blocks without structure above the noise, never a box.
    _, out = _replayed_fields(quiet_gray, False)
    valid = [f for f, _ in out if f.valid]
    assert valid and all(np.isfinite(f.flow).any() for f in valid)
    assert all(_block_aligned(np.isnan(f.flow[..., 0])) for f in valid)
