"""Camera-rate motion: optical flow on the grey/IR image, lifted to vertical speed with depth keyframes."""

from .channel import MotionChannel, grid_intrinsics, resample
from .flow import FlowField, FlowTracker
from .lift import lift_flow, region_speeds, vertical_sensitivity

__all__ = ["FlowField", "FlowTracker", "MotionChannel", "grid_intrinsics", "lift_flow", "region_speeds",
           "resample", "vertical_sensitivity"]
