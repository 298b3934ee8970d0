"""nocturne-depth/1 camera-rate motion stream: round trip, crash safety, old readers, malformed files, privacy."""

import dataclasses
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from appliance.errors import RecordingError
from appliance.motion import FlowField
from appliance.recording import Intrinsics, RecordingWriter, open_recording
from appliance.replay import merged_order, replay_recording

from .conftest import ROOT

INTR = Intrinsics.from_fov(32, 24, 70.0)
GRID = (12, 16)            # flow grid h, w
PRE_MOTION_COMMIT = "e9c0f66"   # the last commit whose reader knew nothing of the motion stream


def field(i, rng, fps=25.0):
    """A FlowField like the tracker's: every 5th frame gated (NaN flow, a reason), the rest valid."""
    t = i / fps
    if i % 5 == 4:
        return FlowField(t, 1.0 / fps, np.full((*GRID, 2), np.nan, np.float32), 0.5, False, "photometric jump",
                         1.31 + i * 1e-3, 0.25)
    flow = (rng.standard_normal((*GRID, 2)) * 40.0).astype(np.float32)
    flow[0, 0] = [1e-3, -3e4]        # tiny and large values: float16 keeps the relative precision
    return FlowField(t, 1.0 / fps, flow, 0.5, True, "", 1.0 + i * 1e-4, 0.6 + i * 1e-3)


def make(path, n_motion=50, depth_every=8, flow_dtype=np.float16, grid_intrinsics=None):
    """Depth at 25/8 fps and motion at 25 fps on one clock (a keyframe shares its flow field's time)."""
    rng = np.random.default_rng(0)
    fields = []
    with RecordingWriter(path, INTR, 25.0 / depth_every, flow_dtype=flow_dtype) as w:
        for i in range(n_motion):
            f = field(i, rng)
            fields.append(f)
            if i % depth_every == 0:
                w.append(f.t, np.full((24, 32), 2.0 + 0.01 * i, np.float32))
            w.append_motion(f.t, f, grid_intrinsics=grid_intrinsics if i == 0 else None, fps=25.0)
    return path, fields


def same_field(a, b, exact=True):
    for f in dataclasses.fields(FlowField):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "flow":
            assert y.dtype == np.float32 and x.shape == y.shape
            assert np.array_equal(np.isnan(x), np.isnan(y))
            if exact:
                assert np.array_equal(x, y, equal_nan=True)
            else:   # float16: round to nearest, relative error <= 2^-11
                ok = np.isfinite(x)
                assert np.all(np.abs(y[ok] - x[ok]) <= np.abs(x[ok]) * 2.0 ** -11)
                assert np.array_equal(y, x.astype(np.float16).astype(np.float32), equal_nan=True)
        else:
            assert type(x) is type(y) and x == y, (f.name, x, y)


@pytest.mark.parametrize("flow_dtype, exact", [(np.float32, True), (np.float16, False)])
def test_round_trip_rebuilds_the_flow_fields(tmp_path, flow_dtype, exact):
    grid = Intrinsics.from_fov(GRID[1], GRID[0], 70.0)
    p, fields = make(tmp_path / "r", flow_dtype=flow_dtype, grid_intrinsics=grid)
    rec = open_recording(p)
    m = rec.motion
    assert rec.complete and len(rec) == 7 and len(m) == 50
    assert isinstance(m.flow, np.memmap) and m.flow.dtype == flow_dtype and m.flow.shape == (50, *GRID, 2)
    assert m.t.dtype == np.float64 and np.array_equal(m.t, [f.t for f in fields])
    assert (m.width, m.height, m.scale) == (16, 12, 0.5) and m.intrinsics == grid
    assert rec.meta["motion"]["camera_width"] == 32 and rec.meta["motion"]["frames"] == 50
    for i, t, g in m.iter_fields():
        assert t == fields[i].t
        same_field(fields[i], g, exact)
    assert not m.field(4).valid and m.field(4).reason == "photometric jump"
    assert rec.streams == ()           # not a per-depth-frame stream
    # Every file is floating point, as all depth-derived data on disk (the privacy checks rely on it).
    assert {np.load(f, mmap_mode="r").dtype.kind for f in (p / "motion").glob("*.npy")} == {"f"}
    assert json.loads((p / "motion" / "strings.json").read_text()) == {"reason": ["", "photometric jump"]}


def test_camera_intrinsics_give_the_grid_intrinsics(tmp_path):
    from appliance.motion import grid_intrinsics

    cam = Intrinsics.from_fov(64, 48, 70.0)
    w = RecordingWriter(tmp_path / "r", INTR, 3.0)
    w.append(0.0, np.full((24, 32), 2.0))
    w.append_motion(0.0, field(0, np.random.default_rng(0)), camera_intrinsics=cam)
    w.close()
    m = open_recording(tmp_path / "r").motion
    assert m.camera_intrinsics == cam and m.intrinsics == grid_intrinsics(cam, 16, 12)
    _edit_meta(tmp_path / "r", lambda d: d["camera"].pop("width"))
    with pytest.raises(RecordingError, match=r"'motion.camera'.*width, height"):
        open_recording(tmp_path / "r")


def test_merged_order_pairs_equal_times_like_the_daemon():
    assert merged_order(np.array([0.0, 0.32]), np.array([0.0, 0.04, 0.32, 0.36])) == \
        [(0, 0), (None, 1), (1, 2), (None, 3)]
    assert merged_order(np.array([0.5]), np.array([0.1])) == [(None, 0), (0, None)]


def test_recording_without_motion_reads_as_before(tmp_path):
    with RecordingWriter(tmp_path / "r", INTR, 10.0) as w:
        for i in range(5):
            w.append(i / 10, np.full((24, 32), 2.0, np.float32))
    rec = open_recording(tmp_path / "r")
    assert rec.motion is None and "motion" not in rec.meta and rec.streams == ()
    assert sorted(os.listdir(tmp_path / "r")) == ["depth.npy", "meta.json", "t.npy"]


def _old_reader(tmp_path):
    """`appliance/recording.py` as it was before the motion stream existed (from git history)."""
    out = subprocess.run(["git", "show", f"{PRE_MOTION_COMMIT}:appliance/recording.py"], check=False,
                         cwd=ROOT, capture_output=True, timeout=30)
    if out.returncode != 0:
        pytest.skip(f"needs the git history (commit {PRE_MOTION_COMMIT}): {out.stderr.decode()[:200]}")
    src = tmp_path / "recording_old.py"
    src.write_bytes(out.stdout)
    spec = importlib.util.spec_from_file_location("appliance._recording_old", src)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_old_reader_ignores_the_motion_stream(tmp_path):
    old = _old_reader(tmp_path)
    assert "def append_motion" not in (tmp_path / "recording_old.py").read_text()
    p, _ = make(tmp_path / "r")
    rec_old, rec = old.open_recording(p), open_recording(p)
    assert len(rec_old) == len(rec) == 7 and rec_old.streams == ()
    assert np.array_equal(rec_old.t, rec.t)
    assert all(np.array_equal(a, b, equal_nan=True) for (_, _, a), (_, _, b) in
               zip(rec_old.iter_frames(), rec.iter_frames()))
    assert rec_old.meta["motion"]["format"] == "nocturne-motion/1"   # an unknown key, kept and ignored
    # Killed mid-stream: the old reader still recovers every whole depth frame.
    meta = json.loads((p / "meta.json").read_text())
    meta["complete"] = False
    (p / "meta.json").write_text(json.dumps(meta))
    with open(p / "motion" / "flow.npy", "r+b") as fh:
        fh.truncate(os.path.getsize(p / "motion" / "flow.npy") - 100)
    assert len(old.open_recording(p)) == 7 and len(open_recording(p).motion) == 49


def test_depth_only_paths_ignore_the_motion_stream(tmp_path):
    """Replay with use_motion=False sees exactly a depth-only recording."""
    p, _ = make(tmp_path / "r", n_motion=200)
    plain = tmp_path / "plain"
    shutil.copytree(p, plain)
    shutil.rmtree(plain / "motion")
    meta = json.loads((plain / "meta.json").read_text())
    del meta["motion"]
    (plain / "meta.json").write_text(json.dumps(meta))
    a = replay_recording(p, use_motion=False, progress=False)
    b = replay_recording(plain, progress=False)
    assert a.frames == b.frames == 25 and a.trace == b.trace and a.events == b.events
    c = replay_recording(p, progress=False)
    assert c.frames == 200      # 25 keyframes share their time with a motion frame: 200 calls


def test_writer_refuses_images_and_a_new_grid(tmp_path):
    w = RecordingWriter(tmp_path / "r", INTR, 3.0)
    w.append(0.0, np.full((24, 32), 2.0))
    rng = np.random.default_rng(1)
    f = field(0, rng)
    with pytest.raises(RecordingError, match="floating-point"):   # an image disguised as a flow field
        w.append_motion(0.0, dataclasses.replace(f, flow=np.zeros((*GRID, 2), np.uint8)))
    with pytest.raises(RecordingError, match="FlowField"):
        w.append_motion(0.0, np.zeros((*GRID, 2), np.float32))
    with pytest.raises(RecordingError, match="cannot be stored"):
        w.append_motion(0.0, FlowField(0.0, 0.04, f.flow, 0.5, True, "", np.zeros((4, 4), np.uint8), 0.5))
    w.append_motion(0.0, f)
    with pytest.raises(RecordingError, match="new flow grid"):
        w.append_motion(0.04, dataclasses.replace(f, flow=np.zeros((24, 32, 2), np.float32)))
    with pytest.raises(RecordingError, match="not after"):
        w.append_motion(0.0, f)
    w.append_motion(0.04, field(1, rng))
    w.close()
    assert len(open_recording(tmp_path / "r").motion) == 2
    with pytest.raises(RecordingError, match="camera image"):
        RecordingWriter(tmp_path / "g", INTR, 10, streams={"gray": ((24, 32), np.uint8)})


def _edit_meta(p, fn):
    meta = json.loads((p / "meta.json").read_text())
    fn(meta["motion"]) if "motion" in meta else None
    (p / "meta.json").write_text(json.dumps(meta))


def _set(key, value):
    return lambda p: _edit_meta(p, lambda m: m.__setitem__(key, value))


@pytest.mark.parametrize("mutate, needles", [
    (_set("format", "nocturne-motion/9"), ["meta.json", "'motion.format'", "nocturne-motion/9"]),
    (_set("width", 15), ["motion/flow.npy", "(N, 12, 15, 2)", "'motion.width'"]),
    (_set("height", "tall"), ["meta.json", "'motion.height'", "'tall'"]),
    (_set("scale", -1), ["meta.json", "'motion.scale'", "-1"]),
    (_set("frames", 49), ["motion/t.npy", "50 frames", "'motion.frames' says 49"]),
    (_set("fields", [1]), ["meta.json", "'motion.fields'", "[1]"]),
    (_set("intrinsics", {"fx": 1}), ["meta.json", "'motion.intrinsics'"]),
    (lambda p: _edit_meta(p, lambda m: m["fields"]["gain"].__setitem__("dtype", "<f4")),
     ["motion/gain.npy", "dtype float64", "'motion.fields.gain' says float32"]),
    (lambda p: (p / "motion" / "valid.npy").unlink(), ["motion/valid.npy", "missing"]),
    (lambda p: _edit_meta(p, lambda m: m["fields"]["valid"].update(dtype="|b1")),
     ["meta.json", "'motion.fields.valid'", "floating point"]),
    (lambda p: _edit_meta(p, lambda m: m["fields"]["gain"].update(kind="picture")),
     ["meta.json", "'motion.fields.gain'", "kind"]),
    (lambda p: (p / "motion" / "strings.json").unlink(), ["motion/strings.json", "missing"]),
    (lambda p: (p / "motion" / "strings.json").write_text('{"reason": [1]}'),
     ["motion/strings.json", "'reason'", "list of strings"]),
    (lambda p: (p / "motion" / "strings.json").write_text('{"reason": [""]}'),
     ["motion/reason.npy", "[4] = 1.0", "not an index", "1 strings"]),
    (lambda p: shutil.rmtree(p / "motion"), ["motion", "missing", "describes a motion stream"]),
    (lambda p: (p / "motion" / "flow.npy").write_bytes(b"garbage"), ["motion/flow.npy", "not an .npy file"]),
    (lambda p: np.save(p / "motion" / "flow.npy", np.zeros((50, 12, 16, 2), np.int16)),
     ["motion/flow.npy", "dtype int16"]),
    (lambda p: np.save(p / "motion" / "t.npy", np.arange(49) / 25.0), ["motion/flow.npy", "50 frames",
                                                                        "motion/t.npy has 49"]),
    (lambda p: np.save(p / "motion" / "t.npy", np.r_[np.arange(25), np.arange(25)] / 25.0),
     ["motion/t.npy", "not strictly increasing", "t[25]"]),
    (lambda p: np.save(p / "motion" / "t.npy", np.r_[np.arange(49) / 25.0, np.nan]),
     ["motion/t.npy", "t[49]", "not finite"]),
])
def test_malformed_motion_stream_names_file_and_field(tmp_path, mutate, needles):
    p, _ = make(tmp_path / "r")
    mutate(p)
    with pytest.raises(RecordingError) as exc:
        open_recording(p)
    for n in needles:
        assert n in str(exc.value), (n, str(exc.value))


def test_truncated_complete_motion_file_is_an_error(tmp_path):
    p, _ = make(tmp_path / "r")
    with open(p / "motion" / "flow.npy", "r+b") as fh:
        fh.truncate(os.path.getsize(p / "motion" / "flow.npy") - 100)
    with pytest.raises(RecordingError, match="motion/flow.npy.*truncated"):
        open_recording(p)


def test_field_the_class_needs_but_the_stream_lacks_is_named(tmp_path):
    p, _ = make(tmp_path / "r")
    _edit_meta(p, lambda m: m["fields"].pop("texture"))
    (p / "motion" / "texture.npy").unlink()
    rec = open_recording(p)           # the stream opens: an older writer may have stored fewer fields
    with pytest.raises(RecordingError, match="no field 'texture'"):
        rec.motion.field(0)


WRITER = """
import sys, numpy as np
from appliance.motion import FlowField
from appliance.recording import Intrinsics, RecordingWriter
w = RecordingWriter(sys.argv[1], Intrinsics.from_fov(64, 48, 70.0), 3.0, sync_every=1000)
i = 0
while True:
    t = i / 25.0
    if i % 8 == 0:
        w.append(t, np.full((48, 64), 1.0 + i % 7, np.float32))
    w.append_motion(t, FlowField(t, 0.04, np.full((120, 160, 2), i % 11, np.float32), 1.0, i % 3 != 0,
                                 "r%d" % i, 1.0 + i, 0.5))
    i += 1
    if i == 17:
        print("ready", flush=True)
"""


@pytest.mark.parametrize("delay", [0.0, 0.007, 0.03, 0.09, 0.21])
def test_writer_killed_at_any_moment_keeps_whole_motion_frames(tmp_path, delay):
    p = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(p)], cwd=ROOT, stdout=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    rec = open_recording(p)
    m = rec.motion
    assert not rec.complete and len(rec) >= 3 and len(m) >= 17
    for i, t, f in m.iter_fields():       # every recovered frame is whole and the one written at its index
        assert t == pytest.approx(i / 25.0) and f.t == t
        assert np.all(f.flow == i % 11), i
        assert (f.valid, f.reason, f.gain) == (i % 3 != 0, f"r{i}", 1.0 + i)
    for i, t, d in rec.iter_frames():
        assert t == pytest.approx(8 * i / 25.0) and np.all(d == 1.0 + (8 * i) % 7)
