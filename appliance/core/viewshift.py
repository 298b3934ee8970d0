"""Where the depth image moved: its edges, their shift between two frames, and the smooth change of the static
scene (pure numpy/OpenCV on (H, W) float32 arrays; used by `appliance.core.monitor`'s plane watch).

A bumped camera shifts the whole image at once; a body moves only itself and its bedding; a monocular depth
network's errors (scale, a smooth error field, pixel noise) move nothing sideways. The edge image of log depth
is scale-free, and a phase correlation of two of them finds a shift of the whole view.
"""

import math

import cv2
import numpy as np

EDGE_MAX_WIDTH = 96       # edge images are made at most this wide (the shift test's cost; ~0.5° per pixel)


def edges(depth):
    """Gradient magnitude of log depth, float32, 0 where invalid: the image's edges, scale-free; reduced to at
    most `EDGE_MAX_WIDTH` pixels wide (area average)."""
    if depth.shape[1] > EDGE_MAX_WIDTH:
        f = EDGE_MAX_WIDTH / depth.shape[1]
        size = (EDGE_MAX_WIDTH, max(8, round(depth.shape[0] * f)))
        ok = np.isfinite(depth) & (depth > 0)
        z = np.where(ok, depth, 0).astype(np.float32)
        w = cv2.resize(ok.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        z = cv2.resize(z, size, interpolation=cv2.INTER_AREA)
        depth = np.where(w > 0.5, z / np.maximum(w, 1e-6), 0).astype(np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    lz = np.log(np.where(ok, depth, np.float32(1.0)).astype(np.float32))
    fill = float(np.median(lz[ok])) if ok.any() else 0.0
    lz[~ok] = fill
    # A median takes out holes and outlier pixels (they would be the sharpest "edges" of the image), and a
    # blur keeps pixel noise from whitening the correlation: what remains are the scene's real edges.
    lz = cv2.medianBlur(np.where(ok, lz, cv2.medianBlur(lz, 5)), 5)
    lz = cv2.GaussianBlur(lz, (0, 0), 1.5)
    gx = cv2.Sobel(lz, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lz, cv2.CV_32F, 0, 1, ksize=3)
    return np.minimum(np.hypot(gx, gy), np.float32(1.0))


_HANN = {}


SHIFT_MIN_PX = 1.2       # a shift of the edge image smaller than this is phase-correlation noise
SHIFT_CLOSE_PX = 1.5     # two shifts this close (or within 30 %) are the same move


def same_shift(a, b):
    d = math.hypot(a[0] - b[0], a[1] - b[1])
    return d <= max(SHIFT_CLOSE_PX, 0.3 * math.hypot(*b))


def shift_deg(ref_edges, cur_edges, intrinsics, exclude=None):
    """View angle (deg) of `shift_px`, or None."""
    v = shift_px(ref_edges, cur_edges, exclude)
    if v is None:
        return None
    f = ref_edges.shape[1] / intrinsics.width    # the edge image may be reduced
    return math.degrees(math.hypot(math.atan(v[0] / (f * intrinsics.fx)), math.atan(v[1] / (f * intrinsics.fy))))


def shift_px(ref_edges, cur_edges, exclude=None):
    """Shift (dx, dy) in edge-image pixels of the whole image between two edge images (`edges`), by phase
    correlation, or None when the correlation finds no clear peak. `exclude` (H, W) bool pixels (the body,
    dilated) take no part: a large thrashing body can otherwise be what the correlation follows."""
    a, b = ref_edges, cur_edges
    win = hann(a.shape)
    if exclude is not None:
        # A smooth window, not a hole: a sharp mask common to both images would itself correlate at zero.
        keep = cv2.GaussianBlur((~exclude).astype(np.float32), (0, 0), 4.0)
        win = (win * keep).astype(np.float32)
    (dx, dy), resp = cv2.phaseCorrelate(a - np.float32(a.mean()), b - np.float32(b.mean()), win)
    if not resp > 0.1:
        return None
    return float(dx), float(dy)


def hann(shape):
    if shape not in _HANN:
        _HANN[shape] = cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)
    return _HANN[shape]


FLICKER_SIGMA_FRACTION = 1.0 / 16   # fine scale of the static-change map, as a share of the image's larger side
FLICKER_MAX_M = 0.05                 # a static pixel changing more than this in a frame is not flicker


def flicker_field(height_s, prev_height_s, body):
    """The smooth height change (H, W) float32 m of the static scene between two frames, everywhere.

    Static pixels are those valid in both frames, outside the body (dilated) and changing by less than
    `FLICKER_MAX_M`; their change is spread by normalised Gaussian convolution at two scales: fine (1/16 of
    the image), where static pixels are near, and coarse (1/4), across the body's interior where they are
    not. What a depth network's smooth error field does to the body, its surroundings show.
    """
    dh = height_s - prev_height_s
    far = cv2.dilate(body.view(np.uint8), np.ones((7, 7), np.uint8)).view(bool)
    with np.errstate(invalid="ignore"):
        m = (np.abs(dh) < FLICKER_MAX_M) & ~far
    v = np.where(m, dh, 0).astype(np.float32)
    mf = m.astype(np.float32)
    side = max(dh.shape)
    out_num = np.zeros_like(v)
    out_den = np.zeros_like(v)
    for frac, weight in ((FLICKER_SIGMA_FRACTION, 1.0), (0.25, 0.02)):
        sigma = max(1.0, side * frac)
        out_num += weight * cv2.GaussianBlur(v, (0, 0), sigma)
        out_den += weight * cv2.GaussianBlur(mf, (0, 0), sigma)
    return np.where(out_den > 1e-6, out_num / np.maximum(out_den, 1e-6), 0).astype(np.float32)
