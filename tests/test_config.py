"""Configuration: defaults, the documented file kept in step, and errors that name file, key, value."""

import subprocess
import sys

import pytest

from appliance import config
from appliance.commands.config_cmd import default_toml
from appliance.errors import ConfigError

from .conftest import ROOT


def write(tmp_path, text):
    p = tmp_path / "n.toml"
    p.write_text(text)
    return p


def test_documented_file_matches_schema():
    # config/nocturne.toml is what technicians read; it must list every option the code knows, no more.
    assert (ROOT / "config" / "nocturne.toml").read_text() == default_toml(), \
        "regenerate with: nocturne config default > config/nocturne.toml"


def test_documented_file_loads_to_defaults():
    s = config.load(ROOT / "config" / "nocturne.toml")
    d = config.Settings()
    for name, _ in config.tables():
        assert getattr(s, name) == getattr(d, name)


def test_every_option_has_doc():
    import dataclasses
    for tname, cls in config.tables():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc"), f"{tname}.{f.name} has no documentation"


@pytest.mark.parametrize("text, needles", [
    ("[camera]\nsoruce = 'v4l2'\n", ["n.toml", "camera.soruce", "unknown key", "did you mean 'source'"]),
    ("[camra]\nsource = 'v4l2'\n", ["n.toml", "[camra]", "did you mean 'camera'"]),
    ("[camera]\nsource = 'v4l3'\n", ["camera.source", "'v4l3'", "did you mean 'v4l2'", "one of"]),
    ("[mqtt]\nport = 70000\n", ["mqtt.port", "70000", "<= 65535"]),
    ("[mqtt]\nport = '1883'\n", ["mqtt.port", "'1883'", "is a str", "int"]),
    ("[depth]\nkeyframe_fps = 0\n", ["depth.keyframe_fps", "0", "> 0.0"]),
    ("[mqtt]\nenabled = 1\n", ["mqtt.enabled", "is a int", "bool"]),
    ("[calibration]\ncamera_to_mattress_m = nan\n", ["calibration.camera_to_mattress_m", "not finite"]),
    ("[camera]\nsource = 'file'\n", ["camera.url", "must be set"]),
    ("[mqtt\n", ["n.toml", "TOML syntax error", "line 1"]),
    ("camera = 3\n", ["'camera' must be a table"]),
])
def test_errors_name_file_key_value(tmp_path, text, needles):
    with pytest.raises(ConfigError) as exc:
        config.load(write(tmp_path, text))
    for n in needles:
        assert n in str(exc.value), (n, str(exc.value))


def test_int_accepted_for_float_and_values_applied(tmp_path):
    s = config.load(write(tmp_path, "[camera]\nfps = 25\n[mqtt]\nenabled = true\nhost = 'broker'\n"))
    assert s.camera.fps == 25.0 and isinstance(s.camera.fps, float)
    assert s.mqtt.enabled is True and s.mqtt.host == "broker"


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        config.load(tmp_path / "absent.toml")


def test_cli_config_check_exit_codes(tmp_path):
    good = subprocess.run([sys.executable, "-m", "appliance", "config", "check", str(ROOT / "config" / "nocturne.toml")],
                          cwd=ROOT, capture_output=True, text=True)
    assert good.returncode == 0, good.stderr
    bad = subprocess.run([sys.executable, "-m", "appliance", "config", "check", str(write(tmp_path, "[x]\n"))],
                         cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == ConfigError.exit_code
    assert "unknown table [x]" in bad.stderr and "Traceback" not in bad.stderr


def test_technician_bed_size_reaches_the_core(tmp_path):
    # The [calibration] bed size must arrive in CoreParams, which hands it to calibrate(); a size that does not
    # reach the core would leave unseen bed ends at the standard 2.0 x 0.9 m without anyone noticing.
    from appliance.analysis import core_params
    from appliance.core import CoreParams

    p = tmp_path / "n.toml"
    p.write_text("[calibration]\nbed_length_m = 1.9\nbed_width_m = 1.4\n")
    cp = core_params(config.load(p))
    assert (cp.bed_length_m, cp.bed_width_m) == (1.9, 1.4)
    with pytest.raises(ValueError, match="bed_width_m"):
        CoreParams(bed_width_m=-1.0)
