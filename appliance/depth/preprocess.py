"""Camera frame -> model input: dark-border crop, region of interest, resize to multiples of 14, ImageNet normalisation.

Pure functions (arrays in, arrays out). The intrinsics of the model-resolution depth map follow from the crop
rectangle and the resize factors; they are computed here so that the depth map and its intrinsics can never
disagree.
"""


import numpy as np

from ..vocab import Intrinsics, Rect  # Rect also importable from here, as before

PATCH = 14


def crop_input_size(rect, intrinsics, far_z_m, pixel_m, max_pixels, min_side=2 * PATCH):
    """Model input (H, W) for a bed crop: the fewest pixels that still resolve `pixel_m` on the bed.

    A model pixel of a crop resized by s (model pixels per camera pixel) spans z / (f·s) metres at depth z, so
    the farthest bed point (`far_z_m`) needs s >= far_z / (f·pixel_m). s never exceeds 1 (more model pixels
    than camera pixels add tokens, not detail), and W·H never exceeds `max_pixels` (the whole view's input:
    a crop must not cost more than the frame). Sides are rounded up to multiples of 14 (the ViT patch),
    at least `min_side`; the aspect ratio follows the crop's.

    Parameters
    ----------
    rect : Rect in camera pixels (the bed crop)
    intrinsics : Intrinsics of the camera image
    far_z_m : float > 0, metres: optical-axis depth of the farthest mattress corner
    pixel_m : float > 0, metres: the coarsest bed pixel wanted (the "effective bed resolution")
    max_pixels : int, the pixel budget (e.g. the manifest's input_height * input_width)

    Returns
    -------
    (H, W) ints, multiples of 14, and the metres per model pixel at `far_z_m` that size gives.
    """
    if not (far_z_m > 0 and pixel_m > 0):
        raise ValueError(f"far_z_m {far_z_m!r} and pixel_m {pixel_m!r} must be > 0")
    f = min(intrinsics.fx, intrinsics.fy)
    s = min(1.0, far_z_m / (f * pixel_m))

    def sides(scale):
        h = max(min_side, int(np.ceil(rect.height * scale / PATCH)) * PATCH)
        w = max(min_side, int(np.ceil(rect.width * scale / PATCH)) * PATCH)
        return h, w

    h, w = sides(s)
    if h * w > max_pixels:
        s *= np.sqrt(max_pixels / float(h * w))
        h, w = sides(s)
        while h * w > max_pixels and (h > min_side or w > min_side):
            s *= 0.98
            h, w = sides(s)
    achieved = far_z_m / (f * min(w / rect.width, h / rect.height))
    return (h, w), float(achieved)


def roi_from_points(points, intrinsics, margin=0.1):
    """Image rectangle covering 3-D points (e.g. the calibrated bed's corners and a point above each), + margin.

    Parameters
    ----------
    points : array (N, 3), camera frame, metres, z > 0
    intrinsics : Intrinsics of the camera image
    margin : fraction of the box's width/height added on each side (a sleeper's arm hangs over the edge)

    Returns
    -------
    Rect clipped to the image, for `DepthStage.set_roi` once `[depth] crop_to_bed` applies.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0 or np.any(p[:, 2] <= 0):
        raise ValueError("`points` must be a non-empty (N, 3) array in front of the camera (z > 0)")
    u = intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx
    v = intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy
    du, dv = margin * (u.max() - u.min()), margin * (v.max() - v.min())
    # Pixel centres are at integers: the pixel holding coordinate u is round(u); x1, y1 are exclusive.
    x0 = max(0, round(u.min() - du))
    y0 = max(0, round(v.min() - dv))
    x1 = min(intrinsics.width, round(u.max() + du) + 1)
    y1 = min(intrinsics.height, round(v.max() + dv) + 1)
    if x1 - x0 < 1 or y1 - y0 < 1:
        raise ValueError("`points` project outside the image")
    return Rect(x0, y0, x1, y1)


def snap_to_patch(n, patch=PATCH):
    """Nearest multiple of `patch` to `n` (at least one patch): the ViT tokenises 14×14 patches."""
    if n <= 0:
        raise ValueError(f"`n` must be > 0, got {n}")
    return max(patch, round(n / patch) * patch)


def luminance(frame):
    """Grey level (H, W) uint8 of an RGB (H, W, 3) or grey (H, W) uint8 frame (Rec. 601 weights)."""
    frame = np.asarray(frame)
    if frame.ndim == 2:
        return frame
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"`frame` must be (H, W) or (H, W, 3), got shape {frame.shape}")
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)


def dark_border_bbox(gray, threshold=16, min_fraction=0.02, min_keep=0.25):
    """Bounding box of the frame without its dark peripheral padding (letterbox / pillarbox bars, vignette).

    A row or column is content when more than `min_fraction` of its pixels are brighter than `threshold`;
    counting a fraction (not the maximum) keeps a few hot pixels in a black bar from defeating the crop.
    A scene that is dark as a whole (a bedroom at night on a weak IR lamp) must not be cropped to a sliver:
    when the content box would keep less than `min_keep` of either side, the whole frame is returned.

    Parameters
    ----------
    gray : ndarray (H, W) uint8
    threshold : int, grey level 0..255
    min_fraction : float in (0, 1)
    min_keep : float in (0, 1]

    Returns
    -------
    Rect in pixels of `gray`.
    """
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise ValueError(f"`gray` must be (H, W), got shape {gray.shape}")
    h, w = gray.shape
    full = Rect(0, 0, w, h)
    bright = gray > threshold
    rows = np.flatnonzero(bright.mean(axis=1) > min_fraction)
    cols = np.flatnonzero(bright.mean(axis=0) > min_fraction)
    if rows.size == 0 or cols.size == 0:
        return full
    r = Rect(int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
    if r.width < min_keep * w or r.height < min_keep * h:
        return full
    return r


def fit_rect_to_aspect(rect, aspect, bounds):
    """Grow `rect` about its centre to width/height = `aspect`; the result may reach beyond `bounds`.

    The model has one fixed input size. Resizing a crop of another shape would stretch the scene (a ViT
    trained on undistorted photographs sees stretched beds and bodies worse), and shrinking the crop would
    silently drop part of what the caller asked to watch. So the rectangle only grows; it is shifted to lie
    inside `bounds` where it fits, and where it is larger than the image the outside is padded
    (`make_input`) and marked invalid in the depth map (`valid_window`).
    """
    if aspect <= 0:
        raise ValueError(f"`aspect` must be > 0, got {aspect}")
    w, h = float(rect.width), float(rect.height)
    if w / h < aspect:
        w = h * aspect
    else:
        h = w / aspect
    w, h = max(1, round(w)), max(1, round(h))

    def place(lo, hi, size, b0, b1):
        if size <= b1 - b0:
            return min(max(round((lo + hi) / 2.0 - size / 2.0), b0), b1 - size)
        return round((b0 + b1) / 2.0 - size / 2.0)

    x0 = place(rect.x0, rect.x1, w, bounds.x0, bounds.x1)
    y0 = place(rect.y0, rect.y1, h, bounds.y0, bounds.y1)
    return Rect(x0, y0, x0 + w, y0 + h)


def valid_window(rect, frame_width, frame_height, out_height, out_width):
    """(v0, v1, u0, u1): the model-resolution pixels whose source lies inside the frame (the rest is padding)."""
    sx = out_width / rect.width
    sy = out_height / rect.height
    u0 = int(np.ceil(max(0, -rect.x0) * sx))
    v0 = int(np.ceil(max(0, -rect.y0) * sy))
    u1 = out_width - int(np.ceil(max(0, rect.x1 - frame_width) * sx))
    v1 = out_height - int(np.ceil(max(0, rect.y1 - frame_height) * sy))
    return v0, v1, u0, u1


def crop_intrinsics(intrinsics, rect, out_height, out_width):
    """Intrinsics of the (`out_height`, `out_width`) image made by cropping `rect` and resizing it.

    Pixel centres are at integer coordinates (OpenCV convention), so a resize by s maps u to (u + 0.5)·s − 0.5.
    """
    sx = out_width / rect.width
    sy = out_height / rect.height
    return Intrinsics(fx=intrinsics.fx * sx, fy=intrinsics.fy * sy,
                      cx=(intrinsics.cx - rect.x0 + 0.5) * sx - 0.5,
                      cy=(intrinsics.cy - rect.y0 + 0.5) * sy - 0.5,
                      width=int(out_width), height=int(out_height))


def area_factor(rect_width, rect_height, out_height, out_width):
    """Integer k >= 1 by which a crop is first block-averaged before the final resize (see `_resize`).

    The largest k <= the shrink ratio that divides both sides (no extra pixels needed); failing that the
    ratio itself, for which `snap_rect_to_factor` grows the rectangle by a few pixels.
    """
    kmax = max(1, int(min(rect_width / out_width, rect_height / out_height)))
    for k in range(kmax, 1, -1):
        if rect_width % k == 0 and rect_height % k == 0:
            return k
    return kmax


def snap_rect_to_factor(rect, k):
    """Grow `rect` (about its centre, by < k pixels per side) so that width and height are multiples of `k`."""
    if k <= 1:
        return rect
    w = -(-rect.width // k) * k
    h = -(-rect.height // k) * k
    x0 = rect.x0 - (w - rect.width) // 2
    y0 = rect.y0 - (h - rect.height) // 2
    return Rect(x0, y0, x0 + w, y0 + h)


def model_rect(frame_shape, roi, out_height, out_width):
    """The crop a model of (out_height, out_width) sees: `roi` (or the whole frame) grown to the model's aspect.

    Parameters
    ----------
    frame_shape : (H, W[, C]) of the camera frame
    roi : Rect in frame pixels, or None for the whole frame
    out_height, out_width : int, the model's input size

    Returns
    -------
    Rect, possibly reaching beyond the frame (padded by make_input), a few pixels larger than the aspect fit
    so that the shrink starts with an exact k× block average (fast path of _resize).
    """
    h, w = frame_shape[:2]
    bounds = Rect(0, 0, w, h)
    rect = bounds if roi is None else bounds.intersect(roi)
    rect = fit_rect_to_aspect(rect, out_width / out_height, bounds)
    return snap_rect_to_factor(rect, area_factor(rect.width, rect.height, out_height, out_width))


def _resize(crop, out_height, out_width):
    """Area-average shrink without aliasing, fast: exact k× block average, then bilinear for the rest (< 2×).

    OpenCV's INTER_AREA is much faster for an integer ratio than for a fractional one (docs/depth-model.md,
    "Evidence"). Both steps keep pixel centres aligned, so the result
    is the same geometric map as a single resize and `crop_intrinsics` holds exactly.
    """
    import cv2

    h, w = crop.shape[:2]
    k = area_factor(w, h, out_height, out_width)
    if k >= 2 and w % k == 0 and h % k == 0:
        crop = cv2.resize(crop, (w // k, h // k), interpolation=cv2.INTER_AREA)
        h, w = crop.shape[:2]
    if (h, w) == (out_height, out_width):
        return crop
    shrink = out_width < w and out_height < h
    # Below 2× bilinear barely aliases; enlarging (a small bed crop on a big model) uses cubic, as the DAV2
    # reference pre-processing does.
    interp = cv2.INTER_LINEAR if shrink else cv2.INTER_CUBIC
    return cv2.resize(crop, (out_width, out_height), interpolation=interp)


def make_input(frame, rect, out_height, out_width, mean, std):
    """Crop `rect`, resize to (`out_height`, `out_width`), normalise, and lay out as NCHW float32.

    Parameters
    ----------
    frame : ndarray (H, W, 3) RGB or (H, W) grey, uint8
    rect : Rect in pixels of `frame`; parts outside the frame are padded
    out_height, out_width : int, multiples of 14 (the model's fixed input)
    mean, std : 3 floats, per RGB channel, for values scaled to 0..1

    Returns
    -------
    ndarray (1, 3, out_height, out_width) float32. A new array: nothing refers to `frame` afterwards.
    """
    import cv2

    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        raise ValueError(f"`frame` must be uint8, got {frame.dtype}")
    if out_height % PATCH or out_width % PATCH:
        raise ValueError(f"model input {out_height}x{out_width} is not a multiple of {PATCH}")
    h, w = frame.shape[:2]
    crop = frame[max(rect.y0, 0):min(rect.y1, h), max(rect.x0, 0):min(rect.x1, w)]
    pads = (max(0, -rect.y0), max(0, rect.y1 - h), max(0, -rect.x0), max(0, rect.x1 - w))
    if any(pads):
        # Pad with the ImageNet mean colour: it normalises to 0, the least informative input for the ViT.
        fill = [float(round(255 * m)) for m in mean]
        crop = cv2.copyMakeBorder(crop, *pads, cv2.BORDER_CONSTANT, value=sum(fill) / 3 if crop.ndim == 2 else fill)
    small = _resize(crop, out_height, out_width)
    # (x/255 - mean)/std folded into one multiply-add per channel, written straight into the NCHW tensor
    # (one pass per channel, no HWC float copy and no transpose copy).
    x = np.empty((1, 3, out_height, out_width), dtype=np.float32)
    for c in range(3):
        plane = small if small.ndim == 2 else small[:, :, c]
        np.multiply(plane, np.float32(1.0 / (255.0 * std[c])), out=x[0, c], casting="unsafe")
        x[0, c] += np.float32(-mean[c] / std[c])
    return x
