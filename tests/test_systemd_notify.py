"""The daemon keeps the unit's Type=notify contract, inside the unit's seccomp limits, without systemd.

The test plays systemd's part: it binds the notification socket (with SO_PASSCRED, as systemd does, to see
the sender's PID), starts `nocturne run` on the simulated bedroom with NOTIFY_SOCKET and WATCHDOG_USEC set,
under the MemoryDenyWriteExecute + `@resources` filter of test_systemd_sandbox.py and UMask=0077, then stops
it with SIGTERM as `systemctl stop` would.
- READY=1 arrives (else systemd kills the start after TimeoutStartSec= and the unit restart-loops);
- WATCHDOG=1 comes at most every WATCHDOG_USEC/2, from the main PID (NotifyAccess=main drops others);
- SIGTERM gives STOPPING=1 and exit 0 within TimeoutStopSec=;
- files the daemon creates in its state directory are private (UMask=0077 is not undone).
WatchdogSec= is shortened to 4 s here so the test takes seconds, not a minute.
"""

import os
import platform
import signal
import socket
import stat
import struct
import subprocess
import sys
import time

import pytest

from tests.test_install import REPO
from tests.test_systemd_sandbox import SECCOMP_LAUNCHER, SYSCALLS
from tests.test_systemd_unit import parse_unit

WATCHDOG_S = 4.0


def unit_value(key):
    return next(v for _, k, v in parse_unit((REPO / "systemd/nocturne.service").read_text()) if k == key)


def receive(sock, deadline, messages):
    """Collect (monotonic t, sender pid, text) until `deadline`."""
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, min(0.2, deadline - time.monotonic())))
        try:
            data, ancdata, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except TimeoutError:
            continue
        pid = None
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = struct.unpack("iII", payload[:12])[0]
        messages.append((time.monotonic(), pid, data.decode("utf-8", "replace")))


@pytest.mark.skipif(platform.machine() not in SYSCALLS, reason=f"no syscall numbers for {platform.machine()}")
def test_daemon_notifies_ready_watchdog_and_stopping_under_the_filter(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    conf = tmp_path / "nocturne.toml"
    conf.write_text(f'[general]\nstate_dir = "{state}"\n[http]\nenabled = false\n')
    launcher = tmp_path / "launch.py"
    launcher.write_text(
        "import os\nos.umask(0o077)\n" + SECCOMP_LAUNCHER.format(nr=SYSCALLS[platform.machine()])
    )
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    sock.bind(sock_path)
    env = dict(
        os.environ, PYTHONPATH=str(REPO), NOTIFY_SOCKET=sock_path, WATCHDOG_USEC=str(int(WATCHDOG_S * 1e6))
    )
    env.pop("WATCHDOG_PID", None)
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, str(launcher), "-m", "appliance", "run", "--config", str(conf)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    messages = []
    try:
        start_budget = min(60.0, float(unit_value("TimeoutStartSec")))
        deadline = t0 + start_budget
        while time.monotonic() < deadline and not any("READY=1" in m for _, _, m in messages):
            receive(sock, min(deadline, time.monotonic() + 0.5), messages)
            assert proc.poll() is None, proc.stderr.read().decode(errors="replace")[-3000:]
        ready_at = next((t for t, _, m in messages if "READY=1" in m), None)
        assert ready_at is not None, f"no READY=1 within {start_budget:.0f} s: {messages}"
        receive(sock, ready_at + 2.5 * WATCHDOG_S, messages)
        proc.send_signal(signal.SIGTERM)
        term_at = time.monotonic()
        stop_budget = float(unit_value("TimeoutStopSec"))
        rc = proc.wait(timeout=stop_budget)
        stopped_s = time.monotonic() - term_at
        receive(sock, time.monotonic() + 0.3, messages)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        sock.close()
    stderr = proc.stderr.read().decode(errors="replace")
    assert rc == 0, stderr[-3000:]
    assert {pid for _, pid, _ in messages} == {proc.pid}, "a notification came from another PID"
    pings = [t for t, _, m in messages if "WATCHDOG=1" in m.split("\n")]
    gaps = [b - a for a, b in zip([ready_at, *pings], pings, strict=False)]
    print(
        f"READY after {ready_at - t0:.1f} s; stopped {stopped_s:.1f} s after SIGTERM; "
        f"watchdog gaps {[round(g, 2) for g in gaps]} s"
    )
    assert len(pings) >= 2, messages
    assert max(gaps) <= WATCHDOG_S / 2 + 1.0, f"watchdog gaps {gaps} for WatchdogSec={WATCHDOG_S}"
    assert any("STOPPING=1" in m for _, _, m in messages)
    made = [p for p in state.rglob("*") if p.is_file()]
    assert made, "the daemon wrote nothing to its state directory"
    for path in made:
        assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, f"{path} is readable by others"
