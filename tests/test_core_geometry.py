"""Known-answer tests of back-projection, disparity->depth, Rodrigues gravity alignment and the MSAC plane fit."""

import math

import numpy as np
import pytest

from appliance.core import (
    FailedFit,
    angle_between_deg,
    backproject,
    disparity_to_depth,
    extract_planes,
    fit_plane_ransac,
    lstsq_plane,
    pixel_rays,
    required_trials,
    rotation_to_gravity,
    scale_from_distance,
    tilt_roll_deg,
    valid_points,
)
from appliance.core.rotation import skew
from appliance.recording import Intrinsics

INTR = Intrinsics(100.0, 110.0, 39.5, 29.5, 80, 60)


# ------------------------------------------------------------------------------------------ back-projection

def test_backproject_follows_eqs_2_3():
    z = np.full((60, 80), 2.0, np.float32)
    z[10, 70] = 3.0
    z[0, 0] = np.nan
    z[1, 1] = -1.0
    p = backproject(z, INTR)
    assert p.shape == (60, 80, 3) and p.dtype == np.float32
    np.testing.assert_allclose(p[10, 70], [(70 - 39.5) * 3.0 / 100.0, (10 - 29.5) * 3.0 / 110.0, 3.0], rtol=1e-6)
    assert np.all(np.isnan(p[0, 0])) and np.all(np.isnan(p[1, 1]))
    # The principal point looks straight down the optical axis.
    np.testing.assert_allclose(pixel_rays(Intrinsics(100, 100, 5, 7, 11, 9))[7, 5], [0, 0, 1])


def test_valid_points_decimates_on_a_grid_and_indexes_pixels():
    z = np.full((60, 80), 1.5, np.float32)
    z[::2, ::2][3, 4] = np.nan
    pts, flat = valid_points(z, INTR, step=2)
    assert len(pts) == 30 * 40 - 1
    v, u = np.divmod(flat, 80)
    assert np.all(u % 2 == 0) and np.all(v % 2 == 0)
    np.testing.assert_allclose(pts[:, 2], 1.5)
    with pytest.raises(ValueError, match="`step`"):
        valid_points(z, INTR, step=0)


def test_shape_mismatch_names_the_parameter():
    with pytest.raises(ValueError, match="`depth`"):
        backproject(np.ones((10, 10), np.float32), INTR)


def test_disparity_to_depth_roundtrip_and_invalid():
    z = np.array([[0.5, 1.0], [2.0, 4.0]], np.float32)
    scale, shift = 0.8, 0.05
    disp = (1.0 / z - shift) / scale
    np.testing.assert_allclose(disparity_to_depth(disp, scale, shift), z, rtol=1e-5)
    out = disparity_to_depth(np.array([[0.0, -1.0, np.nan]]), 1.0)
    assert np.all(np.isnan(out))
    with pytest.raises(ValueError, match="`scale`"):
        disparity_to_depth(disp, 0.0)


def test_scale_from_distance_sets_the_centre_depth():
    rng = np.random.default_rng(0)
    disp = (1.0 + 0.01 * rng.standard_normal((60, 80))).astype(np.float32) * 3.0
    scale = scale_from_distance(disp, 2.4, intrinsics=INTR)
    z = disparity_to_depth(disp, scale)
    assert abs(np.median(z[26:33, 36:43]) - 2.4) < 0.01
    disp[20:40, 30:50] = np.nan
    assert isinstance(scale_from_distance(disp, 2.4, intrinsics=INTR), FailedFit)
    assert not scale_from_distance(disp, 2.4, intrinsics=INTR)
    with pytest.raises(ValueError, match="`distance_m`"):
        scale_from_distance(disp, -1.0, intrinsics=INTR)


# ------------------------------------------------------------------------------------------ Rodrigues

def _check_rotation(R, n, t=(0.0, -1.0, 0.0)):
    n = np.asarray(n, float) / np.linalg.norm(n)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    np.testing.assert_allclose(R @ n, np.asarray(t) / np.linalg.norm(t), atol=1e-9)


def test_rotation_maps_random_normals_to_gravity_up():
    rng = np.random.default_rng(3)
    for n in rng.standard_normal((200, 3)):
        _check_rotation(rotation_to_gravity(n), n)


def test_rotation_equals_the_papers_eq_7_where_it_is_well_conditioned():
    n = np.array([0.2, -0.9, -0.4])
    n /= np.linalg.norm(n)
    t = np.array([0.0, -1.0, 0.0])
    v = np.cross(n, t)
    c = n @ t
    s = np.linalg.norm(v)
    assert abs(c - (-n[1])) < 1e-15 and abs(s - math.hypot(n[0], n[2])) < 1e-15  # eq. 6
    K = skew(v)
    paper = np.eye(3) + K + K @ K * (1 - c) / s ** 2
    np.testing.assert_allclose(rotation_to_gravity(n), paper, atol=1e-12)


@pytest.mark.parametrize("n", [(0, -1, 0), (0, 1, 0), (1e-9, -1, 0), (1e-9, 1, 0), (0, 1, 1e-9),
                               (-1e-9, 1, 1e-9), (3e-16, 1, 0), (0, -1, -1e-12)])
def test_rotation_degenerate_and_near_degenerate_cases(n):
    R = rotation_to_gravity(n)
    _check_rotation(R, n)


def test_rotation_parallel_is_identity_and_antiparallel_is_a_half_turn():
    np.testing.assert_array_equal(rotation_to_gravity((0, -2, 0)), np.eye(3))
    R = rotation_to_gravity((0, 1, 0))
    assert abs(np.trace(R) - (-1.0)) < 1e-12  # rotation by pi
    with pytest.raises(ValueError, match="`normal`"):
        rotation_to_gravity((0, 0, 0))


def test_tilt_and_roll_of_known_normals():
    # Camera looking straight down at the bed: the bed normal (toward the camera) is -z.
    assert tilt_roll_deg((0, 0, -1)) == pytest.approx((0.0, 0.0), abs=1e-9)
    # Pitched 60° below the horizon, upright: tilt 30° from straight down, roll 0.
    a = math.radians(60)
    tilt, roll = tilt_roll_deg((0, -math.cos(a), -math.sin(a)))
    assert tilt == pytest.approx(30.0) and roll == pytest.approx(0.0, abs=1e-9)
    # Rolled: gravity appears toward image right.
    tilt, roll = tilt_roll_deg((-math.sin(math.radians(20)) * 0.8, -math.cos(math.radians(20)) * 0.8, -0.6))
    assert roll == pytest.approx(20.0)


# ------------------------------------------------------------------------------------------ RANSAC / MSAC

def _plane_cloud(n_in, outlier_frac, rng, noise=0.004, normal=(0.15, -0.8, -0.55), d=1.6):
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    uv = rng.uniform(-1.2, 1.2, (n_in, 2))
    pts = -d * n + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, noise, (n_in, 1)) * n
    n_out = round(n_in * outlier_frac / (1 - outlier_frac))
    out = -d * n + rng.uniform(-1.5, 1.5, (n_out, 3))
    allp = np.vstack([pts, out])
    truth = np.zeros(len(allp), bool)
    truth[:n_in] = True
    perm = rng.permutation(len(allp))
    return allp[perm], truth[perm], n, d


@pytest.mark.parametrize("outliers", [0.3, 0.45, 0.6])
def test_ransac_recovers_plane_with_outliers(outliers):
    rng = np.random.default_rng(11)
    pts, truth, n, d = _plane_cloud(8000, outliers, rng)
    fit = fit_plane_ransac(pts.astype(np.float32), 0.015, rng=5)
    assert fit
    assert angle_between_deg(fit.normal, n) < 0.5
    assert abs(fit.d - d) < 0.002
    assert fit.d > 0 and fit.normal @ n > 0   # oriented toward the camera (the origin)
    # The inlier mask: nearly every true inlier, and only outliers that happen to lie within the threshold.
    assert np.mean(fit.inliers[truth]) > 0.99
    assert np.mean(fit.inliers[~truth]) < 0.05
    assert abs(fit.inlier_ratio - fit.inliers.mean()) < 1e-12
    assert 0 < fit.rmse_m < 0.006
    assert required_trials(fit.inlier_ratio, 0.999) <= fit.trials <= 2000


def test_ransac_float64_input_and_reproducible_seed():
    rng = np.random.default_rng(2)
    pts, _, n, _ = _plane_cloud(3000, 0.3, rng)
    a = fit_plane_ransac(pts, 0.015, rng=7)
    b = fit_plane_ransac(pts, 0.015, rng=7)
    np.testing.assert_array_equal(a.normal, b.normal)
    assert angle_between_deg(a.normal, n) < 0.5


def test_ransac_adaptive_trial_count():
    rng = np.random.default_rng(4)
    pts, _, _, _ = _plane_cloud(5000, 0.0, rng)
    fit = fit_plane_ransac(pts, 0.015, batch_size=16, rng=0)
    assert fit.trials == 16          # an all-inlier cloud stops after the first batch
    assert required_trials(0.5, 0.999) == math.ceil(math.log(0.001) / math.log(1 - 0.125))
    assert required_trials(1.0, 0.999) == 1


def test_ransac_expected_failures_are_values():
    assert isinstance(fit_plane_ransac(np.zeros((2, 3)), 0.01), FailedFit)
    line = np.outer(np.linspace(0, 1, 100), [1.0, 2.0, 3.0])
    res = fit_plane_ransac(line, 0.01, rng=0)
    assert isinstance(res, FailedFit) and not res and "degenerate" in res.reason
    assert isinstance(lstsq_plane(line), FailedFit)


def test_ransac_parameter_validation_names_the_parameter():
    pts = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ValueError, match="`residual_threshold`"):
        fit_plane_ransac(pts, -1)
    with pytest.raises(ValueError, match="`confidence`"):
        fit_plane_ransac(pts, 0.01, confidence=1.0)
    with pytest.raises(ValueError, match="`points`"):
        fit_plane_ransac(pts[:, :2], 0.01)
    with pytest.raises(ValueError, match="finite"):
        fit_plane_ransac(np.vstack([pts, [np.nan, 0, 0]]), 0.01)


def test_extract_planes_finds_both_planes_sequentially():
    rng = np.random.default_rng(8)
    a, _, na, da = _plane_cloud(6000, 0.0, rng, normal=(0, -1, -0.3), d=1.4)
    b, _, nb, db = _plane_cloud(3000, 0.0, rng, normal=(1, 0, -0.1), d=2.0)
    planes = extract_planes(np.vstack([a, b]), 0.015, max_planes=4, min_inliers=500, rng=1)
    assert len(planes) == 2
    assert angle_between_deg(planes[0].normal, na) < 0.3 and abs(planes[0].d - da) < 0.003
    assert angle_between_deg(planes[1].normal, nb) < 0.3 and abs(planes[1].d - db) < 0.003
    assert not np.any(planes[0].inliers & planes[1].inliers)
