"""Synthetic per-frame signal streams for detector tests (no rendering): known rhythms, jerks, slow waves.

Each stream is a list of `appliance.core.FrameSignals`, as the core would emit them. Events are added to a
quiet, breathing baseline:

- ``("clonic", start_s, dur_s, f0_hz, f1_hz, regions, amp_mps)``: jerks whose rate slides from f0 to f1;
- ``("sine", start_s, dur_s, f_hz, regions, amp_mps)``: a steady sinusoidal speed;
- ``("jerk", t_s, regions, amp_mps)``: one 0.2 s jerk (hypnic jerk, one PLM);
- ``("slow", start_s, dur_s, regions, amp_mps)``: one broad half-wave (a roll-over);
- ``("thrash", start_s, dur_s, regions, amp_mps)``: irregular violent motion (hypermotor);
- ``("lift", start_s, dur_s, regions, metres)``: regions held risen (tonic stiffening);
- ``("empty", start_s, dur_s)`` / ``("invalid", start_s, dur_s)``: no body / invalid frames.
"""

import numpy as np

from ..core.signals import FrameSignals
from ..vocab import N_REGIONS


def _times(duration_s, fps, jitter, drop, rng):
    n = int(duration_s * fps)
    t = np.arange(n) / fps
    if jitter:
        t = t + rng.uniform(-jitter, jitter, n) / fps
        t = np.maximum.accumulate(t + np.arange(n) * 1e-6)
    if drop:
        t = t[rng.random(n) >= drop]
    return t


def stream(duration_s, fps, events=(), seed=0, noise_mps=0.004, jitter=0.0, drop=0.0):
    """A list of `FrameSignals` at ``fps`` (± ``jitter`` frame periods, ``drop`` fraction dropped).

    Parameters
    ----------
    duration_s, fps : float
        Length (s) and nominal frame rate (frames/s).
    events : sequence of tuple
        See the module docstring.
    seed : int
        Noise seed.
    noise_mps : float
        White noise std on every region's speed, m/s (the depth network's jitter).
    """
    rng = np.random.default_rng(seed)
    t = _times(duration_s, fps, jitter, drop, rng)
    n = t.size
    vz = noise_mps * rng.standard_normal((n, N_REGIONS))
    lift = np.zeros((n, N_REGIONS))
    # Breathing: the torso row rises and falls 5 mm at 0.25 Hz.
    vz[:, 2:4] += (2 * np.pi * 0.25 * 0.005) * np.cos(2 * np.pi * 0.25 * t)[:, None]
    occupied = np.ones(n, dtype=bool)
    valid = np.ones(n, dtype=bool)
    for ev in events:
        kind = ev[0]
        if kind == "clonic":
            _, s, d, f0, f1, regs, amp = ev
            m = (t >= s) & (t < s + d)
            u = (t[m] - s) / d
            phase = 2 * np.pi * s * 0 + 2 * np.pi * d * (f0 * u + 0.5 * (f1 - f0) * u ** 2)
            # A jerk is a sharp rise and slower fall: a skewed wave, not a pure sinusoid.
            w = np.sin(phase) + 0.4 * np.sin(2 * phase)
            for r in regs:
                vz[m, r] += amp * w
        elif kind == "sine":
            _, s, d, f, regs, amp = ev
            m = (t >= s) & (t < s + d)
            for r in regs:
                vz[m, r] += amp * np.sin(2 * np.pi * f * (t[m] - s))
        elif kind == "jerk":
            _, s, regs, amp = ev
            m = (t >= s) & (t < s + 0.2)
            for r in regs:
                vz[m, r] += amp * np.sin(2 * np.pi * (t[m] - s) / 0.2)
        elif kind == "slow":
            _, s, d, regs, amp = ev
            m = (t >= s) & (t < s + d)
            for r in regs:
                vz[m, r] += amp * np.sin(2 * np.pi * (t[m] - s) / d)
        elif kind == "thrash":
            _, s, d, regs, amp = ev
            m = (t >= s) & (t < s + d)
            # Band-limited random speed (0.3-3 Hz): irregular kicks and rolls.
            k = max(4, int(d * 3))
            knots = np.linspace(s, s + d, k)
            for r in regs:
                vz[m, r] += amp * np.interp(t[m], knots, rng.standard_normal(k))
        elif kind == "lift":
            _, s, d, regs, metres = ev
            m = (t >= s) & (t < s + d)
            ramp = np.clip((t[m] - s) / 1.0, 0, 1) * np.clip((s + d - t[m]) / 1.0, 0, 1)
            for r in regs:
                lift[m, r] += metres * ramp
        elif kind == "empty":
            _, s, d = ev
            occupied &= ~((t >= s) & (t < s + d))
        elif kind == "invalid":
            _, s, d = ev
            valid &= ~((t >= s) & (t < s + d))
        else:
            raise ValueError(f"unknown synthetic event kind {kind!r}")
    base = np.array([0.10, 0.10, 0.18, 0.18, 0.12, 0.12])
    height = base + lift
    out = []
    for i in range(n):
        occ = bool(occupied[i])
        rv = vz[i] if occ else np.zeros(N_REGIONS)
        out.append(FrameSignals(
            t=float(t[i]), valid=bool(valid[i]), occupied=occ,
            body_height_m=float(height[i].max() + 0.05) if occ else float("nan"),
            motion_mps=float(np.abs(rv).mean()), body_area_m2=0.6 if occ else 0.0,
            region_vz=rv.copy(), region_height=height[i].copy() if occ else np.full(N_REGIONS, np.nan),
            region_area=np.full(N_REGIONS, 0.1 if occ else 0.0), plane_residual_m=0.005, valid_fraction=0.98,
            scale_correction=1.0))
    return out
