"""The bed crop: the calibrated bed box projected into the camera image (pure geometry, no state).

The daemon narrows the depth model to the crop's rectangle and gives the flow tracker its outline as the bed
mask; `nocturne replay` computes the same crop, so a replay's flow sees the daemon's bed region.
"""

import numpy as np

from ..depth.preprocess import roi_from_points

# A crop that covers this share of the view or more saves nothing: the whole frame is used instead.
MAX_VIEW_SHARE = 0.9


def bed_crop(points, camera, margin):
    """The crop a calibrated bed box implies: (rect, outline, problem).

    Parameters
    ----------
    points : (N, 3) camera-frame metres, the mattress corners and the same corners raised (the analyzer's
        `bed_box_points`), or None (no calibration).
    camera : `Intrinsics` of the camera image.
    margin : fraction of the box's size added on each side.

    Returns
    -------
    rect : `Rect` in camera pixels, or None (whole frame).
    outline : (K, 2) float convex polygon in camera pixels, or None with `rect`.
    problem : '' or why the box gives no crop (it reaches behind the camera or out of the image).
    Both are None without points, for a box that cannot be projected, and for one that fills >= 90 % of the
    view.
    """
    if points is None:
        return None, None, ""
    try:
        rect = roi_from_points(points, camera, margin)
        outline = project_outline(points, camera, margin)
    except ValueError as exc:   # the box reaches behind the camera or outside the image
        return None, None, str(exc)
    if rect.width * rect.height >= MAX_VIEW_SHARE * camera.width * camera.height:
        return None, None, ""
    return rect, outline, ""


def crop_changed(current, new, camera):
    """Whether a new crop differs enough from the current one to switch to it.

    Each switch resets per-pixel state downstream, so a calibration refined by a pixel or two keeps the crop
    it has: the tolerance is 3 % of the camera image's longer side, at least 4 pixels.
    """
    if current is None or new is None:
        return (current is None) != (new is None)
    tol = max(4, round(0.03 * max(camera.width, camera.height)))
    return max(abs(current.x0 - new.x0), abs(current.y0 - new.y0), abs(current.x1 - new.x1),
               abs(current.y1 - new.y1)) > tol


def project_outline(points, intrinsics, margin):
    """Convex outline (K, 2) float, camera pixels, of 3-D points (N, 3), grown by `margin` about its centre."""
    import cv2

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if np.any(p[:, 2] <= 0):
        raise ValueError("bed box points must lie in front of the camera (z > 0)")
    uv = np.stack([intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx,
                   intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy], axis=1)
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    c = hull.mean(axis=0)
    return c + (hull - c) * (1.0 + 2.0 * float(margin))


def outline_mask(outline, scale, shape):
    """(h, w) bool mask of an outline (camera pixels) on a grid that is the camera image resized by `scale`."""
    import cv2

    pts = (np.asarray(outline, dtype=np.float64) + 0.5) * float(scale) - 0.5
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 1)
    return mask.astype(bool)
