"""Calibration preview PNG for the technician: colour-mapped height above the bed, bed outline, tilt and height.

Built from DEPTH ONLY. `render_preview` takes a floating-point depth map and refuses anything else, so a
camera image (uint8) cannot end up in the picture by mistake: the preview is the one image file `nocturne
calibrate --camera` and `nocturne setup` write, and it must carry nothing a camera saw except geometry.
"""

import os
from pathlib import Path

import numpy as np

HEIGHT_LO_M = -0.15      # colour range of the height map: below the mattress (floor edge) ...
HEIGHT_HI_M = 0.60       # ... to well above a lying body
MIN_WIDTH_PX = 640       # small depth maps (160x120) are scaled up so the text and outline stay readable
PANEL_PX = 150           # text panel under the map
BAR_PX = 22              # colour bar height


def height_above_bed(depth, intrinsics, normal, d, depth_scale=1.0):
    """Height above the bed plane of every pixel (NaN where depth is invalid).

    Parameters
    ----------
    depth : ndarray (H, W) float, metres along the optical axis; <= 0 / NaN invalid.
    intrinsics : Intrinsics of `depth`.
    normal : (3,) unit bed normal toward the camera; d : float, m (height = normal . p + d).
    depth_scale : factor the calibration applies to incoming depth.

    Returns
    -------
    ndarray (H, W) float32, metres.
    """
    from .core import backproject

    pts = backproject(np.asarray(depth, np.float32) * np.float32(depth_scale), intrinsics)
    return (pts @ np.asarray(normal, np.float32) + np.float32(d)).astype(np.float32)


def bed_corners_px(cal, intrinsics):
    """The four corners of the calibrated bed rectangle projected into the depth map, (4, 2) float pixels."""
    r = cal.rect
    corners = []
    for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        p = np.asarray(r.centre) + a * r.half_length * np.asarray(r.e_len) + b * r.half_width * np.asarray(r.e_wid)
        z = max(float(p[2]), 1e-6)
        corners.append((intrinsics.fx * p[0] / z + intrinsics.cx, intrinsics.fy * p[1] / z + intrinsics.cy))
    return np.asarray(corners, np.float64)


def _colour(height):
    import cv2

    ok = np.isfinite(height)
    x = np.clip((np.where(ok, height, HEIGHT_LO_M) - HEIGHT_LO_M) / (HEIGHT_HI_M - HEIGHT_LO_M), 0, 1)
    img = cv2.applyColorMap((255 * x).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~ok] = (40, 40, 40)  # invalid depth: dark grey, not black, so it reads as "no data"
    return img


def _text(img, text, org, scale=0.55, colour=(255, 255, 255), thick=1, outline=True):
    import cv2

    # The outline is the same text shifted around, not a thicker stroke: OpenCV widens the letter spacing
    # with the thickness, so a thick black copy would not sit under the white one.
    if outline:
        for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1), (0, 2), (0, -2), (2, 0), (-2, 0)):
            cv2.putText(img, text, (org[0] + dx, org[1] + dy), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick,
                        cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def render_preview(depth, intrinsics, cal, lines=()):
    """The preview picture as a BGR uint8 array.

    Parameters
    ----------
    depth : ndarray (H, W) float, metres (a depth map, never a camera image: a non-float array is refused).
    intrinsics : Intrinsics of `depth`.
    cal : BedCalibration (plane, rectangle, tilt, roll, camera height, scale).
    lines : extra text lines for the panel (camera, frames).

    Returns
    -------
    ndarray (H', W', 3) uint8.
    """
    import cv2

    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype.kind != "f":
        raise TypeError(f"render_preview needs a float depth map (H, W) in metres, got {depth.dtype} "
                        f"{depth.shape}: the preview is built from depth only")
    h, w = depth.shape
    height = height_above_bed(depth, intrinsics, cal.normal, cal.d, cal.depth_scale)
    k = max(1, int(np.ceil(MIN_WIDTH_PX / w)))
    img = cv2.resize(_colour(height), (w * k, h * k), interpolation=cv2.INTER_NEAREST)
    # Bed outline: black under white so it shows on every colour of the map.
    pts = np.round((bed_corners_px(cal, intrinsics) + 0.5) * k - 0.5).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], True, (0, 0, 0), 5, cv2.LINE_AA)
    cv2.polylines(img, [pts], True, (255, 255, 255), 2, cv2.LINE_AA)
    near = (pts[2, 0] + pts[3, 0]) / 2  # corners 2, 3 are on the -e_len side: the end nearer the camera
    H2, W2 = img.shape[:2]

    def inside(x, y, width):  # keep a label on the picture even when the outline leaves it
        return int(min(max(x, 4), W2 - width - 4)), int(min(max(y, 40), H2 - 6))

    _text(img, "bed", inside(pts[:, 0, 0].mean() - 14, pts[:, 0, 1].mean() + 6, 40), 0.7, thick=2)
    _text(img, "near end", inside(near[0] - 36, near[1] + 18, 75), 0.45)
    _text(img, "DEPTH MAP ONLY (no camera image)", (8, 22), 0.55)

    W = img.shape[1]
    panel = np.full((PANEL_PX + BAR_PX + 44, W, 3), 24, np.uint8)
    _text(panel, "colour = height above the bed plane, cm (dark blue: floor; red: wall, furniture)", (10, 18),
          0.45, (210, 210, 210), outline=False)
    # Colour bar with ticks in centimetres above the mattress.
    top = 26
    ramp = np.linspace(HEIGHT_LO_M, HEIGHT_HI_M, W - 40, dtype=np.float32)[None, :].repeat(BAR_PX, 0)
    panel[top:top + BAR_PX, 20:W - 20] = _colour(ramp)
    for cm in (-10, 0, 10, 20, 30, 40, 50):
        x = 20 + round((cm / 100 - HEIGHT_LO_M) / (HEIGHT_HI_M - HEIGHT_LO_M) * (W - 41))
        cv2.line(panel, (x, top), (x, top + BAR_PX + 3), (255, 255, 255), 1)
        label = f"{cm:+d}" if cm else "0 mattress"
        _text(panel, label, (x - (12 if cm else 4), top + BAR_PX + 17), 0.42, outline=False)
    y = top + BAR_PX + 46
    main = [(f"tilt {cal.tilt_deg:.1f} deg   roll {cal.roll_deg:.1f} deg   "
             f"camera {cal.camera_height_above_bed_m:.2f} m above the bed"),
            (f"bed {2 * cal.rect.half_length:.2f} x {2 * cal.rect.half_width:.2f} m   inliers "
             f"{100 * cal.inlier_ratio:.0f} %   rmse {1000 * cal.rmse_m:.1f} mm   scale {cal.scale_source}")]
    for i, line in enumerate(main + list(lines)):
        _text(panel, str(line), (10, y + 24 * i), 0.6 if i < len(main) else 0.5,
              (255, 255, 255) if i < len(main) else (190, 190, 190), 2 if i == 0 else 1, outline=False)
    return np.vstack([img, panel])


def write_preview(path, depth, intrinsics, cal, lines=()):
    """Render and write the preview PNG atomically (temp file + rename); returns the Path."""
    import cv2

    from .errors import UsageError

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UsageError(f"--preview {path}: the preview is a PNG file (name it *.png)")
    ok, buf = cv2.imencode(".png", render_preview(depth, intrinsics, cal, lines))
    if not ok:
        raise UsageError(f"--preview {path}: PNG encoding failed")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UsageError(f"--preview {path}: cannot write: {exc.strerror or exc}") from None
    return path
