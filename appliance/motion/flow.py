"""Camera-rate image motion: dense optical flow on a small grey/IR image, with light changes gated out.

The depth model runs at ~3 frames/s on the target CPU, too slow for 7–8 Hz clonic jerks (Nyquist needs
> 16 samples/s). Optical flow runs at camera rate for a few milliseconds a frame. Only the flow field and a
few global figures leave this module — never the image, which the caller drops after `update`.

Region of interest. Given the bed outline on its grid (`set_roi`), the tracker computes flow, the light
checks and the texture figure on the outline's bounding box plus a margin of a little more than one DIS
patch, and returns the flow on the full grid with NaN outside that box; without one, the whole grid. The
box is the cost saving (the bed is a fraction of the image from most placements); the margin keeps the
patches that straddle the box's edge off the bed.

Light robustness. DIS optical flow matches patches of intensity, so it is largely insensitive to a smooth
change of gain, but a light switched on, an IR illuminator toggling or an auto-exposure step changes the
image everywhere at once. Each frame is normalised by a robust global gain (median ratio to the previous
frame) before flow, and a *photometric jump* — a global brightness change beyond `jump_log_ratio`, or most
pixels changing brightness while the flow finds no coherent motion to explain it — gates the frame: its
flow is reported as invalid (the detector sees a missing sample), never as motion. A light sweeping across
the scene (headlights on the ceiling) changes only part of the image; outside the bed region it is ignored,
and on the bed its warped-residual signature gates it in the same way.
"""

import collections
import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class FlowField:
    """Image motion between two camera frames.

    Attributes
    ----------
    t : float, seconds, time of the newer frame.
    dt : float, seconds between the two frames.
    flow : ndarray (h, w, 2) float32, pixels of the FLOW grid per second (u right, v down); NaN when gated.
    scale : float, flow-grid pixels per camera pixel (the flow grid is the camera image resized by `scale`).
    valid : bool, False when the frame is gated (photometric jump, no previous frame, gap too long).
    reason : str, why not valid ("" when valid).
    gain : float, brightness ratio to the previous frame (1 = unchanged).
    texture : float in [0, 1], share of the region with enough texture for flow (a quality figure).
    """

    t: float
    dt: float
    flow: np.ndarray
    scale: float
    valid: bool
    reason: str
    gain: float
    texture: float


class FlowTracker:
    """Keeps the previous small grey frame and computes DIS optical flow to the next one.

    Parameters
    ----------
    width : int, flow-grid width in pixels (the image is resized to it, aspect kept).
    jump_log_ratio : float, |log(gain)| above which a frame is a photometric jump (0.15 ≈ 16 %).
    changed_fraction : float, share of region pixels whose normalised brightness changes by more than
        `changed_level` (relative) beyond which the frame is a photometric jump unless flow explains it.
    max_dt_s : float, a longer gap gives no flow (the next frame starts afresh).
    texture_grad : float, grey levels per pixel of gradient from which a pixel counts as textured.
    preset : "fine" | "ultrafast" | "fast" | "medium", the DIS configuration (accuracy against cost; see
        bench/motion.py). "fine" (default) estimates the flow on the full 160-px grid (finest pyramid
        scale 0, 8-px patches every 6 px, 12 gradient-descent steps, no variational refinement). OpenCV's
        own presets stop at scale 2 or 1, i.e. the flow of a 40x30 or 80x60 image: an 8-px patch there
        spans 32 grid pixels, more than a forearm or a calf at 2 m, so a jerking limb's motion is averaged
        with the still mattress around it. On the simulator's clonic seizures the "fast" preset recovered
        16 % of the true image motion of body pixels from a foot camera and 1-3 % from a side or corner
        camera; "fine" 71 %, 18 % and 51 % (bench/motion.py --part a, the flow-accuracy table).
    roi_margin : int, grid pixels added around the region of interest's bounding box (`set_roi`); the flow
        is computed on that box only. 10 px is more than one DIS patch (8 px), so the patches that touch the
        box's edge, which see a replicated border, lie outside the region itself.
    snr_min : float, a block of `BLOCK` x `BLOCK` grid pixels (one DIS patch) carries flow only where its
        image gradient energy is at least this many times what the frame's sensor noise alone gives; the
        flow of the other blocks is NaN (unmeasurable), 0: every block carries flow. DIS matches patches:
        where the image has no structure above its noise (a plain wall, a dark corner far from the IR lamp)
        it still returns a flow, coherent over many patches and changing every frame, and the lifting read
        it as a body moving 0.1-0.15 m/s in quiet sleep (docs/motion.md, "Flow where the image has no
        structure"). Blocks, not pixels, so what the flow's NaN pattern keeps of the image is a 20 x 15
        grid of "measurable or not", never an outline.
    """

    PRESETS = ("fine", "ultrafast", "fast", "medium")
    # (finest scale, patch size, patch stride, gradient-descent iterations, variational refinement iterations)
    _FINE = (0, 8, 6, 12, 0)

    def __init__(self, width=160, jump_log_ratio=0.15, changed_fraction=0.5, changed_level=0.12, max_dt_s=0.5,
                 texture_grad=2.0, preset="fine", roi_margin=10, snr_min=4.0):
        import cv2

        if not width >= 32:
            raise ValueError(f"`width` must be >= 32, got {width}")
        if not 0 <= roi_margin <= 64:
            raise ValueError(f"`roi_margin` must be 0..64 grid pixels, got {roi_margin}")
        self.width = int(width)
        self.jump_log_ratio = float(jump_log_ratio)
        self.changed_fraction = float(changed_fraction)
        self.changed_level = float(changed_level)
        self.max_dt_s = float(max_dt_s)
        self.texture_grad = float(texture_grad)
        self.roi_margin = int(roi_margin)
        if not snr_min >= 0:
            raise ValueError(f"`snr_min` must be >= 0, got {snr_min}")
        self.snr_min = float(snr_min)
        self._cv2 = cv2
        if preset not in self.PRESETS:
            raise ValueError(f"`preset` must be one of {self.PRESETS}, got {preset!r}")
        self.preset = preset
        if preset == "fine":
            self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
            fs, ps, st, gd, vr = self._FINE
            self._dis.setFinestScale(fs)
            self._dis.setPatchSize(ps)
            self._dis.setPatchStride(st)
            self._dis.setGradientDescentIterations(gd)
            self._dis.setVariationalRefinementIterations(vr)
        else:
            self._dis = cv2.DISOpticalFlow_create(getattr(cv2, f"DISOPTICAL_FLOW_PRESET_{preset.upper()}"))
        self._grid = None  # (h, w, 2) pixel coordinates of the computed box (for the brightness-constancy warp)
        self._prev = None
        self._prev_t = None
        self.scale = None
        self.roi = None
        self._roi_box = None
        self.box = None    # (y0, y1, x0, x1) grid pixels where the last frame's flow was computed
        self._noise_hist = collections.deque()   # (t, per-frame noise variance) of the last NOISE_MEMORY_S

    def set_roi(self, mask):
        """Compute flow only around `mask` (flow-grid shape bool, e.g. the bed outline); None: the whole grid.

        Flow, the light checks and the texture figure are computed on the mask's bounding box grown by
        `roi_margin` grid pixels; the photometric and texture figures count the mask's pixels only. Outside
        the box the returned flow is NaN (no measurement), which the lifting drops like any invalid pixel.
        """
        if mask is None:
            self.roi, self._roi_box = None, None
            return
        m = np.asarray(mask, bool)
        if m.ndim != 2:
            raise ValueError(f"`mask` must be a 2-D (h, w) bool grid, got shape {m.shape}")
        self.roi, self._roi_box = m, roi_box(m, self.roi_margin)

    def reset(self):
        self._prev = None
        self._prev_t = None

    def _noise(self, t, var):
        """The sensor noise variance to judge blocks by: the lowest estimate of the last `NOISE_MEMORY_S`,
        None until `NOISE_WARMUP_S` of estimates exist (a frame pair that moves most of the box overestimates
        it, and an overestimate would hide measurable blocks)."""
        h = self._noise_hist
        h.append((t, var))
        while h and h[0][0] < t - NOISE_MEMORY_S:
            h.popleft()
        if t - h[0][0] < NOISE_WARMUP_S:
            return None
        return min(v for _, v in h)

    def _small(self, gray):
        cv2 = self._cv2
        g = np.asarray(gray)
        if g.ndim == 3:
            g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY)
        if g.dtype != np.uint8:
            raise ValueError(f"`gray` must be uint8, got {g.dtype}")
        h, w = g.shape
        self.scale = self.width / float(w)
        if w != self.width:
            g = cv2.resize(g, (self.width, max(8, int(round(h * self.scale)))), interpolation=cv2.INTER_AREA)
        return g

    def update(self, gray, t):
        """Flow from the previous frame to `gray` (H, W) uint8 (or BGR) taken at `t` seconds.

        Returns a `FlowField` (invalid for the first frame and after a gap or a photometric jump). With a
        region of interest (`set_roi`) the flow is computed on its box only and is NaN elsewhere.
        """
        cv2 = self._cv2
        g = self._small(gray)
        shape = (*g.shape, 2)
        prev, prev_t = self._prev, self._prev_t
        self._prev, self._prev_t = g, float(t)

        def invalid(reason, gain=1.0, texture=math.nan):
            dt = math.nan if prev_t is None else float(t) - prev_t
            return FlowField(float(t), dt, np.full(shape, np.nan, np.float32), self.scale, False, reason, gain,
                             texture)

        roi = self.roi if self.roi is not None and self.roi.shape == g.shape else None
        if roi is None:
            y0, y1, x0, x1 = 0, g.shape[0], 0, g.shape[1]
        elif self._roi_box is None:
            self.box = None
            return invalid("empty region")
        else:
            y0, y1, x0, x1 = self._roi_box
        self.box = (y0, y1, x0, x1)
        if prev is None or prev.shape != g.shape:
            return invalid("first frame")
        dt = float(t) - prev_t
        if not (0 < dt <= self.max_dt_s):
            return invalid(f"gap of {dt:.3f} s")
        # Everything below runs on the box only: the cost scales with the bed's share of the image.
        gb = np.ascontiguousarray(g[y0:y1, x0:x1])
        a = prev[y0:y1, x0:x1].astype(np.float32)
        b = gb.astype(np.float32)
        r = None if roi is None else roi[y0:y1, x0:x1]
        sel_a = a[r] if r is not None else a.ravel()
        sel_b = b[r] if r is not None else b.ravel()
        # Robust global gain; every 4th pixel is plenty for a median and a quarter of the cost.
        sel_a, sel_b = sel_a[::4], sel_b[::4]
        ok = (sel_a > 4) & (sel_b > 4)  # black pixels carry no brightness information
        if np.count_nonzero(ok) < 13:   # ~50 pixels before the subsampling
            return invalid("too dark")
        gain = float(np.median(sel_b[ok] / sel_a[ok]))
        # Texture share: |Sobel/8| > texture_grad, compared squared (no sqrt, no division per pixel).
        gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=3)
        g2 = gx * gx
        g2 += gy * gy
        textured = g2 > np.float32((8.0 * self.texture_grad) ** 2)
        texture = float(np.mean(textured[r] if r is not None else textured))
        if abs(math.log(max(gain, 1e-6))) > self.jump_log_ratio:
            return invalid("photometric jump", gain, texture)
        # Gain-normalise the older frame so a smooth exposure change is not read as motion.
        a_n = np.clip(a * np.float32(gain), 0, 255).astype(np.uint8)
        flow = self._dis.calc(a_n, gb, None)
        # Brightness constancy check: warp the older frame with the flow and compare.
        hh, ww = gb.shape
        if self._grid is None or self._grid.shape[:2] != gb.shape:
            xs, ys = np.meshgrid(np.arange(ww, dtype=np.float32), np.arange(hh, dtype=np.float32))
            self._grid = np.stack([xs, ys], -1)
        warped = cv2.remap(a_n, self._grid - flow, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # |b - warped| / max(b, 16) > level, without a division per pixel.
        changed = np.abs(b - warped) > np.maximum(b, np.float32(16.0)) * np.float32(self.changed_level)
        if float(np.mean(changed[r] if r is not None else changed)) > self.changed_fraction:
            return invalid("photometric change", gain, texture)
        flow *= np.float32(1.0 / dt)
        if self.snr_min > 0:
            noise_var = self._noise(float(t), frame_noise_variance(b - a_n))
            low = None if noise_var is None else unmeasurable_blocks(g2, noise_var, self.snr_min)
            if low is not None:   # NaN there (a multiply: 6x faster than a boolean assignment on (h, w, 2))
                flow *= np.where(low, np.float32(np.nan), np.float32(1.0))[..., None]
        if roi is None:
            return FlowField(float(t), dt, flow, self.scale, True, "", gain, texture)
        full = np.full(shape, np.nan, np.float32)
        full[y0:y1, x0:x1] = flow
        return FlowField(float(t), dt, full, self.scale, True, "", gain, texture)


# DIS needs a few patches in each direction at its coarsest pyramid level; below this the box is grown.
MIN_BOX = 24
BLOCK = 8             # grid pixels: one DIS patch, the unit the flow's measurability is judged on
# Sobel (3x3, unnormalised) of white noise of variance s2: E[gx^2 + gy^2] = 2 x 12 x s2.
_SOBEL_NOISE_GAIN = 24.0
# The median of a chi-square variable of one degree of freedom, over its mean.
_CHI2_MEDIAN = 0.455
NOISE_MEMORY_S = 30.0    # the noise is the lowest per-frame estimate over this long ...
NOISE_WARMUP_S = 2.0     # ... and no block is judged before this much of it


def frame_noise_variance(diff):
    """One frame pair's estimate of the sensor noise variance (grey levels²) from `diff`, the newer frame
    minus the gain-normalised older one: twice the noise variance where nothing moves. The median over the
    box is the noise when less than half of it moves; more motion inflates it, hence `FlowTracker` keeps the
    lowest estimate of the last `NOISE_MEMORY_S` (an underestimate only keeps blocks, as before the rule)."""
    d = diff.ravel()[::4]   # every 4th pixel is plenty for a median, and a quarter of the cost
    return float(np.median(d * d)) / (2.0 * _CHI2_MEDIAN)


def unmeasurable_blocks(grad2, noise_var, snr_min):
    """(h, w) bool: the pixels of the `BLOCK`-sized blocks where no flow can be measured; None when there is
    no such block.

    grad2 : (h, w) float32, squared Sobel gradient magnitude of the frame (unnormalised 3x3 Sobel).
    noise_var : float, the sensor noise variance, grey levels² (`frame_noise_variance`).
    A block's mean gradient energy below `snr_min` times the noise's own (`_SOBEL_NOISE_GAIN` x variance) is
    structure the noise could have made: DIS has nothing to lock onto there.
    """
    h, w = grad2.shape
    if not noise_var > 0:
        return None     # a noiseless (synthetic) image: every block is measurable
    hb, wb = -(-h // BLOCK), -(-w // BLOCK)
    # Partial blocks at the right and bottom edges: the mean of the pixels they hold.
    pad = np.zeros((hb * BLOCK, wb * BLOCK), np.float32)
    cnt = np.zeros_like(pad)
    pad[:h, :w] = grad2
    cnt[:h, :w] = 1.0
    energy = pad.reshape(hb, BLOCK, wb, BLOCK).sum(axis=(1, 3)) / cnt.reshape(hb, BLOCK, wb, BLOCK).sum(axis=(1, 3))
    low = energy < snr_min * _SOBEL_NOISE_GAIN * noise_var
    if not low.any():
        return None
    return np.repeat(np.repeat(low, BLOCK, axis=0), BLOCK, axis=1)[:h, :w]


def roi_box(mask, margin):
    """Bounding box (y0, y1, x0, x1) of the True pixels of `mask` (h, w), grown by `margin` pixels on each
    side and to at least MIN_BOX pixels per side, clipped to the grid; None when the mask is empty.

    The margin keeps DIS's patch border effects (a patch at the image edge sees only half its support and
    the replicated border) off the masked pixels: 10 grid pixels is more than one 8-px patch.
    """
    m = np.asarray(mask, bool)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        return None
    h, w = m.shape

    def span(lo, hi, n):
        lo, hi = max(0, lo - margin), min(n, hi + 1 + margin)
        short = min(MIN_BOX, n) - (hi - lo)
        if short > 0:
            lo = max(0, lo - (short + 1) // 2)
            hi = min(n, max(hi + short // 2, lo + min(MIN_BOX, n)))
            lo = min(lo, hi - min(MIN_BOX, n))
        return int(lo), int(hi)

    y0, y1 = span(int(rows[0]), int(rows[-1]), h)
    x0, x1 = span(int(cols[0]), int(cols[-1]), w)
    return y0, y1, x0, x1
