"""Pre-processing of camera frames for the depth model: dark-border crop, aspect fit, intrinsics, normalisation."""

import numpy as np
import pytest

from appliance.depth import preprocess as pp
from appliance.depth.manifest import IMAGENET_MEAN, IMAGENET_STD
from appliance.depth.preprocess import Rect
from appliance.recording import Intrinsics


def _letterboxed(rng, h=480, w=640, top=60, bottom=40, left=30, right=50):
    img = np.zeros((h, w, 3), np.uint8)
    img[top:h - bottom, left:w - right] = rng.integers(30, 220, size=(h - top - bottom, w - left - right, 3))
    return img


def test_snap_to_patch():
    assert pp.snap_to_patch(266) == 266
    assert pp.snap_to_patch(270) == 266
    assert pp.snap_to_patch(274) == 280
    assert pp.snap_to_patch(3) == 14
    with pytest.raises(ValueError):
        pp.snap_to_patch(0)


def test_dark_border_bbox_finds_letterbox_and_ignores_hot_pixels():
    rng = np.random.default_rng(1)
    img = _letterboxed(rng)
    img[5, 3] = 255  # hot pixels inside the black bars must not defeat the crop
    img[470, 600] = 255
    r = pp.dark_border_bbox(pp.luminance(img))
    assert r == Rect(30, 60, 590, 440)


def test_dark_border_bbox_keeps_whole_frame_of_a_dark_scene():
    rng = np.random.default_rng(2)
    dark = rng.integers(0, 10, size=(480, 640), dtype=np.uint8)  # night, IR lamp off: all below threshold
    assert pp.dark_border_bbox(dark) == Rect(0, 0, 640, 480)
    # A small bright spot in a dark room is content, not a reason to crop to a sliver.
    dark[200:220, 300:320] = 200
    assert pp.dark_border_bbox(dark) == Rect(0, 0, 640, 480)


def test_luminance_of_grey_is_identity_and_rgb_is_weighted():
    g = np.full((4, 5), 77, np.uint8)
    assert pp.luminance(g) is g
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 1] = 200
    assert abs(int(pp.luminance(rgb)[0, 0]) - round(0.587 * 200)) <= 1
    with pytest.raises(ValueError):
        pp.luminance(np.zeros((4, 5, 2), np.uint8))


@pytest.mark.parametrize("rect,aspect", [(Rect(100, 100, 300, 200), 1.0), (Rect(69, 125, 572, 354), 210 / 98),
                                         (Rect(0, 0, 640, 480), 1.0), (Rect(10, 10, 50, 400), 4 / 3)])
def test_fit_rect_to_aspect_only_grows_and_keeps_aspect(rect, aspect):
    bounds = Rect(0, 0, 640, 480)
    r = pp.fit_rect_to_aspect(rect, aspect, bounds)
    assert r.width >= rect.width and r.height >= rect.height
    assert abs(r.width / r.height - aspect) < 2.0 / min(r.width, r.height) + 1e-9
    # Everything the caller asked for is inside the model's view.
    assert r.x0 <= rect.x0 and r.y0 <= rect.y0 and r.x1 >= rect.x1 and r.y1 >= rect.y1
    if r.width <= bounds.width and r.height <= bounds.height:
        assert r.x0 >= 0 and r.y0 >= 0 and r.x1 <= 640 and r.y1 <= 480


def test_square_model_on_4_3_frame_pads_and_marks_padding_invalid():
    r = pp.fit_rect_to_aspect(Rect(0, 0, 640, 480), 1.0, Rect(0, 0, 640, 480))
    assert r == Rect(0, -80, 640, 560)
    v0, v1, u0, u1 = pp.valid_window(r, 640, 480, 266, 266)
    assert (u0, u1) == (0, 266)
    assert v0 == int(np.ceil(80 * 266 / 640)) and v1 == 266 - v0


def test_crop_intrinsics_maps_projections_consistently():
    intr = Intrinsics.from_fov(640, 480, 70.0)
    rect = Rect(69, 122, 572, 357)
    out = pp.crop_intrinsics(intr, rect, 98, 210)
    assert (out.width, out.height) == (210, 98)
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.8, -0.4, 1.5], [0.8, 0.4, 2.5], size=(50, 3))
    u = intr.fx * pts[:, 0] / pts[:, 2] + intr.cx
    v = intr.fy * pts[:, 1] / pts[:, 2] + intr.cy
    # Same 3-D point through the new intrinsics == old pixel through crop and resize (pixel-centre convention).
    u2 = out.fx * pts[:, 0] / pts[:, 2] + out.cx
    v2 = out.fy * pts[:, 1] / pts[:, 2] + out.cy
    sx, sy = 210 / rect.width, 98 / rect.height
    np.testing.assert_allclose(u2, (u - rect.x0 + 0.5) * sx - 0.5, atol=1e-9)
    np.testing.assert_allclose(v2, (v - rect.y0 + 0.5) * sy - 0.5, atol=1e-9)
    # Agrees with the recording module's own crop-then-scale helpers.
    ref = intr.cropped(rect.x0, rect.y0, rect.width, rect.height).scaled(sx, sy)
    assert abs(ref.cx - out.cx) < 1e-9 and abs(ref.fy - out.fy) < 1e-9


def test_make_input_normalises_and_copies():
    frame = np.empty((120, 160, 3), np.uint8)
    frame[...] = (10, 128, 250)
    x = pp.make_input(frame, Rect(0, 0, 160, 120), 84, 112, IMAGENET_MEAN, IMAGENET_STD)
    assert x.shape == (1, 3, 84, 112) and x.dtype == np.float32 and x.flags.c_contiguous
    for c, val in enumerate((10, 128, 250)):
        np.testing.assert_allclose(x[0, c], (val / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c], atol=1e-5)
    assert not np.shares_memory(x, frame)


def test_make_input_grey_is_replicated_and_padding_is_mean_colour():
    grey = np.full((100, 100), 60, np.uint8)
    x = pp.make_input(grey, Rect(0, -50, 100, 150), 28, 14, IMAGENET_MEAN, IMAGENET_STD)
    assert x.shape == (1, 3, 28, 14)
    np.testing.assert_allclose(x[0, 0, 14], (60 / 255 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], atol=1e-5)
    assert np.abs(x[0, :, 0]).max() < 0.25  # padded rows: the mean grey, close to 0 after normalisation
    with pytest.raises(ValueError):
        pp.make_input(grey.astype(np.float32), Rect(0, 0, 100, 100), 28, 28, IMAGENET_MEAN, IMAGENET_STD)
    with pytest.raises(ValueError):
        pp.make_input(grey, Rect(0, 0, 100, 100), 30, 28, IMAGENET_MEAN, IMAGENET_STD)


def test_roi_from_bed_corners():
    intr = Intrinsics.from_fov(640, 480, 70.0)
    corners = np.array([[-1.0, -0.45, 2.0], [1.0, -0.45, 2.0], [1.0, 0.45, 2.0], [-1.0, 0.45, 2.0]])
    r = pp.roi_from_points(corners, intr, margin=0.0)
    m_per_px = 2.0 / intr.fx
    assert abs(r.width - 2.0 / m_per_px) <= 2 and abs(r.height - 0.9 / m_per_px) <= 2
    big = pp.roi_from_points(corners, intr, margin=0.5)
    assert big == Rect(0, big.y0, 640, big.y1) and big.y0 < r.y0  # clipped to the image
    with pytest.raises(ValueError):
        pp.roi_from_points([[0.0, 0.0, -1.0]], intr)


@pytest.mark.parametrize("far_z", [1.8, 2.6, 3.5])
@pytest.mark.parametrize("pixel_m", [0.008, 0.0125, 0.02])
def test_crop_input_size_is_the_smallest_that_resolves_the_far_end(far_z, pixel_m):
    cam = Intrinsics.from_fov(640, 480, 70.0)
    rect = Rect(100, 150, 540, 370)   # 440x220 camera pixels
    budget = 266 * 266
    (h, w), got = pp.crop_input_size(rect, cam, far_z, pixel_m, budget)
    assert h % 14 == 0 and w % 14 == 0 and h * w <= budget
    s_needed = far_z / (cam.fx * pixel_m)
    if s_needed <= 1.0 and np.ceil(440 * s_needed / 14) * np.ceil(220 * s_needed / 14) * 196 <= budget:
        # Resolution met, and one patch less on either side would not meet it.
        assert got <= pixel_m * (1 + 1e-9)
        assert far_z / (cam.fx * (w - 14) / 440) > pixel_m or far_z / (cam.fx * (h - 14) / 220) > pixel_m
    else:
        # Camera-limited (never more model pixels than camera pixels) or budget-limited.
        assert w <= 440 + 14 and h <= 220 + 14
    # The aspect follows the crop's (within one patch of rounding).
    assert abs(w / h - 2.0) <= 14.0 / h + 1e-9


def test_crop_input_size_caps_at_camera_pixels_and_budget():
    cam = Intrinsics.from_fov(320, 240, 70.0)
    rect = Rect(0, 0, 200, 100)
    (h, w), got = pp.crop_input_size(rect, cam, 5.0, 0.001, 10 ** 6)   # asks for far more than the camera has
    assert (h, w) == (112, 210)                                           # 100x200 rounded up to patches
    assert got > 0.001
    (h, w), _ = pp.crop_input_size(rect, cam, 5.0, 0.001, 56 * 112)    # and a budget of 56x112 holds
    assert h * w <= 56 * 112 and h % 14 == 0 and w % 14 == 0
    with pytest.raises(ValueError):
        pp.crop_input_size(rect, cam, 0.0, 0.01, 1000)
