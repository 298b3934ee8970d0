"""The daemon's threads: capture -> depth -> analysis -> alarm bus, bounded queues, supervision, watchdog.

Threads (each loop watches its own stop event; every blocking call has a timeout):

============  =====================================  ==========================  =========================
thread        input (queue)                          heartbeat / stall timeout   blocking calls (timeout)
============  =====================================  ==========================  =========================
capture       frame source                           every read / 5 s            source.read (1 s; V4L2
                                                                                 select 2 s)
depth         frame_q: 2 frames, drop oldest         every get / 5 s             frame_q.get (0.5 s; a model
                                                                                 result wakes it)
              (motion field on every frame; depth
              from the source, or keyframes handed
              to the model thread; keeps items in
              time order, at most 64 waiting)
model         model_q: 1 keyframe image per model    every get / 15 s            model_q.get (0.5 s),
              thread, drop oldest (only with [depth]                             one inference
              model; model2.. with frames_in_flight)
analysis      core_q: 2 depth items, drop oldest;    every get / 5 s             core_q.get (0.2 s)
              ctl_q: commands + faults (unbounded)
bus           bus_q: events (unbounded: never drops) every get / 5 s             bus_q.get (0.5 s)
supervisor    (stage heartbeats, counters)           pings systemd WATCHDOG=1    sleep (0.25 s)
clips         clip jobs (4096, drop + count)         (not a stage: never blocks  get (0.5 s)
                                                     anything upstream)
eventlog      its own unbounded queue                (an output)                 get (0.5 s)
log writer    logging QueueHandler queue             (logsetup)                  -
============  =====================================  ==========================  =========================

Privacy: the camera image (`Frame.image`) exists only in the capture, depth and model threads (and in
`frame_q` / `model_q` between them). The depth thread
builds a `DepthItem` (depth float32 metres, intrinsics, motion field) whose constructor refuses anything that
is not floating point, and drops the frame. `core_q`, the analyzer, event clips and every output see
depth-derived data only.

Bed crop (`[depth] crop_to_bed`): once the core has calibrated, the analysis thread projects the bed box (the
mattress corners and points `crop_above_bed_m` above them) into the camera image and publishes the rectangle,
the bed as an inverse-depth plane, the mattress pixels (camera image), the box outline and, for a dynamic-size
model, the crop's model input size (`[depth] crop_pixel_m`) in one lock-guarded slot (`_roi_slot`, with a
generation number). Before each inference the model thread applies a new generation
to the depth stage (`set_roi`, the plane a relative model tracks its scale against, and, when the stage takes
it, the mattress mask to fit on); the depth thread gives the outline to the flow tracker as its bed mask.
No calibration (none yet, camera moved): the slot holds the whole frame. The analyzer is never shared: only
these plain values cross, and each depth item carries its own intrinsics, so the analyzer follows the change
(`Analyzer.set_intrinsics`) from the first cropped frame on.

Ownership: the analysis thread is the one owner of the analyzer (core + detector + alarm state machine).
Commands from outputs and faults from the supervisor reach it through `ctl_q`; it stamps each event with a
sequence number (persisted in `state_dir/seq.json`, so it is monotonic across restarts) and wall time, then
puts it on `bus_q`, from which the bus thread hands it to every output. Alarms are never dropped: `bus_q` is
unbounded and `Output.publish` must queue rather than drop.

Start-up is `Pipeline.start()`, a flat list of steps in dependency order; `stop()` runs their undo in
reverse (SIGTERM: capture stops, depth and analysis finish the item in hand, the open clip is closed, the
bus flushes to every output, outputs stop) within `stop_timeout_s` (5 s) in total.

Clock: every event time is on the *source* clock (frame `t`); between frames it advances with the monotonic
clock times `speed`, so mute expiry and auto-clear work while the camera is gone and when replaying fast.
"""

import collections
import dataclasses
import json
import logging
import math
import os
import queue
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from . import __version__
from .capture import SourceEnded, make_source
from .clips import ClipRecorder, ClipWriter
from .config import resolve_path
from .control import CommandGate, CommandRefused
from .errors import CaptureError, ConfigError, NocturneError
from .motion import FlowField
from .outputs.base import wall_clock_iso
from .outputs.eventlog import EventLogOutput
from .outputs.isolated import isolate, journal_first
from .sdnotify import Notifier
from .state import LATCH_FILE, SEQ_FILE, Sequencer, open_state  # noqa: F401 (Sequencer: re-exported)
from .supervisor import FaultSet, LatencyWindow, RateMeter, RestartPolicy, Stage, check_stage

logger = logging.getLogger(__name__)

STATUS_FILE = "status.json"
EVENTLOG_FILE = "events.jsonl"
CLIP_ROOM_BYTES = 1_000_000   # space regained after a clip's ENOSPC that clears 'disk-full'
OUTPUT_FAULT_KIND = {"mqtt": "broker-unreachable", "bedside": "bedside-lost"}


@dataclasses.dataclass(frozen=True)
class DepthItem:
    """What crosses from the depth stage to analysis: depth-derived data only (checked on construction).

    t : source time, s. depth : (H, W) float32 metres (NaN invalid) or None (motion-only item).
    intrinsics : `Intrinsics` of depth. motion : optional floating-point motion field. captured : monotonic
    time the frame left the source (for frame-to-decision latency). camera : `Intrinsics` of the camera image
    the depth model saw (its whole frame; the depth may cover a crop of it), None for depth sources.
    """

    t: float
    depth: object
    intrinsics: object
    motion: object = None
    captured: float = 0.0
    camera: object = None

    def __post_init__(self):
        d = self.depth
        if d is not None and not (isinstance(d, np.ndarray) and d.dtype.kind == "f"):
            raise TypeError(f"DepthItem.depth must be a floating-point ndarray (depth-derived data only), "
                            f"got {type(d).__name__} {getattr(d, 'dtype', '')}")
        m = self.motion
        if m is None:
            return
        if isinstance(m, np.ndarray):
            parts = [m]
        elif dataclasses.is_dataclass(m):  # a FlowField: check every array it carries
            parts = [v for v in (getattr(m, f.name) for f in dataclasses.fields(m)) if isinstance(v, np.ndarray)]
        else:
            parts = [None]
        for v in parts:
            if not (isinstance(v, np.ndarray) and v.dtype.kind == "f"):
                raise TypeError(f"DepthItem.motion must be a floating-point field (depth-derived data only), "
                                f"got {type(m).__name__} {getattr(v, 'dtype', '')}")


class DropQueue:
    """A bounded queue whose `put` never blocks: when full, an old item is dropped and counted.

    `expendable(item)` (optional) marks items to drop first: on `core_q` the motion-only items go before a
    depth keyframe, since one keyframe costs a whole model call and carries the geometry.
    """

    def __init__(self, maxsize, expendable=None):
        self.maxsize = int(maxsize)
        self.expendable = expendable
        self._items = collections.deque()
        self._cond = threading.Condition()
        self._woken = False
        self.drops = RateMeter(10.0)
        self.puts = RateMeter(10.0)

    def put(self, item, wait_s=0.0):
        """Add `item`; if full, wait up to `wait_s` s for room (lossless runs), then drop an old item."""
        with self._cond:
            self.puts.add()
            if wait_s > 0 and len(self._items) >= self.maxsize:
                self._cond.wait_for(lambda: len(self._items) < self.maxsize, wait_s)
            if len(self._items) >= self.maxsize:
                victim = 0
                if self.expendable is not None:
                    victim = next((k for k, it in enumerate(self._items) if self.expendable(it)), 0)
                del self._items[victim]
                self.drops.add()
            self._items.append(item)
            self._cond.notify_all()

    def get(self, timeout):
        """The oldest item; `queue.Empty` after `timeout` s without one, or at once after a `wake`."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._woken, timeout)
            self._woken = False
            if not self._items:
                raise queue.Empty
            item = self._items.popleft()
            self._cond.notify_all()   # a lossless producer may be waiting for room
            return item

    def wake(self):
        """End the consumer's wait in `get` now (it gets an item, or `queue.Empty`): news from elsewhere."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    def qsize(self):
        return len(self._items)

    def clear(self):
        with self._cond:
            self._items.clear()

    def snapshot(self):
        return {"size": self.qsize(), "maxsize": self.maxsize, "drops": self.drops.total,
                "puts": self.puts.total, "drops_10s": self.drops.count()}


def build_outputs(settings, on_command, status_provider=None, console=None):
    """The alarm outputs the configuration asks for: event log always, console if given, MQTT/bedside/HTTP.

    An output that is enabled but cannot be built is a start-up error (a monitor must refuse to start and
    say why rather than run without the alarm path the family relies on).
    """
    state_dir = Path(settings.general.state_dir)
    outs = [EventLogOutput(state_dir / EVENTLOG_FILE, on_command=on_command)]
    if console is not None:
        outs.append(console)
    if settings.mqtt.enabled:
        from .outputs.mqtt import MqttOutput
        outs.append(MqttOutput(settings.mqtt, on_command=on_command, state_dir=state_dir,
                               room=settings.general.room))
    if settings.bedside.enabled:
        from .outputs.bedside import BedsideOutput
        outs.append(BedsideOutput(settings.bedside, on_command=on_command))
    if settings.http.enabled:
        from .outputs.http_status import HttpStatusOutput
        outs.append(HttpStatusOutput(settings.http, on_command=on_command, status_provider=status_provider))
    return outs


def _default_analyzer_factory(settings, intrinsics):
    from .analysis import Analyzer
    return Analyzer(settings, intrinsics)


def _frame_signature(frame):
    """A cheap fingerprint of a frame (image or depth) to notice a camera that repeats the same picture."""
    a = frame.image if frame.image is not None else frame.depth
    if a is None:
        return None
    a = np.asarray(a)
    sub = a[:: max(1, a.shape[0] // 24), :: max(1, a.shape[1] // 32)] if a.ndim >= 2 else a
    return hash(np.ascontiguousarray(sub).tobytes())


def _valid_frame(frame):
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


class Pipeline:
    """The running monitor. Build, `start()`, later `stop()`; everything else is for status and tests.

    Parameters
    ----------
    settings : `Settings`.
    source : a `FrameSource` (default: `make_source(settings, speed)`).
    estimator : an object with `process(image, intrinsics) -> obj with .depth, .intrinsics` (the depth stage's
        `DepthStage`); default: built from `[depth] model` when set, else None (depth sources only).
    analyzer_factory : callable(settings, intrinsics) -> analyzer (default `appliance.analysis.Analyzer`);
        called in the analysis thread when the first depth frame arrives.
    outputs : list of `Output` (default: `build_outputs(settings, ...)`).
    console : an extra `Output` (the demo's console) added to the default outputs.
    speed : source playback speed (recordings and the simulator); 1 for a camera.
    notifier : `Notifier` (sd_notify); default from the environment.
    restart_policy : keywords of `RestartPolicy` for every stage (default 5 restarts per 60 s).
    heartbeat_timeouts : {stage name: seconds} overriding the stall timeouts in the table above.
    lossless : for recorded/simulated sources run as fast as the CPU allows: queues make the source wait
        (up to 1 s per frame, then drop and count) instead of dropping; the frame-rate check is off.
    """

    def __init__(self, settings, source=None, estimator=None, analyzer_factory=None, outputs=None, console=None,
                 speed=1.0, notifier=None, stop_timeout_s=5.0, restart_policy=None,
                 heartbeat_timeouts=None, lossless=False):
        self.settings = settings
        self.speed = float(speed)
        self.state_dir = Path(settings.general.state_dir)
        self.source = source
        self.estimator = estimator
        self.analyzer_factory = analyzer_factory or _default_analyzer_factory
        self._outputs_arg, self._console = outputs, console
        self.outputs = []
        self.notifier = notifier or Notifier()
        self.stop_timeout_s = float(stop_timeout_s)
        self.restart_policy = dict(restart_policy or {})   # RestartPolicy keywords (tests shorten it)
        self.heartbeat_timeouts = dict(heartbeat_timeouts or {})
        # lossless: a recorded or simulated source waits for the stages instead of losing frames (the demo,
        # accelerated runs); never for a live camera, whose frames cannot wait.
        self.lossless = bool(lossless)
        self.lossless_wait_s = 1.0 if lossless else 0.0

        self.frame_q = DropQueue(2)
        self.core_q = DropQueue(2, expendable=lambda item: item.depth is None)
        self.ctl_q = queue.Queue()
        self.commands = CommandGate()         # rate limit, repeats, bound on ctl_q's commands (appliance/control.py)
        self.bus_q = queue.Queue()
        self.finished = threading.Event()     # the source ended (a recording or a simulated night)
        self.stopped = threading.Event()
        self._sup_stop = threading.Event()
        self._undo = []
        self.started_mono = None

        self.analyzer = None
        self._latch = None                    # the standing alarm as last persisted (LATCH_FILE)
        self.sequencer = None
        self.clip_writer = None
        self.clips = None
        self.history = collections.deque(maxlen=2000)
        self.state = "OK"
        self.last_alarm = None
        self.active_faults = {}               # kind -> event, as published
        self._faults_view = ()                # sorted kinds of active_faults, republished by _emit
        self.durable = None                   # DurableState (appliance/state.py), from _start_state_dir
        self.shell_faults = FaultSet()        # causes the supervisor sees
        self._announced = set()               # fault kinds published before the analyzer existed
        self._media = None                    # (source t, monotonic) of the newest analysed frame
        self._media_last = 0.0
        self._motion_ok = None

        c = settings.camera
        self.capture_info = None
        self.capture_open = False
        self.capture_error = ""
        self.last_frame_mono = None
        self.capture_opened_mono = None
        self.frames_in = RateMeter(5.0)
        self.bad_frames = 0
        self._outage_logged = False
        self._flow = None          # FlowTracker: lives in the depth thread (it keeps the previous small image)
        self._flow_error = ""
        self._analyzer_ready = None
        self.overload_warmup_s = 10.0
        # [depth] frames_in_flight model threads share one session; the depth thread hands out no more
        # keyframes than there are threads free, so the queue holds at most one per thread.
        from .depth.session import frames_at_once  # (no more than [depth] threads, as the estimator's)

        self.model_threads = frames_at_once(getattr(settings.depth, "frames_in_flight", 1),
                                            getattr(settings.depth, "threads", 1))
        self.model_q = DropQueue(self.model_threads)   # keyframe images: depth -> model threads (privacy zone)
        self._model_lock = threading.Lock()  # model threads: a bed-crop switch or the calibration, one at a time
        self.model_results = queue.Queue()   # (key id, depth, intrinsics): model thread -> depth thread
        self._key_id = 0
        self._inflight = {}          # key id -> monotonic time it went to the model (depth thread only)
        self.keyframes_skipped = 0
        self.keyframes_abandoned = 0
        self.key_latency = LatencyWindow()   # capture -> decision for frames that carried depth
        self.latency_log = None
        # The bed crop handoff (module docstring): (generation, Rect | None, (a, b, c) | None, outline | None,
        # mattress mask | None), written by the analysis thread, read by the model and depth threads.
        self._roi_lock = threading.Lock()
        self._roi_slot = (0, None, None, None, None, None)
        self._roi_model_gen = 0      # the generation the model thread applied (model thread only)
        self._roi_flow_gen = 0       # the generation the flow tracker has (depth thread only)
        self.roi_changes = 0
        self.frozen = False
        self._sig = None
        self._sig_since = None
        self._last_src_t = None
        self.model_error = ""
        self.model_errors = 0
        self.last_key_t = None
        self.decision_latency = None
        self.stages = {}
        self.frozen_after_s = c.frozen_after_s
        self.watchdog_pings = 0
        self.progress_ok = False

    # ------------------------------------------------------------------------------------ start / stop

    def start(self):
        """Start-up: a flat list of steps in dependency order (each registers its undo for `stop`)."""
        for step in (self._start_state_dir, self._start_outputs, self._start_bus, self._start_clips,
                     self._start_analysis, self._start_depth, self._start_capture, self._start_supervisor):
            step()
        logger.info("pipeline started: source %s, speed %g, state_dir %s", type(self.source).__name__,
                    self.speed, self.state_dir)
        return self

    def stop(self):
        """Shutdown: the start-up steps' undo in reverse order, within `stop_timeout_s` in total."""
        if self.stopped.is_set():
            return
        deadline = time.monotonic() + self.stop_timeout_s
        self.notifier.stopping("stopping")
        while self._undo:
            name, undo = self._undo.pop()
            try:
                undo(max(0.05, deadline - time.monotonic()))
            except Exception:
                logger.exception("shutdown step %s failed", name)
        self.stopped.set()
        logger.info("pipeline stopped")

    def _start_state_dir(self):
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{self.settings.source}: general.state_dir: cannot create {self.state_dir}: "
                              f"{exc.strerror}") from None
        if not os.access(self.state_dir, os.W_OK):
            raise ConfigError(f"{self.settings.source}: general.state_dir: {self.state_dir} is not writable")
        self.started_mono = time.monotonic()
        # Durable state (appliance/state.py): recovered before anything is published, written off-thread.
        self.durable = open_state(self.settings)
        self.sequencer = self.durable.sequencer
        self._undo.append(("state", lambda budget: self.durable.close(min(budget, 2.0))))
        latch = self.durable.latch
        if latch:   # a standing alarm is announced first: no FAULT (camera missing) may hide it
            self._latch = latch
            self._emit(self._shell_event(0.0, "alarm", latch["kind"], "ALARM", source="restored")
                       | {"confidence": latch.get("confidence"), "restored": True,
                          "assumed": bool(latch.get("assumed"))})

    def _start_outputs(self):
        self.outputs = isolate(list(self._outputs_arg) if self._outputs_arg is not None else
                               build_outputs(self.settings, self.command, self.snapshot, self._console))
        started = []

        def undo(budget):
            each = budget / max(1, len(started))
            for out in reversed(started):
                out.stop(timeout=each)
        self._undo.append(("outputs", undo))   # first, so a later output failing to start stops the earlier
        for out in self.outputs:
            out.start()
            started.append(out)

    def _start_bus(self):
        st = self._stage("bus", self._bus_body, 5.0, restart_on_stall=False)
        st.start()
        self._undo.append(("bus", lambda budget: self._stop_stage(st, max(0.5, budget - 0.5))))

    def _start_clips(self):
        cs = self.settings.clips
        if not cs.enabled:
            return
        cdir = resolve_path(self.settings, cs.dir, "clips")
        self.clip_writer = ClipWriter(cdir, cs.max_age_days, cs.max_total_mb)
        self.clip_writer.start()
        self.clip_writer.apply_retention()
        self.clips = ClipRecorder(self.clip_writer, cs.pre_s, cs.post_s, self.settings.depth.keyframe_fps)
        self._undo.append(("clips", lambda budget: self.clip_writer.stop(timeout=min(budget - 1.0, 1.0))))

    def _start_analysis(self):
        st = self._stage("analysis", self._analysis_body, 5.0, restart_on_stall=False)
        st.start()
        self._undo.append(("analysis", lambda budget: self._stop_stage(st, min(budget - 1.0, 1.5))))

    def _start_depth(self):
        if self.estimator is None and self.settings.depth.model:
            from .depth.session import DepthStage
            self.estimator = DepthStage.from_settings(self.settings.depth)  # ModelError: refuse to start
        if self.estimator is not None:
            for k in range(self.model_threads):   # "model", then "model2", ... ([depth] frames_in_flight)
                sm = self._stage("model" if k == 0 else f"model{k + 1}", self._model_body, 15.0, timeout_key="model")
                sm.start()
                self._undo.append((sm.name, lambda budget, sm=sm: self._stop_stage(sm, min(budget - 2.0, 1.0))))
        st = self._stage("depth", self._depth_body, 5.0)
        st.start()
        self._undo.append(("depth", lambda budget: self._stop_stage(st, min(budget - 2.0, 1.5))))

    def _start_capture(self):
        if self.source is None:
            self.source = make_source(self.settings, speed=self.speed)
        st = self._stage("capture", self._capture_body, 5.0, teardown=self._capture_close)
        st.start()
        self._undo.append(("capture", lambda budget: self._stop_stage(st, min(budget - 3.0, 1.0))))

    def _start_supervisor(self):
        self._sup_thread = threading.Thread(target=self._supervisor_loop, name="nocturne-supervisor",
                                            daemon=True)
        self._sup_thread.start()

        def undo(budget):
            self._sup_stop.set()
            self._sup_thread.join(min(budget, 1.0))
        self._undo.append(("supervisor", undo))

    def _stage(self, name, body, timeout_s, timeout_key=None, **kw):
        """A supervised stage; `heartbeat_timeouts[timeout_key or name]` overrides `timeout_s`."""
        st = Stage(name, body, self.heartbeat_timeouts.get(timeout_key or name, timeout_s), **kw)
        if self.restart_policy:
            st.policy = RestartPolicy(**self.restart_policy)
        self.stages[name] = st
        return st

    def _stop_stage(self, stage, budget):
        if not stage.stop(budget):
            logger.error("stage %s did not stop within %.1f s; leaving it behind", stage.name, budget)

    # ------------------------------------------------------------------------------------------ capture

    def _capture_close(self, stage, gen):
        self.capture_open = False
        try:
            self.source.close()
        except Exception:
            logger.exception("closing the frame source failed")

    def _capture_body(self, stage, gen):
        reopen_s = self.settings.camera.reopen_interval_s
        while stage.running(gen):
            stage.beat()
            if not self.capture_open:
                try:
                    self.source.close()
                    self.capture_info = self.source.open()
                    self.capture_open = True
                    self.capture_opened_mono = time.monotonic()
                    self.frames_in = RateMeter(5.0)
                    self.capture_error = ""
                    self._sig = self._sig_since = self._last_src_t = None
                    self.frozen = False
                except CaptureError as exc:
                    if not self._outage_logged:
                        self._outage_logged = True
                        logger.error("camera: %s (retrying every %.1f s)", exc, reopen_s)
                    self.capture_error = str(exc)
                    stage.stop_event.wait(reopen_s)
                    continue
            try:
                frame = self.source.read(timeout=1.0)
            except SourceEnded as exc:
                logger.info("source ended: %s", exc)
                self.finished.set()
                self.capture_open = False
                stage.stop_event.wait(0.5)
                return
            except CaptureError as exc:
                if not self._outage_logged:
                    self._outage_logged = True
                    logger.error("camera lost: %s (re-opening every %.1f s)", exc, reopen_s)
                self.capture_error = str(exc)
                self.capture_open = False
                stage.stop_event.wait(min(reopen_s, 0.5))
                continue
            if frame is None or not stage.running(gen):
                continue
            captured = time.monotonic()
            why = _valid_frame(frame)
            if why:
                self.bad_frames += 1
                self.capture_error = f"garbage frame: {why}"
                if self.bad_frames in (1, 10, 100) or self.bad_frames % 1000 == 0:
                    logger.error("camera delivered a garbage frame (%s); %d so far", why, self.bad_frames)
                continue
            self._check_frozen(frame, captured)
            if self._outage_logged:
                self._outage_logged = False
                logger.info("camera delivering frames again")
            self.last_frame_mono = captured
            self.frames_in.add(now=captured)
            stage.done(time.monotonic() - captured)
            self.frame_q.put((frame, captured), wait_s=self.lossless_wait_s)
            del frame  # the image lives on only in frame_q, read by the depth thread

    def _check_frozen(self, frame, now):
        """Identical pictures or a clock that stopped for `frozen_after_s`: the camera is frozen."""
        sig = _frame_signature(frame)
        stale = self._last_src_t is not None and frame.t <= self._last_src_t
        self._last_src_t = frame.t if not stale else self._last_src_t
        if (sig is not None and sig == self._sig) or stale:
            if self._sig_since is None:
                self._sig_since = now
            self.frozen = now - self._sig_since >= self.frozen_after_s
        else:
            self._sig_since = None
            self.frozen = False
        self._sig = sig

    # -------------------------------------------------------------------------------------------- depth

    def _depth_body(self, stage, gen):
        """Every camera frame: motion field; keyframes: depth (from the source, or handed to the model thread).

        Items reach analysis in time order: while a keyframe is with the model, the motion items that follow
        it wait here (bounded), so the analyzer sees (t, depth, motion) in the same order `nocturne replay`
        gives it; motion never waits for more than one model call.
        """
        key_dt = 1.0 / self.settings.depth.keyframe_fps
        order = collections.deque()  # [t, depth, intrinsics, motion, captured, awaiting key id or None, camera]
        self._inflight = {}
        while stage.running(gen):
            stage.beat()
            self._collect_depth(order)
            if not self._flush_ordered(order, stage, gen):
                return
            try:
                # A model thread's `wake` ends the wait as soon as a keyframe's depth is in: the keyframe and the
                # motion items behind it go on then, not when the next camera frame comes (up to 1 / fps later).
                frame, captured = self.frame_q.get(timeout=0.5)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            t = float(frame.t)
            depth, intr, awaiting, camera = None, frame.intrinsics, None, None
            motion = None if frame.motion is None else np.asarray(frame.motion, dtype=np.float32)
            if frame.image is not None:
                motion = self._flow_field(frame.image, t)
                self._apply_flow_roi(motion)
            src_fps = self.capture_info.fps if self.capture_info else self.settings.camera.fps
            # Depth at <= keyframe_fps whenever a camera image drives the camera-rate motion channel (what a
            # small CPU's model delivers); the test is on the source clock, so an accelerated replay sees the
            # same keyframes, with half a frame of tolerance for timestamp jitter. A depth-only source (a
            # recording, the simulator without grey frames) gives every depth frame, as `nocturne replay` does.
            keyed = frame.image is not None
            due = not keyed or self.last_key_t is None or t < self.last_key_t or \
                t - self.last_key_t >= key_dt - 0.5 / max(src_fps, 1e-3)
            if due and self.estimator is not None and keyed:
                if len(self._inflight) < self.model_threads:   # a model thread is free: the next keyframe
                    self._key_id += 1
                    self._inflight[self._key_id] = time.monotonic()
                    self.model_q.put((self._key_id, frame.image, frame.intrinsics))
                    awaiting, camera = self._key_id, frame.intrinsics
                    self.last_key_t = t
                else:
                    self.keyframes_skipped += 1   # the model is slower than keyframe_fps: it sets the pace
            elif due and frame.depth is not None:
                depth = np.asarray(frame.depth, dtype=np.float32)
                if keyed:
                    self.last_key_t = t
            frame = None  # privacy: the camera image ends here (or in the model thread); nothing below sees it
            if depth is None and motion is None and awaiting is None:
                continue
            order.append([t, depth, intr, motion, captured, awaiting, camera])
            if len(order) > 64:   # the model hangs: give up on the keyframe that holds motion back
                self._give_up_keyframe(order, order[0][5])
            if not self._flush_ordered(order, stage, gen):
                return
            stage.done(time.monotonic() - t0)

    def _collect_depth(self, order):
        """Fill the waiting keyframe with the model's result; give up on it after the model's stall timeout."""
        while True:
            try:
                key_id, depth, intr = self.model_results.get_nowait()
            except queue.Empty:
                break
            for it in order:
                if it[5] == key_id:
                    it[1], it[5] = depth, None
                    if intr is not None:
                        it[2] = intr
            self._inflight.pop(key_id, None)
        if self._inflight and "model" in self.stages:
            now, limit = time.monotonic(), self.stages["model"].heartbeat_timeout_s
            for key_id in [k for k, t0 in self._inflight.items() if now - t0 > limit]:
                self._give_up_keyframe(order, key_id)

    def _give_up_keyframe(self, order, key_id):
        """Send the items waiting for keyframe `key_id` on without its depth (None: no keyframe waits)."""
        if key_id is None:
            return
        for it in order:
            if it[5] == key_id:
                it[5] = None
        self._inflight.pop(key_id, None)
        self.keyframes_abandoned += 1

    def _flush_ordered(self, order, stage, gen):
        """Hand the items that no longer wait for the model to analysis; False if this thread was abandoned."""
        while order and order[0][5] is None:
            if not stage.running(gen):
                return False
            t, depth, intr, motion, captured, _, camera = order.popleft()
            if depth is not None or motion is not None:
                # After a model call the motion items that waited for it leave in a burst: give analysis
                # (milliseconds per item) a moment to take them rather than drop them from a 2-slot queue.
                self.core_q.put(DepthItem(t, depth, intr, motion, captured, camera if depth is not None else None),
                                wait_s=max(self.lossless_wait_s, 0.25))
        return True

    def _model_body(self, stage, gen):
        """The depth model on keyframe images, one at a time (inside the capture->depth privacy zone)."""
        calib_m = self.settings.calibration.camera_to_mattress_m
        while stage.running(gen):
            stage.beat()
            try:
                key_id, image, intr = self.model_q.get(timeout=0.5)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            with self._model_lock:
                self._apply_model_roi()
            depth, dintr = self._infer(image, intr, calib_m)
            image = None  # privacy: the keyframe image ends here
            if not stage.running(gen):
                return  # abandoned while the model hung: its result is no longer awaited
            self.model_results.put((key_id, depth, dintr))
            self.frame_q.wake()
            stage.done(time.monotonic() - t0)

    def _flow_field(self, image, t):
        """Camera-rate motion field from the grey image (`appliance.motion.FlowTracker`), or None."""
        try:
            if self._flow is None:
                from .motion import FlowTracker
                self._flow = FlowTracker()
            return self._flow.update(image, t)
        except Exception as exc:  # noqa: BLE001 - the motion channel failing must not stop depth
            if not self._flow_error:
                logger.error("motion channel failed: %s", exc)
            self._flow_error = str(exc)
            return None

    def _roi(self):
        with self._roi_lock:
            return self._roi_slot

    def _apply_model_roi(self):
        """Model thread: hand a newly published bed crop (or the whole frame) to the depth stage."""
        gen, rect, plane, _, mattress, input_hw = self._roi()
        if gen == self._roi_model_gen:
            return
        self._roi_model_gen = gen
        set_roi = getattr(self.estimator, "set_roi", None)
        if set_roi is None:
            return
        if plane is not None and getattr(self.estimator, "bed_plane", None) is not None:
            # A relative model re-fits its per-frame scale inside the crop against its bed plane; the core's
            # calibrated plane (a RANSAC fit of the mattress itself, refined over time) is a better one
            # than the stage's start-up fit over the whole frame, where the floor may outweigh the bed.
            from .depth.metric import InversePlane
            self.estimator.bed_plane = InversePlane(*plane)
        # The mattress mask: a relative model re-fits its per-frame scale there only (not on the blanket, the
        # sleeper, the floor).
        try:
            set_roi(rect, bed_mask=mattress if rect is not None else None, input_hw=input_hw)
        except Exception as exc:  # noqa: BLE001 - a re-open failed (file replaced, onnxruntime): a model error
            # The file is checked before the old session goes: a replaced file keeps the verified model running
            # at its old size; a failed load leaves no session, and every keyframe then fails as a
            # 'model-error' (FAULT). Either way the model thread lives on: a crash would only restart it into
            # the same failure.
            self.model_errors += 1
            self.model_error = f"{type(exc).__name__}: {exc}"
            logger.error("depth model could not switch to the %s: %s",
                         "whole frame" if rect is None else "bed crop", exc)
            return
        logger.info("depth model now runs on %s", "the whole frame" if rect is None else
                    f"the bed crop x {rect.x0}..{rect.x1}, y {rect.y0}..{rect.y1}"
                    + (f" at {input_hw[1]}x{input_hw[0]}" if input_hw else ""))

    def _apply_flow_roi(self, field):
        """Depth thread: give the flow tracker the bed outline on its grid (its light gating looks there)."""
        if field is None or self._flow is None or not hasattr(self._flow, "set_roi"):
            return
        gen, _, _, outline, _, _ = self._roi()
        shape = field.flow.shape[:2]
        mask = getattr(self._flow, "roi", None)
        if gen == self._roi_flow_gen and (outline is None or (mask is not None and mask.shape == shape)):
            return
        self._roi_flow_gen = gen
        self._flow.set_roi(None if outline is None else _outline_mask(outline, field.scale, shape))

    def _publish_roi(self, item):
        """Analysis thread: after a depth frame, the bed crop the calibration implies (or the whole frame).

        Without a depth model (a depth source: the simulator) only the flow tracker uses it: the depth and
        the grey image share the camera's view, so the depth's intrinsics stand for the camera's.
        """
        ds = self.settings.depth
        model = self.estimator is not None
        if not ds.crop_to_bed or (model and item.camera is None):
            return
        cam = item.camera if item.camera is not None else item.intrinsics
        rect, outline, pts, problem = bed_crop(self.analyzer, cam, ds)
        if problem:
            logger.warning("bed crop not applied: %s", problem)
        plane = None
        gen, cur, _, _, _, _ = self._roi()
        if not _roi_changed(cur, rect, cam):
            return
        mattress = input_hw = None
        if rect is not None and model:
            input_hw = self._crop_input_size(rect, cam, pts)
            inv = getattr(self.analyzer, "bed_inverse_plane", None)
            plane = inv() if inv is not None else None
            pix = getattr(self.analyzer, "mattress_pixels", None)
            m = pix() if pix is not None else None
            if m is not None:
                from .motion import resample
                mattress = resample(m.astype(np.int32), item.intrinsics, cam, nearest=True) > 0
        with self._roi_lock:
            self._roi_slot = (gen + 1, rect, plane, outline if rect is not None else None, mattress, input_hw)
        self.roi_changes += 1

    def _crop_input_size(self, rect, cam, pts):
        """Model input (H, W) for the bed crop of a dynamic-size model ([depth] crop_pixel_m), else None."""
        est = getattr(self.estimator, "estimator", None)
        if est is None or not getattr(est, "dynamic", False):
            return None
        from .depth.preprocess import crop_input_size

        # pts: the mattress corners and the same corners raised; the farthest mattress corner sets the need.
        far_z = float(np.max(np.asarray(pts)[:, 2]))
        hw, pixel_m = crop_input_size(rect, cam, far_z, self.settings.depth.crop_pixel_m,
                                      est.default_hw[0] * est.default_hw[1])
        logger.info("bed crop %dx%d camera px -> model input %dx%d (%.1f mm per pixel at the far end, %.2f m)",
                    rect.width, rect.height, hw[1], hw[0], 1e3 * pixel_m, far_z)
        return hw

    def _infer(self, image, intrinsics, calib_m):
        """Run the depth model on a camera image; (depth float32 m, intrinsics) or (None, None) on failure."""
        try:
            if not getattr(self.estimator, "ready", True) and calib_m > 0:
                with self._model_lock:   # one model thread calibrates; the others then find it ready
                    if not getattr(self.estimator, "ready", True):
                        self.estimator.calibrate(image, intrinsics, calib_m)
            out = self.estimator.process(image, intrinsics)
            depth = np.asarray(out.depth, dtype=np.float32)
            if depth.ndim != 2 or not (np.isfinite(depth) & (depth > 0)).any():
                raise NocturneError(f"depth model output of shape {depth.shape} has no valid pixel")
            self.model_error = ""
            return depth, out.intrinsics
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types: every failure is a 'model-error'
            self.model_errors += 1
            if not self.model_error:
                logger.error("depth model failed: %s", exc)
            self.model_error = f"{type(exc).__name__}: {exc}"
            return None, None

    # ----------------------------------------------------------------------------------------- analysis

    def media_now(self):
        """Source-clock time now: the newest frame's t plus wall time since, times `speed` (monotonic)."""
        mono = time.monotonic()
        if self._media is None:
            now = (mono - (self.started_mono or mono)) * self.speed
        else:
            now = self._media[0] + (mono - self._media[1]) * self.speed
        self._media_last = now = max(now, self._media_last)
        return now

    def command(self, cmd):
        """Hand a caregiver command (`{"cmd": "ack"|"mute"|"unmute"|"test", ...}`) to the owner thread.

        False if it was not admitted (a flood: rate limit, repeat, too many waiting; appliance/control.py).
        """
        try:
            self.commands.admit(cmd)
        except CommandRefused:
            return False
        self.ctl_q.put(("cmd", dict(cmd)))
        return True

    def _analysis_body(self, stage, gen):
        last_tick = -1e18
        while stage.running(gen):
            stage.beat()
            self._drain_control()
            try:
                item = self.core_q.get(timeout=0.2)
            except queue.Empty:
                item = None
            if item is not None:
                self._analyse(item)
                done = time.monotonic()
                self.decision_latency = done - item.captured
                stage.done(done - item.captured)
                if item.depth is not None:
                    self.key_latency.add(done - item.captured)
                if self.latency_log is not None:  # bench/soak.py keeps every figure
                    self.latency_log.append((item.depth is not None, done - item.captured))
            now = self.media_now()
            if self.analyzer is not None and now - last_tick >= 0.5:
                last_tick = now
                self._emit_all(self.analyzer.tick(now))
                self._persist_latch()   # retries a write that failed (disk full); a no-op otherwise
        # SIGTERM: the item in hand is finished; what the supervisor raised last still goes out.
        self._drain_control()
        if self.clips is not None:
            self.clips.flush()

    def _analyse(self, item):
        if self.analyzer is None:
            if item.depth is None:
                return
            self.analyzer = self.analyzer_factory(self.settings, item.intrinsics)
            self._analyzer_ready = time.monotonic()
            logger.info("analyzer ready: %dx%d depth", item.intrinsics.width, item.intrinsics.height)
            now = self.media_now()
            for kind in list(self.shell_faults.active):  # faults seen before the analyzer existed
                evs = self.analyzer.fault(kind, True, now)
                self._emit_all([e for e in evs if not (e.get("event") == "fault" and e.get("kind") in
                                                       self._announced)])
            self._announced.clear()
            self._restore_latch(now)
        self._media = (item.t, time.monotonic())
        self._media_last = max(self._media_last, item.t)
        if item.depth is not None and self.clips is not None:
            if self.capture_info is not None:  # the clip's nominal rate: the model's, or the depth source's
                self.clips.fps = self.settings.depth.keyframe_fps if self.estimator is not None \
                    else self.capture_info.fps
            # A motion array that comes with each depth frame (a recording's motion.npy) is kept beside it; a
            # camera-rate FlowField goes to the clip's motion stream below (docs/recording-format.md).
            self.clips.push(item.t, item.depth, item.intrinsics,
                            item.motion if isinstance(item.motion, np.ndarray) else None, camera=item.camera)
        if self.clips is not None and isinstance(item.motion, FlowField):
            # Before analyzer.process, so the field of the frame whose event opens a clip is in the clip.
            self.clips.push_motion(item.t, item.motion)
        if item.depth is not None:
            set_intr = getattr(self.analyzer, "set_intrinsics", None)
            if set_intr is not None:   # the bed crop switched on or off: new depth intrinsics (module docstring)
                set_intr(item.intrinsics, item.camera)
        if item.motion is not None and self._accepts_motion():
            events = self.analyzer.process(item.t, item.depth, motion=item.motion)
        elif item.depth is not None:
            events = self.analyzer.process(item.t, item.depth)
        else:
            events = []
        self._emit_all(events)
        if item.depth is not None:
            self._publish_roi(item)

    def _accepts_motion(self):
        if self._motion_ok is None:
            import inspect
            try:
                self._motion_ok = "motion" in inspect.signature(self.analyzer.process).parameters
            except (TypeError, ValueError):
                self._motion_ok = False
        return self._motion_ok

    def _drain_control(self):
        while True:
            try:
                msg = self.ctl_q.get_nowait()
            except queue.Empty:
                return
            now = self.media_now()
            if msg[0] == "cmd":
                self.commands.done(msg[1])
                self._apply_command(msg[1], now)
            elif msg[0] == "fault":
                _, kind, active = msg
                if self.analyzer is not None:
                    self._emit_all(self.analyzer.fault(kind, active, now))
                else:  # no analyzer yet (no frame ever arrived): publish the fault ourselves
                    if active and kind not in self._announced:
                        self._announced.add(kind)
                        self._emit(self._shell_event(now, "fault", kind, "FAULT"))
                    elif not active and kind in self._announced:
                        self._announced.discard(kind)
                        self._emit(self._shell_event(now, "fault_clear", kind,
                                                     "FAULT" if self._announced else "OK"))

    def _apply_command(self, cmd, now):
        if self.analyzer is not None:
            self._emit_all(self.analyzer.command(cmd, now))
        elif cmd.get("cmd") == "test":
            self._emit(self._shell_event(now, "test", "test", self.state, source=cmd.get("source", "cli")))
        else:
            logger.warning("command %s ignored: monitoring has not started (no depth frame yet)", cmd)

    @staticmethod
    def _shell_event(now, event, kind, state, source="supervisor"):
        return {"t": float(now), "event": event, "state": state, "kind": kind, "confidence": None,
                "features": {}, "source": source}

    def _emit_all(self, events):
        for ev in events or ():
            self._emit(ev)

    def _emit(self, ev, clip=True):
        """Stamp seq and wall time (the one place that does), book-keep, clip, hand to the bus."""
        ev = dict(ev)
        ev["seq"] = self.sequencer.next()
        ev["wall"] = wall_clock_iso()
        ev.setdefault("source", "detector")
        ev.setdefault("confidence", None)
        ev.setdefault("features", {})
        name = ev.get("event")
        if self.analyzer is None and self._latch and ev.get("state") in ("OK", "FAULT"):
            ev["state"] = "ALARM"    # a latched ALARM is never hidden by a FAULT (restored, no analyzer yet)
        if ev.get("state"):
            self.state = ev["state"]
        if name == "fault":
            self.active_faults[ev.get("kind")] = ev
        elif name == "fault_clear":
            self.active_faults.pop(ev.get("kind"), None)
        self._faults_view = tuple(sorted(self.active_faults))   # what snapshot() reads from other threads
        if name in ("alarm", "warning"):
            self.last_alarm = ev
        self.history.append(ev)
        log = logger.warning if name in ("alarm", "warning", "fault") else logger.info
        log("event %s %s state=%s seq=%d", name, ev.get("kind"), ev.get("state"), ev["seq"])
        if clip and self.clips is not None:  # the clip recorder belongs to the analysis thread
            self.clips.on_event(ev, float(ev.get("t", self.media_now())))
        self.bus_q.put(ev)
        self._persist_latch()

    def _restore_latch(self, now):
        """Raise again in the analyzer the alarm that stood, unacknowledged, when the previous process stopped
        (start-up read it and already announced it: its restored alarm event is not published twice)."""
        latch = self.durable.latch if self.durable is not None else None
        restore = getattr(self.analyzer, "restore_latch", None)
        if restore is not None and latch:
            logger.warning("restoring the alarm that stood before the restart: %s", latch.get("kind"))
            self._latch = latch
            self._emit_all([e for e in restore(latch, now) if not (e.get("event") == "alarm" and e.get("restored"))])

    def _persist_latch(self):
        latched = getattr(self.analyzer, "latched", None)
        if latched is None:
            return
        latch = latched()
        if (latch or {}).get("kind") == (self._latch or {}).get("kind"):
            return
        # The state writer's thread writes it (and retries a full disk); its alarm's seq lets start-up tell
        # it from the event log's newer verdict.
        self.durable.put_latch(latch and {**latch, "seq": (self.last_alarm or {}).get("seq")})
        self._latch = latch

    # ---------------------------------------------------------------------------------------------- bus

    def _bus_body(self, stage, gen):
        # On stop the bus drains what is queued (flush to the outputs); an abandoned bus thread does not.
        while stage.running(gen) or (gen == stage.generation and not self.bus_q.empty()):
            stage.beat()
            try:
                ev = self.bus_q.get(timeout=0.5)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            journal_first(self.outputs, ev)   # durable before published (appliance/outputs/isolated.py)
            for out in self.outputs:
                try:
                    out.publish(ev)
                except Exception:  # one broken output must not keep the alarm from the others
                    logger.exception("output %s failed to accept event seq %s", out.name, ev.get("seq"))
            stage.done(time.monotonic() - t0)

    # --------------------------------------------------------------------------------------- supervisor

    def _fault(self, kind, present, detail=""):
        if self.shell_faults.update(kind, present, detail):
            (logger.error if present else logger.info)("fault %s %s%s", kind, "raised" if present else "cleared",
                                                       f": {detail}" if detail and present else "")
            self.ctl_q.put(("fault", kind, present))

    def _evaluate_faults(self, now):
        """Each shell-observed cause -> its fault, raised while present, cleared when gone."""
        c, g = self.settings.camera, self.settings.general
        if not self.finished.is_set():
            ref = self.last_frame_mono or self.capture_opened_mono or self.started_mono
            # The first frame after the daemon opened the camera may take longer (driver start-up, the
            # simulator building its scene): 5 s of grace then; afterwards `stall_timeout_s` holds.
            limit = c.stall_timeout_s if self.last_frame_mono or not self.capture_opened_mono \
                else max(c.stall_timeout_s, 5.0)
            lost = now - ref > limit
            self._fault("camera-lost", lost, self.capture_error or "no frame")
            self._fault("camera-frozen", self.frozen and not lost, "identical or stale frames")
            expected = (self.capture_info.fps if self.capture_info else c.fps) * self.speed
            rate = self.frames_in.rate(now)
            warm = self.capture_opened_mono is not None and now - self.capture_opened_mono > self.frames_in.window_s
            self._fault("fps-collapse", warm and not lost and not self.lossless and
                        rate < c.fps_collapse_ratio * expected,
                        f"{rate:.1f} frames/s, expected {expected:.1f}")
        self._fault("model-error", bool(self.model_error), self.model_error)
        # The share of camera frames lost: each frame enters frame_q once and is lost at most once (in
        # frame_q or in core_q); adding core_q's puts to the denominator would about halve the share.
        puts = self.frame_q.puts.count(now)
        drops = self.frame_q.drops.count(now) + self.core_q.drops.count(now)
        # Not in the first 10 s of analysis: building the analyzer and the first calibration take a while.
        warm = self._analyzer_ready is not None and now - self._analyzer_ready > self.overload_warmup_s
        self._fault("cpu-overload", warm and puts >= 10 and drops > g.overload_drop_ratio * puts,
                    f"{drops} of {puts} frames dropped in 10 s")
        for name, st in self.stages.items():
            if name != "analysis":
                self._fault(f"{name}-stage-failing", st.policy.failing(now), st.last_error)
        slow = self.durable.writer.slow_detail(now) if self.durable is not None else ""
        self._fault("disk-slow", bool(slow), slow)
        flood = self.commands.flood_detail(now)
        self._fault("command-flood", bool(flood), flood)

    def _check_disk(self):
        try:
            usage = shutil.disk_usage(self.state_dir)
            free_mb = usage.free / 1e6
        except OSError as exc:
            self._fault("disk-full", True, str(exc))
            return
        cw = self.clip_writer
        if cw is not None and cw.disk_full and usage.free > cw.disk_full_free + CLIP_ROOM_BYTES:
            # A clip hit ENOSPC and space has come back since: the cause went (the writer itself resets
            # the flag only when a later clip completes, which may be nights away).
            cw.disk_full = False
        full = free_mb < self.settings.general.min_free_mb or (cw is not None and cw.disk_full)
        self._fault("disk-full", full, f"{free_mb:.0f} MB free on {self.state_dir}")

    def _check_outputs(self):
        for out in self.outputs:
            try:
                h = out.health()
                ok, detail = h.ok, h.detail
            except Exception as exc:  # noqa: BLE001 (a thread boundary: report, never die)
                ok, detail = False, f"health() raised {exc}"
            self._fault(OUTPUT_FAULT_KIND.get(out.name, f"{out.name}-output-failing"), not ok, detail)

    def _analysis_watch(self, now):
        """The owner thread itself stalled: faults cannot go through it, so publish one directly."""
        st = self.stages.get("analysis")
        bad = st is not None and (st.stalled(now) or (st.thread is not None and not st.alive)
                                  or st.policy.failing(now))   # crash-looping owner: same, it cannot report
        if bad and "analysis-stalled" not in self.active_faults:
            self._emit(self._shell_event(self.media_now(), "fault", "analysis-stalled", "FAULT"), clip=False)
        elif not bad and "analysis-stalled" in self.active_faults and st.beat_age(now) < 1.0 \
                and st.rate.count(now, 2.0) > 0:
            self._emit(self._shell_event(self.media_now(), "fault_clear", "analysis-stalled", self.state),
                       clip=False)

    def _supervisor_loop(self):
        n = 0
        wd_interval = self.notifier.watchdog_interval_s or 1.0
        last_wd = 0.0
        self.notifier.ready("monitoring started")
        while not self._sup_stop.wait(0.25):
            now = time.monotonic()
            try:
                for st in list(self.stages.values()):
                    if st.name == "capture" and self.finished.is_set():
                        continue
                    check_stage(st, now)
                self._analysis_watch(now)
                self._evaluate_faults(now)
                if n % 4 == 0:
                    self._check_outputs()
                    self.write_status()
                if n % 8 == 0:
                    self._check_disk()  # statvfs: cheap
                # WATCHDOG=1 only while every stage turns its loop: a hung stage the restarts cannot cure
                # stops the pings and systemd restarts the whole process.
                self.progress_ok = all(st.beat_age(now) < st.heartbeat_timeout_s for name, st in self.stages.items()
                                       if not (name == "capture" and self.finished.is_set()))
                if self.progress_ok and now - last_wd >= wd_interval:
                    self.notifier.watchdog()
                    self.watchdog_pings += 1
                    last_wd = now
                    self.notifier.status(self.status_line())
            except Exception:
                logger.exception("supervisor step failed")
            n += 1

    # ------------------------------------------------------------------------------------------- status

    def status_line(self):
        faults = ",".join(sorted(self.active_faults)) or "none"
        rate = self.stages["analysis"].rate.rate() if "analysis" in self.stages else 0.0
        return f"{self.state}; faults {faults}; analysis {rate:.1f}/s"

    def snapshot(self):
        """Everything `nocturne status` shows, JSON-serialisable."""
        now = time.monotonic()
        info = dataclasses.asdict(self.capture_info) if self.capture_info else None
        healths = [dataclasses.asdict(_health(o)) for o in self.outputs]
        return {
            "format": "nocturne-status/1", "pid": os.getpid(), "updated": wall_clock_iso(),
            "uptime_s": round(now - (self.started_mono or now), 1), "state": self.state,
            "seq": self.sequencer.value if self.sequencer else 0,
            "faults": list(self._faults_view),
            "fault_causes": {k: v for k, v in self.shell_faults.active.items()},
            "last_alarm": self.last_alarm,
            "last_event": self.history[-1] if self.history else None,
            "source": {"info": info, "open": self.capture_open, "error": self.capture_error,
                       "frame_rate_hz": round(self.frames_in.rate(now), 2), "bad_frames": self.bad_frames,
                       "frozen": self.frozen, "finished": self.finished.is_set(), "speed": self.speed},
            "stages": {name: st.snapshot(now) for name, st in self.stages.items()},
            "queues": {"frame": self.frame_q.snapshot(), "core": self.core_q.snapshot(),
                       "bus": {"size": self.bus_q.qsize()}, "control": {"size": self.ctl_q.qsize()}},
            "model": {"errors": self.model_errors, "last_error": self.model_error,
                      "keyframes_skipped_busy": self.keyframes_skipped, "keyframes_abandoned": self.keyframes_abandoned,
                      "roi": _rect_list(self._roi()[1]) if self.estimator is not None else None,
                      "roi_changes": self.roi_changes,
                      "input_size": _model_input_size(self.estimator)},
            "motion": _motion_status(self.analyzer),
            "clips": None if self.clip_writer is None else
            {"dir": str(self.clip_writer.dir), "written": self.clip_writer.written,
             "dropped_frames": self.clip_writer.dropped, "lost_frames": self.clip_writer.lost,
             "errors": self.clip_writer.errors,
             "backlog": self.clip_writer.backlog, "buffered_mb": round(self.clips.buffered_bytes / 1e6, 2)},
            "outputs": healths,
            # what start-up found wrong in state_dir and set aside (seq.json, alarm-latch.json)
            "state_problems": list(self.durable.problems) if self.durable is not None else [],
            "watchdog": {"systemd": self.notifier.enabled, "pings": self.watchdog_pings,
                         "progress_ok": self.progress_ok},
            "decision_latency_ms": None if self.decision_latency is None else round(self.decision_latency * 1e3, 1),
            "keyframe_decision_latency_ms": {k: None if v is None else round(v * 1e3, 1)
                                             for k, v in self.key_latency.percentiles().items()},
            # the keys the HTTP status endpoint and its /metrics read
            "health": {**{h["name"]: {"ok": h["ok"], "detail": h["detail"]} for h in healths},
                       **{f"stage:{n}": {"ok": st.alive and not st.policy.failing(now)}
                          for n, st in self.stages.items()}},
            "rates": {**{f"{n}_hz": round(st.rate.rate(now), 3) for n, st in self.stages.items()},
                      "frame_drops": self.frame_q.drops.total, "core_drops": self.core_q.drops.total},
            "version": __version__,
        }

    def write_status(self):
        """Rewrite `state_dir/status.json` atomically (rename; no fsync: it is rewritten every second)."""
        path = self.state_dir / STATUS_FILE
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.snapshot(), default=str, indent=1), encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            logger.debug("status file %s: %s", path, exc)

    def summary(self):
        """Counts of events by type and kind, for `nocturne demo` and the soak."""
        by = collections.Counter((e.get("event"), e.get("kind")) for e in self.history)
        return {"events": [{"event": e, "kind": k, "count": n} for (e, k), n in sorted(by.items(), key=str)],
                "alarms": [e for e in self.history if e.get("event") == "alarm"],
                "state": self.state, "faults": sorted(self.active_faults),
                "frames": self.frames_in.total, "analysed": self.stages["analysis"].rate.total
                if "analysis" in self.stages else 0,
                "drops": {"frame": self.frame_q.drops.total, "core": self.core_q.drops.total}}

    def run_until_finished(self, timeout_s=None):
        """Start, run until the (finite) source ends, let the last frames reach a decision, stop; the summary.

        For `nocturne demo` and tests on the simulated bedroom or a recording (use `lossless=True` to go as
        fast as the CPU allows without losing frames).
        """
        self.start()
        try:
            self.wait(timeout_s)
            end = time.monotonic() + 5.0
            while time.monotonic() < end and (self.frame_q.qsize() or self.core_q.qsize() or not self.bus_q.empty()
                                              or self._inflight):
                time.sleep(0.05)
            time.sleep(0.2)
        finally:
            self.stop()
        return self.summary()

    def wait(self, timeout=None):
        """Block until the source has ended (recording, simulated night) or `timeout` s; True if ended."""
        return self.finished.wait(timeout)


def bed_crop(analyzer, camera, depth_settings):
    """The bed crop the calibration implies: (rect, outline, box points, problem).

    The calibrated bed box (mattress corners and the same corners `crop_above_bed_m` higher) projected into
    the camera image and grown by `crop_margin`: `rect` (Rect) and `outline` (its projected polygon). Both
    None when there is no calibration, when the box reaches behind the camera or out of the image
    (`problem` says so), or when it fills >= 90 % of the view (cropping would save nothing). The daemon's
    `_publish_roi` and `nocturne replay` both call this, so a replay's flow sees the daemon's bed region.
    """
    box = getattr(analyzer, "bed_box_points", None)
    pts = box(depth_settings.crop_above_bed_m) if box is not None and depth_settings.crop_to_bed else None
    if pts is None:
        return None, None, None, ""
    from .depth.preprocess import roi_from_points

    try:
        rect = roi_from_points(pts, camera, depth_settings.crop_margin)
        outline = _project_outline(pts, camera, depth_settings.crop_margin)
    except ValueError as exc:   # the box reaches behind the camera or outside the image
        return None, None, pts, str(exc)
    if rect.width * rect.height >= 0.9 * camera.width * camera.height:
        return None, None, pts, ""
    return rect, outline, pts, ""


def _motion_status(analyzer):
    """The camera-rate motion channel's quality figures for `nocturne status` (None without an analysis).

    A technician mounting the camera above the bed sees here that the flow measures little of the body (the
    rays run along the vertical there) and how many regions fall back to the depth keyframes' speed.
    """
    ch = getattr(analyzer, "motion", None)
    if ch is None:
        return None
    cov = ch.coverage
    return {"active": bool(analyzer.motion_active), "samples": analyzer.motion_samples,
            "coverage": None if not math.isfinite(cov) else round(float(cov), 3),
            "flow_regions": int(np.count_nonzero(ch.flow_regions)), "regions": int(np.size(ch.flow_regions)),
            "last_reason": ch.last_reason}


def _model_input_size(estimator):
    """[width, height] the depth model runs at now (the bed crop's size for a dynamic-size model), or None."""
    hw = getattr(getattr(estimator, "estimator", None), "input_hw", None)
    return None if hw is None else [int(hw[1]), int(hw[0])]


def _roi_changed(cur, new, cam):
    """Whether a new bed crop differs enough from the current one to switch (each switch resets per-pixel
    state downstream, so a calibration refined by a pixel or two keeps the crop it has)."""
    if cur is None or new is None:
        return (cur is None) != (new is None)
    tol = max(4, round(0.03 * max(cam.width, cam.height)))
    return max(abs(cur.x0 - new.x0), abs(cur.y0 - new.y0), abs(cur.x1 - new.x1), abs(cur.y1 - new.y1)) > tol


def _project_outline(points, intrinsics, margin):
    """Convex outline (K, 2) float, camera pixels, of 3-D points (N, 3), grown by `margin` about its centre."""
    import cv2

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if np.any(p[:, 2] <= 0):
        raise ValueError("bed box points must lie in front of the camera (z > 0)")
    uv = np.stack([intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx,
                   intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy], axis=1)
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    c = hull.mean(axis=0)
    return c + (hull - c) * (1.0 + 2.0 * float(margin))


def _outline_mask(outline, scale, shape):
    """(h, w) bool mask of an outline (camera pixels) on a grid that is the camera image resized by `scale`."""
    import cv2

    pts = (np.asarray(outline, dtype=np.float64) + 0.5) * float(scale) - 0.5
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 1)
    return mask.astype(bool)


def _rect_list(rect):
    return None if rect is None else [rect.x0, rect.y0, rect.x1, rect.y1]


def _health(out):
    try:
        return out.health()
    except Exception as exc:  # noqa: BLE001 (a thread boundary: report, never die)
        from .outputs.base import OutputHealth
        return OutputHealth(getattr(out, "name", "?"), False, f"health() raised {exc}")

