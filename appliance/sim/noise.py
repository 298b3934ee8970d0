"""Noise models imitating a monocular depth network's errors on clean simulated depth.

Two presets:
- "legacy" (`NoiseParams()` / `NoiseParams.legacy()`, `DepthNoise`): one fixed, mild model; every figure made
  before the envelope existed used it, and it stays bit-identical so they remain reproducible.
- "envelope" (`EnvelopeParams`, `EnvelopeNoise`): domain randomisation. Each recording draws its own
  parameters from wide ranges (`ENVELOPE_RANGES`), and a level multiplier L scales every magnitude (0 = clean
  depth, 1 = the envelope, 1.5 = beyond). The random realisation does not depend on L, so one render can be
  written at several levels that differ only in magnitude. See docs/simulator.md.

What the legacy DAV2-style network gets wrong, and how each is imitated here:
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
    def legacy(cls):
        """Today's default model (the figures made before the envelope): the same as `NoiseParams()`."""
        return cls()

    @classmethod
    def clean(cls):
        return cls(0.0, 1.0, 0.0, 0.0, 8, 2.0, 0.06, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def is_clean(self):
        return self == NoiseParams.clean()


class DepthNoise:
    """Stateful per-recording noise generator (its state is the AR processes); call `apply` per frame."""

    last_levels = None     # only the envelope writes several levels at once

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

    def truth(self):
        """The truth.json "noise" dict (unchanged from before the envelope: the preset's parameters)."""
        return dataclasses.asdict(self.p)

    def _glitch(self, d):
        """A garbage frame: a wrong global scale and a large blob of nonsense."""
        rng = self.rng
        out = d * np.float32(rng.uniform(0.7, 1.4))
        h, w = d.shape
        y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
        out[y0:y0 + h // 2, x0:x0 + w // 2] = np.float32(rng.uniform(0.5, 4.0))
        return out


# Level-1 ranges each recording draws from (uniform; "log" ones log-uniform). Magnitudes are then multiplied
# by the level; correlation times, periods, blob counts and sizes are not.
ENVELOPE_RANGES = {
    "scale_sigma": (0.005, 0.04),         # per-frame global scale jitter, stationary std (fraction)
    "scale_tau_s": (0.3, 3.0, "log"),     # its correlation time
    "drift_max": (0.0, 0.05),             # slow scale drift bound (fraction)
    "drift_period_s": (120.0, 600.0),     # periods of its three sinusoids
    "field_sigma_m": (0.005, 0.04),       # smooth error field std at 2.5 m (proportional to depth)
    "field_cells": (5, 14, "int"),        # blobs across the image width
    "field_tau_s": (0.3, 3.0, "log"),     # correlation time of its moving part
    "field_static": (0.3, 0.7),           # fraction of its variance that never moves
    "radial_corner": (0.005, 0.03),       # lens-like depth distortion at the image corners (fraction, +-)
    "radial_period_s": (60.0, 600.0),     # its slow drift (between 60 and 100 % of the amplitude)
    "pixel_sigma_m": (0.002, 0.008),      # white pixel noise std
    "outlier_fraction": (0.0005, 0.003),  # pixels x or / by 1.1-2
    "invalid_fraction": (0.001, 0.01),    # pixels 0 (invalid)
    "edge_blur_px": (1.0, 3.0),           # Gaussian smear at depth discontinuities (px)
    "flatten_px": (5, 10, "int"),         # relief narrower than this box (px) ...
    "flatten_fraction": (0.0, 0.2),       # ... is flattened by this fraction
    "glitch_prob": (0.0002, 0.002),       # per-frame probability of a garbage frame
    "light_step": (0.01, 0.04),           # depth re-scale while a light event lasts (each event: 50-100 %, +-)
}
# Fields of EnvelopeParams the level multiplies.
MAGNITUDES = ("scale_sigma", "drift_max", "field_sigma_m", "radial_corner", "pixel_sigma_m", "outlier_fraction",
              "invalid_fraction", "edge_blur_px", "flatten_fraction", "glitch_prob", "light_step")
EDGE_JUMP_M = 0.06         # depth step that counts as a discontinuity (as the legacy model)
FLATTEN_CLIP_M = 0.1       # flattening acts on small relief; larger steps are the smear's business
DEPTH_REF_M = 2.5          # the error field's sigma is given at this depth


@dataclasses.dataclass(frozen=True)
class EnvelopeParams:
    """One recording's drawn depth-error parameters at level 1 (see `ENVELOPE_RANGES`); `draw(rng)` draws them."""

    scale_sigma: float
    scale_tau_s: float
    drift_max: float
    drift_periods_s: tuple
    drift_phases: tuple
    drift_weights: tuple
    field_sigma_m: float
    field_cells: int
    field_tau_s: float
    field_static: float
    radial_corner: float        # signed: + = corners read farther
    radial_period_s: float
    radial_phase: float
    pixel_sigma_m: float
    outlier_fraction: float
    invalid_fraction: float
    edge_blur_px: float
    flatten_px: int
    flatten_fraction: float
    glitch_prob: float
    light_step: float
    drop_prob: float = 0.005    # frame drops and timestamp jitter: as the legacy model, never scaled
    t_jitter_s: float = 0.003

    @classmethod
    def draw(cls, rng):
        rng = np.random.default_rng(rng)
        kw = {}
        for k, rg in ENVELOPE_RANGES.items():
            lo, hi = rg[0], rg[1]
            kind = rg[2] if len(rg) > 2 else ""
            if kind == "log":
                kw[k] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            elif kind == "int":
                kw[k] = int(rng.integers(lo, hi + 1))
            elif k == "drift_period_s":
                kw["drift_periods_s"] = tuple(float(v) for v in rng.uniform(lo, hi, 3))
                kw["drift_phases"] = tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3))
                kw["drift_weights"] = tuple(float(v) for v in rng.uniform(0.2, 1.0, 3))
            else:
                kw[k] = float(rng.uniform(lo, hi))
        kw["radial_corner"] *= float(rng.choice([-1.0, 1.0]))
        kw["radial_phase"] = float(rng.uniform(0, 2 * np.pi))
        return cls(**kw)

    def scaled(self, level):
        """Effective parameters at `level` (magnitudes multiplied, the rest as drawn), a dict."""
        d = dataclasses.asdict(self)
        for k in MAGNITUDES:
            d[k] = d[k] * float(level)
        return d

    def drift(self, t):
        """Slow scale drift at time t (s), within +-drift_max (level 1)."""
        w = np.asarray(self.drift_weights)
        s = np.sin(2 * np.pi * t / np.asarray(self.drift_periods_s) + np.asarray(self.drift_phases))
        return float(self.drift_max * (w @ s) / w.sum())

    def radial(self, t):
        """Depth distortion at the image corners at time t (fraction, level 1)."""
        return float(self.radial_corner * (0.8 + 0.2 * np.sin(2 * np.pi * t / self.radial_period_s +
                                                              self.radial_phase)))


def check_level(level):
    """A noise level as float, or SimulationError."""
    from ..errors import SimulationError
    try:
        v = float(level)
    except (TypeError, ValueError):
        raise SimulationError(f"noise level must be a number, got {level!r}") from None
    if not 0.0 <= v <= 3.0:
        raise SimulationError(f"noise level must be within 0..3, got {level!r}")
    return v


class EnvelopeNoise:
    """Per-recording randomised depth errors, written at one or several levels from the same draws.

    `apply(depth, t)` returns the frame at the first level; all levels are in `last_levels`
    ({level: (depth, global scale)}) after each call. The state (AR processes) advances with t, so the
    noise spectrum does not depend on the frame rate or on dropped frames. `params=None` draws them from rng.
    """

    def __init__(self, params, shape, fps, rng=None, levels=(1.0,)):
        rng = np.random.default_rng(rng)
        r_params, self._r_time, self._r_frame, self._r_light = rng.spawn(4)
        self.p = params if params is not None else EnvelopeParams.draw(r_params)
        self.shape = tuple(shape)
        self.fps = float(fps)
        self.levels = tuple(check_level(v) for v in levels)
        h, w = self.shape
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
        self._r2 = (((x - cx) ** 2 + (y - cy) ** 2) / (cx ** 2 + cy ** 2)).astype(np.float32)  # 1 at corners
        r = self._r_frame
        a = float(np.sqrt(self.p.field_static))
        self._field_static = np.float32(a) * self._new_field()
        self._field_dyn = self._new_field()
        self._s = float(r.standard_normal())       # unit AR(1) state of the scale jitter
        self._t_last = None
        self.light_steps = []   # (start s, end s, step at level 1)
        self.last_scale = 1.0
        self.last_levels = None

    def add_light_events(self, events):
        """Light events (dicts with start/end) re-scale depth while they last (not "exposure")."""
        for e in events:
            if e["kind"] != "exposure":
                step = float(self._r_light.choice([-1, 1]) * self._r_light.uniform(0.5, 1.0) * self.p.light_step)
                self.light_steps.append((e["start"], e["end"], step))

    def _new_field(self):
        h, w = self.shape
        n = max(2, self.p.field_cells)
        g = self._r_frame.standard_normal((max(2, round(n * h / w)), n)).astype(np.float32)
        f = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        f -= f.mean()          # zero mean: the global scale is the jitter's and the drift's alone
        return f / (f.std() + 1e-9)

    def keep_frame(self):
        """Draw whether the next frame survives (False: dropped, leaving a gap in t)."""
        return not (self.p.drop_prob and self._r_time.random() < self.p.drop_prob)

    def timestamp(self, t_nominal, t_prev):
        """Jittered timestamp, strictly after `t_prev` (s)."""
        if not self.p.t_jitter_s:
            return t_nominal
        j = float(np.clip(self._r_time.normal(0, self.p.t_jitter_s), -0.3 / self.fps, 0.3 / self.fps))
        return max(t_nominal + j, t_prev + 1e-4, 0.0)

    def _draw(self, t):
        """This frame's level-independent random realisation (unit magnitudes)."""
        p, r = self.p, self._r_frame
        dt = 1.0 / self.fps if self._t_last is None else max(t - self._t_last, 1e-6)
        self._t_last = t
        rho = float(np.exp(-dt / p.scale_tau_s))
        self._s = rho * self._s + np.sqrt(1 - rho ** 2) * float(r.standard_normal())
        rho = np.float32(np.exp(-dt / p.field_tau_s))
        self._field_dyn = rho * self._field_dyn + np.sqrt(1 - rho ** 2) * self._new_field()
        field = self._field_static + np.float32(np.sqrt(1 - p.field_static)) * self._field_dyn
        light = sum(j for a, b, j in self.light_steps if a <= t < b)
        shape = self.shape
        return {
            "scale": p.scale_sigma * self._s + p.drift(t) + light,   # global scale - 1, level 1
            "radial": p.radial(t),
            "field": field,
            "pixel": r.standard_normal(shape, dtype=np.float32),
            "u": r.random(shape, dtype=np.float32),                # invalid (low end) / outlier (high end)
            "glitch": (float(r.random()), float(r.uniform(0.7, 1.4)), int(r.integers(0, shape[0] // 2)),
                       int(r.integers(0, shape[1] // 2)), float(r.uniform(0.5, 4.0))),
        }

    def apply(self, depth, t=None):
        """Noisy copy of a clean depth frame (H, W) float32 m at time t (s) at the first level; 0 = invalid."""
        t = 0.0 if t is None else float(t)
        clean = depth.astype(np.float32)
        dr = self._draw(t)
        p = self.p
        edge = None
        hp = None
        if p.edge_blur_px and any(self.levels):
            # A discontinuity is a jump in the slope (second difference), not a steep slope: a surface seen
            # at a grazing angle is no edge.
            lap = np.abs(cv2.Laplacian(clean, cv2.CV_32F, ksize=1))
            # At the border the mirrored neighbour turns a slope into a jump: take the inner neighbour's.
            lap[0], lap[-1], lap[:, 0], lap[:, -1] = lap[1], lap[-2], lap[:, 1], lap[:, -2]
            edge = (lap > EDGE_JUMP_M).astype(np.uint8)
        if p.flatten_fraction and any(self.levels):
            hp = np.clip(clean - cv2.blur(clean, (p.flatten_px, p.flatten_px)), -FLATTEN_CLIP_M, FLATTEN_CLIP_M)
        out = {}
        for lv in self.levels:
            out[lv] = self._compose(clean, dr, lv, edge, hp)
        self.last_levels = out
        d, self.last_scale = out[self.levels[0]]
        return d

    def _compose(self, clean, dr, L, edge, hp):
        """The frame at level L from the shared draws: magnitudes times L, nothing else differs."""
        p = self.p
        if L == 0:
            return clean.copy(), 1.0
        d = clean
        if hp is not None:
            d = d - np.float32(L * p.flatten_fraction) * hp
        if edge is not None:
            s = L * p.edge_blur_px
            k = 2 * int(np.ceil(s)) + 1
            near = cv2.dilate(edge, np.ones((k, k), np.uint8)) > 0
            d = np.where(near, cv2.GaussianBlur(d, (0, 0), s), d)
        g = 1.0 + L * dr["scale"]
        # Global scale x radial distortion, plus the smooth field (proportional to depth): one multiplier.
        m = np.float32(g) * (np.float32(1.0) + np.float32(L * dr["radial"]) * self._r2)
        m += np.float32(L * p.field_sigma_m / DEPTH_REF_M) * dr["field"]
        d = d * m + np.float32(L * p.pixel_sigma_m) * dr["pixel"]
        u = dr["u"]
        if p.outlier_fraction:
            o = u > 1.0 - L * p.outlier_fraction
            # x or / by 1.1-2 (direction and size from this pixel's noise draw, which the outlier replaces).
            n = dr["pixel"][o]
            off = 1.0 + np.minimum(0.1 + 0.3 * np.abs(n), 1.0)
            d[o] = clean[o] * np.where(n < 0, 1.0 / off, off)
        g_u, g_scale, y0, x0, g_val = dr["glitch"]
        if g_u < L * p.glitch_prob:
            h, w = d.shape
            d = d * np.float32(g_scale)
            d[y0:y0 + h // 2, x0:x0 + w // 2] = np.float32(g_val)
        if p.invalid_fraction:
            d[u < L * p.invalid_fraction] = 0.0
        return np.maximum(d, 0.0).astype(np.float32, copy=False), float(g)

    def truth(self, level=None):
        """The truth.json "noise" dict at `level` (default: the first): preset, level, effective parameters
        under their legacy names where they mean the same, the level-1 draws and the light steps."""
        lv = self.levels[0] if level is None else float(level)
        return {"preset": "envelope", "level": lv, **self.p.scaled(lv),
                "drawn": dataclasses.asdict(self.p),
                "light_steps": [[a, b, round(j * lv, 6)] for a, b, j in self.light_steps]}


def make_noise(clean, noise, noise_level, shape, fps, rng):
    """The noise generator for a simulation: legacy (`noise_level` None: `noise` or `NoiseParams()`, or clean)
    or the envelope at the level(s) `noise_level` (a number or a sequence; `noise` may fix EnvelopeParams)."""
    from ..errors import SimulationError
    if noise_level is None:
        if isinstance(noise, EnvelopeParams):
            raise SimulationError("EnvelopeParams need a noise level")
        return DepthNoise(NoiseParams.clean() if clean else (noise or NoiseParams()), shape, fps, rng=rng)
    if clean:
        raise SimulationError("give clean or a noise level, not both (level 0 is clean depth)")
    if noise is not None and not isinstance(noise, EnvelopeParams):
        raise SimulationError("a noise level applies to the envelope: noise must be EnvelopeParams or None")
    levels = tuple(noise_level) if isinstance(noise_level, (list, tuple)) else (noise_level,)
    if not levels:
        raise SimulationError("no noise level given")
    return EnvelopeNoise(noise, shape, fps, rng=rng, levels=levels)
