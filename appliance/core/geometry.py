"""Pinhole back-projection (paper eqs. 2-3), disparity -> depth and the ray grid the height map is built on.

Camera frame (docs/ARCHITECTURE.md): OpenCV, x right, y down, z forward along the optical axis, metres,
camera at the origin. ``depth[v, u]`` is z (distance along the optical axis), not the ray length.

The paper's eq. 1, ``z = f·B/d``, is the stereo triangulation formula: a monocular camera has no baseline
``B``. Depth-Anything-V2's *relative* models output an affine-invariant inverse depth (disparity) ``D``,
so metric depth is ``z = 1 / (scale·D + shift)`` with ``scale`` and ``shift`` found by a calibration, here
from a technician-entered camera-to-mattress distance (`scale_from_distance`). The plane-refined fit that
also solves for ``shift`` lives in ``appliance/depth/metric.py`` (depth-model engineer), which may call
these functions.
"""

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class FailedFit:
    """An expected failure of a numeric routine (too few points, degenerate sample): falsy, with a reason."""

    reason: str

    def __bool__(self):
        return False


def _check_intrinsics(intrinsics):
    for name in ("fx", "fy", "cx", "cy", "width", "height"):
        if not hasattr(intrinsics, name):
            raise ValueError(f"`intrinsics` must have fx, fy, cx, cy, width, height; missing {name!r}")
    if not (intrinsics.fx > 0 and intrinsics.fy > 0):
        raise ValueError(f"`intrinsics` focal lengths must be > 0, got fx={intrinsics.fx}, fy={intrinsics.fy}")
    if intrinsics.width < 1 or intrinsics.height < 1:
        raise ValueError(f"`intrinsics` size must be >= 1 px, got {intrinsics.width}x{intrinsics.height}")


def _check_depth(depth, intrinsics, name="depth"):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"`{name}` must be 2-D (H, W), got shape {depth.shape}")
    if intrinsics is not None and depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"`{name}` has shape {depth.shape} but `intrinsics` is "
                         f"{intrinsics.height}x{intrinsics.width} (H x W)")
    return depth


def pixel_rays(intrinsics, dtype=np.float32):
    """Unit-z ray direction of every pixel: ``p = z * ray`` back-projects a pixel of depth z (eqs. 2-3).

    Parameters
    ----------
    intrinsics : Intrinsics
        Pinhole intrinsics in pixels (fx, fy, cx, cy, width, height).
    dtype : numpy dtype
        float32 (default, what the per-frame path uses) or float64.

    Returns
    -------
    rays : ndarray (H, W, 3)
        ``((u - cx)/fx, (v - cy)/fy, 1)``: unitless; multiply by z (metres) for the point in metres.
    """
    _check_intrinsics(intrinsics)
    u = (np.arange(intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    rays = np.empty((intrinsics.height, intrinsics.width, 3), dtype=dtype)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def backproject(depth, intrinsics):
    """Point cloud of a depth map, one point per pixel (paper eqs. 2-3).

    Parameters
    ----------
    depth : ndarray (H, W), float, metres along the optical axis; NaN, inf or <= 0 is invalid.
    intrinsics : Intrinsics matching the depth map's size.

    Returns
    -------
    points : ndarray (H, W, 3) float32, metres, camera frame; NaN where the depth is invalid.
    """
    _check_intrinsics(intrinsics)
    depth = _check_depth(depth, intrinsics)
    z = np.asarray(depth, dtype=np.float32)
    z = np.where(np.isfinite(z) & (z > 0), z, np.float32(np.nan))
    return pixel_rays(intrinsics) * z[..., None]


def valid_points(depth, intrinsics, step=1):
    """The valid pixels' 3-D points as a flat cloud, optionally decimated on a regular pixel grid.

    Parameters
    ----------
    depth : ndarray (H, W), metres; NaN/inf/<= 0 invalid.
    intrinsics : Intrinsics matching the depth map.
    step : int >= 1
        Keep every `step`-th pixel in u and in v (a regular grid keeps the cloud spatially uniform).

    Returns
    -------
    points : ndarray (N, 3) float32, metres, camera frame.
    flat_index : ndarray (N,) int64, index of each point's pixel in ``depth.ravel()``.
    """
    if int(step) != step or step < 1:
        raise ValueError(f"`step` must be an integer >= 1, got {step}")
    _check_intrinsics(intrinsics)
    depth = _check_depth(depth, intrinsics)
    step = int(step)
    h, w = depth.shape
    grid = np.zeros((h, w), dtype=bool)
    grid[::step, ::step] = True
    z = np.asarray(depth, dtype=np.float32)
    ok = grid & np.isfinite(z) & (z > 0)
    flat = np.flatnonzero(ok)
    rays = pixel_rays(intrinsics).reshape(-1, 3)[flat]
    return rays * z.ravel()[flat][:, None], flat


def disparity_to_depth(disparity, scale, shift=0.0):
    """Metric depth from an affine-invariant disparity (DAV2 relative output): ``z = 1 / (scale·D + shift)``.

    Parameters
    ----------
    disparity : ndarray (H, W) float, model units (larger = nearer).
    scale : float > 0, 1/(metres · model unit).
    shift : float, 1/metres.

    Returns
    -------
    depth : ndarray (H, W) float32, metres; NaN where ``scale·D + shift <= 0`` or the input is not finite
        (a point at or behind infinity has no depth).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"`scale` must be a finite number > 0, got {scale}")
    if not np.isfinite(shift):
        raise ValueError(f"`shift` must be finite, got {shift}")
    inv = np.asarray(disparity, dtype=np.float32) * np.float32(scale) + np.float32(shift)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.float32(1.0) / inv
    return np.where(np.isfinite(z) & (inv > 0), z, np.float32(np.nan)).astype(np.float32, copy=False)


def scale_from_distance(disparity, distance_m, intrinsics=None, pixel=None, shift=0.0, radius_px=3):
    """Disparity scale such that the depth at one pixel equals a technician-measured distance.

    With ``shift`` fixed (0 for a pure inverse-depth model), ``1/z = scale·D + shift`` at the reference
    pixel gives ``scale = (1/distance - shift) / D_ref``. The reference disparity is the median over a
    small window so one noisy pixel does not set the scale of the whole night.

    Parameters
    ----------
    disparity : ndarray (H, W) float, model units; NaN invalid.
    distance_m : float > 0
        Camera-to-mattress distance along the optical axis at `pixel`, metres (the technician measures it at
        the image centre).
    intrinsics : Intrinsics, optional
        Used only to locate the principal point when `pixel` is None.
    pixel : (u, v) float, optional
        Reference pixel; default the principal point (cx, cy), else the image centre.
    shift : float, 1/metres, held fixed.
    radius_px : int >= 0, half size of the median window.

    Returns
    -------
    scale : float, or FailedFit when the window holds no valid positive disparity or the scale is <= 0.
    """
    if not np.isfinite(distance_m) or distance_m <= 0:
        raise ValueError(f"`distance_m` must be a finite number > 0, got {distance_m}")
    if int(radius_px) != radius_px or radius_px < 0:
        raise ValueError(f"`radius_px` must be an integer >= 0, got {radius_px}")
    disparity = _check_depth(disparity, intrinsics, "disparity")
    h, w = disparity.shape
    if pixel is None:
        pixel = (intrinsics.cx, intrinsics.cy) if intrinsics is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    u, v = round(pixel[0]), round(pixel[1])
    if not (0 <= u < w and 0 <= v < h):
        raise ValueError(f"`pixel` {pixel} is outside the {w}x{h} image")
    r = int(radius_px)
    win = np.asarray(disparity[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1], dtype=np.float64)
    win = win[np.isfinite(win) & (win > 0)]
    if win.size == 0:
        return FailedFit(f"no valid disparity within {r} px of pixel ({u}, {v})")
    scale = (1.0 / distance_m - shift) / float(np.median(win))
    if not scale > 0:
        return FailedFit(f"`shift` {shift} leaves a non-positive scale ({scale}) at distance {distance_m} m")
    return float(scale)
