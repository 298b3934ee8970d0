"""`nocturne doctor` via the real CLI: default config, a real Mosquitto, a pty bedside unit, real files."""

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.cli import main
from firmware_bridge.ptyrelay import PtyRelay
from firmware_bridge.unitproc import UnitProcess
from tools.mosquitto import free_port

REPO = Path(__file__).resolve().parents[1]


def doctor(*args):
    """(exit code, {check name: (status, detail)}, [names in order]) of `nocturne doctor --json ...`.

    In process through the CLI's `main` (an interpreter start per call would double this file's run time);
    the tests at the end run the installed-style subprocess for the human output and the usage error.
    """
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["doctor", "--json", *args])
    try:
        report = json.loads(out.getvalue())
    except json.JSONDecodeError:
        raise AssertionError(f"doctor printed no JSON (exit {rc}):\n{out.getvalue()}") from None
    checks = {c["name"]: (c["status"], c["detail"]) for c in report["checks"]}
    # The exit code and "ok" follow the list: non-zero exactly when something FAILed.
    failed = any(s == "FAIL" for s, _ in checks.values())
    assert report["ok"] is (not failed) and rc == (1 if failed else 0), (rc, checks)
    return rc, checks, [c["name"] for c in report["checks"]]


def write_config(path, state_dir, **tables):
    # No HTTP endpoint: doctor would otherwise ask 127.0.0.1:8080 whether a daemon runs, and another test's
    # daemon there would change the answer.
    tables.setdefault("http", {"enabled": False})
    lines = [f'[general]\nstate_dir = "{state_dir}"\n']
    for table, values in tables.items():
        lines.append(f"[{table}]")
        for k, v in values.items():
            lines.append(f"{k} = {json.dumps(v)}")
        lines.append("")
    path.write_text("\n".join(lines))
    return path


@pytest.fixture
def state(tmp_path):
    d = tmp_path / "state"
    d.mkdir()
    return d


def test_default_config_with_temp_state_dir(state):
    # The shipped default file (what install.sh puts in /etc/nocturne), with a temporary state directory.
    rc, checks, order = doctor("--config", str(REPO / "config" / "nocturne.toml"), "--state-dir", str(state))
    assert checks["config"][0] == "PASS"
    # The defaults enable neither MQTT nor the bedside unit: that is a failed installation.
    assert checks["outputs"] == (
        "FAIL",
        ("mqtt.enabled and bedside.enabled are both false: no alarm reaches a caregiver"),
    )
    assert rc == 1
    assert checks["permissions: state dir"][0] == "PASS" and str(state) in checks["permissions: state dir"][1]
    assert checks["disk"][0] == "PASS" and "MB free" in checks["disk"][1]
    assert checks["model"][0] == "PASS" and "not needed" in checks["model"][1]
    assert checks["camera: source"][0] == "WARN" and "simulated" in checks["camera: source"][1]
    # The simulated source always delivers: a depth frame through the daemon's own frame source.
    assert checks["camera: frame"][0] == "PASS" and "depth frame" in checks["camera: frame"][1]
    assert checks["clock"][0] in ("PASS", "WARN")
    assert checks["broker"][0] == "WARN" and checks["bedside"][0] == "WARN"
    assert order[0] == "config"


def test_disk_threshold_is_the_daemons_min_free_mb(tmp_path, state):
    # doctor and the daemon ('disk-full' below general.min_free_mb) judge free space by the same number.
    import shutil
    free_mb = shutil.disk_usage(state).free / 1e6
    def config(name, min_free):
        path = tmp_path / name
        path.write_text(f'[general]\nstate_dir = "{state}"\nmin_free_mb = {min_free}\n'
                        '[http]\nenabled = false\n[clips]\nenabled = false\n')
        return path

    _, checks, _ = doctor("--config", str(config("hi.toml", free_mb + 10_000.0)))
    assert checks["disk"][0] == "FAIL" and "general.min_free_mb" in checks["disk"][1], checks["disk"]
    _, checks, _ = doctor("--config", str(config("lo.toml", 0.0)))
    assert checks["disk"][0] == "PASS", checks["disk"]


def test_human_output_is_one_line_per_check(state):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "appliance",
            "doctor",
            "--config",
            str(REPO / "config" / "nocturne.toml"),
            "--state-dir",
            str(state),
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    lines = proc.stdout.strip().splitlines()
    body, summary = lines[:-2], lines[-1]
    assert body and all(ln.split()[0] in ("PASS", "WARN", "FAIL") for ln in body)
    fails = sum(ln.startswith("FAIL") for ln in body)
    assert summary.startswith(f"{fails} failed, ") and proc.returncode == 1


def test_unparsable_config_is_one_failed_check(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[camera]\nsource = "webcam"\n')
    rc, checks, order = doctor("--config", str(bad))
    assert order == ["config"] and rc == 1
    assert (
        checks["config"][0] == "FAIL"
        and "camera.source" in checks["config"][1]
        and "webcam" in checks["config"][1]
    )


@pytest.fixture
def broker(make_broker):
    return make_broker(users={"nocturne": "s3cret"})


@pytest.fixture
def bedside(tmp_path):
    relay = PtyRelay(str(tmp_path / "nocturne-bedside"), rate=0.0, seed=3).start()
    unit = UnitProcess(relay.unit_path)
    assert unit.wait_for("READY", 10), "unit firmware did not start"
    yield relay
    unit.stop()
    relay.stop()


def test_real_broker_and_pty_bedside_unit_pass(tmp_path, state, broker, bedside):
    pw = tmp_path / "mqtt-password"
    pw.write_text("s3cret\n")
    conf = write_config(
        tmp_path / "n.toml",
        state,
        mqtt={
            "enabled": True,
            "host": "127.0.0.1",
            "port": broker.port,
            "username": "nocturne",
            "password_file": str(pw),
        },
        bedside={"enabled": True, "port": bedside.link_path},
    )
    _, checks, _ = doctor("--config", str(conf))
    assert "outputs" not in checks
    assert checks["broker"] == ("PASS", f"MQTT CONNECT to 127.0.0.1:{broker.port} as nocturne accepted")
    assert checks["bedside: port"][0] == "PASS" and checks["bedside: port"][1].startswith(
        bedside.link_path + " -> /dev/pts/"
    )
    assert checks["permissions: bedside port"][0] == "PASS"
    assert checks["bedside: unit"][0] == "PASS" and "answered the handshake" in checks["bedside: unit"][1]
    # Doctor's connection used its own client id, and the broker saw it leave cleanly.
    log = broker.log.read_text()
    assert "nocturne-doctor-" in log


def test_wrong_broker_password_fails(tmp_path, state, broker):
    pw = tmp_path / "mqtt-password"
    pw.write_text("wrong\n")
    conf = write_config(
        tmp_path / "n.toml",
        state,
        mqtt={
            "enabled": True,
            "host": "127.0.0.1",
            "port": broker.port,
            "username": "nocturne",
            "password_file": str(pw),
        },
    )
    rc, checks, _ = doctor("--config", str(conf))
    assert rc == 1
    assert checks["broker"][0] == "FAIL" and "refused" in checks["broker"][1]
    assert "Not authorized" in checks["broker"][1] or "Bad user name or password" in checks["broker"][1]


def test_broker_down_fails_with_tcp_error(tmp_path, state):
    port = free_port()
    conf = write_config(tmp_path / "n.toml", state, mqtt={"enabled": True, "host": "127.0.0.1", "port": port})
    _, checks, _ = doctor("--config", str(conf), "--timeout", "2")
    assert checks["broker"][0] == "FAIL" and f"TCP connect to 127.0.0.1:{port} failed" in checks["broker"][1]


def test_bedside_port_without_a_unit_fails(tmp_path, state):
    relay = PtyRelay(str(tmp_path / "nocturne-bedside"), rate=0.0, seed=4).start()  # cable, no unit
    try:
        conf = write_config(tmp_path / "n.toml", state, bedside={"enabled": True, "port": relay.link_path})
        rc, checks, _ = doctor("--config", str(conf), "--timeout", "1.5")
    finally:
        relay.stop()
    assert checks["bedside: port"][0] == "PASS"
    assert checks["bedside: unit"][0] == "FAIL" and "no handshake" in checks["bedside: unit"][1]
    assert rc == 1


def test_missing_bedside_port_fails(tmp_path, state):
    conf = write_config(tmp_path / "n.toml", state, bedside={"enabled": True, "port": str(tmp_path / "nope")})
    _, checks, _ = doctor("--config", str(conf))
    assert checks["bedside: port"][0] == "FAIL" and "does not exist" in checks["bedside: port"][1]


def test_model_and_manifest(tmp_path, state):
    from appliance.depth.manifest import write_manifest

    model = tmp_path / "depth.onnx"
    model.write_bytes(os.urandom(4096))
    write_manifest(model, kind="relative", input_height=266, input_width=350)
    conf = write_config(tmp_path / "n.toml", state, depth={"model": str(model)})
    _, checks, _ = doctor("--config", str(conf))
    assert checks["model"][0] == "PASS" and "matches its manifest" in checks["model"][1]
    data = bytearray(model.read_bytes())
    data[100] ^= 0xFF
    model.write_bytes(bytes(data))
    rc, checks, _ = doctor("--config", str(conf))
    assert checks["model"][0] == "FAIL" and "SHA-256 mismatch" in checks["model"][1] and rc == 1
    os.remove(str(model)[:-5] + ".json")
    _, checks, _ = doctor("--config", str(conf))
    assert checks["model"][0] == "FAIL" and "manifest missing" in checks["model"][1]


def test_real_camera_without_model_fails(tmp_path, state):
    conf = write_config(tmp_path / "n.toml", state, camera={"source": "v4l2", "device": "/dev/null"})
    _, checks, _ = doctor("--config", str(conf))
    assert checks["model"][0] == "FAIL" and "needs a depth model" in checks["model"][1]
    # /dev/null is a character device but not V4L2 (major 81): the service's DeviceAllow= would refuse it.
    assert checks["camera: device"][0] == "FAIL" and "not a V4L2 device" in checks["camera: device"][1]


def test_missing_camera_device_fails(tmp_path, state):
    conf = write_config(
        tmp_path / "n.toml", state, camera={"source": "v4l2", "device": str(tmp_path / "video9")}
    )
    _, checks, _ = doctor("--config", str(conf))
    assert checks["camera: device"][0] == "FAIL" and "does not exist" in checks["camera: device"][1]


@pytest.mark.skipif(
    os.geteuid() != 0, reason="needs root to judge another user's permissions on root's files"
)
def test_permissions_are_judged_for_the_service_user(tmp_path, state):
    state.chmod(0o700)  # root's private directory
    conf = write_config(tmp_path / "n.toml", state)
    conf.chmod(0o600)
    tmp_path.chmod(0o755)
    rc, checks, _ = doctor("--config", str(conf), "--user", "nobody")
    assert checks["permissions: state dir"] == ("FAIL", f"user nobody cannot write {state}")
    assert checks["permissions: config"][0] == "FAIL" and "cannot read" in checks["permissions: config"][1]
    assert rc == 1
    # The same files are fine for root.
    _, checks, _ = doctor("--config", str(conf), "--user", "root")
    assert checks["permissions: state dir"][0] == "PASS" and checks["permissions: config"][0] == "PASS"


def test_missing_state_dir_fails(tmp_path):
    conf = write_config(tmp_path / "n.toml", tmp_path / "not-yet")
    _, checks, _ = doctor("--config", str(conf))
    assert (
        checks["permissions: state dir"][0] == "FAIL"
        and "does not exist" in checks["permissions: state dir"][1]
    )


def test_unknown_user_is_a_usage_error(state):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "appliance",
            "doctor",
            "--state-dir",
            str(state),
            "--user",
            "no-such-user-xyz",
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert proc.returncode == 64 and "no-such-user-xyz" in proc.stderr and "Traceback" not in proc.stderr


def _write_status(state_dir, age_s, **fields):
    import datetime

    wall = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(seconds=age_s)
    status = {
        "format": "nocturne-status/1",
        "pid": 1,
        "updated": wall.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z",
    }
    status.update(fields)
    (state_dir / "status.json").write_text(json.dumps(status))


def test_running_daemon_in_fault_fails_and_its_devices_are_left_alone(tmp_path, state):
    _write_status(state, 0.5, state="FAULT", faults=["camera-lost"])
    relay = PtyRelay(str(tmp_path / "nocturne-bedside"), rate=0.0, seed=5).start()
    try:
        conf = write_config(tmp_path / "n.toml", state, bedside={"enabled": True, "port": relay.link_path})
        rc, checks, _ = doctor("--config", str(conf))
    finally:
        relay.stop()
    assert checks["daemon"][0] == "FAIL" and "state FAULT, faults camera-lost" in checks["daemon"][1]
    # The daemon holds the port: doctor does not try a handshake (which would fail and mislead).
    assert checks["bedside: unit"][0] == "WARN" and "daemon is running" in checks["bedside: unit"][1]
    assert rc == 1


def test_running_daemon_ok_passes(tmp_path, state):
    _write_status(state, 0.5, state="OK", faults=[])
    _, checks, _ = doctor("--config", str(write_config(tmp_path / "n.toml", state)))
    assert checks["daemon"][0] == "PASS" and "state OK" in checks["daemon"][1]


def test_stale_status_means_not_running(tmp_path, state):
    _write_status(state, 60.0, state="OK", faults=[])
    _, checks, _ = doctor("--config", str(write_config(tmp_path / "n.toml", state)))
    assert checks["daemon"][0] == "WARN" and "not running" in checks["daemon"][1]
