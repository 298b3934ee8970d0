"""The model workers: the depth model on keyframe images (threads 'model', 'model2', ...).

`[depth] frames_in_flight` threads share one session; the keyframe stage hands out no more jobs than there
are workers free, so `model_q` holds at most one per worker. Before each inference a worker applies a newly
published bed crop to the estimator. The keyframe image ends here (privacy zone).
"""

import logging
import queue
import threading
import time

import numpy as np

from ..depth.session import frames_at_once
from ..errors import NocturneError
from .interfaces import Estimator
from .messages import BedCropBoard, DropQueue, ModelResult

logger = logging.getLogger("appliance.pipeline")   # the journal names the daemon "pipeline"


class ModelWorkers:
    """The estimator, its job queue and its results; state for `nocturne status` (the `model` table).

    errors, error : inference failures so far and the last one ('' once a call succeeds again).
    """

    def __init__(self, depth_settings, calibration_m, board: BedCropBoard, estimator: Estimator | None = None):
        self.settings = depth_settings
        self.calibration_m = calibration_m
        self.board = board
        self.estimator = estimator
        self.threads = frames_at_once(depth_settings.frames_in_flight, depth_settings.threads)
        self.jobs = DropQueue(self.threads)     # keyframe images: keyframes -> workers (privacy zone)
        self.results = queue.Queue()           # ModelResult: worker -> keyframe stage
        self.wake_keyframes = lambda: None     # set by the pipeline: a result is in
        self._lock = threading.Lock()          # a bed-crop switch or the calibration, one worker at a time
        self._crop_gen = 0                     # the crop generation applied to the estimator
        self.errors = 0
        self.error = ""

    @property
    def enabled(self):
        return self.estimator is not None

    def load(self):
        """Build the estimator from `[depth] model` when none was given (ModelError: refuse to start)."""
        if self.estimator is None and self.settings.model:
            from ..depth.session import DepthStage
            self.estimator = DepthStage.from_settings(self.settings)

    def body(self, stage, gen):
        """One worker: take a keyframe job, infer, hand the depth back (inside the privacy zone)."""
        while stage.running(gen):
            stage.beat()
            try:
                job = self.jobs.get(timeout=0.5)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            with self._lock:
                self._apply_crop()
            key_id = job.key_id
            depth, dintr = self._infer(job)
            job = None  # privacy: the keyframe image ends here
            if not stage.running(gen):
                return  # abandoned while the model hung: its result is no longer awaited
            self.results.put(ModelResult(key_id, depth, dintr))
            self.wake_keyframes()
            stage.done(time.monotonic() - t0)

    def _apply_crop(self):
        """Hand a newly published bed crop (or the whole frame) to the estimator."""
        crop = self.board.current()
        if crop.generation == self._crop_gen:
            return
        self._crop_gen = crop.generation
        rect = crop.rect
        if crop.plane is not None and self.estimator.bed_plane is not None:
            # A relative model re-fits its per-frame scale inside the crop against its bed plane; the core's
            # calibrated plane (a RANSAC fit of the mattress itself, refined over time) is a better one
            # than the stage's start-up fit over the whole frame, where the floor may outweigh the bed.
            from ..depth.metric import InversePlane
            self.estimator.bed_plane = InversePlane(*crop.plane)
        # The mattress mask: a relative model re-fits its per-frame scale there only (not on the blanket, the
        # sleeper, the floor).
        try:
            self.estimator.set_roi(rect, bed_mask=crop.mattress if rect is not None else None,
                                   input_hw=crop.input_hw)
        except Exception as exc:  # noqa: BLE001 - a re-open failed (file replaced, onnxruntime): a model error
            # The file is checked before the old session goes: a replaced file keeps the verified model running
            # at its old size; a failed load leaves no session, and every keyframe then fails as a
            # 'model-error' (FAULT). Either way the worker lives on: a crash would only restart it into
            # the same failure.
            self.errors += 1
            self.error = f"{type(exc).__name__}: {exc}"
            logger.error("depth model could not switch to the %s: %s",
                         "whole frame" if rect is None else "bed crop", exc)
            return
        logger.info("depth model now runs on %s", "the whole frame" if rect is None else
                    f"the bed crop x {rect.x0}..{rect.x1}, y {rect.y0}..{rect.y1}"
                    + (f" at {crop.input_hw[1]}x{crop.input_hw[0]}" if crop.input_hw else ""))

    def _infer(self, job):
        """Run the model on a job's image; (depth float32 m, intrinsics) or (None, None) on failure."""
        est = self.estimator
        try:
            if not est.ready and self.calibration_m > 0:
                with self._lock:   # one worker calibrates; the others then find it ready
                    if not est.ready:
                        est.calibrate(job.image, job.intrinsics, self.calibration_m)
            out = est.process(job.image, job.intrinsics)
            depth = np.asarray(out.depth, dtype=np.float32)
            if depth.ndim != 2 or not (np.isfinite(depth) & (depth > 0)).any():
                raise NocturneError(f"depth model output of shape {depth.shape} has no valid pixel")
            self.error = ""
            return depth, out.intrinsics
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types: every failure is a 'model-error'
            self.errors += 1
            if not self.error:
                logger.error("depth model failed: %s", exc)
            self.error = f"{type(exc).__name__}: {exc}"
            return None, None

    def crop_input_size(self, rect, camera, points):
        """Model input (H, W) for a bed crop of a dynamic-size model ([depth] crop_pixel_m), else None."""
        est = self.estimator
        if est is None or not est.dynamic:
            return None
        from ..depth.preprocess import crop_input_size

        # points: the mattress corners and the same corners raised; the farthest mattress corner sets the need.
        far_z = float(np.max(np.asarray(points)[:, 2]))
        hw, pixel_m = crop_input_size(rect, camera, far_z, self.settings.crop_pixel_m,
                                      est.default_hw[0] * est.default_hw[1])
        logger.info("bed crop %dx%d camera px -> model input %dx%d (%.1f mm per pixel at the far end, %.2f m)",
                    rect.width, rect.height, hw[1], hw[0], 1e3 * pixel_m, far_z)
        return hw

    def input_size(self):
        """[width, height] the model runs at now (the bed crop's size for a dynamic-size model), or None."""
        hw = None if self.estimator is None else self.estimator.input_hw
        return None if hw is None else [int(hw[1]), int(hw[0])]
