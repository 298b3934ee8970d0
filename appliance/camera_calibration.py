"""Calibrate the bed from the live camera: grab frames, depth through the depth stage, fit, preview PNG.

The shell behind `nocturne calibrate --camera` and the calibration step of `nocturne setup`. Frames come
from the configured source (`appliance.capture.make_source`); depth from the `[depth]` model when one is
configured (exactly as the daemon's depth stage: a relative model is scaled with the technician's distance
first), else from a depth source (simulator, recording). The camera image is dropped right after depth is
made from it; only depth reaches the calibration and the preview.

The calibration itself is `appliance.core.calibrate_recording` over the grabbed frames, so the JSON is the
same as `nocturne calibrate REC` gives for a recording of those frames.
"""

import time

import numpy as np

from .errors import CaptureError, ModelError

DEFAULT_FRAMES = 30
DEFAULT_CONFIG = "/etc/nocturne/nocturne.toml"
PROBE_S = 1.0  # how long the camera's real frame rate is timed before depth frames are grabbed


class GrabbedFrames:
    """Depth frames grabbed from a camera, shaped like a recording for `calibrate_recording`.

    t : ndarray (T,) float64, s (source clock, rebased to 0); depth : list of (H, W) float32 m.
    """

    def __init__(self, t, depth, intrinsics):
        self.t = np.asarray(t, np.float64) - float(t[0])
        self.depth = depth
        self.intrinsics = intrinsics

    def __len__(self):
        return len(self.depth)

    def iter_frames(self, start=0, stop=None):
        stop = len(self) if stop is None else min(stop, len(self))
        for i in range(start, stop):
            yield i, float(self.t[i]), self.depth[i]


def _depth_of(frame, estimator, distance_m):
    """(depth float32 m, intrinsics) of one frame; the frame's image is not kept anywhere."""
    if estimator is not None and frame.image is not None:
        if not estimator.ready:
            if not distance_m > 0:
                raise ModelError("[depth] model is a relative (disparity) model: set [calibration] "
                                 "camera_to_mattress_m (the measured camera-to-mattress distance, m) or use a "
                                 "metric model")
            fit, _ = estimator.calibrate(frame.image, frame.intrinsics, distance_m)
            if not fit:
                raise ModelError(f"depth model scale from the {distance_m:g} m distance failed: "
                                 f"{getattr(fit, 'reason', fit)}")
        out = estimator.process(frame.image, frame.intrinsics)
        return np.asarray(out.depth, np.float32), out.intrinsics
    if frame.depth is not None:
        return np.asarray(frame.depth, np.float32), frame.intrinsics
    raise ModelError("the camera delivers images but [depth] model is empty: a camera needs a depth model "
                     "(`nocturne model export ...`, then set [depth] model)")


def _probe_rate(source, timeout_s, probe_s=PROBE_S):
    """Frames per second the source delivers, timed over `probe_s` of reads with nothing else done (a slow
    depth model in the loop would otherwise be measured instead of the camera); None if < 2 frames came."""
    first = last = None
    n = 0
    end = time.monotonic() + probe_s
    hard = end + timeout_s
    while time.monotonic() < (end if n >= 2 else hard):
        frame = source.read(timeout=0.5)
        if frame is None:
            continue
        frame = None  # privacy: the probe only counts frames
        last = time.monotonic()
        first = first or last
        n += 1
    return round((n - 1) / (last - first), 2) if n >= 2 and last > first else None


def grab_depth(settings, n_frames=DEFAULT_FRAMES, timeout_s=10.0, source=None, estimator=None):
    """Open the camera, grab `n_frames` frames and turn them into depth.

    Parameters
    ----------
    settings : Settings. n_frames : int >= 1. timeout_s : s, the longest wait for any one frame.
    source : a FrameSource (default `make_source(settings)`); estimator : a DepthStage (default: from
        `[depth] model` when set).

    Returns
    -------
    (GrabbedFrames, camera dict) : the depth frames and what the camera really delivered
    {kind, name, width, height, fps (what the source reports), measured_fps (timed over `PROBE_S` of plain
    reads), fourcc, detail, depth_from, depth_width, depth_height}.
    """
    from .capture import make_source

    if n_frames < 1:
        raise ValueError(f"`n_frames` must be >= 1, got {n_frames}")
    if estimator is None and settings.depth.model:
        from .depth.session import DepthStage
        estimator = DepthStage.from_settings(settings.depth)
    source = source or make_source(settings)
    info = source.open()
    ts, depths, intr = [], [], None
    try:
        measured = _probe_rate(source, timeout_s)
        while len(depths) < n_frames:
            deadline = time.monotonic() + timeout_s
            frame = None
            while frame is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CaptureError(f"camera {info.kind} {info.name}: no frame within {timeout_s:g} s "
                                       f"({len(depths)} of {n_frames} grabbed)")
                frame = source.read(timeout=min(1.0, left))
            depth, intr = _depth_of(frame, estimator, settings.calibration.camera_to_mattress_m)
            ts.append(float(frame.t))
            frame = None  # privacy: the camera image goes no further
            depths.append(depth)
    finally:
        source.close()
    camera = {"kind": info.kind, "name": info.name, "width": info.width, "height": info.height,
              "fps": round(float(info.fps), 3),
              "measured_fps": measured,
              "fourcc": info.fourcc, "detail": info.detail,
              "depth_from": f"model {settings.depth.model}" if estimator is not None else f"{info.kind} source",
              "depth_width": intr.width, "depth_height": intr.height}
    return GrabbedFrames(ts, depths, intr), camera


def calibrate_camera(settings, n_frames=DEFAULT_FRAMES, preview=None, timeout_s=10.0, source=None,
                     estimator=None):
    """Grab, calibrate, write the preview; returns (result dict as printed, BedCalibration or FailedFit).

    The result holds `ok`, `camera`, the `BedCalibration.to_dict()` keys (as `nocturne calibrate REC`),
    `frames_used` and `preview` (path or None); on failure `ok` False and `reason`.
    """
    from .analysis import core_params
    from .core import calibrate_recording, median_depth
    from .preview import write_preview

    grabbed, camera = grab_depth(settings, n_frames, timeout_s, source=source, estimator=estimator)
    cal, info = calibrate_recording(grabbed, core_params(settings))
    if not cal:
        return {"ok": False, "camera": camera, "reason": cal.reason, "frames_used": len(grabbed),
                "preview": None}, cal
    out = {"ok": True, "camera": camera, **cal.to_dict(), "frames_used": info.get("frames_used"),
           "preview": None}
    if preview:
        fps = f"{camera['measured_fps']:g}" if camera["measured_fps"] else "?"
        lines = [f"camera {camera['kind']} {camera['name']}"[:90],
                 f"delivers {camera['width']}x{camera['height']} @ {fps} frames/s (reports {camera['fps']:g}); "
                 f"depth {camera['depth_width']}x{camera['depth_height']} from {camera['depth_from']}"[:100],
                 f"median of {len(grabbed)} frames, {time.strftime('%Y-%m-%d %H:%M:%S')}"]
        depth = median_depth(np.stack(grabbed.depth))
        out["preview"] = str(write_preview(preview, depth, grabbed.intrinsics, cal, lines))
    return out, cal


def run(args):
    """`nocturne calibrate --camera [--config FILE] [--preview PNG] [--frames N]`."""
    import json

    from .config import load_or_default
    from .core import CoreParams
    from .errors import UsageError
    from .replay import _jsonable

    least = CoreParams().calib_frames  # the calibration is on a per-pixel median of this many frames
    if args.frames < least:
        raise UsageError(f"--frames must be >= {least} (the bed is fitted on the median of {least} frames), "
                         f"got {args.frames}")
    if args.preview and not str(args.preview).lower().endswith(".png"):
        raise UsageError(f"--preview {args.preview}: the preview is a PNG file (name it *.png)")
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    import os

    # On site the camera is the one in the installed configuration (as `nocturne doctor` reads it).
    config = args.config or (DEFAULT_CONFIG if os.path.isfile(DEFAULT_CONFIG) else None)
    settings = load_or_default(config)
    out, _ = calibrate_camera(settings, args.frames, preview=args.preview, timeout_s=args.timeout)
    print(json.dumps(_jsonable(out), indent=1))
    return 0 if out["ok"] else 1
