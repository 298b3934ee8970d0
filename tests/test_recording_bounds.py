"""Recordings are read bounded: non-regular files refused at once, shapes checked, frame size capped."""

import os
import threading

import numpy as np
import pytest

from appliance.errors import RecordingError
from appliance.npyfile import npy_header
from appliance.recording import Recording
from tests.helpers.pipeline import write_scene_recording


def _open_within(path, seconds=5.0):
    """Recording(path)'s exception (or None) within `seconds`; a hang fails the test instead of the run."""
    box = {}

    def go():
        try:
            Recording(path)
            box["exc"] = None
        except Exception as exc:  # noqa: BLE001
            box["exc"] = exc
    th = threading.Thread(target=go, daemon=True)
    th.start()
    th.join(seconds)
    assert "exc" in box, f"opening {path} hung"
    return box["exc"]


@pytest.mark.parametrize("name", ["depth.npy", "t.npy", "meta.json"])
def test_a_fifo_in_a_recording_is_refused_not_read(tmp_path, name):
    rec = write_scene_recording(tmp_path / "r", duration_s=1.0)
    (rec / name).unlink()
    os.mkfifo(rec / name)
    exc = _open_within(rec)
    assert isinstance(exc, RecordingError) and "not a regular file" in str(exc) and name in str(exc)


def _with_header(rec, shape, dtype="<f2"):
    p = rec / "depth.npy"
    raw = p.read_bytes()
    head = raw[:256]
    text = head[10:].decode("latin1")
    new = text.replace(text[text.index("'shape':"):text.index("}")], f"'shape': {shape}, ")
    p.write_bytes(head[:10] + new.ljust(len(text) - 1).encode("latin1")[:len(text) - 1] + b"\n" + raw[256:])


@pytest.mark.parametrize("shape, says", [("('10', 48, 64)", "non-negative integers"),
                                         ("(10, 6000, 6000)", "MiB each"),
                                         ("(-1, 48, 64)", "non-negative integers")])
def test_odd_shapes_and_huge_frames_are_clear_errors(tmp_path, shape, says):
    rec = write_scene_recording(tmp_path / "r", duration_s=1.0)
    _with_header(rec, shape)
    exc = _open_within(rec)
    assert isinstance(exc, RecordingError) and says in str(exc), exc


def test_the_header_helper_keeps_a_readable_file(tmp_path):
    rec = write_scene_recording(tmp_path / "r", duration_s=1.0)
    _with_header(rec, "(10, 48, 64)")
    assert _open_within(rec) is None and len(Recording(rec).t) == 10
    assert npy_header(np.float16, (1, 2))  # (the writer's own header still builds)
