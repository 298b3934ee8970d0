"""The health checks: shell-observed causes -> faults, stage restarts, the systemd watchdog (thread 'supervisor').

Four times a second the supervisor checks every stage's heartbeat (restarting a stalled or crashed one), the
camera (lost, frozen, frame rate), the model, dropped frames, the disk (full; slow: the state writer's
writes), a command flood and the outputs. A cause raises its
fault while present and clears it when gone; faults go to the analysis stage, which publishes them. The one
exception is the analysis stage itself stalling: that fault is published directly. WATCHDOG=1 goes to
systemd only while every stage turns its loop.
"""

import logging
import shutil
import threading
import time

from ..supervisor import FaultSet, check_stage
from .bus import output_health

logger = logging.getLogger("appliance.pipeline")   # the journal names the daemon "pipeline"

CLIP_ROOM_BYTES = 1_000_000   # space regained after a clip's ENOSPC that clears 'disk-full'
OUTPUT_FAULT_KIND = {"mqtt": "broker-unreachable", "bedside": "bedside-lost"}


class Health:
    """The checks and the supervisor thread; `faults` holds the causes seen, with their details.

    progress_ok : every stage turned its loop within its heartbeat timeout at the last check.
    watchdog_pings : WATCHDOG=1 datagrams sent. overload_warmup_s : no 'cpu-overload' in the first seconds of
    analysis (building the analyzer and the first calibration take a while).
    """

    def __init__(self, pipeline, faults: FaultSet):
        self.p = pipeline
        self.faults = faults
        self.progress_ok = False
        self.watchdog_pings = 0
        self.overload_warmup_s = 10.0
        self._stop = threading.Event()
        self._thread = None

    def start(self):
        self._thread = threading.Thread(target=self._loop, name="nocturne-supervisor", daemon=True)
        self._thread.start()

    def stop(self, budget):
        self._stop.set()
        self._thread.join(min(budget, 1.0))

    def _fault(self, kind, present, detail=""):
        if self.faults.update(kind, present, detail):
            (logger.error if present else logger.info)("fault %s %s%s", kind, "raised" if present else "cleared",
                                                       f": {detail}" if detail and present else "")
            self.p.analysis.fault(kind, present)

    def _check_camera(self, now):
        p, c = self.p, self.p.settings.camera
        cap = p.capture
        ref = cap.last_frame_mono or cap.opened_mono or p.started_mono
        # The first frame after the daemon opened the camera may take longer (driver start-up, the
        # simulator building its scene): 5 s of grace then; afterwards `stall_timeout_s` holds.
        limit = c.stall_timeout_s if cap.last_frame_mono or not cap.opened_mono else max(c.stall_timeout_s, 5.0)
        lost = now - ref > limit
        self._fault("camera-lost", lost, cap.error or "no frame")
        self._fault("camera-frozen", cap.frozen and not lost, "identical or stale frames")
        expected = (cap.info.fps if cap.info else c.fps) * p.speed
        rate = cap.frames_in.rate(now)
        warm = cap.opened_mono is not None and now - cap.opened_mono > cap.frames_in.window_s
        self._fault("fps-collapse", warm and not lost and not p.lossless and rate < c.fps_collapse_ratio * expected,
                    f"{rate:.1f} frames/s, expected {expected:.1f}")

    def evaluate(self, now):
        """Each shell-observed cause -> its fault, raised while present, cleared when gone."""
        p, g = self.p, self.p.settings.general
        if not p.finished.is_set():
            self._check_camera(now)
        self._fault("model-error", bool(p.models.error), p.models.error)
        # The share of camera frames lost: each frame enters frame_q once and is lost at most once (in
        # frame_q or in core_q); adding core_q's puts to the denominator would about halve the share.
        puts = p.frame_q.puts.count(now)
        drops = p.frame_q.drops.count(now) + p.core_q.drops.count(now)
        ready = p.analysis.analyzer_ready
        warm = ready is not None and now - ready > self.overload_warmup_s
        self._fault("cpu-overload", warm and puts >= 10 and drops > g.overload_drop_ratio * puts,
                    f"{drops} of {puts} frames dropped in 10 s")
        for name, st in p.stages.items():
            if name != "analysis":
                self._fault(f"{name}-stage-failing", st.policy.failing(now), st.last_error)
        durable = p.analysis.durable
        slow = durable.writer.slow_detail(now) if durable is not None and durable.writer is not None else ""
        self._fault("disk-slow", bool(slow), slow)
        flood = p.analysis.commands.flood_detail(now)
        self._fault("command-flood", bool(flood), flood)

    def check_disk(self):
        state_dir = self.p.state_dir
        try:
            usage = shutil.disk_usage(state_dir)
            free_mb = usage.free / 1e6
        except OSError as exc:
            self._fault("disk-full", True, str(exc))
            return
        cw = self.p.clip_writer
        if cw is not None and cw.disk_full and usage.free > cw.disk_full_free + CLIP_ROOM_BYTES:
            # A clip hit ENOSPC and space has come back since: the cause went (the writer itself resets
            # the flag only when a later clip completes, which may be nights away).
            cw.disk_full = False
        full = free_mb < self.p.settings.general.min_free_mb or (cw is not None and cw.disk_full)
        self._fault("disk-full", full, f"{free_mb:.0f} MB free on {state_dir}")

    def check_outputs(self):
        for out in self.p.bus.outputs:
            h = output_health(out)
            self._fault(OUTPUT_FAULT_KIND.get(out.name, f"{out.name}-output-failing"), not h.ok, h.detail)

    def _analysis_watch(self, now):
        """The owner thread itself stalled: faults cannot go through it, so publish one directly."""
        an = self.p.analysis
        st = self.p.stages.get("analysis")
        bad = st is not None and (st.stalled(now) or (st.thread is not None and not st.alive)
                                  or st.policy.failing(now))   # crash-looping owner: same, it cannot report
        if bad and "analysis-stalled" not in an.active_faults:
            an.emit(an.stalled_event(an.clock.now(), clear=False), clip=False)
        elif not bad and "analysis-stalled" in an.active_faults and st.beat_age(now) < 1.0 \
                and st.rate.count(now, 2.0) > 0:
            an.emit(an.stalled_event(an.clock.now(), clear=True), clip=False)

    def _turning(self, now):
        """Every stage turns its loop (the capture stage of a source that ended is not counted)."""
        return all(st.beat_age(now) < st.heartbeat_timeout_s for name, st in self.p.stages.items()
                   if not (name == "capture" and self.p.finished.is_set()))

    def _loop(self):
        p = self.p
        n = 0
        wd_interval = p.notifier.watchdog_interval_s or 1.0
        last_wd = 0.0
        p.notifier.ready("monitoring started")
        while not self._stop.wait(0.25):
            now = time.monotonic()
            try:
                for st in list(p.stages.values()):
                    if st.name == "capture" and p.finished.is_set():
                        continue
                    check_stage(st, now)
                self._analysis_watch(now)
                self.evaluate(now)
                if n % 4 == 0:
                    self.check_outputs()
                    p.write_status()
                if n % 8 == 0:
                    self.check_disk()  # statvfs: cheap
                # WATCHDOG=1 only while every stage turns its loop: a hung stage the restarts cannot cure
                # stops the pings and systemd restarts the whole process.
                self.progress_ok = self._turning(now)
                if self.progress_ok and now - last_wd >= wd_interval:
                    p.notifier.watchdog()
                    self.watchdog_pings += 1
                    last_wd = now
                    p.notifier.status(p.status_line())
            except Exception:
                logger.exception("supervisor step failed")
            n += 1

    def snapshot(self, now):
        return {"faults": list(self.p.analysis.faults_view),   # published by the analysis thread
                "fault_causes": dict(self.faults.active),
                "watchdog": {"systemd": self.p.notifier.enabled, "pings": self.watchdog_pings,
                             "progress_ok": self.progress_ok}}
