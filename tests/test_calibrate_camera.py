"""`nocturne calibrate --camera` on the simulated camera: plane vs the simulator's truth, a depth-only preview."""

import json
import math
import os

import cv2
import numpy as np
import pytest

from appliance import cli, config
from appliance.camera_calibration import calibrate_camera
from appliance.capture import RenderSource, SimulationSource
from appliance.recording import Intrinsics
from appliance.sim import Simulation

pytestmark = pytest.mark.timeout(60)

RES = (160, 120)


def sim_truth():
    sim = Simulation("night", seed=0, res=RES, fps=15.0)
    return sim.camera0.truth(sim.room.mattress_top)


def _files(root):
    return {os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs}


def test_cli_on_the_sim_camera_matches_truth_and_writes_only_the_preview(tmp_path, capsys, monkeypatch):
    state = tmp_path / "state"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[general]\nstate_dir = "{state}"\n[http]\nenabled = false\n')
    monkeypatch.chdir(tmp_path)
    before = _files(tmp_path)
    rc = cli.main(["calibrate", "--camera", "--config", str(cfg), "--preview", "out/bed.png", "--frames", "12"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out
    truth = sim_truth()
    n_true = np.asarray(truth["plane_normal"])
    angle = math.degrees(math.acos(min(1.0, abs(float(np.dot(out["plane_normal"], n_true))))))
    assert angle < 1.5, (out["plane_normal"], n_true)
    assert abs(out["camera_height_above_bed_m"] - truth["camera_height_above_bed_m"]) < 0.03
    assert out["scale_source"] == "metric" and out["inlier_ratio"] > 0.05 and out["rmse_m"] < 0.015
    for key in ("tilt_deg", "roll_deg", "plane_d_m", "bed", "rotation_to_gravity"):
        assert key in out  # the same keys as `nocturne calibrate REC`
    cam = out["camera"]
    assert (cam["width"], cam["height"]) == RES and cam["fps"] == 15.0 and cam["kind"] == "sim"
    assert cam["measured_fps"] is not None and 5.0 < cam["measured_fps"] < 30.0  # paced in real time
    assert out["frames_used"] == 12
    # Exactly one new file: the preview (no camera image, no depth dump, nothing in the state dir).
    assert _files(tmp_path) - before == {os.path.join("out", "bed.png")}
    png = cv2.imread(str(tmp_path / "out" / "bed.png"))
    assert png is not None and png.shape[1] >= 640 and png.shape[0] > png.shape[1] * 0.75


def _map_region(png, w, h):
    k = png.shape[1] // w
    return png[: h * k, : w * k]


def _r2(img, gray):
    """Share of the grey image's variance a linear mix of the picture's colour channels explains."""
    g = gray.astype(np.float64).ravel()
    x = [cv2.resize(img[..., c].astype(np.float64), gray.shape[::-1], interpolation=cv2.INTER_AREA).ravel()
         for c in range(3)]
    design = np.stack(x + [np.ones_like(g)], 1)
    coef, *_ = np.linalg.lstsq(design, g, rcond=None)
    return 1.0 - (g - design @ coef).var() / g.var()


def test_preview_is_depth_only_even_when_the_camera_gives_a_grey_image(tmp_path):
    s = config.from_dict({"general": {"state_dir": str(tmp_path / "state")}, "camera": {"fps": 15.0}})

    def make():
        return Simulation("night", seed=0, res=RES, fps=15.0, gray=True)

    out, cal = calibrate_camera(s, 8, preview=tmp_path / "p.png", source=SimulationSource(make, speed=50.0))
    assert out["ok"] and cal
    gray = next(iter(make().frames())).gray
    assert gray is not None and gray.std() > 10  # the source really offered a camera image
    png = _map_region(cv2.imread(str(tmp_path / "p.png")), *RES)
    r2 = _r2(png, gray)
    assert r2 < 0.3, r2
    # The measure is not blind: a picture carrying the grey image in one channel is flagged at once.
    leak = png.copy()
    leak[..., 0] = cv2.resize(gray, leak.shape[1::-1], interpolation=cv2.INTER_NEAREST)
    assert _r2(leak, gray) > 0.95
    assert sorted(os.listdir(tmp_path)) == ["p.png"]


def test_images_without_a_depth_model_are_refused_with_a_clear_message(tmp_path):
    s = config.from_dict({"general": {"state_dir": str(tmp_path)}})
    intr = Intrinsics.from_fov(64, 48, 70.0)
    src = RenderSource(lambda t: (None, np.full((48, 64), 128, np.uint8)), intr, fps=30.0, speed=100.0)
    from appliance.errors import ModelError
    with pytest.raises(ModelError, match=r"\[depth\] model"):
        calibrate_camera(s, 3, source=src)


def test_flat_floor_only_reports_failure_as_json(tmp_path):
    s = config.from_dict({"general": {"state_dir": str(tmp_path)}})
    intr = Intrinsics.from_fov(64, 48, 70.0)
    rng = np.random.default_rng(0)
    src = RenderSource(lambda t: (rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32), None), intr, fps=30.0,
                       speed=100.0)
    out, cal = calibrate_camera(s, 3, preview=tmp_path / "p.png", source=src)
    assert not out["ok"] and not cal and out["reason"]
    assert out["preview"] is None and not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("argv", [["calibrate"], ["calibrate", "some/rec", "--camera"]])
def test_rec_xor_camera(argv, capsys):
    assert cli.main(argv) == 64
    assert "either a recording REC or --camera" in capsys.readouterr().err


def test_preview_must_be_png(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[general]\nstate_dir = "{tmp_path}"\n')
    assert cli.main(["calibrate", "--camera", "--config", str(cfg), "--preview", str(tmp_path / "x.jpg"),
                     "--frames", "6"]) == 64
    assert "PNG" in capsys.readouterr().err
    assert cli.main(["calibrate", "--camera", "--config", str(cfg), "--frames", "2"]) == 64
    assert "--frames must be >= 5" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["c.toml"]
