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


def facing_cosine(points, normal):
    """|cos| of the angle between each pixel's local surface normal and `normal`, (H, W) float32.

    The local normal is taken four times, from the one-sided differences toward each pair of neighbours
    (right/down, left/up, right/up, left/down), and the least |cos| is returned: a pixel at a depth
    discontinuity (the foot of a wall just past the mattress edge) has one pair spanning the jump, which
    makes a bogus, often "up-facing" normal, and another pair on its own surface, which tells the truth.
    NaN where a neighbour is invalid and on the 1-px image rim.

    Parameters
    ----------
    points : ndarray (H, W, 3) float, metres, camera frame; NaN invalid.
    normal : array-like (3,), unit.
    """
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"`points` must have shape (H, W, 3), got {p.shape}")
    out = np.full(p.shape[:2], np.nan, np.float32)
    if p.shape[0] < 3 or p.shape[1] < 3:
        return out
    n = np.asarray(normal, dtype=np.float32)
    c0 = p[1:-1, 1:-1]
    right, left = p[1:-1, 2:] - c0, c0 - p[1:-1, :-2]
    down, up = p[2:, 1:-1] - c0, c0 - p[:-2, 1:-1]
    worst = None
    with np.errstate(invalid="ignore", divide="ignore"):
        for du, dv in ((right, down), (left, up), (right, up), (left, down)):
            c = np.cross(du, dv)
            cos = np.abs(c @ n) / np.linalg.norm(c, axis=-1)
            worst = cos if worst is None else np.minimum(worst, cos)   # NaN (invalid neighbour) stays NaN
    out[1:-1, 1:-1] = worst
    return out


def plan_connected(uv, seed, cell_m, radius_cells=1, max_extent_m=4.0):
    """Which in-plane points are connected, on an occupancy grid, to the `seed` points.

    Why a plan-view grid and not pixel adjacency: two surfaces that touch in the image (a night-stand top
    seen just past the far edge of the bed) can be far apart on the floor plan, and one surface seen at a
    grazing angle is a sparse strip of samples; on the plan the gap between bed and furniture is metric.

    Parameters
    ----------
    uv : ndarray (N, 2) float, metres, in-plane coordinates.
    seed : ndarray (N,) bool, points known to belong (the flat mattress).
    cell_m : float > 0, metres, grid cell.
    radius_cells : int >= 0, morphological closing radius (bridges gaps up to 2 * radius cells: the sample
        spacing of a grazing view).
    max_extent_m : float, metres: points farther than this from the seeds' median are never connected
        (bounds the grid).

    Returns
    -------
    keep : ndarray (N,) bool (always includes `seed`).
    """
    import cv2

    uv = np.asarray(uv, dtype=np.float64)
    seed = np.asarray(seed, dtype=bool)
    if not cell_m > 0:
        raise ValueError(f"`cell_m` must be > 0, got {cell_m}")
    if int(radius_cells) != radius_cells or radius_cells < 0:
        raise ValueError(f"`radius_cells` must be an integer >= 0, got {radius_cells}")
    if uv.ndim != 2 or uv.shape[1] != 2 or seed.shape != (len(uv),):
        raise ValueError(f"`uv` must be (N, 2) and `seed` (N,), got {uv.shape} and {seed.shape}")
    keep = seed.copy()
    if not seed.any():
        return keep
    c0 = np.median(uv[seed], axis=0)
    near = np.all(np.abs(uv - c0) <= max_extent_m, axis=1)
    r = int(radius_cells)
    idx = np.floor((uv[near] - (c0 - max_extent_m)) / cell_m).astype(np.int64) + r
    shape = tuple(int(s) for s in idx.max(axis=0) + r + 1)
    occ = np.zeros(shape, np.uint8)
    occ[idx[:, 0], idx[:, 1]] = 1
    if r:
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, k)
    _, lab = cv2.connectedComponents(occ, connectivity=8)
    pl = lab[idx[:, 0], idx[:, 1]]
    seeds = np.unique(pl[seed[near]])
    seeds = seeds[seeds > 0]
    keep[np.flatnonzero(near)[np.isin(pl, seeds)]] = True
    return keep


def plan_pieces(uv, cell_m, close_radius=1, open_radius=1, max_extent_m=4.0):
    """Label each in-plane point with its piece on an occupancy grid (0: its cell was opened away).

    Closing (`close_radius` cells) first joins a sparsely sampled surface into one piece; opening
    (`open_radius` cells) then cuts thin bridges between pieces (a line of points a depth network smears
    between a bed and a night-stand) without eating a wide surface.

    Parameters
    ----------
    uv : ndarray (N, 2) float, metres, in-plane coordinates.
    cell_m : float > 0, metres.
    close_radius, open_radius : int >= 0, cells.
    max_extent_m : float, metres: points farther than this from the median get label 0.

    Returns
    -------
    labels : ndarray (N,) int64, 0 or a piece number >= 1.
    """
    import cv2

    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"`uv` must be (N, 2), got {uv.shape}")
    if not cell_m > 0:
        raise ValueError(f"`cell_m` must be > 0, got {cell_m}")
    for name, r in (("close_radius", close_radius), ("open_radius", open_radius)):
        if int(r) != r or r < 0:
            raise ValueError(f"`{name}` must be an integer >= 0, got {r}")
    labels = np.zeros(len(uv), np.int64)
    if len(uv) == 0:
        return labels
    c0 = np.median(uv, axis=0)
    near = np.all(np.abs(uv - c0) <= max_extent_m, axis=1)
    pad = int(close_radius) + int(open_radius) + 1
    idx = np.floor((uv[near] - (c0 - max_extent_m)) / cell_m).astype(np.int64) + pad
    shape = tuple(int(s) for s in idx.max(axis=0) + pad + 1)
    occ = np.zeros(shape, np.uint8)
    occ[idx[:, 0], idx[:, 1]] = 1
    if close_radius:
        r = int(close_radius)
        occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    if open_radius:
        r = int(open_radius)
        occ = cv2.morphologyEx(occ, cv2.MORPH_OPEN, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    _, lab = cv2.connectedComponents(occ, connectivity=8)
    labels[near] = lab[idx[:, 0], idx[:, 1]]
    return labels
