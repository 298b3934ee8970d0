"""Model output -> metric depth: the calibrated scale of relative (disparity) models; metric models pass through.

Why not the paper's eq. 1
-------------------------
The paper writes z = f·B/d. That is the stereo relation: B is the baseline between two cameras and d a pixel
disparity between them. One camera has no baseline, and a monocular "relative" model such as
Depth-Anything-V2 does not output a stereo disparity: it outputs an *affine-invariant inverse depth*. The
true inverse depth is w = 1/z = s·d + t with two unknowns, a scale s > 0 and a shift t, that are the same
for the whole image but unknown to the network. They must come from the scene. (Metric-indoor models are
trained to output z in metres and need none of this.)

What the bed plane does and does not tell us
--------------------------------------------
Write x̄ = (u − cx)/fx, ȳ = (v − cy)/fy for a pixel's normalised coordinates. A 3-D point on the ray is
P = z·(x̄, ȳ, 1). A plane not through the camera, α·X + β·Y + γ·Z = 1, becomes α·x̄·z + β·ȳ·z + γ·z = 1, i.e.

    1/z = α·x̄ + β·ȳ + γ                         (inverse depth is *linear* in x̄, ȳ on a plane)

So the bed in the model's output is a plane in (x̄, ȳ, d) space: d = a·x̄ + b·ȳ + c, fitted here robustly.
Now apply any (s, t): s·d + t = (s·a)·x̄ + (s·b)·ȳ + (s·c + t) is again linear, i.e. again a plane in 3-D.
**Every** affine map of the disparity turns a plane into a plane, so asking the bed pixels to back-project
to a plane cannot fix the second unknown (the idea that it does is a common slip; it is why this module
does not pretend to). What the plane does give:

1. A robust, denoised disparity at the pixel where the technician measured (the plane evaluated there,
   from thousands of bed pixels rather than one noisy pixel), and a planarity residual that says whether the
   model's view of the bed is believable at all.
2. With one more independent measurement the shift is determined in closed form. We support:
   - `camera_height_m`: the perpendicular height of the camera above the mattress. The back-projected plane
     (s·a, s·b, s·c + t)·P = 1 lies at distance h = 1/‖(s·a, s·b, s·c + t)‖ from the camera; with
     t = 1/z_p − s·d_p from the distance equation this is a quadratic in s (see
     `scale_from_distance_and_height`). Geometrically: the distance along the optical axis and the
     perpendicular height fix the camera tilt, cos θ = h/z at the principal point, and the tilt is what the
     shift changes.
   - several (pixel, distance) references: linear least squares in (s, t).
3. With a single distance and nothing else the shift is not observable; we take the prior t = 0 (pure
   scale), so z = 1/(s·d) and the entered distance is reproduced exactly at the measured pixel. The plane
   fit's residual and the resulting tilt are reported so the calibration output says what was assumed.

Per-frame drift
---------------
A relative model normalises each inference by its content: (s, t) are not constants of the camera but of the
frame, and drift when a sleeper moves or the crop changes. Once the bed plane is known in metres (as an
inverse-depth plane 1/z = α·x̄ + β·ȳ + γ, independent of crop and resize because x̄, ȳ are normalised
coordinates), each frame's (s, t) can be re-fitted robustly on the mattress pixels: `refit_scale`. For a
tilted bed 1/z varies across the mattress and both unknowns are determined; for a bed seen straight on
1/z is constant over it and only the scale can be re-fitted (the calibrated shift is kept).

Everything here is pure: arrays and scalars in, arrays and small frozen dataclasses out.
"""

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class FailedFit:
    """An expected failure of a fit (too few pixels, degenerate geometry); falsy, carries the reason."""

    reason: str

    def __bool__(self):
        return False


@dataclasses.dataclass(frozen=True)
class DisparityPlane:
    """Robust fit d ≈ a·x̄ + b·ȳ + c over bed pixels, in the model's (unitless) disparity.

    rmse : root-mean-square residual of the inliers, disparity units.
    inlier_fraction : fraction of the fitted pixels within the trimming band.
    n_pixels : pixels used.
    """

    a: float
    b: float
    c: float
    rmse: float
    inlier_fraction: float
    n_pixels: int

    def at(self, xbar, ybar):
        return self.a * xbar + self.b * ybar + self.c


@dataclasses.dataclass(frozen=True)
class DisparityScale:
    """Calibrated inverse depth 1/z = scale·d + shift (1/m per model unit, 1/m); `source` says how it was found."""

    scale: float
    shift: float
    source: str
    plane_rmse: float = float("nan")
    tilt_deg: float = float("nan")


@dataclasses.dataclass(frozen=True)
class InversePlane:
    """The bed in metres as inverse depth over normalised coordinates: 1/z = alpha·x̄ + beta·ȳ + gamma (1/m)."""

    alpha: float
    beta: float
    gamma: float


def inverse_plane(plane, scale):
    """The metric bed plane implied by a disparity-space plane fit and its calibrated (scale, shift)."""
    return InversePlane(scale.scale * plane.a, scale.scale * plane.b, scale.scale * plane.c + scale.shift)


def normalized_coordinates(intrinsics):
    """x̄ (W,) and ȳ (H,) of every pixel column / row of an image with these intrinsics (unitless)."""
    xbar = (np.arange(intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    ybar = (np.arange(intrinsics.height, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    return xbar, ybar


def fit_disparity_plane(disparity, intrinsics, mask=None, n_iter=5, trim=3.0, max_pixels=20000):
    """Fit the bed as a plane in disparity space, robust to the body and blankets lying on it.

    Iteratively trimmed least squares: refit on pixels whose residual is within `trim` robust sigmas
    (1.4826·MAD). A sleeper covers a minority of the bed, so the median follows the mattress.

    Parameters
    ----------
    disparity : ndarray (H, W) float, model output (relative model), any positive units
    intrinsics : Intrinsics of the (H, W) map
    mask : ndarray (H, W) bool or None; pixels believed to be bed (None: all finite positive pixels)
    n_iter : int >= 1
    trim : float > 0, robust sigmas
    max_pixels : int, pixels used at most (a regular subsample keeps it fast and deterministic)

    Returns
    -------
    DisparityPlane, or FailedFit when fewer than 50 usable pixels or a degenerate layout.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"`disparity` shape {d.shape} does not match intrinsics "
                         f"{intrinsics.height}x{intrinsics.width}")
    if trim <= 0:
        raise ValueError(f"`trim` must be > 0, got {trim}")
    ok = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"`mask` shape {mask.shape} does not match disparity {d.shape}")
        ok &= mask
    vv, uu = np.nonzero(ok)
    if vv.size < 50:
        return FailedFit(f"only {vv.size} usable bed pixels (need 50)")
    step = max(1, vv.size // max_pixels)
    vv, uu = vv[::step], uu[::step]
    xbar, ybar = normalized_coordinates(intrinsics)
    A = np.stack([xbar[uu], ybar[vv], np.ones(vv.size)], axis=1)
    y = d[vv, uu]
    keep = np.ones(vv.size, dtype=bool)
    coef = None
    for _ in range(max(1, n_iter)):
        if keep.sum() < 50:
            return FailedFit(f"only {int(keep.sum())} pixels left after trimming")
        coef, _, rank, _ = np.linalg.lstsq(A[keep], y[keep], rcond=None)
        if rank < 3:
            # All bed pixels on one row or column: the tilt cannot be estimated.
            return FailedFit("bed pixels are collinear in the image")
        r = y - A @ coef
        # Centre on the median residual: the first fit, pulled by the body, is offset from the mattress.
        centre = np.median(r[keep])
        sigma = 1.4826 * np.median(np.abs(r[keep] - centre))
        # Floor the band at 1e-6 of the signal so a perfectly planar (synthetic) bed keeps all its pixels.
        band = max(trim * sigma, 1e-6 * float(np.median(np.abs(y))))
        keep = np.abs(r - centre) <= band
    r = (y - A @ coef)[keep]
    return DisparityPlane(a=float(coef[0]), b=float(coef[1]), c=float(coef[2]),
                          rmse=float(np.sqrt(np.mean(r * r))) if r.size else float("nan"),
                          inlier_fraction=float(keep.mean()), n_pixels=int(vv.size))


def _pixel_xbar(intrinsics, pixel):
    # The technician measures along the optical axis: by default the principal point.
    u, v = (intrinsics.cx, intrinsics.cy) if pixel is None else pixel
    return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy


def _tilt_deg(plane, scale, shift):
    # Normal of the back-projected plane (s·a, s·b, s·c + t); tilt = angle between it and the optical axis.
    n = np.array([scale * plane.a, scale * plane.b, scale * plane.c + shift])
    norm = float(np.linalg.norm(n))
    return float(np.degrees(np.arccos(min(1.0, abs(n[2]) / norm)))) if norm > 0 else float("nan")


def scale_from_distance(plane, intrinsics, distance_m, pixel=None, shift=0.0):
    """Scale from one technician-entered distance, with the shift fixed by prior (default 0: pure scale).

    Parameters
    ----------
    plane : DisparityPlane of the bed
    intrinsics : Intrinsics of the map the plane was fitted on
    distance_m : float > 0, depth z (along the optical axis) of the mattress at `pixel`, metres
    pixel : (u, v) or None for the principal point
    shift : float, assumed t in 1/m

    Returns
    -------
    DisparityScale, or FailedFit if the plane's disparity at the pixel is not positive.
    """
    if not distance_m > 0:
        raise ValueError(f"`distance_m` must be > 0, got {distance_m}")
    d_p = plane.at(*_pixel_xbar(intrinsics, pixel))
    if not d_p > 0:
        return FailedFit(f"bed-plane disparity at the measured pixel is {d_p:.3g} (must be > 0)")
    s = (1.0 / distance_m - shift) / d_p
    if not s > 0:
        return FailedFit(f"scale {s:.3g} from distance {distance_m} m and shift {shift} is not positive")
    return DisparityScale(scale=float(s), shift=float(shift), source=f"distance:{distance_m:g}",
                          plane_rmse=plane.rmse, tilt_deg=_tilt_deg(plane, s, shift))


def scale_from_distance_and_height(plane, intrinsics, distance_m, height_m, pixel=None):
    """Scale and shift from the distance at a pixel and the camera's perpendicular height above the mattress.

    With q = a·x̄_p + b·ȳ_p, the distance gives t = 1/z_p − s·d_p, so the plane's normal vector is
    (s·a, s·b, 1/z_p − s·q) and its distance from the camera is 1/‖·‖ = h:

        s²·(a² + b² + q²) − 2·s·q/z_p + 1/z_p² − 1/h² = 0.

    At the principal point (q = 0) this is s = sqrt((1/h² − 1/z²)/(a² + b²)): the disparity gradient across
    the bed must account for the tilt cos θ = h/z.

    Returns
    -------
    DisparityScale, or FailedFit when h exceeds the range to the measured point, the model shows no
    disparity gradient across a tilted bed, or no root gives positive inverse depth on the bed.
    """
    if not distance_m > 0 or not height_m > 0:
        raise ValueError(f"`distance_m` and `height_m` must be > 0, got {distance_m}, {height_m}")
    xp, yp = _pixel_xbar(intrinsics, pixel)
    range_m = distance_m * math.sqrt(1.0 + xp * xp + yp * yp)
    if height_m > range_m * (1 + 1e-9):
        return FailedFit(f"camera height {height_m} m exceeds the range {range_m:.3f} m to the measured point")
    q = plane.a * xp + plane.b * yp
    A = plane.a ** 2 + plane.b ** 2 + q * q
    B = -2.0 * q / distance_m
    C = 1.0 / distance_m ** 2 - 1.0 / height_m ** 2
    if A <= 1e-18 * max(plane.c * plane.c, 1e-300):
        return FailedFit("the model's disparity has no gradient across the bed, but the entered height and "
                         "distance say the camera is tilted")
    disc = B * B - 4 * A * C
    if disc < 0:
        return FailedFit("distance and height are inconsistent with the bed plane seen by the model")
    d_p = plane.at(xp, yp)
    for s in sorted(((-B + math.sqrt(disc)) / (2 * A), (-B - math.sqrt(disc)) / (2 * A)), reverse=True):
        t = 1.0 / distance_m - s * d_p
        if s > 0:
            return DisparityScale(scale=float(s), shift=float(t),
                                  source=f"distance:{distance_m:g}+height:{height_m:g}",
                                  plane_rmse=plane.rmse, tilt_deg=_tilt_deg(plane, s, t))
    return FailedFit("no positive scale satisfies the entered distance and height")


def scale_from_references(disparities, depths_m):
    """Least-squares (scale, shift) from two or more (model disparity, true depth) pairs.

    Parameters
    ----------
    disparities : array (N,), model output at the reference pixels (plane-evaluated preferably)
    depths_m : array (N,), measured z at those pixels, metres
    """
    d = np.asarray(disparities, dtype=np.float64)
    z = np.asarray(depths_m, dtype=np.float64)
    if d.shape != z.shape or d.ndim != 1:
        raise ValueError(f"`disparities` {d.shape} and `depths_m` {z.shape} must be equal 1-D shapes")
    if d.size < 2:
        return FailedFit(f"{d.size} reference(s): two or more are needed for scale and shift")
    if np.any(z <= 0):
        raise ValueError("`depths_m` must all be > 0")
    A = np.stack([d, np.ones_like(d)], axis=1)
    (s, t), _, rank, _ = np.linalg.lstsq(A, 1.0 / z, rcond=None)
    if rank < 2 or not s > 0:
        return FailedFit("references do not determine a positive scale (equal disparities?)")
    return DisparityScale(scale=float(s), shift=float(t), source=f"references:{d.size}")


def refit_scale(disparity, intrinsics, bed, mask=None, shift=0.0, n_iter=4, trim=3.0, max_pixels=20000):
    """This frame's (scale, shift) from the mattress pixels, given the calibrated metric bed plane.

    Robust (trimmed) least squares of w_bed(u, v) ≈ s·d(u, v) + t over the pixels in `mask`; the body lies
    above the mattress (larger inverse depth) and is trimmed as long as the mattress is the majority.

    Parameters
    ----------
    disparity : ndarray (H, W), this frame's relative model output
    intrinsics : Intrinsics of the (H, W) map
    bed : InversePlane of the calibrated bed
    mask : ndarray (H, W) bool or None (all finite positive pixels), pixels that may be mattress
    shift : float, kept when the bed's inverse depth is too uniform to determine a shift (bed seen head-on)

    Returns
    -------
    DisparityScale (source "tracked"), or FailedFit.
    """
    d = np.asarray(disparity, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    vv, uu = np.nonzero(ok)
    if vv.size < 50:
        return FailedFit(f"only {vv.size} usable pixels to track the scale (need 50)")
    step = max(1, vv.size // max_pixels)
    vv, uu = vv[::step], uu[::step]
    xbar, ybar = normalized_coordinates(intrinsics)
    w = bed.alpha * xbar[uu] + bed.beta * ybar[vv] + bed.gamma
    y = d[vv, uu]
    # 1 % spread of inverse depth across the visible mattress is the least that separates shift from scale.
    two = np.std(w) > 0.01 * abs(np.mean(w)) and np.std(y) > 0
    keep = np.ones(y.size, dtype=bool)
    s, t = 0.0, shift
    for _ in range(max(1, n_iter)):
        if keep.sum() < 50:
            return FailedFit(f"only {int(keep.sum())} pixels left after trimming")
        if two:
            A = np.stack([y[keep], np.ones(int(keep.sum()))], axis=1)
            (s, t), *_ = np.linalg.lstsq(A, w[keep], rcond=None)
        else:
            yk = y[keep]
            s = float(yk @ (w[keep] - shift) / (yk @ yk))
        r = s * y + t - w
        centre = np.median(r[keep])
        sigma = 1.4826 * np.median(np.abs(r[keep] - centre))
        keep = np.abs(r - centre) <= max(trim * sigma, 1e-6 * abs(float(np.mean(w))))
    if not s > 0:
        return FailedFit(f"tracked scale {s:.3g} is not positive")
    return DisparityScale(scale=float(s), shift=float(t), source="tracked")


def disparity_to_depth(disparity, scale, shift=0.0, max_depth_m=20.0):
    """z = 1/(scale·d + shift) in metres; 0 marks pixels whose inverse depth is ≤ 1/max_depth_m (sky, holes).

    Parameters
    ----------
    disparity : ndarray (H, W) float32, relative model output
    scale, shift : DisparityScale values
    max_depth_m : float > 0, farthest depth reported as valid

    Returns
    -------
    ndarray (H, W) float32, metres along the optical axis.
    """
    w = np.asarray(disparity, dtype=np.float32) * np.float32(scale)
    w += np.float32(shift)
    valid = w > np.float32(1.0 / max_depth_m)
    z = np.zeros_like(w)
    np.divide(np.float32(1.0), w, out=z, where=valid)
    return z


def metric_output_to_depth(values, max_depth_m):
    """A metric model's output is already z in metres; keep it as float32, 0 for non-positive or beyond range."""
    z = np.array(values, dtype=np.float32, copy=True)
    z[~((z > 0) & (z <= np.float32(max_depth_m)))] = 0.0
    return z
