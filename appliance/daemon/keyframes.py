"""The keyframe stage: every camera frame's motion field, keyframe scheduling, items in time order (thread 'depth').

Every camera frame gets its flow field (`appliance.motion.FlowTracker`); at most `[depth] keyframe_fps` frames
are keyframes, handed to a free model worker (or, from a depth source, taken as they come). While a keyframe
is with the model, the motion items behind it wait here (at most 64), so analysis sees (t, depth, motion) in
the order `nocturne replay` gives it; motion never waits for more than one model call. Here the camera image
ends: what goes on (`DepthItem`) is depth-derived only.
"""

import collections
import dataclasses
import logging
import queue
import time

import numpy as np

from ..core.bedcrop import outline_mask
from .messages import BedCropBoard, CapturedFrame, DepthItem, DropQueue, ModelJob, Waiting
from .models import ModelWorkers

logger = logging.getLogger("appliance.pipeline")   # the journal names the daemon "pipeline"

MAX_WAITING = 64   # items held back behind a keyframe before it is given up


class KeyframeStage:
    """State of the depth thread (written here only): keyframe counts, the flow tracker, the waiting line.

    skipped : keyframes due while every model worker was busy. abandoned : keyframes given up after the
    model's stall timeout (or a line of `MAX_WAITING`). flow : the `FlowTracker` (it keeps the previous small
    image), None until the first camera image.
    """

    name = "depth"

    def __init__(self, settings, frame_q: DropQueue, core_q: DropQueue, models: ModelWorkers,
                 board: BedCropBoard, capture, model_timeout_s, lossless_wait_s=0.0):
        self.key_dt = 1.0 / settings.depth.keyframe_fps
        self.camera_fps = settings.camera.fps
        self.frame_q, self.core_q = frame_q, core_q
        self.models, self.board, self.capture = models, board, capture
        self.model_timeout_s = model_timeout_s
        self.lossless_wait_s = lossless_wait_s
        self.flow = None
        self.flow_error = ""
        self.skipped = 0
        self.abandoned = 0
        self.last_key_t = None
        self._key_id = 0
        self._inflight = {}        # key id -> monotonic time it went to a worker
        self._flow_gen = 0         # the bed-crop generation the flow tracker has

    @property
    def in_flight(self):
        return len(self._inflight)

    def body(self, stage, gen):
        line = collections.deque()   # Waiting items in time order (this thread's own: a restart starts anew)
        self._inflight = {}
        while stage.running(gen):
            stage.beat()
            self._collect(line)
            if not self._flush(line, stage, gen):
                return
            try:
                # A worker's `wake` ends the wait as soon as a keyframe's depth is in: the keyframe and the
                # motion items behind it go on then, not when the next camera frame comes (up to 1 / fps later).
                got: CapturedFrame = self.frame_q.get(timeout=0.5)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            item = self._take(got.frame, got.captured)
            got = None  # privacy: the camera image ends here (or in a model worker); nothing below sees it
            if item is None:
                continue
            line.append(item)
            if len(line) > MAX_WAITING:   # the model hangs: give up on the keyframe that holds motion back
                self._give_up(line, line[0].awaiting)
            if not self._flush(line, stage, gen):
                return
            stage.done(time.monotonic() - t0)

    def _take(self, frame, captured):
        """The frame's motion field and keyframe decision as a `Waiting` item (None: nothing to pass on)."""
        t = float(frame.t)
        depth, awaiting, camera = None, None, None
        motion = None if frame.motion is None else np.asarray(frame.motion, dtype=np.float32)
        if frame.image is not None:
            motion = self._flow_field(frame.image, t)
            self._apply_flow_crop(motion)
        info = self.capture.info
        src_fps = info.fps if info else self.camera_fps
        # Depth at <= keyframe_fps whenever a camera image drives the camera-rate motion channel (what a
        # small CPU's model delivers); the test is on the source clock, so an accelerated replay sees the
        # same keyframes, with half a frame of tolerance for timestamp jitter. A depth-only source (a
        # recording, the simulator without grey frames) gives every depth frame, as `nocturne replay` does.
        keyed = frame.image is not None
        due = not keyed or self.last_key_t is None or t < self.last_key_t or \
            t - self.last_key_t >= self.key_dt - 0.5 / max(src_fps, 1e-3)
        if due and self.models.enabled and keyed:
            if len(self._inflight) < self.models.threads:   # a worker is free: the next keyframe
                self._key_id += 1
                self._inflight[self._key_id] = time.monotonic()
                self.models.jobs.put(ModelJob(self._key_id, frame.image, frame.intrinsics))
                awaiting, camera = self._key_id, frame.intrinsics
                self.last_key_t = t
            else:
                self.skipped += 1   # the model is slower than keyframe_fps: it sets the pace
        elif due and frame.depth is not None:
            depth = np.asarray(frame.depth, dtype=np.float32)
            if keyed:
                self.last_key_t = t
        if depth is None and motion is None and awaiting is None:
            return None
        return Waiting(t, depth, frame.intrinsics, motion, captured, awaiting, camera)

    def _collect(self, line):
        """Fill the waiting keyframes with the model's results; give up on one after the model's stall timeout."""
        while True:
            try:
                res = self.models.results.get_nowait()
            except queue.Empty:
                break
            for k, it in enumerate(line):
                if it.awaiting == res.key_id:
                    line[k] = dataclasses.replace(
                        it, depth=res.depth, awaiting=None,
                        intrinsics=res.intrinsics if res.intrinsics is not None else it.intrinsics)
            self._inflight.pop(res.key_id, None)
        if self._inflight and self.model_timeout_s is not None:
            now = time.monotonic()
            for key_id in [k for k, t0 in self._inflight.items() if now - t0 > self.model_timeout_s]:
                self._give_up(line, key_id)

    def _give_up(self, line, key_id):
        """Send the items waiting for keyframe `key_id` on without its depth (None: no keyframe waits)."""
        if key_id is None:
            return
        for k, it in enumerate(line):
            if it.awaiting == key_id:
                line[k] = dataclasses.replace(it, awaiting=None)
        self._inflight.pop(key_id, None)
        self.abandoned += 1

    def _flush(self, line, stage, gen):
        """Hand the items that no longer wait for the model to analysis; False if this thread was abandoned."""
        while line and line[0].awaiting is None:
            if not stage.running(gen):
                return False
            it = line.popleft()
            if it.depth is not None or it.motion is not None:
                # After a model call the motion items that waited for it leave in a burst: give analysis
                # (milliseconds per item) a moment to take them rather than drop them from a 2-slot queue.
                self.core_q.put(DepthItem(it.t, it.depth, it.intrinsics, it.motion, it.captured,
                                          it.camera if it.depth is not None else None),
                                wait_s=max(self.lossless_wait_s, 0.25))
        return True

    def _flow_field(self, image, t):
        """Camera-rate motion field from the grey image, or None when the motion channel fails."""
        try:
            if self.flow is None:
                from ..motion import FlowTracker
                self.flow = FlowTracker()
            return self.flow.update(image, t)
        except Exception as exc:  # noqa: BLE001 - the motion channel failing must not stop depth
            if not self.flow_error:
                logger.error("motion channel failed: %s", exc)
            self.flow_error = str(exc)
            return None

    def _apply_flow_crop(self, field):
        """Give the flow tracker the bed outline on its grid (its light gating looks there)."""
        if field is None or self.flow is None:
            return
        crop = self.board.current()
        shape = field.flow.shape[:2]
        mask = self.flow.roi
        if crop.generation == self._flow_gen and (crop.outline is None or
                                                  (mask is not None and mask.shape == shape)):
            return
        self._flow_gen = crop.generation
        self.flow.set_roi(None if crop.outline is None else outline_mask(crop.outline, field.scale, shape))
