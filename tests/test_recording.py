"""nocturne-depth/1: round trip, streaming, malformed input named precisely, a writer killed at any moment."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from appliance.errors import RecordingError
from appliance.recording import Intrinsics, RecordingWriter, open_recording

from .conftest import ROOT

INTR = Intrinsics.from_fov(32, 24, 70.0)


def make(path, n=20, fps=10.0, dtype=np.float16, **kw):
    rng = np.random.default_rng(0)
    with RecordingWriter(path, INTR, fps, dtype=dtype, **kw) as w:
        for i in range(n):
            d = (2.0 + 0.01 * rng.standard_normal((24, 32))).astype(np.float32)
            d[0, 0] = np.nan
            w.append(i / fps, d)
    return path


def test_round_trip_and_invalid_is_nan(tmp_path):
    rec = open_recording(make(tmp_path / "r"))
    assert len(rec) == 20 and rec.complete and rec.fps == 10.0
    assert rec.intrinsics == Intrinsics(INTR.fx, INTR.fy, INTR.cx, INTR.cy, 32, 24)
    f = rec.frame(3)
    assert f.dtype == np.float32 and f.shape == (24, 32)
    assert np.isnan(f[0, 0]) and abs(np.nanmean(f) - 2.0) < 0.01
    assert isinstance(rec.depth, np.memmap)  # streamed, not loaded
    ts = [t for _, t, _ in rec.iter_frames()]
    assert ts == pytest.approx(np.arange(20) / 10.0)


def test_unknown_meta_keys_are_kept_and_ignored(tmp_path):
    p = make(tmp_path / "r")
    meta = json.loads((p / "meta.json").read_text())
    meta["future_key"] = {"x": 1}
    (p / "meta.json").write_text(json.dumps(meta))
    assert open_recording(p).meta["future_key"] == {"x": 1}


def test_writer_refuses_images_and_nonincreasing_t(tmp_path):
    with pytest.raises(RecordingError, match="camera image"):
        RecordingWriter(tmp_path / "g", INTR, 10, streams={"gray": ((24, 32), np.uint8)})
    w = RecordingWriter(tmp_path / "t", INTR, 10)
    w.append(1.0, np.ones((24, 32)))
    with pytest.raises(RecordingError, match="not after"):
        w.append(1.0, np.ones((24, 32)))


def test_gray_refused_in_non_synthetic_recording(tmp_path):
    p = make(tmp_path / "r")
    np.save(p / "gray.npy", np.zeros((20, 24, 32), np.uint8))
    with pytest.raises(RecordingError, match="gray.npy.*synthetic"):
        open_recording(p)


def edit_meta(p, **changes):
    meta = json.loads((p / "meta.json").read_text())
    for k, v in changes.items():
        if v is None:
            meta.pop(k)
        else:
            meta[k] = v
    (p / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("mutate, needles", [
    (lambda p: edit_meta(p, format="nocturne-depth/2"), ["meta.json", "'format'", "nocturne-depth/2"]),
    (lambda p: edit_meta(p, fx=None), ["meta.json", "missing field 'fx'"]),
    (lambda p: edit_meta(p, fy="wide"), ["meta.json", "'fy'", "'wide'"]),
    (lambda p: edit_meta(p, width=31), ["depth.npy", "meta.json says", "width=31"]),
    (lambda p: (p / "meta.json").write_text("{not json"), ["meta.json", "not valid JSON", "line 1"]),
    (lambda p: (p / "meta.json").unlink(), ["meta.json", "missing"]),
    (lambda p: np.save(p / "t.npy", np.arange(19) / 10.0), ["depth.npy has 20 frames", "t.npy has 19",
                                                              "shape mismatch"]),
    (lambda p: np.save(p / "t.npy", np.r_[np.arange(10), np.arange(10)] / 10.0),
     ["t.npy", "not strictly increasing", "t[10]"]),
    (lambda p: np.save(p / "depth.npy", np.zeros((20, 24, 32), np.float32)), ["depth.npy", "all-invalid"]),
    (lambda p: (p / "depth.npy").write_bytes(b"garbage"), ["depth.npy", "not an .npy file"]),
    (lambda p: np.save(p / "depth.npy", np.ones((20, 24, 32), np.int16)), ["depth.npy", "dtype int16"]),
])
def test_malformed_recordings_name_file_and_field(tmp_path, mutate, needles):
    p = make(tmp_path / "r")
    mutate(p)
    with pytest.raises(RecordingError) as exc:
        open_recording(p)
    for n in needles:
        assert n in str(exc.value), (n, str(exc.value))


def test_truncated_complete_recording_is_an_error(tmp_path):
    p = make(tmp_path / "r")
    with open(p / "depth.npy", "r+b") as fh:
        fh.truncate(os.path.getsize(p / "depth.npy") - 100)
    with pytest.raises(RecordingError, match="truncated"):
        open_recording(p)


def test_cli_reports_malformed_recording_without_traceback(tmp_path):
    p = make(tmp_path / "r")
    edit_meta(p, format="other")
    r = subprocess.run([sys.executable, "-m", "appliance", "calibrate", str(p)], cwd=ROOT,
                       capture_output=True, text=True)
    if "invalid choice" in r.stderr:
        pytest.fail("`nocturne calibrate` is not registered")
    assert r.returncode == RecordingError.exit_code and "Traceback" not in r.stderr
    assert "'format'" in r.stderr


WRITER = """
import sys, numpy as np
from appliance.recording import Intrinsics, RecordingWriter
w = RecordingWriter(sys.argv[1], Intrinsics.from_fov(64, 48, 70.0), 30.0, sync_every=1000)
i = 0
while True:
    w.append(i / 30.0, np.full((48, 64), 1.0 + i % 7, np.float32))
    i += 1
    if i == 5:
        print("ready", flush=True)
"""


@pytest.mark.parametrize("delay", [0.0, 0.013, 0.05, 0.11, 0.2, 0.37])
def test_writer_killed_at_any_moment_keeps_whole_frames(tmp_path, delay):
    p = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(p)], cwd=ROOT, stdout=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    rec = open_recording(p)
    assert not rec.complete and len(rec) >= 5
    # Every recovered frame is whole and the one written at its index.
    for i, t, d in rec.iter_frames():
        assert t == pytest.approx(i / 30.0)
        assert np.all(d == 1.0 + i % 7), i
