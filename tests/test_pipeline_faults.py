"""Injected faults: each is raised as a FAULT within its deadline and clears by itself when the cause goes."""

import time

from appliance.daemon import Pipeline
from appliance.supervisor import RestartPolicy, Stage, check_stage
from tests.helpers.pipeline import (
    BedScene,
    FailingEstimator,
    FaultySource,
    ListOutput,
    MotionAnalyzer,
    settings_for,
)


def _start(tmp_path, estimator=None, analyzer=MotionAnalyzer, scene=None, settings=None, **kw):
    s = settings or settings_for(tmp_path, camera={"stall_timeout_s": 1.5, "frozen_after_s": 1.5})
    src = FaultySource(scene or BedScene(seizure=None, gray=estimator is not None), fps=10.0)
    out = ListOutput()
    p = Pipeline(s, source=src, analyzer_factory=analyzer, outputs=[out], estimator=estimator, **kw)
    p.start()
    return p, src, out


def _raised_and_cleared(out, src, mode, kind, after=None, raise_s=3.0, clear_s=10.0):
    """Inject `mode`, wait for the fault; remove it, wait for the clear; return both delays (s)."""
    n_before = len(out.events)
    t0 = time.monotonic()
    src.mode = mode
    ev = _wait_new(out, "fault", kind, n_before, raise_s + 1.0)
    t_raise = time.monotonic() - t0
    assert ev is not None, f"{kind} not raised for {mode}: {out.events[n_before:]}"
    if after:
        after()
    t1 = time.monotonic()
    src.mode = None
    ev = _wait_new(out, "fault_clear", kind, n_before, clear_s + 1.0)
    t_clear = time.monotonic() - t1
    assert ev is not None, f"{kind} not cleared after {mode}: {out.events[n_before:]}"
    return t_raise, t_clear


def _wait_new(out, event, kind, start, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with out.lock:
            for e in out.events[start:]:
                if e["event"] == event and e["kind"] == kind:
                    return e
        time.sleep(0.05)
    return None


def test_camera_unplug_freeze_garbage_and_stall_raise_and_clear_in_time(tmp_path):
    p, src, out = _start(tmp_path, heartbeat_timeouts={"capture": 3.0})
    try:
        time.sleep(1.5)
        assert out.events == []          # a healthy start publishes nothing
        r, c = _raised_and_cleared(out, src, "unplug", "camera-lost")
        assert r <= 3.0 and c <= 10.0, (r, c)
        assert src.opens >= 2           # the camera was re-opened when it came back
        r, c = _raised_and_cleared(out, src, "freeze", "camera-frozen")
        assert r <= 3.0 and c <= 10.0, (r, c)
        bad = p.capture.bad_frames
        r, c = _raised_and_cleared(out, src, "garbage", "camera-lost")
        assert r <= 3.0 and c <= 10.0 and p.capture.bad_frames > bad, (r, c)
        stalls = p.stages["capture"].stalls
        r, c = _raised_and_cleared(out, src, "stall", "camera-lost",
                                   after=lambda: time.sleep(2.5))   # long enough for the heartbeat timeout
        assert r <= 3.0 and c <= 10.0, (r, c)
        assert p.stages["capture"].stalls == stalls + 1 and p.stages["capture"].policy.total >= 1
    finally:
        t0 = time.monotonic()
        p.stop()
        assert time.monotonic() - t0 < 5.0


def test_model_error_and_hung_model_are_faults_that_clear(tmp_path):
    est = FailingEstimator()
    p, src, out = _start(tmp_path, estimator=est, heartbeat_timeouts={"model": 2.0})
    try:
        time.sleep(1.5)
        est.failing = True
        assert out.wait_for("fault", "model-error", timeout=3.0)
        est.failing = False
        assert out.wait_for("fault_clear", "model-error", timeout=3.0)
        est.hang_s = 4.0                     # a model call that hangs beyond the depth heartbeat timeout
        assert out.wait_for("fault", "camera-lost", timeout=1.0) is None   # capture itself is fine
        time.sleep(3.0)
        est.hang_s = 0.0
        deadline = time.monotonic() + 8.0
        while p.stages["model"].stalls == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert p.stages["model"].stalls >= 1 and p.stages["model"].policy.total >= 1
        assert p.stages["depth"].stalls == 0     # the motion channel went on while the model hung
        n = p.stages["analysis"].rate.total
        time.sleep(1.5)
        assert p.stages["analysis"].rate.total > n   # a fresh model thread feeds analysis again
    finally:
        p.stop()


class _HangOnce(FailingEstimator):
    """One model call hangs `hang_s` (a stuck keyframe); the calls beside and after it are quick."""

    def __init__(self, hang_s):
        super().__init__()
        self.hang_once_s = hang_s
        self.threads_seen = set()

    def process(self, image, intrinsics):
        import threading

        self.threads_seen.add(threading.current_thread().name)
        if self.hang_once_s and self.calls >= 5:
            hang, self.hang_once_s = self.hang_once_s, 0.0
            self.calls += 1
            self.hung_at = time.monotonic()
            time.sleep(hang)
        return super().process(image, intrinsics)


def test_two_frames_in_flight_keep_depth_coming_while_one_keyframe_hangs(tmp_path):
    """[depth] frames_in_flight = 2: two model threads; a keyframe stuck in one leaves the other serving the
    next keyframes (one thread skips them as busy), items still reach analysis in time order, and the stuck
    one is given up as before."""
    est = _HangOnce(hang_s=4.0)
    s = settings_for(tmp_path, camera={"stall_timeout_s": 1.5, "frozen_after_s": 1.5},
                     depth={"keyframe_fps": 5.0, "frames_in_flight": 2})
    seen = []
    p, src, out = _start(tmp_path, estimator=est, settings=s, heartbeat_timeouts={"model": 2.0})

    class Tap:   # what the analysis thread is handed, in order
        def __init__(self, real):
            self.real = real

        def put(self, item, **kw):
            seen.append((item.captured, item.t, item.depth is not None))
            self.real.put(item, **kw)

        def __getattr__(self, name):
            return getattr(self.real, name)
    p.keyframes.core_q = Tap(p.keyframes.core_q)
    try:
        assert set(p.stages) >= {"model", "model2"} and p.models.jobs.maxsize == 2
        deadline = time.monotonic() + 10.0
        while est.hang_once_s and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not est.hang_once_s, "the hanging call never came"
        time.sleep(6.0)   # the 4 s hang, its give-up after the 2 s model heartbeat, and the burst after it
        assert p.keyframes.abandoned >= 1
        # Frames captured while the keyframe hung, before anything was given up or restarted, carry depth:
        # the other thread took the keyframes due meanwhile (5 per s). One model thread skips them all.
        during = [x for x in seen if est.hung_at + 0.3 < x[0] < est.hung_at + 1.8 and x[2]]
        assert len(during) >= 3, seen[-30:]
        ts = [t for _, t, _ in seen]
        assert ts == sorted(ts)               # time order, through the hang and its give-up
        assert est.threads_seen == {"nocturne-model", "nocturne-model2"}, est.threads_seen
        snap = p.snapshot()
        assert {"model", "model2"} <= set(snap["stages"])
    finally:
        p.stop()


def test_crash_looping_stage_is_rate_limited_then_a_fault_and_recovers(tmp_path):
    p, src, out = _start(tmp_path, restart_policy=dict(max_restarts=3, window_s=20.0, base_s=0.1,
                                                       max_backoff_s=0.2, slow_retry_s=1.0))
    try:
        time.sleep(1.0)
        src.mode = "crash"                   # a driver bug: RuntimeError escapes the capture loop
        ev = out.wait_for("fault", "capture-stage-failing", timeout=8.0)
        assert ev is not None, out.events
        assert p.stages["capture"].crashes >= 3
        assert out.wait_for("fault", "camera-lost", timeout=3.0)   # no frames meanwhile
        src.mode = None
        assert out.wait_for("fault_clear", "camera-lost", timeout=10.0)
        restarts = p.stages["capture"].policy.total
        time.sleep(2.0)
        assert p.stages["capture"].policy.total == restarts   # it stays up: no more restarts
    finally:
        p.stop()


class _HangingAnalyzer(MotionAnalyzer):
    hang_s = 0.0

    def process(self, t, depth, motion=None):
        if _HangingAnalyzer.hang_s:
            time.sleep(_HangingAnalyzer.hang_s)
            _HangingAnalyzer.hang_s = 0.0
        return super().process(t, depth, motion)


def test_hung_owner_thread_is_reported_directly_and_not_doubled(tmp_path):
    p, src, out = _start(tmp_path, analyzer=_HangingAnalyzer, heartbeat_timeouts={"analysis": 1.5})
    try:
        time.sleep(1.5)
        _HangingAnalyzer.hang_s = 5.0
        ev = out.wait_for("fault", "analysis-stalled", timeout=4.0)
        assert ev is not None and ev["source"] == "supervisor"
        pings = p.health.watchdog_pings
        time.sleep(1.5)
        assert not p.health.progress_ok and p.health.watchdog_pings == pings   # no WATCHDOG=1 while the owner is stuck
        assert out.wait_for("fault_clear", "analysis-stalled", timeout=8.0)
        time.sleep(1.5)
        assert p.health.progress_ok and p.health.watchdog_pings > pings
        assert p.stages["analysis"].stalls == 1
        assert p.stages["analysis"].policy.total == 0   # never a second thread inside the analyzer
    finally:
        p.stop()


class _SlowAnalyzer(MotionAnalyzer):
    def process(self, t, depth, motion=None):
        time.sleep(0.6)
        return super().process(t, depth, motion)


def test_cpu_overload_from_queue_drops_and_disk_full(tmp_path):
    s = settings_for(tmp_path, general={"min_free_mb": 1e12}, depth={"keyframe_fps": 10.0})
    p, src, out = _start(tmp_path, analyzer=_SlowAnalyzer, settings=s)
    p.health.overload_warmup_s = 1.0
    try:
        assert out.wait_for("fault", "disk-full", timeout=3.0)
        assert out.wait_for("fault", "cpu-overload", timeout=12.0), p.snapshot()["queues"]
        assert p.core_q.drops.total > 0
    finally:
        p.stop()


def test_restart_policy_backs_off_and_limits():
    pol = RestartPolicy(max_restarts=5, window_s=60.0, base_s=0.5, max_backoff_s=8.0, slow_retry_s=30.0)
    delays = []
    for i in range(6):
        delays.append(pol.next_delay(100.0 + i))
        pol.record(100.0 + i)
    assert delays == [0.0, 1.0, 2.0, 4.0, 8.0, 30.0]
    assert pol.failing(106.0) and not pol.failing(170.0)


def test_check_stage_restarts_a_crashed_thread():
    runs = []

    def body(stage, gen):
        runs.append(gen)
        if len(runs) == 1:
            raise RuntimeError("boom")
        while stage.running(gen):
            stage.beat()
            stage.stop_event.wait(0.05)
    st = Stage("t", body, 1.0)
    st.start()
    time.sleep(0.2)
    assert st.crashes == 1 and not st.alive
    assert check_stage(st, time.monotonic()) == "restarted"
    time.sleep(0.2)
    assert st.alive and runs == [1, 2]
    assert st.stop(1.0)


def test_an_analyzer_that_cannot_be_built_is_a_fault_published_by_the_supervisor(tmp_path):
    def broken(settings, intrinsics):
        raise RuntimeError("analyzer bug")
    p, _src, out = _start(tmp_path, analyzer=broken, restart_policy={"max_restarts": 3, "window_s": 20.0,
                                                                     "base_s": 0.1, "max_backoff_s": 0.2})
    try:
        ev = out.wait_for("fault", "analysis-stalled", timeout=6.0)
        assert ev is not None and ev["state"] == "FAULT" and p.stages["analysis"].crashes >= 1
        time.sleep(3.0)
        assert p.stages["analysis"].crashes >= 3 and p.stages["analysis"].policy.failing(time.monotonic())
        assert out.wait_for("fault_clear", "analysis-stalled", timeout=0.1) is None   # it stays raised
    finally:
        p.stop()
