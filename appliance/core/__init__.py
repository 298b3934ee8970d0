"""Geometry core (pure numpy): back-projection, plane fitting, gravity alignment, bed model, height map,
per-frame signals and the camera-moved watch. See docs/ARCHITECTURE.md for the coordinate frames."""

from .bed import (
                  BedCalibration,
                  BedRect,
                  bed_rectangle,
                  calibrate,
                  choose_bed_plane,
                  footprint_coef,
                  median_depth,
                  refit_calibration,
)
from .geometry import (
                  FailedFit,
                  backproject,
                  disparity_to_depth,
                  pixel_rays,
                  scale_from_distance,
                  valid_points,
)
from .heightmap import (
                  BedGeometry,
                  bed_coordinates,
                  bed_geometry,
                  body_mask,
                  fast_median,
                  height_map,
                  mattress_check,
                  scale_correction,
                  smooth3,
                  smooth_nan,
                  spatial_residual,
                  temporal_residual,
                  update_background,
)
from .monitor import CoreMonitor, CoreParams, calibrate_frames, calibrate_recording
from .ransac import PlaneFit, extract_planes, fit_plane_ransac, lstsq_plane, required_trials
from .rotation import GRAVITY_UP, angle_between_deg, rotation_to_gravity, tilt_roll_deg
from .signals import (
                  N_REGIONS,
                  FrameSignals,
                  beside_area,
                  body_signals,
                  region_index,
                  smooth_surface_mask,
                  weighted_quantile,
)

__all__ = [
    "GRAVITY_UP", "N_REGIONS",
    "BedCalibration", "BedGeometry", "BedRect", "CoreMonitor", "CoreParams", "FailedFit", "FrameSignals",
    "PlaneFit",
    "angle_between_deg", "backproject", "bed_coordinates", "bed_geometry", "bed_rectangle", "beside_area",
    "body_mask", "body_signals", "calibrate", "calibrate_frames", "calibrate_recording", "choose_bed_plane",
    "disparity_to_depth", "extract_planes", "fast_median", "fit_plane_ransac", "footprint_coef", "height_map",
    "lstsq_plane", "mattress_check", "median_depth", "pixel_rays", "refit_calibration", "region_index",
    "required_trials", "rotation_to_gravity", "scale_correction", "scale_from_distance", "smooth3",
    "smooth_nan", "smooth_surface_mask", "spatial_residual", "temporal_residual", "tilt_roll_deg",
    "update_background", "valid_points", "weighted_quantile",
]
