"""Camera-rate image motion: dense optical flow on a small grey/IR image, with light changes gated out.

The depth model runs at ~3 frames/s on the target CPU, too slow for 7–8 Hz clonic jerks (Nyquist needs
> 16 samples/s). Optical flow runs at camera rate for a few milliseconds a frame. Only the flow field and a
few global figures leave this module — never the image, which the caller drops after `update`.

Light robustness. DIS optical flow matches patches of intensity, so it is largely insensitive to a smooth
change of gain, but a light switched on, an IR illuminator toggling or an auto-exposure step changes the
image everywhere at once. Each frame is normalised by a robust global gain (median ratio to the previous
frame) before flow, and a *photometric jump* — a global brightness change beyond `jump_log_ratio`, or most
pixels changing brightness while the flow finds no coherent motion to explain it — gates the frame: its
flow is reported as invalid (the detector sees a missing sample), never as motion. A light sweeping across
the scene (headlights on the ceiling) changes only part of the image; outside the bed region it is ignored,
and on the bed its warped-residual signature gates it in the same way.
"""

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
    """

    PRESETS = ("fine", "ultrafast", "fast", "medium")
    # (finest scale, patch size, patch stride, gradient-descent iterations, variational refinement iterations)
    _FINE = (0, 8, 6, 12, 0)

    def __init__(self, width=160, jump_log_ratio=0.15, changed_fraction=0.5, changed_level=0.12, max_dt_s=0.5,
                 texture_grad=2.0, preset="fine"):
        import cv2

        if not width >= 32:
            raise ValueError(f"`width` must be >= 32, got {width}")
        self.width = int(width)
        self.jump_log_ratio = float(jump_log_ratio)
        self.changed_fraction = float(changed_fraction)
        self.changed_level = float(changed_level)
        self.max_dt_s = float(max_dt_s)
        self.texture_grad = float(texture_grad)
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
        self._grid = None  # pixel coordinate grids of the flow image (for the brightness-constancy warp)
        self._prev = None
        self._prev_t = None
        self.scale = None
        self.roi = None

    def set_roi(self, mask):
        """Restrict the photometric and texture figures to `mask` (flow-grid shape bool), e.g. the bed."""
        self.roi = None if mask is None else np.asarray(mask, bool)

    def reset(self):
        self._prev = None
        self._prev_t = None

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

        Returns a `FlowField` (invalid for the first frame and after a gap or a photometric jump).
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

        if prev is None or prev.shape != g.shape:
            return invalid("first frame")
        dt = float(t) - prev_t
        if not (0 < dt <= self.max_dt_s):
            return invalid(f"gap of {dt:.3f} s")
        roi = self.roi if self.roi is not None and self.roi.shape == g.shape else None
        a = prev.astype(np.float32)
        b = g.astype(np.float32)
        sel_a = a[roi] if roi is not None else a.ravel()
        sel_b = b[roi] if roi is not None else b.ravel()
        ok = (sel_a > 4) & (sel_b > 4)  # black pixels carry no brightness information
        if np.count_nonzero(ok) < 50:
            return invalid("too dark")
        # Robust global gain; every 4th pixel is plenty for a median and a quarter of the cost.
        gain = float(np.median(sel_b[ok][::4] / sel_a[ok][::4]))
        gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        grad = np.hypot(gx, gy)
        texture = float(np.mean((grad[roi] if roi is not None else grad) > self.texture_grad))
        if abs(math.log(max(gain, 1e-6))) > self.jump_log_ratio:
            return invalid("photometric jump", gain, texture)
        # Gain-normalise the older frame so a smooth exposure change is not read as motion.
        a_n = np.clip(a * gain, 0, 255).astype(np.uint8)
        flow = self._dis.calc(a_n, g, None)
        # Brightness constancy check: warp the older frame with the flow and compare.
        hh, ww = g.shape
        if self._grid is None or self._grid[0].shape != g.shape:
            self._grid = np.meshgrid(np.arange(ww, dtype=np.float32), np.arange(hh, dtype=np.float32))
        xs, ys = self._grid
        warped = cv2.remap(a_n, xs - flow[..., 0], ys - flow[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        rel = np.abs(b - warped) / np.maximum(b, 16.0)
        rel_sel = rel[roi] if roi is not None else rel.ravel()
        if float(np.mean(rel_sel > self.changed_level)) > self.changed_fraction:
            return invalid("photometric change", gain, texture)
        return FlowField(float(t), dt, (flow / np.float32(dt)).astype(np.float32), self.scale, True, "", gain,
                         texture)
