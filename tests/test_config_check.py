"""`nocturne config check` refuses what `nocturne run` would (exit 78, naming the file and the key), and reads
no file unboundedly: FIFOs, devices and deep nesting are clear errors, never a hang or a traceback."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _check(path, timeout=20):
    return subprocess.run([sys.executable, "-m", "appliance", "config", "check", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _conf(tmp_path, body, name="n.toml"):
    p = tmp_path / name
    p.write_text(f'[general]\nstate_dir = "{tmp_path / "state"}"\n[http]\nenabled = false\n' + body)
    return p


def _secret(tmp_path, name, text, mode=0o600):
    p = tmp_path / name
    p.write_text(text)
    p.chmod(mode)
    return p


@pytest.mark.parametrize("body, key, says", [
    ('[mqtt]\nenabled = true\ndiscovery_prefix = "home/#/x"\n', "mqtt.discovery_prefix", "wildcard '#'"),
    ('[mqtt]\nenabled = true\ntopic_prefix = "a/+/b"\n', "mqtt.topic_prefix", "wildcard '+'"),
    ('[mqtt]\nenabled = true\ntopic_prefix = "/"\n', "mqtt.topic_prefix", "empty"),
    ('[mqtt]\nenabled = true\nhost = ""\n', "mqtt.host", "not a host"),
    ('[mqtt]\nenabled = true\nusername = "u"\npassword_file = "{d}/absent"\n', "mqtt.password_file",
     "no such file"),
    ('[mqtt]\nenabled = true\nusername = "u"\npassword_file = "{d}/open.txt"\n', "mqtt.password_file",
     "readable by every user"),
    ('[mqtt]\nenabled = true\nusername = "u"\npassword_file = "{d}/empty.txt"\n', "mqtt.password_file", "empty"),
    ('[mqtt]\nenabled = true\ntls_ca_file = "{d}/garbage.pem"\n', "mqtt.tls_ca_file", "not a PEM"),
    ('[mqtt]\nenabled = true\ntls_ca_file = "{d}"\n', "mqtt.tls_ca_file", "not a regular file"),
    ('[http]\nenabled = true\nport = {port}\ntoken_file = "{d}/absent"\n', "http.token_file", "no such file"),
    ('[http]\nenabled = true\nbind = "192.0.2.77"\nport = {port}\n', "http.port", "cannot bind"),
    ('[http]\nenabled = true\nbind = "no such host.invalid"\nport = {port}\n', "http.bind", "not an address"),
    ('[http]\nenabled = true\nport = {busy}\n', "http.port", "cannot bind"),
    ('[depth]\nmodel = "{d}/absent.onnx"\n', "depth.model", "no such file"),
])
def test_config_check_refuses_what_run_would_and_names_the_key(tmp_path, body, key, says):
    _secret(tmp_path, "open.txt", "hunter22", 0o644)
    _secret(tmp_path, "empty.txt", "\n")
    _secret(tmp_path, "garbage.pem", "not a certificate\n")
    with socket.socket() as busy, socket.socket() as free:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
        free.close()
        text = body.format(d=tmp_path, port=port, busy=busy.getsockname()[1])
        # [http] may appear twice: the helper's `enabled = false` is replaced, not duplicated.
        p = tmp_path / "n.toml"
        head = f'[general]\nstate_dir = "{tmp_path / "state"}"\n'
        p.write_text(head + (text if "[http]" in text else "[http]\nenabled = false\n" + text))
        r = _check(p)
    assert r.returncode == 78, (r.returncode, r.stdout, r.stderr)
    assert str(p) in r.stderr and key in r.stderr and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_a_good_configuration_with_its_secrets_passes(tmp_path):
    pw = _secret(tmp_path, "pw.txt", "hunter22\n")
    p = _conf(tmp_path, f'[mqtt]\nenabled = true\nusername = "u"\npassword_file = "{pw}"\n')
    r = _check(p)
    assert r.returncode == 0, r.stderr


def test_odd_files_are_refused_at_once_not_read(tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    for path, says in ((fifo, "not a regular file"), ("/dev/zero", "not a regular file"),
                       (deep, "nested too deeply")):
        r = _check(path, timeout=20)
        assert r.returncode == 78 and says in r.stderr and "Traceback" not in r.stderr, (path, r.stderr)
