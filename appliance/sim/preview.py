"""Colour-mapped PNG of a simulated or recorded depth frame, for a human to look at."""

from pathlib import Path

import cv2
import numpy as np


def depth_to_bgr(depth, lo=None, hi=None):
    """Colour-map a depth frame (H, W) m: near = red, far = blue, invalid = black; robust range."""
    d = np.asarray(depth, np.float32)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = np.percentile(d[ok], 2) if lo is None else lo
    hi = np.percentile(d[ok], 98) if hi is None else hi
    x = np.clip(np.where(ok, (d - lo) / max(hi - lo, 1e-6), 1.0), 0, 1)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)
    # Shading from the depth gradient makes limbs and folds readable.
    gy, gx = np.gradient(np.where(ok, d, hi))
    shade = np.clip(1.0 - 8.0 * (gx + gy), 0.55, 1.25)[..., None]
    img = np.clip(img * shade, 0, 255).astype(np.uint8)
    img[~ok] = 0
    return img


def height_to_bgr(depth, intrinsics, normal, d, lo=-0.08, hi=0.45):
    """Colour-map height above the bed plane (n·p + d) so the person stands out; invalid = black."""
    dd = np.asarray(depth, np.float32)
    ok = np.isfinite(dd) & (dd > 0)
    h, w = dd.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = np.where(ok, dd, 0.0)
    p = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], -1)
    height = p @ np.asarray(normal) + d
    x = np.clip((height - lo) / (hi - lo), 0, 1)
    img = cv2.applyColorMap((255 * x).astype(np.uint8), cv2.COLORMAP_TURBO)
    gy, gx = np.gradient(z)
    shade = np.clip(1.0 - 6.0 * (gx + gy), 0.6, 1.3)[..., None]
    img = np.clip(img * shade, 0, 255).astype(np.uint8)
    img[~ok] = 0
    return img


def preview(src, index=None, out=None, scale=4):
    """Write a PNG of one depth frame and return its path.

    Parameters
    ----------
    src : a recording path / `Recording`, a `Simulation`, or a depth array (H, W).
    index : frame index (recordings: default the middle frame; simulations: default frame 0 rendered clean).
    out : PNG path (default: beside the recording, or /tmp).
    scale : integer upscaling for viewing.
    """
    from ..recording import Recording, open_recording
    from .generate import Simulation
    plane = None
    if isinstance(src, Simulation):
        t = 0.0 if index is None else index / src.fps
        src._update_camera(t)
        _, prims, bf = src.scene_at(t)
        depth, _ = src.renderer.render(prims, bf)
        plane = (src.intrinsics, *src.renderer.camera.bed_plane(src.room.mattress_top))
        out = Path(out or f"/tmp/nocturne-sim-{src.scenario}-{src.placement}.png")
    elif isinstance(src, np.ndarray):
        depth = src
        out = Path(out or "/tmp/nocturne-depth.png")
    else:
        rec = src if isinstance(src, Recording) else open_recording(src)
        i = len(rec) // 2 if index is None else int(index)
        depth = rec.frame(i)
        truth = rec.truth()
        if truth is not None:
            seg = [c for c in truth["camera_segments"] if c["t_from"] <= rec.t[i] + 1e-6][-1]
            plane = (rec.intrinsics, seg["plane_normal"], seg["plane_d"])
        out = Path(out or (rec.path.parent / f"{rec.path.name}-preview-{i}.png"))
    img = depth_to_bgr(depth) if plane is None else height_to_bgr(depth, *plane)
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(out), img)
    return out
