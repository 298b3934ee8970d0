"""Privacy by content: nothing the daemon writes or sends resembles the camera's grey frames.

A dtype check passes any float array, including a float copy of a camera frame. Here the daemon runs on a
night of grey frames whose texture is independent of the depth (a fresh speckle pattern every frame, with a
weak depth shading as an IR lamp gives), and every array in every file it wrote, every event it handed its
outputs, its status snapshots (what HTTP /data serves) and every MQTT message a subscriber on `#` of a real
broker received (any dtype, any scale; resized to the frame's size) is correlated with every grey frame. The threshold is
measured, not guessed: the true depth frames' own correlation with the grey frames, plus a margin. The same
check run with an estimator that returns a scaled copy of the image finds it.
"""

import json
import time

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from appliance.depth.session import DepthFrame
from appliance.outputs.eventlog import EventLogOutput
from appliance.pipeline import Pipeline
from tools.mosquitto import Broker, Subscriber
from tests.helpers.pipeline import INTR, BedScene, FaultySource, ListOutput, MotionAnalyzer, settings_for

MARGIN = 0.15


class TexturedNight(BedScene):
    """BedScene's depth; grey frames = 90 + weak depth shading + a fresh speckle texture (independent of depth)."""

    def __init__(self, **kw):
        super().__init__(gray=False, **kw)
        self.tex_rng = np.random.default_rng(7)
        self.frames = []          # (grey, depth) in render order
        self.by_key = {}

    def __call__(self, t):
        depth, _ = super().__call__(t)
        with self.lock:
            tex = gaussian_filter(self.tex_rng.normal(0, 1, depth.shape), 1.2)
        tex *= 40 / tex.std()
        grey = np.clip(90 + 60 * (2.0 - depth) + tex, 0, 255).astype(np.uint8)
        with self.lock:
            self.frames.append((grey, depth.copy()))
            self.by_key[grey.tobytes()] = depth
        return depth, grey

    def true_depth(self, image):
        with self.lock:
            return self.by_key[np.ascontiguousarray(image).tobytes()]


class _MetricWholeFrame:
    """What a metric, fixed-size model on the whole frame answers to the daemon (`daemon.interfaces.Estimator`)."""

    ready = True
    bed_plane = None
    dynamic = False
    default_hw = input_hw = None

    def calibrate(self, image, intrinsics, distance_m):
        """A metric model needs no calibration."""

    def set_roi(self, roi, bed_mask=None, input_hw=None):
        """The whole frame is always used."""


class TrueDepthEstimator(_MetricWholeFrame):
    """A depth stage that knows the scene: returns the true depth of the frame it is given (depth-derived only)."""

    def __init__(self, scene):
        self.scene = scene

    def process(self, image, intrinsics):
        return DepthFrame(np.asarray(self.scene.true_depth(image), np.float32).copy(), intrinsics)


class CopyingEstimator(_MetricWholeFrame):
    """A leaking stand-in: 'depth' that is a scaled copy of the grey image (as the tests' old stand-in was)."""

    def process(self, image, intrinsics):
        return DepthFrame((1.8 + (image.astype(np.float32) - 100.0) / 400.0).astype(np.float32), intrinsics)


class Recorder(ListOutput):
    """Keeps every event handed to the outputs, serialised as for the wire (JSON), to inspect their content;
    the test adds the daemon's status snapshots (what HTTP /data and the status file are made from)."""

    def __init__(self):
        super().__init__("recorder")
        self.payloads = []

    def publish(self, event):
        super().publish(event)
        self.payloads.append(json.dumps(event, default=str))


def _arrays_in_json(obj, out, where):
    """Numeric arrays in a JSON value: every list of numbers (1-D), and rectangular lists of them (2-D)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _arrays_in_json(v, out, f"{where}.{k}")
    elif isinstance(obj, list):
        if obj and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in obj):
            out.append((where, np.asarray(obj, dtype=np.float64)))
        elif obj and all(isinstance(x, list) for x in obj):
            try:
                a = np.asarray(obj, dtype=np.float64)
                if a.ndim >= 2:
                    out.append((where, a))
                    return
            except (ValueError, TypeError):
                pass
        for i, v in enumerate(obj):
            if isinstance(v, (dict, list)):
                _arrays_in_json(v, out, f"{where}[{i}]")


def collect_arrays(state_dir, payloads):
    """(where, ndarray) for every array in the files under `state_dir` and in the JSON `payloads`."""
    found = []
    for p in sorted(state_dir.rglob("*")):
        if not p.is_file():
            continue
        if p.suffix == ".npy":
            try:
                found.append((str(p), np.load(p, allow_pickle=False)))
            except ValueError:
                pass          # a writer stopped between create and header: no array in it
            continue
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                found.extend((f"{p}:{k}", z[k]) for k in z.files)
            continue
        text = p.read_bytes()
        for i, line in enumerate(text.splitlines()):
            try:
                _arrays_in_json(json.loads(line), found, f"{p}:{i + 1}")
            except (ValueError, UnicodeDecodeError):
                continue
        try:
            _arrays_in_json(json.loads(text), found, str(p))
        except (ValueError, UnicodeDecodeError):
            pass
        # Raw bytes as an image: a uint8 dump would be read back at the frame's size.
        n = INTR.width * INTR.height
        if len(text) >= n:
            found.append((f"{p}:bytes", np.frombuffer(text[: (len(text) // n) * n], np.uint8).reshape(-1, INTR.height,
                                                                                                       INTR.width)))
    for i, payload in enumerate(payloads):
        _arrays_in_json(json.loads(payload), found, f"payload[{i}]")
    return found


def _planes(a, limit=64):
    """2-D planes of an array as images: its last two axes (evenly chosen slices), or a flat frame-sized vector."""
    a = np.asarray(a)
    if a.dtype.kind not in "biuf" or a.size < 16:
        return []
    if a.ndim == 1:
        n = INTR.width * INTR.height
        return [a[k * n:(k + 1) * n].reshape(INTR.height, INTR.width) for k in range(min(a.size // n, limit))]
    planes = a.reshape(-1, *a.shape[-2:])
    idx = np.unique(np.linspace(0, len(planes) - 1, min(limit, len(planes))).astype(int))
    return [planes[i] for i in idx if min(planes[i].shape) >= 2]


def max_correlation(arrays, greys):
    """Largest |Pearson r| between any plane (resized to the frames' size) and any grey frame, and where."""
    g = np.stack([x.astype(np.float64).ravel() for x in greys])
    g = (g - g.mean(1, keepdims=True)) / g.std(1, keepdims=True)
    h, w = greys[0].shape
    best = (0.0, None)
    for where, a in arrays:
        for plane in _planes(a):
            p = np.nan_to_num(plane.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            p = cv2.resize(p, (w, h), interpolation=cv2.INTER_AREA if p.shape[0] > h else cv2.INTER_LINEAR)
            v = p.astype(np.float64).ravel()
            if v.std() == 0:
                continue
            r = float(np.max(np.abs(g @ ((v - v.mean()) / v.std())) / v.size))
            if r > best[0]:
                best = (r, where)
    return best


def _night(tmp_path, make_estimator):
    """The night through the daemon with its event log and a real MQTT output (a real broker, a subscriber on
    every topic); returns the scene, the recorder (events, status snapshots and every MQTT message) and the alarm."""
    from appliance.outputs.mqtt import MqttOutput

    scene = TexturedNight(seizure=(3.0, 12.0))
    broker = Broker(tmp_path / "broker").start()
    sub = Subscriber(broker, ["#"])
    s = settings_for(tmp_path, depth={"keyframe_fps": 5.0},
                     mqtt={"enabled": True, "host": broker.host, "port": broker.port, "heartbeat_s": 1.0})
    src = FaultySource(scene, fps=10.0, speed=4.0)
    rec = Recorder()
    log = EventLogOutput(tmp_path / "state" / "events.jsonl")
    mqtt = MqttOutput(s.mqtt, state_dir=tmp_path / "state")
    p = Pipeline(s, source=src, analyzer_factory=MotionAnalyzer, outputs=[rec, log, mqtt], speed=4.0,
                 estimator=make_estimator(scene))
    try:
        alarm = _run_night(p, rec)
        sub.wait_for(lambda msgs: any('"alarm"' in m[2] for m in msgs), 10)
        rec.mqtt = sub.messages()
    finally:
        sub.close()
        broker.stop()
    for topic, _retained, payload in rec.mqtt:
        try:
            json.loads(payload)
            rec.payloads.append(payload)
        except ValueError:
            rec.payloads.append(json.dumps({"topic": topic, "text": payload}))
    return scene, rec, alarm


def _run_night(p, rec):
    p.start()
    try:
        end = time.monotonic() + 20.0
        while time.monotonic() < end and rec.wait_for("alarm", timeout=0.5) is None:
            rec.payloads.append(json.dumps(p.snapshot(), default=str))
        alarm = rec.wait_for("alarm", timeout=0.1)
        for _ in range(5):  # the clip's post-roll (5 s of source time at 4x)
            time.sleep(0.5)
            rec.payloads.append(json.dumps(p.snapshot(), default=str))
    finally:
        p.stop()
    return alarm


@pytest.fixture(scope="module")
def honest(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("honest")
    return tmp, _night(tmp, TrueDepthEstimator)


def _threshold(scene):
    greys = [g for g, _ in scene.frames]
    depths = [("true depth", np.stack([d for _, d in scene.frames[::5]]))]
    baseline, _ = max_correlation(depths, greys)
    return baseline, baseline + MARGIN


def test_nothing_written_or_sent_resembles_the_camera_frames(honest):
    tmp, (scene, rec, alarm) = honest
    assert alarm is not None, "the night must alarm (so that clips, events and payloads exist)"
    baseline, threshold = _threshold(scene)
    # The grey frames are mostly texture: true depth explains little of them, a copy explains all.
    assert 0.05 < baseline < 0.7, baseline
    arrays = collect_arrays(tmp / "state", rec.payloads)
    assert any(where.endswith("depth.npy") for where, _ in arrays), [w for w, _ in arrays][:20]
    assert len(rec.payloads) > 5 and any('"alarm"' in x for x in rec.payloads)
    topics = {t.rsplit("/", 1)[-1] for t, _, _ in rec.mqtt}
    assert {"state", "event", "availability"} <= topics, topics
    r, where = max_correlation(arrays, [g for g, _ in scene.frames])
    assert r <= threshold, f"{where} correlates with a camera frame: |r| = {r:.3f} > {threshold:.3f}"


def test_the_check_finds_an_estimator_that_returns_a_scaled_copy_of_the_image(honest, tmp_path):
    _, (honest_scene, _, _) = honest
    _, threshold = _threshold(honest_scene)
    scene, rec, _alarm = _night(tmp_path, lambda scene: CopyingEstimator())
    arrays = collect_arrays(tmp_path / "state", rec.payloads)
    r, where = max_correlation(arrays, [g for g, _ in scene.frames])
    assert r > threshold and r > 0.95, (r, where)
    assert where.endswith("depth.npy"), where
