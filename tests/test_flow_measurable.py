"""Flow only where the image can carry it: a block without structure above the sensor noise gives no flow.

DIS returns a flow for every patch, also where the image holds nothing but sensor noise (a plain wall, a dark
corner far from the IR lamp). There the flow is garbage, coherent over many patches and new every frame; lifted
into the bed frame it read as a body moving 0.1-0.15 m/s in quiet sleep, as loud as a seizure
(docs/motion.md, "Flow where the image has no structure").
"""

import math

import cv2
import numpy as np

from appliance.motion import FlowTracker
from appliance.motion.flow import BLOCK, NOISE_WARMUP_S, unmeasurable_blocks

FPS = 20.0


def _texture(h, w, seed):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.5)
    return (t - t.mean()) / t.std()


class Scene:
    """A flat wall (grey 60) with a textured patch (a limb under a patterned duvet) in the middle, and
    sensor noise of std 4 grey levels on every frame."""

    def __init__(self, seed=1):
        self.rng = np.random.default_rng(seed)
        self.tex = 110 + 40 * _texture(120, 160, seed + 1)
        self.mask = np.zeros((120, 160), np.float32)
        self.mask[40:80, 56:104] = 1.0

    def frame(self, dy=0.0, dx_all=0.0):
        m = np.float32([[1, 0, dx_all], [0, 1, dy]])
        tex = cv2.warpAffine(self.tex.astype(np.float32), m, (160, 120), borderMode=cv2.BORDER_REFLECT)
        mk = cv2.warpAffine(self.mask, m, (160, 120))
        img = 60 * (1 - mk) + tex * mk + self.rng.normal(0, 4, (120, 160))
        return np.clip(img, 0, 255).astype(np.uint8)


def _run(tracker, scene, seconds, motion):
    fields = []
    for k in range(int(seconds * FPS)):
        t = k / FPS
        fields.append(tracker.update(scene.frame(**motion(t)), t))
    return fields


def test_blocks_of_noise_alone_are_unmeasurable_and_textured_ones_are_not():
    rng = np.random.default_rng(0)
    img = np.full((48, 64), 60.0, np.float32) + rng.normal(0, 4, (48, 64)).astype(np.float32)
    img[:, 32:] += 40 * _texture(48, 32, 3)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    low = unmeasurable_blocks(gx * gx + gy * gy, 16.0, 16.0)
    assert low is not None
    assert low[:, :32 - BLOCK].all()          # the flat half (its blocks away from the seam)
    assert not low[:, 32 + BLOCK:].any()      # the textured half
    assert unmeasurable_blocks(gx * gx + gy * gy, 0.0, 16.0) is None   # no noise known: nothing judged


def test_a_flat_noisy_wall_reports_no_flow_while_the_textured_limb_keeps_its_motion():
    scene = Scene()
    jerk = lambda t: {"dy": 0.3 * math.sin(2 * math.pi * 4.0 * t)}   # a 4 Hz jerk of +-0.3 px
    fields = _run(FlowTracker(width=160), scene, 4.0, jerk)
    late = [f for f in fields if f.valid and f.t >= NOISE_WARMUP_S + 0.5]
    assert late
    wall = np.zeros((120, 160), bool)
    wall[:, :40] = True
    wall[:, 120:] = True
    limb = np.zeros((120, 160), bool)
    limb[48:72, 64:96] = True
    for f in late:
        assert np.isnan(f.flow[wall]).all(), f.t               # garbage is not reported as motion
        assert np.isfinite(f.flow[limb]).all(), f.t
    # The limb's vertical image speed follows the jerk (a gain near 1, as without the rule).
    est = np.array([np.median(f.flow[limb][:, 1]) for f in late])
    true = np.array([2 * math.pi * 4.0 * 0.3 * math.cos(2 * math.pi * 4.0 * (f.t - 0.5 / FPS)) for f in late])
    gain = float(est @ true / (true @ true))
    assert 0.6 <= gain <= 1.3, gain


def test_without_the_rule_the_wall_reads_as_motion():
    # The failure the rule removes, measured on the same scene: DIS's flow over the flat wall.
    scene = Scene()
    fields = _run(FlowTracker(width=160, snr_min=0.0), scene, 3.0, lambda t: {})
    speed = [np.nanmedian(np.hypot(f.flow[:, :40, 0], f.flow[:, :40, 1])) for f in fields if f.valid]
    assert np.median(speed) > 1.0    # px/s of a still wall; the limb's jerk above peaks at 7.5 px/s


def test_motion_filling_the_whole_view_does_not_hide_the_texture():
    # A frame pair in which everything moves overestimates the noise (its difference is motion, not noise);
    # the noise kept is the lowest of the last 30 s, so a textured view keeps its flow while it all moves.
    scene = Scene()
    still_then_all = lambda t: {} if t < 3.0 else {"dx_all": 1.5 * math.sin(2 * math.pi * 2.0 * t)}
    fields = _run(FlowTracker(width=160), scene, 6.0, still_then_all)
    limb = np.zeros((120, 160), bool)
    limb[48:72, 64:96] = True
    moving = [f for f in fields if f.valid and f.t >= 3.5]
    assert moving and all(np.isfinite(f.flow[limb]).mean() > 0.9 for f in moving)
