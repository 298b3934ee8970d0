"""The daemon in-process: alarm end to end, sequence numbers, commands, outputs, status, clips, privacy, shutdown."""

import json
import queue
import threading
import time

import numpy as np
import pytest

from appliance.daemon import DepthItem, DropQueue, Pipeline, Sequencer
from appliance.outputs.eventlog import EventLogOutput, read_events
from tests.helpers.pipeline import (
    INTR,
    BedScene,
    FailingEstimator,
    FaultySource,
    ListOutput,
    MotionAnalyzer,
    settings_for,
)


def _pipeline(tmp_path, scene=None, speed=4.0, outputs=None, estimator=None, **kw):
    s = settings_for(tmp_path, **kw)
    src = FaultySource(scene or BedScene(seizure=(3.0, 12.0)), fps=10.0, speed=speed)
    out = ListOutput()
    log = EventLogOutput(tmp_path / "state" / "events.jsonl")
    p = Pipeline(s, source=src, analyzer_factory=MotionAnalyzer, outputs=outputs or [out, log], speed=speed,
                 estimator=estimator)
    return p, src, out


def _threads():
    return {t for t in threading.enumerate() if t.name.startswith("nocturne-")}


def test_seizure_raises_warning_then_alarm_with_seq_wall_clip_log_status_and_stops_fast(tmp_path):
    before = _threads()
    p, src, out = _pipeline(tmp_path)
    p.start()
    alarm = out.wait_for("alarm", timeout=15.0)
    assert alarm is not None, out.events
    assert out.wait_for("warning", timeout=0.1)["seq"] < alarm["seq"]
    assert alarm["kind"] == "tonic-clonic" and alarm["state"] == "ALARM" and alarm["wall"].endswith("Z")
    assert 3.0 <= alarm["t"] <= 12.0
    time.sleep(2.0)   # post_s of the clip (5 s of source time at 4x)
    t0 = time.monotonic()
    p.stop()
    assert time.monotonic() - t0 < 5.0
    assert not (_threads() - before), _threads() - before
    seqs = [e["seq"] for e in out.events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    logged = read_events(tmp_path / "state" / "events.jsonl")
    assert [e["seq"] for e in logged] == seqs
    status = json.loads((tmp_path / "state" / "status.json").read_text())
    assert status["state"] == "ALARM" and status["last_alarm"]["seq"] == alarm["seq"]
    assert set(status["stages"]) == {"bus", "analysis", "depth", "capture"}
    assert status["stages"]["analysis"]["processed"] > 20
    clips = list((tmp_path / "state" / "clips").iterdir())
    assert len(clips) == 1
    meta = json.loads((clips[0] / "meta.json").read_text())
    assert meta["complete"] and meta["trigger"]["event"] == "warning"


def test_sequence_numbers_survive_a_restart(tmp_path):
    seq = Sequencer(tmp_path / "seq.json")
    assert [seq.next(), seq.next()] == [1, 2]
    assert Sequencer(tmp_path / "seq.json").next() == 3
    (tmp_path / "seq.json").write_text("{torn")
    assert Sequencer(tmp_path / "seq.json").next() > 3   # never reuse numbers a consumer has seen


def test_commands_from_an_output_are_applied_once_and_published(tmp_path):
    p, src, out = _pipeline(tmp_path)
    p.start()
    try:
        assert out.wait_for("alarm", timeout=15.0)
        p.command({"cmd": "ack", "source": "mqtt"})
        ack = out.wait_for("ack", timeout=5.0)
        assert ack is not None and ack["source"] == "mqtt" and ack["state"] != "ALARM"
        p.command({"cmd": "test", "source": "cli"})
        assert out.wait_for("test", timeout=5.0)
    finally:
        p.stop()
    assert len([e for e in out.events if e["event"] == "ack"]) == 1


def test_unhealthy_output_raises_its_fault_and_clears_it(tmp_path):
    mqtt_like = ListOutput(name="mqtt")
    out = ListOutput()
    p, src, _ = _pipeline(tmp_path, scene=BedScene(seizure=None), outputs=[out, mqtt_like])
    p.start()
    try:
        time.sleep(1.5)
        mqtt_like.ok = False
        ev = out.wait_for("fault", "broker-unreachable", timeout=5.0)
        assert ev is not None and ev["state"] == "FAULT"
        assert mqtt_like.wait_for("fault", "broker-unreachable", timeout=2.0)   # the output hears it too
        mqtt_like.ok = True
        assert out.wait_for("fault_clear", "broker-unreachable", timeout=5.0)
    finally:
        p.stop()


def test_drop_queue_drops_oldest_and_counts():
    q = DropQueue(2)
    for i in range(5):
        q.put(i)
    assert [q.get(0.1), q.get(0.1)] == [3, 4]
    assert q.drops.total == 3 and q.puts.total == 5
    with pytest.raises(queue.Empty):
        q.get(0.05)
    q = DropQueue(2, expendable=lambda item: item[1] is None)   # core_q: motion-only items go first
    q.put((1, "depth"))
    q.put((2, None))
    q.put((3, None))
    q.put((4, "depth"))
    assert [q.get(0.1), q.get(0.1)] == [(1, "depth"), (4, "depth")]


def test_drop_queue_wake_ends_a_wait_without_losing_an_item():
    q = DropQueue(2)
    waited = []

    def consumer():
        t0 = time.monotonic()
        try:
            q.get(5.0)
        except queue.Empty:
            waited.append(time.monotonic() - t0)
    th = threading.Thread(target=consumer)
    th.start()
    time.sleep(0.2)
    q.wake()
    th.join(2.0)
    assert not th.is_alive() and waited and waited[0] < 2.0, waited   # not the 5 s timeout
    q.wake()
    q.put("frame")
    assert q.get(0.1) == "frame"       # a wake never hides an item
    with pytest.raises(queue.Empty):   # and is used up by the get it ended
        q.get(0.05)


class _SlowModel(FailingEstimator):
    delay_s = 0.15

    def process(self, image, intrinsics):
        time.sleep(self.delay_s)
        return super().process(image, intrinsics)


def test_a_keyframe_goes_on_when_its_depth_is_in_not_with_the_next_camera_frame(tmp_path):
    """With a 1 frame/s camera the next frame is 1 s away: the model thread wakes the depth thread, so the
    keyframe reaches analysis about one model call after capture (the depth thread's own poll is 0.5 s)."""
    s = settings_for(tmp_path, depth={"keyframe_fps": 1.0})
    src = FaultySource(BedScene(seizure=None, gray=True), fps=1.0)
    p = Pipeline(s, source=src, analyzer_factory=MotionAnalyzer, outputs=[ListOutput()], estimator=_SlowModel())
    delays = []
    real_put = p.core_q.put

    def spy(item, **kw):
        if item.depth is not None:
            delays.append(time.monotonic() - item.captured)
        real_put(item, **kw)
    p.core_q.put = spy
    p.start()
    try:
        end = time.monotonic() + 12.0
        while len(delays) < 4 and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        p.stop()
    assert len(delays) >= 4, delays
    # One model call is 0.15 s; waiting for the poll or the next frame would be >= 0.5 s.
    assert sorted(delays)[len(delays) // 2] < 0.4, delays


def test_model_threads_follow_frames_in_flight_up_to_the_threads(tmp_path):
    """[depth] frames_in_flight (default 2) model threads, but never more than [depth] threads: 1 is one core."""
    def threads_of(**depth):
        p = Pipeline(settings_for(tmp_path, depth=depth), source=FaultySource(BedScene(seizure=None, gray=True)),
                     analyzer_factory=MotionAnalyzer, outputs=[ListOutput()], estimator=FailingEstimator())
        return p.models.threads, p.models.jobs.maxsize
    assert threads_of() == (2, 2)
    assert threads_of(threads=1) == (1, 1)
    assert threads_of(frames_in_flight=1) == (1, 1)
    assert threads_of(threads=4, frames_in_flight=3) == (3, 3)


def test_depth_item_refuses_anything_but_floating_point_data():
    DepthItem(0.0, np.zeros((4, 4), np.float32), INTR)
    with pytest.raises(TypeError, match="depth-derived data only"):
        DepthItem(0.0, np.zeros((48, 64), np.uint8), INTR)
    with pytest.raises(TypeError):
        DepthItem(0.0, np.zeros((48, 64), np.float32), INTR, motion=np.zeros((48, 64, 3), np.uint8))


def test_no_camera_image_passes_the_depth_stage_or_reaches_the_disk(tmp_path):
    """Camera frames (grey) through the model path: only float depth reaches analysis; no file holds an image."""
    scene = BedScene(seizure=(3.0, 12.0), gray=True)
    p, src, out = _pipeline(tmp_path, scene=scene, estimator=FailingEstimator())
    seen = []
    real_put = p.core_q.put

    def spy(item, **kw):  # observe (not replace) what crosses depth -> analysis
        seen.append(item)
        real_put(item, **kw)
    p.core_q.put = spy
    images = []
    real_render = scene.__call__

    class Tap:
        def __call__(self, t):
            d, g = real_render(t)
            images.append(g)
            return d, g
    src.inner.render = Tap()
    p.start()
    try:
        assert out.wait_for("alarm", timeout=15.0), ("the model path must still detect the seizure",
                                                 p.stages["depth"].last_error)
        time.sleep(2.0)
    finally:
        p.stop()
    assert seen and all(isinstance(i, DepthItem) for i in seen)
    assert any(i.motion is not None for i in seen)   # the camera-rate motion channel ran on the images
    assert any(i.depth is not None for i in seen) and any(i.depth is None for i in seen)   # keyframes only
    ts = [i.t for i in seen]
    assert ts == sorted(ts) and len(set(ts)) == len(ts)   # model results waited their turn: time order

    def arrays(obj, depth=0):
        if isinstance(obj, np.ndarray):
            yield obj
        elif depth < 3 and hasattr(obj, "__dict__"):
            for v in vars(obj).values():
                yield from arrays(v, depth + 1)
    for item in seen:
        for a in arrays(item):
            assert a.dtype.kind == "f", (a.dtype, a.shape)    # no uint8 picture of any shape
    written = [f for f in (tmp_path / "state").rglob("*") if f.is_file()]
    assert any(f.name == "depth.npy" for f in written)        # a clip was written (depth only)
    probes = [bytes(images[i][20, :]) for i in range(0, len(images), max(1, len(images) // 20))]
    for f in written:
        assert f.name != "gray.npy"
        if f.suffix == ".npy":
            assert np.load(f, mmap_mode="r").dtype.kind == "f", f
        data = f.read_bytes()
        assert not any(probe in data for probe in probes), f"{f} contains camera image bytes"


def test_status_command_reads_the_running_daemons_status(tmp_path, capsys):
    from appliance.cli import main
    p, src, out = _pipeline(tmp_path, scene=BedScene(seizure=None))
    p.start()
    try:
        time.sleep(2.0)
        rc = main(["status", "--state-dir", str(tmp_path / "state"), "--json"])
        st = json.loads(capsys.readouterr().out)
        assert rc == 0 and st["running"] and st["status"]["state"] == "OK"
        assert st["status"]["stages"]["capture"]["rate_hz"] > 5
        rc = main(["status", "--state-dir", str(tmp_path / "state")])
        text = capsys.readouterr().out
        assert rc == 0 and "state      OK" in text and "analysis" in text and "drops" in text
    finally:
        p.stop()
    time.sleep(0.1)
    (tmp_path / "state" / "status.json").write_text(
        (tmp_path / "state" / "status.json").read_text().replace('"updated": "20', '"updated": "19'))
    assert main(["status", "--state-dir", str(tmp_path / "state")]) == 3   # stale: not running
    assert "NOT running" in capsys.readouterr().out


def test_sd_notify_sends_datagrams_and_reads_the_watchdog_interval(tmp_path):
    import os
    import socket

    from appliance.sdnotify import Notifier
    path = str(tmp_path / "n.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(1.0)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert n.ready("up") and n.watchdog() and n.status("OK; faults none") and n.stopping()
    got = [s.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1\nSTATUS=up", "WATCHDOG=1", "STATUS=OK; faults none", "STOPPING=1"]
    n.close()
    assert not Notifier({}).enabled and not Notifier({}).watchdog()     # outside systemd: a no-op
    assert Notifier({"NOTIFY_SOCKET": "@abstract"}).address == "\0abstract"
    assert Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}).watchdog() is False   # never raises
