"""`python -m appliance run` as a real subprocess: sd_notify, status, events log, SIGTERM -> exit 0 within 5 s."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.helpers import wait_for
from tests.helpers.pipeline import write_config, write_scene_recording

ROOT = Path(__file__).resolve().parents[1]


def _env(**extra):
    return {**os.environ, "PYTHONPATH": str(ROOT), **extra}


def _cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "appliance", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=_env())



def _events(state):
    p = state / "events.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []


def test_daemon_on_the_simulated_bedroom_notifies_systemd_and_stops_cleanly_on_sigterm(tmp_path):
    cfg = write_config(tmp_path, camera={"source": "sim"})
    state = tmp_path / "state"
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", str(cfg)], cwd=ROOT,
                            env=_env(NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="2000000"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got = []
    done = threading.Event()

    def reader():  # drain like systemd does: a unix datagram queue holds only ~10 messages
        while not done.is_set():
            try:
                got.append(sock.recv(4096).decode())
            except TimeoutError:
                pass
    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        def notified():
            text = "\n".join(got)
            return "READY=1" in text and "WATCHDOG=1" in text and "STATUS=" in text
        assert wait_for(notified, 30.0), (got, proc.poll())
        assert wait_for(lambda: any(e["event"] == "calibrated" for e in _events(state)), 30.0), _events(state)
        st = _cli("status", "--config", str(cfg), "--json")
        assert st.returncode == 0, st.stdout + st.stderr
        status = json.loads(st.stdout)["status"]
        assert status["state"] == "OK" and status["stages"]["analysis"]["alive"]
        assert status["source"]["info"]["kind"] == "sim" and status["watchdog"]["systemd"]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    err = proc.stderr.read()
    assert rc == 0 and took < 5.0, (rc, took, err[-2000:])
    time.sleep(0.5)
    done.set()
    th.join(2.0)
    assert "STOPPING=1" in "\n".join(got)
    assert "info pipeline: pipeline stopped" in err          # one journald-friendly line per record
    assert "Traceback" not in err
    seqs = [e["seq"] for e in _events(state)]
    assert seqs == sorted(seqs) and seqs


def test_daemon_replays_a_recording_and_exits_0_at_its_end_and_seq_continues(tmp_path):
    rec = write_scene_recording(tmp_path / "rec", duration_s=12.0, fps=10.0, seizure=None)
    cfg = write_config(tmp_path, camera={"source": "recording", "url": str(rec)})
    state = tmp_path / "state"
    (state).mkdir()
    (state / "seq.json").write_text(json.dumps({"seq": 41}))   # a previous run's last sequence number
    out = _cli("run", "--config", str(cfg), "--speed", "4", timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "source ended" in out.stderr
    assert json.loads((state / "status.json").read_text())["source"]["finished"]
    evs = _events(state)
    assert [e["event"] for e in evs] == ["calibrated"] and evs[0]["seq"] == 42   # numbering continues


def test_daemon_refuses_to_start_on_a_bad_config_and_says_why(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[camera]\nsource = 'recording'\n")
    out = _cli("run", "--config", str(cfg))
    assert out.returncode == 78 and "camera.url" in out.stderr and "Traceback" not in out.stderr
