"""Disparity -> metric depth: bed-plane fit in disparity space, scale/shift from distance (and height)."""

import math

import numpy as np
import pytest

from appliance.depth import metric
from appliance.recording import Intrinsics

INTR = Intrinsics.from_fov(160, 120, 70.0)


def _bed_depth(intr, tilt_deg, distance_m):
    """z of a plane tilted by `tilt_deg` about the camera x axis, hit by the optical axis at `distance_m`."""
    t = math.radians(tilt_deg)
    n = np.array([0.0, math.sin(t), -math.cos(t)])  # normal toward the camera
    p0 = np.array([0.0, 0.0, distance_m])
    xbar, ybar = metric.normalized_coordinates(intr)
    rays = np.stack(np.broadcast_arrays(xbar[None, :], ybar[:, None], np.ones((intr.height, intr.width))), -1)
    z = (n @ p0) / (rays @ n)
    return z, n, -(n @ p0)  # height of camera above plane = |n·0 + d|


def _disparity(z, s, t):
    return ((1.0 / z) - t) / s


def _with_body(d, rng):
    d = d.copy()
    d[40:80, 50:110] *= 1.0 + rng.uniform(0.05, 0.25, size=(40, 60))  # a sleeper: closer -> larger disparity
    return d


def test_inverse_depth_of_a_plane_is_linear_so_any_affine_disparity_stays_planar():
    # The reason the bed plane cannot fix the shift: every (s, t) back-projects the bed to *a* plane.
    z, _, _ = _bed_depth(INTR, 30.0, 2.0)
    d = _disparity(z, 0.7, 0.05)
    xbar, ybar = metric.normalized_coordinates(INTR)
    for s, t in [(0.7, 0.05), (1.3, 0.0), (0.4, 0.3)]:
        zz = 1.0 / (s * d + t)
        pts = np.stack([xbar[None, :] * zz, ybar[:, None] * zz, zz], -1).reshape(-1, 3)
        centred = pts - pts.mean(0)
        smallest = np.linalg.svd(centred, compute_uv=False)[-1]
        assert smallest / math.sqrt(len(pts)) < 1e-9  # coplanar to rounding, whatever (s, t)


def test_plane_fit_is_robust_to_the_body():
    rng = np.random.default_rng(0)
    z, _, _ = _bed_depth(INTR, 25.0, 2.0)
    d = _with_body(_disparity(z, 2.0, 0.1), rng)
    plane = metric.fit_disparity_plane(d, INTR)
    assert plane
    truth = metric.fit_disparity_plane(_disparity(z, 2.0, 0.1), INTR)
    assert abs(plane.a - truth.a) < 1e-6 and abs(plane.b - truth.b) < 1e-6 and abs(plane.c - truth.c) < 1e-6
    assert plane.inlier_fraction < 0.9  # the body was trimmed


def test_distance_only_reproduces_depth_when_shift_is_zero():
    rng = np.random.default_rng(1)
    z, _, _ = _bed_depth(INTR, 20.0, 2.3)
    d = _with_body(_disparity(z, 0.37, 0.0), rng)
    plane = metric.fit_disparity_plane(d, INTR)
    cal = metric.scale_from_distance(plane, INTR, 2.3)
    assert cal and cal.source == "distance:2.3"
    assert abs(cal.scale - 0.37) / 0.37 < 1e-6 and cal.shift == 0.0
    depth = metric.disparity_to_depth(d, cal.scale, cal.shift)
    bed = np.ones(d.shape, bool)
    bed[40:80, 50:110] = False
    np.testing.assert_allclose(depth[bed], z[bed], rtol=1e-5)
    assert abs(cal.tilt_deg - 20.0) < 1e-3


def test_distance_and_height_recover_scale_and_shift():
    rng = np.random.default_rng(2)
    z, _, height = _bed_depth(INTR, 35.0, 2.0)
    s_true, t_true = 1.7, 0.12
    d = _with_body(_disparity(z, s_true, t_true), rng)
    plane = metric.fit_disparity_plane(d, INTR)
    cal = metric.scale_from_distance_and_height(plane, INTR, 2.0, height)
    assert cal, cal
    assert abs(cal.scale - s_true) / s_true < 1e-5 and abs(cal.shift - t_true) < 1e-5
    assert abs(cal.tilt_deg - 35.0) < 1e-3
    # Distance alone would have assumed t = 0 and got the tilt wrong: the shift matters.
    wrong = metric.scale_from_distance(plane, INTR, 2.0)
    assert abs(wrong.tilt_deg - 35.0) > 1.0


def test_scale_from_references():
    cal = metric.scale_from_references([0.5, 0.25, 0.2], [1.0 / (0.5 * 3 + 0.1), 1.0 / (0.25 * 3 + 0.1),
                                                          1.0 / (0.2 * 3 + 0.1)])
    assert abs(cal.scale - 3.0) < 1e-9 and abs(cal.shift - 0.1) < 1e-9
    assert not metric.scale_from_references([0.5], [2.0])
    assert not metric.scale_from_references([0.5, 0.5], [2.0, 2.0])


def test_failed_fits_are_values_with_reasons():
    d = np.zeros((INTR.height, INTR.width), np.float32)
    f = metric.fit_disparity_plane(d, INTR)
    assert not f and "usable" in f.reason
    z, _, _ = _bed_depth(INTR, 10.0, 2.0)
    plane = metric.fit_disparity_plane(_disparity(z, 1.0, 0.0), INTR)
    too_high = metric.scale_from_distance_and_height(plane, INTR, 2.0, 2.5)
    assert not too_high and "exceeds" in too_high.reason
    with pytest.raises(ValueError):
        metric.scale_from_distance(plane, INTR, 0.0)
    with pytest.raises(ValueError):
        metric.fit_disparity_plane(d[:10], INTR)


def test_disparity_to_depth_marks_invalid_and_metric_passthrough():
    d = np.array([[0.5, 0.0, -1.0, 0.01]], np.float32)
    z = metric.disparity_to_depth(d, 1.0, 0.0, max_depth_m=20.0)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z, [[2.0, 0.0, 0.0, 0.0]])
    m = metric.metric_output_to_depth(np.array([[1.5, -0.1, 25.0]], np.float32), 20.0)
    np.testing.assert_allclose(m, [[1.5, 0.0, 0.0]])


def test_refit_scale_follows_per_frame_drift_on_a_tilted_bed():
    rng = np.random.default_rng(4)
    z, _, height = _bed_depth(INTR, 35.0, 2.0)
    d0 = _disparity(z, 1.7, 0.12)
    plane = metric.fit_disparity_plane(d0, INTR)
    cal = metric.scale_from_distance_and_height(plane, INTR, 2.0, height)
    bed = metric.inverse_plane(plane, cal)
    for s_f, t_f in [(1.2, 0.3), (2.5, -0.05)]:  # the network's normalisation moved between frames
        d = _with_body(_disparity(z, s_f, t_f), rng)
        fit = metric.refit_scale(d, INTR, bed)
        assert fit and fit.source == "tracked"
        assert abs(fit.scale - s_f) / s_f < 1e-5 and abs(fit.shift - t_f) < 1e-5


def test_refit_scale_on_a_head_on_bed_keeps_the_shift():
    rng = np.random.default_rng(5)
    z = np.full((INTR.height, INTR.width), 2.0)
    bed = metric.InversePlane(0.0, 0.0, 0.5)
    d = _with_body(_disparity(z, 0.8, 0.0), rng)
    fit = metric.refit_scale(d, INTR, bed, shift=0.0)
    assert fit and abs(fit.scale - 0.8) < 1e-6 and fit.shift == 0.0
    assert not metric.refit_scale(np.zeros_like(d), INTR, bed)
