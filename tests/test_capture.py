"""Frame sources: recording replay pacing and looping, OpenCV on a real video file, missing devices, sim renderer."""

import os
import time

import numpy as np
import pytest

from appliance import capture
from appliance.capture import OpenCVSource, RecordingSource, RenderSource, SourceEnded, camera_intrinsics
from appliance.errors import CaptureError
from tests.helpers.pipeline import INTR, BedScene, settings_for, write_scene_recording


def test_select_timeout_is_set_before_opencv_opens_a_camera():
    # OpenCV's V4L2 backend waits 10 s on a stalled camera unless told otherwise.
    assert 1 <= int(os.environ["OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT"]) <= 2


def test_recording_source_replays_at_speed_and_ends(tmp_path):
    rec = write_scene_recording(tmp_path / "r", duration_s=3.0, fps=10.0)
    src = RecordingSource(rec, speed=5.0)
    info = src.open()
    assert (info.width, info.height, info.fps) == (64, 48, 10.0)
    t0 = time.monotonic()
    frames = []
    while True:
        try:
            f = src.read(timeout=1.0)
        except SourceEnded:
            break
        if f is not None:
            frames.append(f)
    wall = time.monotonic() - t0
    assert len(frames) == 30
    assert 2.9 / 5.0 * 0.8 < wall < 2.9 / 5.0 * 2.5   # paced: 2.9 s of recording at 5x
    assert frames[0].depth.dtype == np.float32 and frames[0].depth.shape == (48, 64)
    assert frames[0].image is None and frames[0].intrinsics == INTR
    assert np.all(np.diff([f.t for f in frames]) > 0)


def test_recording_source_loops_with_increasing_time(tmp_path):
    rec = write_scene_recording(tmp_path / "r", duration_s=1.0, fps=10.0)
    src = RecordingSource(rec, speed=50.0, loop=True)
    src.open()
    ts = [src.read(1.0) for _ in range(35)]
    ts = [f.t for f in ts if f is not None]
    assert len(ts) >= 30 and np.all(np.diff(ts) > 0) and ts[-1] > 3.0


def test_recording_source_bad_path_is_a_capture_error_naming_it(tmp_path):
    with pytest.raises(CaptureError, match=str(tmp_path / "nope")):
        RecordingSource(tmp_path / "nope").open()


def _write_video(path, n=20, fps=10.0, size=(80, 60)):
    import cv2
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0], 3), 40 + 8 * i, np.uint8)
        img[10:20, 5 + i:15 + i] = 250
        w.write(img)
    w.release()
    return path


def test_video_file_source_reads_grey_frames_reports_mode_and_ends(tmp_path):
    path = _write_video(tmp_path / "v.avi")
    s = settings_for(tmp_path, camera={"width": 80, "height": 60})
    src = OpenCVSource(path, "file", speed=20.0, camera_settings=s.camera)
    info = src.open()
    assert (info.width, info.height) == (80, 60) and abs(info.fps - 10.0) < 0.01
    frames = []
    with pytest.raises(SourceEnded):
        while True:
            f = src.read()
            frames.append(f)
    src.close()
    assert len(frames) == 20
    assert frames[0].image.dtype == np.uint8 and frames[0].image.shape == (60, 80)
    assert frames[0].depth is None and frames[0].intrinsics.width == 80
    assert np.all(np.diff([f.t for f in frames]) > 0)


def test_video_file_source_loops(tmp_path):
    path = _write_video(tmp_path / "v.avi", n=5)
    src = OpenCVSource(path, "file", speed=50.0, loop=True)
    src.open()
    ts = [src.read().t for _ in range(12)]
    assert np.all(np.diff(ts) > 0)


def test_missing_v4l2_device_names_the_key_and_path(tmp_path):
    src = OpenCVSource(tmp_path / "video9", "v4l2")
    with pytest.raises(CaptureError, match="camera.device: .*video9 does not exist"):
        src.open()


def test_unopenable_rtsp_url_is_a_capture_error():
    src = OpenCVSource("rtsp://127.0.0.1:1/none", "rtsp")
    t0 = time.monotonic()
    with pytest.raises(CaptureError, match="cannot open rtsp"):
        src.open()
    assert time.monotonic() - t0 < 10.0


def test_render_source_paces_and_ends_the_night():
    src = RenderSource(BedScene(), INTR, fps=10.0, duration_s=1.0, speed=10.0)
    src.open()
    t0 = time.monotonic()
    n = 0
    with pytest.raises(SourceEnded):
        while True:
            if src.read(0.5) is not None:
                n += 1
    assert n == 11 and 0.05 < time.monotonic() - t0 < 1.0


def test_camera_intrinsics_from_fov_and_scaled_from_configured_focal(tmp_path):
    s = settings_for(tmp_path, camera={"width": 640, "height": 480, "hfov_deg": 90.0})
    k = camera_intrinsics(s.camera, 640, 480)
    assert abs(k.fx - 320.0) < 1e-9 and k.width == 640
    s = settings_for(tmp_path, camera={"width": 640, "height": 480, "fx": 500.0})
    k = camera_intrinsics(s.camera, 320, 240)    # the camera gave half the size asked for
    assert abs(k.fx - 250.0) < 1e-9 and abs(k.fy - 250.0) < 1e-9 and (k.width, k.height) == (320, 240)


def test_make_source_builds_what_the_config_names(tmp_path):
    rec = write_scene_recording(tmp_path / "r", duration_s=1.0)
    s = settings_for(tmp_path, camera={"source": "recording", "url": str(rec)})
    assert isinstance(capture.make_source(s), RecordingSource)
    s = settings_for(tmp_path, camera={"source": "v4l2", "device": "/dev/video7", "fourcc": "MJPG"})
    src = capture.make_source(s)
    assert isinstance(src, OpenCVSource) and src.fourcc == "MJPG" and src.kind == "v4l2"
