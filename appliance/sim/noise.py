"""Noise model imitating a monocular depth network's errors on clean simulated depth.

What a DAV2-style network gets wrong, and how each is imitated here:
- the global scale wobbles from frame to frame but not independently: AR(1) per-frame scale jitter;
- the scale drifts slowly over minutes (lighting, auto-exposure): a slow random walk pulled back to 0;
- errors are spatially smooth blobs, not white noise: a low-pass random field (~1 cm), itself AR(1) in time;
- depth edges are smeared (the network's receptive field): pixels near a discontinuity get blurred depth;
- a few pixels are invalid (0), and rarely a whole frame is garbage (glitch);
- frames are dropped (gaps in t) and timestamps jitter (but stay strictly increasing).
"""

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class NoiseParams:
    """Noise magnitudes; `NoiseParams.clean()` turns everything off."""

    scale_sigma: float = 0.007        # stationary std of the per-frame scale jitter (fraction)
    scale_tau_s: float = 1.0          # correlation time of the scale jitter (AR(1), any frame rate)
    drift_sigma_per_min: float = 0.004  # random-walk std of the slow scale drift per sqrt(minute)
    field_sigma_m: float = 0.01       # std of the spatially correlated error (m)
    field_cells: int = 8              # the error field has about this many blobs across the image
    field_tau_s: float = 2.0          # correlation time of the error field
    edge_jump_m: float = 0.06         # depth step that counts as a discontinuity
    edge_blur_px: float = 1.5         # Gaussian sigma of the smear at discontinuities (px)
    invalid_fraction: float = 0.003   # isolated invalid pixels per frame
    glitch_prob: float = 0.0007       # per-frame probability of a garbage frame
    drop_prob: float = 0.005          # per-frame probability that a frame is dropped
    t_jitter_s: float = 0.003         # timestamp jitter std (s), clipped to keep t increasing

    @classmethod
    def clean(cls):
        return cls(0.0, 1.0, 0.0, 0.0, 8, 2.0, 0.06, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def is_clean(self):
        return self == NoiseParams.clean()


class DepthNoise:
    """Stateful per-recording noise generator (its state is the AR processes); call `apply` per frame."""

    def __init__(self, params, shape, fps, rng=None):
        self.p = params
        self.shape = shape
        self.fps = float(fps)
        self.rng = np.random.default_rng(rng)
        # Per-frame AR(1) coefficients from correlation times, so the noise spectrum does not depend on fps.
        self._rho_s = float(np.exp(-1.0 / (self.fps * max(params.scale_tau_s, 1e-6))))
        self._rho_f = float(np.exp(-1.0 / (self.fps * max(params.field_tau_s, 1e-6))))
        self.scale = self.rng.normal(0, params.scale_sigma) if params.scale_sigma else 0.0
        self.drift = 0.0
        self._field = self._new_field() if params.field_sigma_m else None
        self.last_scale = 1.0
        self.light_steps = []      # (start s, end s, scale step): a depth network re-scales when the light changes

    def add_light_events(self, events):
        """Light events (dicts with start/end) shift the depth scale by 1–3 % while they last."""
        if self.p.is_clean:
            return
        for e in events:
            if e["kind"] != "exposure":
                self.light_steps.append((e["start"], e["end"], float(self.rng.choice([-1, 1]) *
                                                                     self.rng.uniform(0.01, 0.03))))

    def _new_field(self):
        h, w = self.shape
        n = max(2, self.p.field_cells)
        g = self.rng.standard_normal((max(2, round(n * h / w)), n)).astype(np.float32)
        f = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        return f / (f.std() + 1e-9)

    def keep_frame(self):
        """Draw whether the next frame survives (False: dropped, leaving a gap in t)."""
        return not (self.p.drop_prob and self.rng.random() < self.p.drop_prob)

    def timestamp(self, t_nominal, t_prev):
        """Jittered timestamp, strictly after `t_prev` (s)."""
        if not self.p.t_jitter_s:
            return t_nominal
        j = float(np.clip(self.rng.normal(0, self.p.t_jitter_s), -0.3 / self.fps, 0.3 / self.fps))
        return max(t_nominal + j, t_prev + 1e-4, 0.0)

    def apply(self, depth, t=None):
        """Noisy copy of a clean depth frame (H, W) float32 m at time t (s); 0 marks invalid pixels."""
        p = self.p
        rng = self.rng
        d = depth.astype(np.float32)
        if p.is_clean:
            self.last_scale = 1.0
            return d
        if p.scale_sigma:
            self.scale = self._rho_s * self.scale + np.sqrt(1 - self._rho_s ** 2) * rng.normal(0, p.scale_sigma)
        if p.drift_sigma_per_min:
            step = p.drift_sigma_per_min / np.sqrt(60.0 * self.fps)
            self.drift += rng.normal(0, step) - 0.0005 * self.drift
        light = sum(j for a, b, j in self.light_steps if t is not None and a <= t < b)
        self.last_scale = float(1.0 + self.scale + self.drift + light)
        if p.edge_blur_px:
            blurred = cv2.GaussianBlur(d, (0, 0), p.edge_blur_px)
            grad = cv2.morphologyEx(d, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
            edge = cv2.dilate((grad > p.edge_jump_m).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            d = np.where(edge, blurred, d)
        d = d * np.float32(self.last_scale)
        if self._field is not None:
            rho = self._rho_f
            self._field = rho * self._field + np.sqrt(1 - rho ** 2) * self._new_field()
            d = d + np.float32(p.field_sigma_m) * self._field * (d / 2.5)
        if p.glitch_prob and rng.random() < p.glitch_prob:
            d = self._glitch(d)
        if p.invalid_fraction:
            m = rng.random(d.shape) < p.invalid_fraction
            d[m] = 0.0
        return np.maximum(d, 0.0).astype(np.float32)

    def _glitch(self, d):
        """A garbage frame: a wrong global scale and a large blob of nonsense."""
        rng = self.rng
        out = d * np.float32(rng.uniform(0.7, 1.4))
        h, w = d.shape
        y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
        out[y0:y0 + h // 2, x0:x0 + w // 2] = np.float32(rng.uniform(0.5, 4.0))
        return out
