"""`nocturne setup`: answers file and a real pty, fake /dev, a real broker and the reference firmware on a pty."""

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance import cli, config
from appliance.commands.setup import set_toml_values, toml_value
from firmware_bridge.ptyrelay import PtyRelay
from firmware_bridge.unitproc import UnitProcess
from tools.mosquitto import cleanup_env, free_port

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]
BY_ID = "serial/by-id/usb-Silicon_Labs_CP2102_Nocturne_0001-if00-port0"


@pytest.fixture
def site(tmp_path):
    """A fake root: /dev with a bedside unit on a pty under serial/by-id, /etc with the shipped config."""
    dev = tmp_path / "dev"
    (dev / "serial" / "by-id").mkdir(parents=True)
    relay = PtyRelay(str(dev / BY_ID), seed=2).start()
    unit = UnitProcess(relay.unit_path)
    assert unit.wait_for("READY", 10)
    state = tmp_path / "var" / "lib" / "nocturne"
    state.mkdir(parents=True)
    etc = tmp_path / "etc" / "nocturne"
    etc.mkdir(parents=True)
    shipped = (ROOT / "config" / "nocturne.toml").read_text()
    assert 'state_dir = "/var/lib/nocturne"' in shipped
    cfg = etc / "nocturne.toml"
    cfg.write_text(shipped.replace('state_dir = "/var/lib/nocturne"', f'state_dir = "{state}"'))
    yield {"dev": dev, "cfg": cfg, "state": state, "unit": unit, "tmp": tmp_path}
    unit.stop()
    relay.stop()


def answers(tmp_path, **kw):
    p = tmp_path / "answers.json"
    p.write_text(json.dumps(kw))
    return str(p)


def setup(site, ans, *extra):
    return cli.main(["setup", "--config", str(site["cfg"]), "--answers", ans, "--dev", str(site["dev"]),
                     "--timeout", "3", *extra])


def test_answers_file_full_install(site, broker, capsys):
    before = site["cfg"].read_text()
    mark = site["unit"].mark()
    ans = answers(site["tmp"], room="Ada's room", camera="sim", frames="8", mqtt_host="127.0.0.1",
                  mqtt_port=str(broker.port), mqtt_topic_prefix="nocturne/ada", bedside_port="1", write="y")
    rc = setup(site, ans)
    out = capsys.readouterr().out
    assert rc == 0, out
    # It showed what the camera delivers, calibrated with a preview, tested the broker, beeped the unit.
    assert "source reports 160x120@15" in out
    assert "calibrated: tilt" in out
    preview = site["state"] / "calibration-preview.png"
    assert preview.is_file() and str(preview) in out
    assert "PASS  broker" in out
    assert "CONFIRMED" in out and "acknowledged TEST" in out
    assert site["unit"].wait_for("STATE", 3, since=mark, pattern="alarm")
    assert "systemctl enable --now nocturne" in out and "nocturne test-alarm" in out and "nocturne doctor" in out
    # The written file validates, holds the answers, and kept every comment; the old one is the .bak.
    s = config.load(site["cfg"])
    assert s.general.room == "Ada's room" and s.camera.source == "sim"
    assert s.mqtt.enabled and s.mqtt.host == "127.0.0.1" and s.mqtt.port == broker.port
    assert s.mqtt.topic_prefix == "nocturne/ada"
    assert s.bedside.enabled and s.bedside.port == str(site["dev"] / BY_ID)  # the stable by-id name
    new = site["cfg"].read_text()
    assert Path(str(site["cfg"]) + ".bak").read_text() == before
    assert [ln for ln in new.splitlines() if ln.startswith("#")] == \
        [ln for ln in before.splitlines() if ln.startswith("#")]
    # Only image file written anywhere: the depth-only preview.
    pngs = [p for p in site["tmp"].rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".npy", ".pgm")]
    assert pngs == [preview]


def test_refuses_without_a_terminal_and_without_answers(site, capsys):
    before = site["cfg"].read_text()
    proc = subprocess.run([sys.executable, "-m", "appliance", "setup", "--config", str(site["cfg"])],
                          check=False, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=30, cwd=ROOT,
                          env=cleanup_env())
    assert proc.returncode == 64
    assert "interactive" in proc.stderr and "--answers" in proc.stderr
    assert site["cfg"].read_text() == before


def test_unknown_answer_key_is_refused(site, capsys):
    assert setup(site, answers(site["tmp"], camrea="sim")) == 64
    assert "unknown key(s) camrea" in capsys.readouterr().err


def test_no_overwrite_without_confirmation(site, capsys):
    before = site["cfg"].read_text()
    ans = answers(site["tmp"], camera="sim", calibrate="n", mqtt_enabled="n", bedside_port="none")
    assert setup(site, ans) == 1  # "write" defaults to no for an existing file
    assert "Nothing written" in capsys.readouterr().out
    assert site["cfg"].read_text() == before and not Path(str(site["cfg"]) + ".bak").exists()


def test_broker_down_stops_setup_and_writes_nothing(site, capsys):
    before = site["cfg"].read_text()
    ans = answers(site["tmp"], camera="sim", calibrate="n", mqtt_host="127.0.0.1", mqtt_port=str(free_port()),
                  write="y")
    assert setup(site, ans) == 64
    captured = capsys.readouterr()
    assert "FAIL  broker" in captured.out and "MQTT broker test failed" in captured.err
    assert site["cfg"].read_text() == before


def test_camera_that_is_not_a_camera_is_reported(site, capsys):
    (site["dev"] / "v4l" / "by-id").mkdir(parents=True)
    (site["dev"] / "v4l" / "by-id" / "usb-Fake_Cam-video-index0").write_text("")
    assert setup(site, answers(site["tmp"], camera="1")) == 64
    captured = capsys.readouterr()
    assert "usb-Fake_Cam-video-index0" in captured.out and "not a V4L2 device" in captured.out
    assert "camera did not deliver" in captured.err


def test_new_file_is_created_0640_and_warns_without_outputs(tmp_path, capsys):
    cfg = tmp_path / "etc" / "nocturne.toml"
    dev = tmp_path / "dev"
    dev.mkdir()
    ans = answers(tmp_path, camera="sim", calibrate="n", mqtt_enabled="n", bedside_port="none")
    rc = cli.main(["setup", "--config", str(cfg), "--answers", ans, "--dev", str(dev)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "neither MQTT nor a bedside unit" in out
    assert os.stat(cfg).st_mode & 0o777 == 0o640
    s = config.load(cfg)
    assert not s.mqtt.enabled and not s.bedside.enabled and s.camera.source == "sim"


def test_toml_editing_keeps_comments_and_adds_what_is_missing():
    text = "# top\n[mqtt]\n# Broker host.\nhost = \"a\"\n# port = 1\n\n[bedside]\nenabled = false\n"
    new = set_toml_values(text, {"mqtt": {"host": "b", "port": 1884, "username": "u"},
                                 "bedside": {"enabled": True}, "general": {"room": "R \"x\""}})
    assert new.startswith("# top\n[mqtt]\n# Broker host.\nhost = \"b\"\nport = 1884\nusername = \"u\"\n\n[bedside]")
    s = config.from_dict(__import__("tomllib").loads(new))
    assert s.mqtt.host == "b" and s.mqtt.port == 1884 and s.bedside.enabled and s.general.room == 'R "x"'
    assert toml_value(2.0) == "2.0" and toml_value(1e-5) == "1e-05" and toml_value(False) == "false"


def _expect(fd, buf, text, timeout=20.0):
    deadline = time.monotonic() + timeout
    while text not in buf[0]:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no {text!r} within {timeout} s; got: {buf[0][-800:]}")
        r, _, _ = select.select([fd], [], [], left)
        if r:
            try:
                chunk = os.read(fd, 4096).decode(errors="replace")
            except OSError:
                chunk = ""
            if not chunk:
                raise AssertionError(f"setup ended before {text!r}; got: {buf[0][-800:]}")
            buf[0] += chunk
    at = buf[0].index(text) + len(text)
    seen, buf[0] = buf[0][:at], buf[0][at:]
    return seen


def test_interactive_through_a_real_pty(site):
    """A technician at a terminal: prompts with defaults, an invalid answer re-asked, Enter for defaults."""
    before = site["cfg"].read_text()
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "setup", "--config", str(site["cfg"]),
                             "--dev", str(site["dev"]), "--timeout", "3"], stdin=slave, stdout=slave,
                            stderr=slave, cwd=ROOT, env=cleanup_env(), close_fds=True)
    os.close(slave)
    buf = [""]
    try:
        script = [("Room name (shown in alarms) [Bedroom]: ", "Nursery"),
                  ("Camera [sim]: ", "7"),                       # not on the list: asked again
                  ("no camera device listed", None),
                  ("Camera [sim]: ", ""),
                  ("Depth model []: ", ""),
                  ("Distance in metres [0]: ", ""),
                  ("(y/n) [y]: ", "n"),                           # no calibration this time
                  ("Use an MQTT broker? (y/n) [y]: ", "n"),
                  ("Bedside unit port ('none': no unit) [", "1"),
                  ("Did the unit beep? (y/n) [y]: ", ""),
                  ("(the old one is kept as", None),
                  ("(y/n) [n]: ", "y")]
        for prompt, reply in script:
            _expect(master, buf, prompt)
            if reply is not None:
                os.write(master, (reply + "\n").encode())
        _expect(master, buf, "Next steps:")
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    s = config.load(site["cfg"])
    assert s.general.room == "Nursery" and s.bedside.enabled and not s.mqtt.enabled
    assert Path(str(site["cfg"]) + ".bak").read_text() == before
