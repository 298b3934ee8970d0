"""The capture stage: frames from the source, checked, onto `frame_q` (the thread named 'capture').

It re-opens a lost camera every `[camera] reopen_interval_s`, drops garbage frames (counted) and notices a
frozen camera (the same picture, or a clock that stopped). The image leaves this stage only in `frame_q`.
"""

import dataclasses
import logging
import time

import numpy as np

from ..capture import SourceEnded, SourceInfo
from ..errors import CaptureError
from ..supervisor import RateMeter
from .messages import CapturedFrame

logger = logging.getLogger("appliance.pipeline")   # the journal names the daemon "pipeline"


def frame_signature(frame):
    """A cheap fingerprint of a frame (image or depth) to notice a camera that repeats the same picture."""
    a = frame.image if frame.image is not None else frame.depth
    if a is None:
        return None
    a = np.asarray(a)
    sub = a[:: max(1, a.shape[0] // 24), :: max(1, a.shape[1] // 32)] if a.ndim >= 2 else a
    return hash(np.ascontiguousarray(sub).tobytes())


def frame_problem(frame):
    """'' if the frame has a usable shape, else why not (garbage shapes from a broken driver)."""
    for name in ("image", "depth"):
        a = getattr(frame, name)
        if a is None:
            continue
        if not isinstance(a, np.ndarray):
            return f"{name} is a {type(a).__name__}"
        if a.ndim not in (2, 3) or a.shape[0] < 8 or a.shape[1] < 8 or (a.ndim == 3 and a.shape[2] not in (1, 3)):
            return f"{name} has shape {a.shape}"
        if name == "depth" and a.dtype.kind != "f":
            return f"depth has dtype {a.dtype}"
        if name == "image" and a.dtype != np.uint8:
            return f"image has dtype {a.dtype}"
    if frame.image is None and frame.depth is None:
        return "frame has neither image nor depth"
    if frame.depth is not None and frame.intrinsics is not None and \
            frame.depth.shape[:2] != (frame.intrinsics.height, frame.intrinsics.width):
        return f"depth shape {frame.depth.shape} does not match intrinsics {frame.intrinsics.width}x" \
               f"{frame.intrinsics.height}"
    if not np.isfinite(frame.t):
        return f"t = {frame.t}"
    return ""


class FreezeWatch:
    """Identical pictures or a clock that stopped for `after_s`: the camera is frozen."""

    def __init__(self, after_s):
        self.after_s = float(after_s)
        self.reset()

    def reset(self):
        self.frozen = False
        self._sig = self._since = self._last_t = None

    def update(self, frame, now):
        sig = frame_signature(frame)
        stale = self._last_t is not None and frame.t <= self._last_t
        self._last_t = frame.t if not stale else self._last_t
        if (sig is not None and sig == self._sig) or stale:
            if self._since is None:
                self._since = now
            self.frozen = now - self._since >= self.after_s
        else:
            self._since = None
            self.frozen = False
        self._sig = sig


class CaptureStage:
    """The source's thread: state read by the other stages and `nocturne status` (written here only).

    info : `SourceInfo` of the open source, or None. is_open, error : the source's condition.
    opened_mono, last_frame_mono : monotonic times the source opened and its last good frame arrived.
    frames_in : good frames per second. bad_frames : garbage frames dropped. finished : set when a finite
    source (a recording, a simulated night) ended.
    """

    name = "capture"

    def __init__(self, camera_settings, frame_q, finished, lossless_wait_s=0.0):
        self.reopen_s = camera_settings.reopen_interval_s
        self.frame_q = frame_q
        self.finished = finished
        self.lossless_wait_s = lossless_wait_s
        self.source = None
        self.info: SourceInfo | None = None
        self.is_open = False
        self.error = ""
        self.opened_mono: float | None = None
        self.last_frame_mono: float | None = None
        self.frames_in = RateMeter(5.0)
        self.bad_frames = 0
        self.freeze = FreezeWatch(camera_settings.frozen_after_s)
        self._outage_logged = False

    @property
    def frozen(self):
        return self.freeze.frozen

    def close(self, stage=None, gen=None):
        """The stage's teardown: release the source."""
        self.is_open = False
        try:
            self.source.close()
        except Exception:
            logger.exception("closing the frame source failed")

    def _lost(self, what, exc, wait_s, stage):
        if not self._outage_logged:
            self._outage_logged = True
            logger.error("camera%s: %s (%s every %.1f s)", what, exc,
                         "retrying" if what == "" else "re-opening", self.reopen_s)
        self.error = str(exc)
        self.is_open = False
        stage.stop_event.wait(wait_s)

    def _open(self):
        self.source.close()
        self.info = self.source.open()
        self.is_open = True
        self.opened_mono = time.monotonic()
        self.frames_in = RateMeter(5.0)
        self.error = ""
        self.freeze.reset()

    def body(self, stage, gen):
        while stage.running(gen):
            stage.beat()
            if not self.is_open:
                try:
                    self._open()
                except CaptureError as exc:
                    self._lost("", exc, self.reopen_s, stage)
                    continue
            try:
                frame = self.source.read(timeout=1.0)
            except SourceEnded as exc:
                logger.info("source ended: %s", exc)
                self.finished.set()
                self.is_open = False
                stage.stop_event.wait(0.5)
                return
            except CaptureError as exc:
                self._lost(" lost", exc, min(self.reopen_s, 0.5), stage)
                continue
            if frame is None or not stage.running(gen):
                continue
            self._deliver(frame, stage)
            del frame  # the image lives on only in frame_q, read by the keyframe stage

    def _deliver(self, frame, stage):
        captured = time.monotonic()
        why = frame_problem(frame)
        if why:
            self.bad_frames += 1
            self.error = f"garbage frame: {why}"
            if self.bad_frames in (1, 10, 100) or self.bad_frames % 1000 == 0:
                logger.error("camera delivered a garbage frame (%s); %d so far", why, self.bad_frames)
            return
        self.freeze.update(frame, captured)
        if self._outage_logged:
            self._outage_logged = False
            logger.info("camera delivering frames again")
        self.last_frame_mono = captured
        self.frames_in.add(now=captured)
        stage.done(time.monotonic() - captured)
        self.frame_q.put(CapturedFrame(frame, captured), wait_s=self.lossless_wait_s)

    def snapshot(self, now, speed):
        return {"source": {"info": dataclasses.asdict(self.info) if self.info else None, "open": self.is_open,
                           "error": self.error, "frame_rate_hz": round(self.frames_in.rate(now), 2),
                           "bad_frames": self.bad_frames, "frozen": self.frozen,
                           "finished": self.finished.is_set(), "speed": speed}}
