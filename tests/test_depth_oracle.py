"""The image -> depth geometry, checked with a model that says something (appliance.depth.oracle).

A ray-cast bedroom (floor and a mattress, the camera pitched and rolled, black bars top and bottom) has its
inverse depth written into the frame; the oracle graph decodes it with the real input layout and
normalisation. The depth stage (dark-border crop, bed crop, letterbox, resize, intrinsics) must then return
the scene's depth along the rays its intrinsics name, to 1 mm, and a one-pixel shift, a flip or a transpose
in the pre-processing must break that. The expectation is the test's own ray cast, not the stage's code.
"""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.ndimage import maximum_filter, minimum_filter

from appliance.core import bed as core_bed
from appliance.depth import oracle, preprocess
from appliance.depth.preprocess import Rect
from appliance.depth.session import DepthEstimator, DepthStage
from appliance.recording import Intrinsics

CAM = Intrinsics.from_fov(640, 480, 70.0)
TOL_M = 0.001
BED_HALF_WIDTH, BED_NEAR, BED_FAR = 0.7, 0.3, 2.3   # mattress in world metres (x across, z ahead of the camera)


class Scene:
    """Floor and mattress top (planes), seen by a camera `cam_h` above the floor, pitched and rolled.

    World: y down (gravity), camera at the origin. `up` is the world's up in camera coordinates, i.e. the
    mattress normal toward the camera; the camera is `cam_h - bed_h` above the mattress.
    """

    def __init__(self, cam=CAM, cam_h=2.0, pitch_deg=55.0, roll_deg=25.0, bed_h=0.5, bars=30,
                 bed=(BED_HALF_WIDTH, BED_NEAR, BED_FAR)):
        p, r = np.radians(pitch_deg), np.radians(roll_deg)
        zc, yc, xc = np.array([0, np.sin(p), np.cos(p)]), np.array([0, np.cos(p), -np.sin(p)]), np.array([1.0, 0, 0])
        xr, yr = np.cos(r) * xc + np.sin(r) * yc, -np.sin(r) * xc + np.cos(r) * yc
        self.R = np.stack([xr, yr, zc], axis=1)          # world = R @ camera
        self.up = self.R.T @ np.array([0.0, -1.0, 0.0])
        self.cam, self.cam_h, self.bed_h, self.bars = cam, cam_h, bed_h, bars
        self.bed = bed

    @property
    def height_above_mattress_m(self):
        return self.cam_h - self.bed_h

    def rays(self, intr):
        xb = (np.arange(intr.width) - intr.cx) / intr.fx
        yb = (np.arange(intr.height) - intr.cy) / intr.fy
        return np.stack(np.broadcast_arrays(xb[None, :], yb[:, None], np.ones((1, 1))), -1), xb, yb

    def depth(self, intr):
        """(z (H, W) metres along the optical axis, label (H, W)) for the pixels of `intr`.

        Labels: 0 floor, 1 mattress, -1 a black bar of the camera frame, -2 outside the camera frame.
        """
        rays, xb, yb = self.rays(intr)
        down = np.minimum(rays @ self.up, -1e-9)
        z_floor, z_bed = -self.cam_h / down, -(self.cam_h - self.bed_h) / down
        world = (rays * z_bed[..., None]) @ self.R.T
        half_width, near, far = self.bed
        on_bed = (np.abs(world[..., 0]) < half_width) & (world[..., 2] > near) & (world[..., 2] < far)
        label = on_bed.astype(int)
        u_cam, v_cam = self.cam.fx * xb + self.cam.cx, self.cam.fy * yb + self.cam.cy
        bar = (v_cam < self.bars - 0.5) | (v_cam > self.cam.height - self.bars - 0.5)
        label[bar, :] = -1
        label[:, (u_cam < -0.5) | (u_cam > self.cam.width - 0.5)] = -2
        label[(v_cam < -0.5) | (v_cam > self.cam.height - 0.5), :] = -2
        return np.where(on_bed, z_bed, z_floor), label

    def frame(self):
        z, label = self.depth(self.cam)
        w = np.where(label == -1, oracle.W0, 1.0 / z)   # the bars are black whatever lies behind them
        img = oracle.encode(w)
        img[label == -1] = 0
        return img

    def bed_points(self):
        """Mattress corners and the same raised 0.3 m, camera frame (what the daemon crops to)."""
        half_width, near, far = self.bed
        pts = [(x, self.cam_h - self.bed_h - up, z) for x in (-half_width, half_width)
               for z in (near, far) for up in (0.0, 0.3)]
        return np.asarray(pts) @ self.R      # camera = R.T @ world


SCENE = Scene()


def depth_error(res, scene=SCENE):
    """(max |z - z_true| over the checked pixels, number checked, pixels wrongly valid/invalid).

    Checked: pixels whose neighbourhood (the resize's support, in model pixels) lies on one surface inside the
    frame's content and inside the map; across a depth edge or a black bar the resize mixes surfaces by design,
    and at the crop's edge it replicates the border.
    """
    z_true, label = scene.depth(res.intrinsics)
    s = res.intrinsics.fx / scene.cam.fx   # model pixels per camera pixel
    r = int(np.ceil(2 * max(1.0, s))) + 1
    size = 2 * r + 1
    one_surface = (minimum_filter(label, size, mode="constant", cval=-3)
                   == maximum_filter(label, size, mode="constant", cval=-3))
    checked = one_surface & (label >= 0)
    err = np.abs(res.depth.astype(np.float64) - z_true)[checked]
    # Padding beyond the camera frame is invalid (0); content well inside the frame is valid.
    inside = minimum_filter(label, 3, mode="nearest") >= 0
    wrong = int(np.count_nonzero(res.depth[label == -2] != 0) + np.count_nonzero(res.depth[inside] <= 0))
    return float(err.max()), int(checked.sum()), wrong


@pytest.fixture(scope="module")
def oracles(tmp_path_factory):
    d = tmp_path_factory.mktemp("oracle")
    paths = {}
    for name, hw, dynamic in (("square", (266, 266), True), ("wide", (224, 308), True), ("fixed", (266, 266), False)):
        paths[name] = str(d / f"{name}.onnx")
        oracle.write_model(paths[name], "metric", hw, dynamic)
    paths["relative"] = str(d / "relative.onnx")
    oracle.write_model(paths["relative"], "relative", (266, 266), True, scale=3.7, shift=0.9)
    return paths


def _crops():
    bed = preprocess.roi_from_points(SCENE.bed_points(), CAM, margin=0.1)
    return {"whole": None, "bed": bed, "edge": Rect(0, 0, 640, 100), "small": Rect(300, 200, 400, 300)}


CROPS = _crops()


def _input_hw(est, roi):
    """The size the daemon gives a bed crop on a dynamic-size model (crop_input_size), None otherwise."""
    if roi is None or not est.dynamic:
        return None
    far_z = float(np.max(SCENE.bed_points()[:, 2]))
    return preprocess.crop_input_size(roi, CAM, far_z, 0.0125, est.default_hw[0] * est.default_hw[1])[0]


def _run(path, crop, frame=None):
    stage = DepthStage(DepthEstimator(path, threads=1))
    roi = CROPS[crop]
    stage.set_roi(roi, input_hw=_input_hw(stage.estimator, roi))
    return stage.process(SCENE.frame() if frame is None else frame, CAM)


def test_scene_is_what_the_oracle_needs():
    z, label = SCENE.depth(CAM)
    inside = label >= 0
    assert 0.25 < (label == 1).mean() < 0.6 and (label == 0).mean() > 0.2   # mattress and floor in view
    assert oracle.W0 < (1 / z[inside]).min() and (1 / z[inside]).max() < oracle.W1
    frame = SCENE.frame()
    # The dark-border crop finds the bars (the encoding keeps the content bright).
    assert preprocess.dark_border_bbox(preprocess.luminance(frame)) == Rect(0, 30, 640, 450)
    # The optical axis meets the mattress (the technician's distance is measured there).
    assert label[round(CAM.cy), round(CAM.cx)] == 1


@pytest.mark.parametrize("model", ["square", "wide", "fixed"])
@pytest.mark.parametrize("crop", list(CROPS))
def test_stage_returns_the_scene_depth_at_the_pixels_its_intrinsics_name(oracles, model, crop):
    res = _run(oracles[model], crop)
    err, n, wrong = depth_error(res)
    assert n > 0.3 * res.depth.size or (crop == "edge" and n > 0.1 * res.depth.size), n
    assert wrong == 0
    assert err <= TOL_M, f"{model}/{crop}: {1e3 * err:.3f} mm"


# Pre-processing mutated the ways a pipeline goes wrong; each must break the depth somewhere.
_make_input, _resize = preprocess.make_input, preprocess._resize


def _shift(dx, dy):
    def make_input(frame, rect, *args, **kwargs):
        return _make_input(frame, dataclasses.replace(rect, x0=rect.x0 + dx, x1=rect.x1 + dx,
                                                      y0=rect.y0 + dy, y1=rect.y1 + dy), *args, **kwargs)
    return ("make_input", make_input)


def _flip(frame, rect, *args, **kwargs):
    return np.ascontiguousarray(_make_input(frame, rect, *args, **kwargs)[:, :, :, ::-1])


def _transposed_resize(crop, out_height, out_width):
    return cv2.resize(np.ascontiguousarray(crop.swapaxes(0, 1)), (out_width, out_height),
                      interpolation=cv2.INTER_AREA)


def _intrinsics_without_half_pixel(intrinsics, rect, out_height, out_width):
    sx, sy = out_width / rect.width, out_height / rect.height
    return Intrinsics(intrinsics.fx * sx, intrinsics.fy * sy, (intrinsics.cx - rect.x0) * sx,
                      (intrinsics.cy - rect.y0) * sy, int(out_width), int(out_height))


MUTATIONS = {"shift-x-1px": _shift(1, 0), "shift-y-1px": _shift(0, 1), "flip": ("make_input", _flip),
             "transpose": ("_resize", _transposed_resize),
             "no-half-pixel": ("crop_intrinsics", _intrinsics_without_half_pixel)}


@pytest.mark.parametrize("mutation", list(MUTATIONS))
def test_mutated_preprocessing_fails_the_check(oracles, monkeypatch, mutation):
    attr, fake = MUTATIONS[mutation]
    monkeypatch.setattr(preprocess, attr, fake)
    caught = {}
    for crop in ("whole", "bed", "small"):
        res = _run(oracles["square"], crop)
        err, _n, wrong = depth_error(res)
        caught[crop] = (err > TOL_M or wrong > 0, round(1e3 * err, 2))
    if mutation == "no-half-pixel":
        # Off by (s - 1)/2 model pixels: nothing at s = 1, a visible shift where the crop is shrunk.
        assert caught["whole"][0] and caught["bed"][0], caught
    else:
        assert all(c for c, _ in caught.values()), caught


def _mattress_mask(intr):
    _, label = SCENE.depth(intr)
    return minimum_filter(label, 5, mode="nearest") == 1


@pytest.mark.parametrize("how", ["metric", "relative-distance-height"])
def test_core_calibration_on_oracle_depth(oracles, how):
    frame = SCENE.frame()
    z_axis = SCENE.height_above_mattress_m / -SCENE.up[2]   # where the optical axis meets the mattress
    if how == "metric":
        stage = DepthStage(DepthEstimator(oracles["square"], threads=1))
    else:
        # A relative model: the stage must find scale and shift from the technician's distance (at the
        # principal point) and the camera's height above the mattress.
        stage = DepthStage(DepthEstimator(oracles["relative"], threads=1))
        _, out = stage.calibrate(frame, CAM, distance_m=1.0)   # for the output intrinsics only
        stage.scale = None
        fit, out = stage.calibrate(frame, CAM, distance_m=float(z_axis), bed_mask=_mattress_mask(out.intrinsics),
                                   camera_height_m=SCENE.height_above_mattress_m)
        assert fit, fit
        assert abs(fit.scale * 3.7 - 1) < 1e-3 and abs(fit.shift / fit.scale + 0.9) < 1e-3, fit
    res = stage.process(frame, CAM)
    cal = core_bed.calibrate(res.depth, res.intrinsics, rng=0)
    assert cal, cal
    angle = np.degrees(np.arccos(min(1.0, float(np.dot(cal.normal, SCENE.up)))))
    assert angle <= 0.2, angle
    h = SCENE.height_above_mattress_m
    assert abs(cal.camera_height_above_bed_m - h) <= 0.005 * h, (cal.camera_height_above_bed_m, h)


# ------------------------------------------------------------------ int8 against a model that says something

MIX = [[0.8, 0.3], [-0.4, 0.9]]


def _weight_scales(path):
    """{weight name: per-column scales} of the MatMulInteger weights of a dynamic-int8 graph."""
    import onnx
    from onnx import numpy_helper

    g = onnx.load(path).graph
    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    return {node.input[1].removesuffix("_quantized"): inits[node.input[1].removesuffix("_quantized") + "_scale"]
            for node in g.node if node.op_type == "MatMulInteger"}


def int8_depth_bound(model_input, checked, z, scales):
    """Largest |z_int8 - z_fp32| (m) the int8 steps allow on the oracle with MIX, at the `checked` pixels.

    Dynamic int8: activations uint8 with scale (max(0, max) - min(0, min)) / 255 over the tensor, weights
    int8 with the model's per-column scales; each rounding is at most half a step. The errors of the two
    MatMuls are bounded term by term, become a phase error through the fine channels' amplitude, a level
    error through the period, and a depth error through z² · dw.
    """
    W = np.asarray(MIX)
    V = np.linalg.inv(W)
    gb = model_input[1:, :, :]                                  # G, B levels at model resolution
    x_max, x_min = float(gb.max()), float(gb.min())
    s1 = (max(0.0, x_max) - min(0.0, x_min)) / 255
    sw, sv = scales["mix"], scales["unmix"]
    xa = max(abs(x_max), abs(x_min))
    dy = np.array([sum(abs(W[i, j]) * s1 / 2 + (xa + s1 / 2) * sw[j] / 2 for i in range(2)) for j in range(2)])
    y_hi = np.array([sum(max(0.0, W[i, j] * x_max, W[i, j] * x_min) for i in range(2)) for j in range(2)]) + dy
    y_lo = np.array([sum(min(0.0, W[i, j] * x_max, W[i, j] * x_min) for i in range(2)) for j in range(2)]) - dy
    s2 = (max(0.0, y_hi.max()) - min(0.0, y_lo.min())) / 255
    ya = max(abs(y_hi).max(), abs(y_lo).max())
    du = np.array([sum(abs(V[j, c]) * (dy[j] + s2 / 2) + (ya + s2 / 2) * sv[c] / 2 for j in range(2))
                   for c in range(2)])
    amplitude = np.hypot(gb[0] - oracle.CENTRE, gb[1] - oracle.CENTRE)[checked].min()
    dphi = np.arcsin(min(1.0, float(np.hypot(*du)) / amplitude))
    dw = oracle.level_step_inverse_m() * oracle.PERIOD * dphi / (2 * np.pi)
    zc = z[checked]
    return float(np.max(zc * zc * dw / (1 - zc * dw)))


def _levels(frame, hw):
    """The model input of the whole view as the stage builds it, back in 0..255 levels (C, H, W)."""
    from appliance.depth import manifest as mf

    border = preprocess.dark_border_bbox(preprocess.luminance(frame))
    rect = preprocess.model_rect(frame.shape, border, *hw)
    x = preprocess.make_input(frame, rect, *hw, mf.IMAGENET_MEAN, mf.IMAGENET_STD)[0]
    return x * (255 * np.asarray(mf.IMAGENET_STD)[:, None, None]) + 255 * np.asarray(mf.IMAGENET_MEAN)[:, None, None]


@pytest.mark.parametrize("scheme", ["u8s8-reduce-range", "u8s8", "u8u8"])
def test_int8_oracle_depth_stays_within_the_bound_of_its_int8_steps(tmp_path, scheme):
    from appliance.depth import manifest as mf
    from appliance.depth import quantize

    fp32, q = str(tmp_path / "fp32.onnx"), str(tmp_path / "int8.onnx")
    oracle.write_model(fp32, "metric", (266, 266), True, mix=MIX)
    quantize.quantize_dynamic_model(fp32, q, scheme)
    mf.write_manifest(q, kind="metric", input_height=266, input_width=266, dynamic_size=True, max_depth_m=20.0,
                      precision="int8-dynamic", int8_scheme=scheme, int8_scheme_reason="test")
    ref, res = _run(fp32, "whole"), _run(q, "whole")
    assert depth_error(ref)[0] <= TOL_M          # the mix is the identity in fp32
    z_true, label = SCENE.depth(ref.intrinsics)
    size = 2 * (int(np.ceil(2 * max(1.0, ref.intrinsics.fx / CAM.fx))) + 1) + 1
    checked = (minimum_filter(label, size, mode="constant", cval=-3)
               == maximum_filter(label, size, mode="constant", cval=-3)) & (label >= 0)
    bound = int8_depth_bound(_levels(SCENE.frame(), (266, 266)), checked, z_true, _weight_scales(q))
    err = float(np.abs(res.depth.astype(np.float64) - ref.depth)[checked].max())
    # The int8 steps really move the depth, and never beyond what they allow. Measured (max over the checked
    # pixels, bound): reduce-range 1.23 mm (7.1), u8s8 1.06 (4.1), u8u8 0.61 (3.0).
    assert 0.05 * bound < err <= bound, (scheme, 1e3 * err, 1e3 * bound)


def test_the_daemon_calibrates_the_bed_on_the_oracle_through_its_own_path(tmp_path):
    # The daemon's path end to end: camera frames -> its depth stage (a relative model, whose shift is 0 here,
    # calibrated from [calibration] camera_to_mattress_m only, as the daemon does) -> the core's bed fit,
    # which rescales the depth so the mattress meets the optical axis at that distance -> the bed crop and
    # the per-frame re-fit inside it. The bed it reports must be the scene's.
    import time

    from appliance.capture import RenderSource
    from appliance.pipeline import Pipeline
    from tests.helpers.pipeline import ListOutput, settings_for

    scene = Scene(bed=(0.45, 0.8, 2.3))   # a single bed: the crop to it saves half the view
    path = str(tmp_path / "relative.onnx")
    oracle.write_model(path, "relative", (266, 266), True, scale=2.5, shift=0.0)
    frame = scene.frame()
    z_axis = scene.height_above_mattress_m / -scene.up[2]
    s = settings_for(tmp_path, calibration={"camera_to_mattress_m": round(float(z_axis), 4)},
                     depth={"keyframe_fps": 4.0, "threads": 1}, camera={"fps": 4.0})
    out = ListOutput()
    rng = np.random.default_rng(0)

    def camera(t):
        # A live camera's frames are never identical (the daemon calls that a frozen camera): sensor noise in
        # the black bar's top row, below the dark-border threshold, where no depth is compared.
        f = frame.copy()
        f[0] = rng.integers(0, 10, size=f[0].shape, dtype=np.uint8)
        return None, f

    p = Pipeline(s, source=RenderSource(camera, CAM, fps=4.0, speed=2.0),
                 outputs=[out], speed=2.0, estimator=DepthStage(DepthEstimator(path, threads=1)))
    p.start()
    try:
        cal = out.wait_for("calibrated", timeout=30.0)
        assert cal is not None, p.snapshot()
        end = time.monotonic() + 15.0
        while time.monotonic() < end and p.models.estimator._roi is None:
            time.sleep(0.1)
        roi = p.models.estimator._roi
        time.sleep(2.0)
        signals = p.analyzer.last_signals
    finally:
        p.stop()
    h = scene.height_above_mattress_m
    angle = np.degrees(np.arccos(min(1.0, float(np.dot(cal["plane_normal"], scene.up)))))
    assert angle <= 0.2 and abs(cal["camera_height_above_bed_m"] - h) <= 0.005 * h, (angle, cal)
    # The daemon narrowed the model to the bed, and there the mattress still lies on the calibrated plane
    # (the stage's scale re-fitted per frame against the core's plane, in the stage's own units).
    assert roi is not None and roi.width * roi.height < 0.7 * CAM.width * CAM.height, roi
    assert signals.valid and signals.plane_residual_m < 0.005, signals
    assert not [e for e in out.events if e["event"] == "fault"], out.events


def test_distance_only_calibration_on_the_mattress_reproduces_the_scene_on_a_pure_scale_model(tmp_path):
    # [calibration] camera_to_mattress_m alone (the shift taken as 0). On a relative model whose disparity is
    # a pure scale of the inverse depth that assumption holds, so with the plane fitted on the mattress the
    # whole depth map must come out right, not only the entered distance at the principal point, and the bed
    # crop's per-frame re-fit must keep it so. (Without the mattress mask the stage's fit spans floor and
    # mattress: 17 % off here; the daemon's core rescales that away, see the test above.)
    path = str(tmp_path / "relative.onnx")
    oracle.write_model(path, "relative", (266, 266), True, scale=2.5, shift=0.0)
    stage = DepthStage(DepthEstimator(path, threads=1))
    frame = SCENE.frame()
    z_axis = SCENE.height_above_mattress_m / -SCENE.up[2]
    _, out = stage.calibrate(frame, CAM, distance_m=1.0)   # for the output intrinsics only
    stage.scale = None
    fit, _out = stage.calibrate(frame, CAM, distance_m=float(z_axis), bed_mask=_mattress_mask(out.intrinsics))
    assert fit and fit.source.startswith("distance:") and abs(fit.scale * 2.5 - 1) < 1e-3, fit
    err, n, wrong = depth_error(stage.process(frame, CAM))
    assert err <= TOL_M and wrong == 0 and n > 0.3 * 266 * 266, (1e3 * err, n, wrong)
    bed = CROPS["bed"]
    # The daemon hands the crop the mattress pixels of the calibration (camera image resolution).
    stage.set_roi(bed, bed_mask=_mattress_mask(CAM), input_hw=_input_hw(stage.estimator, bed))
    res = stage.process(frame, CAM)
    assert stage.last_scale.source == "tracked"
    assert depth_error(res)[0] <= TOL_M
