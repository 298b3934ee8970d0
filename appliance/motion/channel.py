"""The camera-rate motion channel: flow fields + the latest depth keyframe's geometry -> detector samples.

Depth keyframes (a few per second) give the geometry: bed plane, body mask, heights, regions. Between
them, every camera frame's flow field is lifted with that geometry into per-region vertical speeds. The
samples it returns have the fields of `appliance.core.FrameSignals`, so the detector needs no second code
path: heights and areas come from the latest keyframe, speeds from the flow.
"""

import dataclasses
import math

import numpy as np

from ..vocab import Intrinsics
from .lift import N_REGIONS, fused_speeds, lift_plan, vertical_sensitivity


def grid_intrinsics(intrinsics, width, height):
    """Intrinsics of an image covering the same field of view as `intrinsics`, resized to width x height."""
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return Intrinsics(intrinsics.fx * sx, intrinsics.fy * sy, (intrinsics.cx + 0.5) * sx - 0.5,
                      (intrinsics.cy + 0.5) * sy - 0.5, int(width), int(height))


def resample(values, src, dst, nearest=False):
    """Resample a per-pixel map from intrinsics `src` to intrinsics `dst` of the same camera centre."""
    import cv2

    u = (np.arange(dst.width, dtype=np.float32) - dst.cx) / dst.fx * src.fx + src.cx
    v = (np.arange(dst.height, dtype=np.float32) - dst.cy) / dst.fy * src.fy + src.cy
    mu, mv = np.meshgrid(u, v)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    border = -1 if values.dtype.kind in "iu" else np.nan
    return cv2.remap(values, mu, mv, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


@dataclasses.dataclass
class Keyframe:
    """Geometry of the latest depth keyframe on the flow grid."""

    t: float
    sensitivity: np.ndarray   # (h, w, 2) px/m
    region: np.ndarray        # (h, w) int32, -1 off the body
    signals: object           # the keyframe's FrameSignals
    plan: object = None       # lift.LiftPlan: the usable body pixels, gathered once per keyframe


class MotionChannel:
    """Turns flow fields into detector samples using the latest keyframe (see the module docstring).

    Parameters
    ----------
    max_keyframe_age_s : float, older geometry is not used (the sample is invalid).
    min_sensitivity : float, px/m (see `lift_flow`).
    min_region_share : float, share of a region's body pixels the flow must measure to give its speed;
        other regions take the keyframe's depth-difference speed (see `lift.fused_speeds`), which the
        detector counts as motion but not as rhythm. Only cameras looking down steeply have such regions:
        from the foot, side or a corner the flow measures 90-100 % of every region in the simulator's
        placements, from the ceiling 0-53 %. Small on purpose: a region seen in part keeps its camera-rate
        rhythm (on the TUNE split's 4 ceiling seizures 0.25 lost 1 alarm and 0.5 lost 3; 0 to 0.1 gave the
        same alarms).
    """

    def __init__(self, max_keyframe_age_s=3.0, min_sensitivity=20.0, min_region_share=0.05):
        self.max_keyframe_age_s = float(max_keyframe_age_s)
        self.min_sensitivity = float(min_sensitivity)
        self.min_region_share = float(min_region_share)
        self.flow_regions = np.zeros(N_REGIONS, bool)
        self.keyframe = None
        self.coverage = math.nan
        self.last_reason = ""

    def update_keyframe(self, t, depth, depth_intrinsics, grid_intr, normal, body, region, signals):
        """Adopt the geometry of a depth keyframe.

        depth : (H, W) metres (NaN invalid) with `depth_intrinsics`; body : (H, W) bool; region : (H, W)
        int 0..5 (ignored off the body); grid_intr : intrinsics of the flow grid; normal : (3,) up vector.
        """
        reg = np.where(body, region, -1).astype(np.int32)
        d = resample(np.asarray(depth, np.float32), depth_intrinsics, grid_intr)
        r = resample(reg, depth_intrinsics, grid_intr, nearest=True)
        sens = vertical_sensitivity(d, grid_intr.fx, grid_intr.fy, grid_intr.cx, grid_intr.cy, normal)
        self.keyframe = Keyframe(float(t), sens, r, signals, lift_plan(sens, r, self.min_sensitivity))

    def invalidate(self):
        self.keyframe = None

    def sample(self, field):
        """A FrameSignals-like sample at the flow field's time, or None without usable geometry."""
        kf = self.keyframe
        if kf is None or not kf.signals.valid:
            self.last_reason = "no valid keyframe"
            return None
        if field.t - kf.t > self.max_keyframe_age_s:
            self.last_reason = "keyframe too old"
            return None
        if field.flow.shape[:2] != kf.region.shape:
            self.last_reason = "flow grid differs from keyframe grid"
            return None
        if not field.valid:
            self.last_reason = field.reason
            # A gated frame is a missing sample, never motion: NaN speeds.
            return dataclasses.replace(kf.signals, t=field.t, motion_mps=math.nan,
                                       region_vz=np.full(6, np.nan))
        plan = kf.plan if kf.plan is not None else lift_plan(kf.sensitivity, kf.region, self.min_sensitivity)
        # Flow is NaN outside the tracker's computed box (the bed region): those pixels drop out like any
        # invalid one, so only the body pixels the tracker measured contribute.
        rvz, motion, cov, self.flow_regions = fused_speeds(field.flow, plan, kf.signals.region_vz,
                                                           kf.signals.motion_mps, self.min_region_share)
        self.coverage = cov
        self.last_reason = ""
        return dataclasses.replace(kf.signals, t=field.t, motion_mps=motion, region_vz=rvz,
                                   region_flow=self.flow_regions)
