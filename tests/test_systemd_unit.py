"""nocturne.service as install.sh lays it out: `systemd-analyze verify` clean, `security` rated OK (<= 2.0).

systemd-analyze runs offline here (no systemd as PID 1) with `--root` pointing at a throwaway root that
install.sh filled. The root also gets a copy of the host's /usr/lib/systemd/system, as a real Debian root has,
so the unit's default dependencies (sysinit.target, ...) resolve; ExecStart's binary is a launcher for this
checkout (a real venv install is tested in test_install_venv.py, which runs verify on it too).
"""

import os
import re
import shlex
import shutil
import subprocess
import sys

import pytest

from tests.test_install import REPO, make_checkout, run_install

ANALYZE = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"
UNIT = "/etc/systemd/system/nocturne.service"
pytestmark = [
    pytest.mark.skipif(
        not os.path.exists(ANALYZE), reason="systemd-analyze not installed (apt install systemd)"
    ),
    pytest.mark.skipif(os.geteuid() != 0, reason="install.sh sets owners (root:nocturne); run as root"),
]


def parse_unit(text):
    """[(section, key, value)] in file order (repeated keys such as DeviceAllow= stay separate)."""
    out, section = [], None
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def make_launcher_venv(path):
    """A directory shaped like a venv whose `nocturne` runs this checkout's CLI with the test's Python."""
    (path / "bin").mkdir(parents=True)
    (path / "bin" / "python").symlink_to(sys.executable)
    launcher = path / "bin" / "nocturne"
    launcher.write_text(
        f"#!/bin/sh\nPYTHONPATH={shlex.quote(str(REPO))} exec {shlex.quote(sys.executable)} "
        f'-m appliance "$@"\n'
    )
    launcher.chmod(0o755)
    return path


def add_host_units(root):
    shutil.copytree("/usr/lib/systemd/system", root / "usr/lib/systemd/system", symlinks=True)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    base = tmp_path_factory.mktemp("unit")
    root = base / "root"
    root.mkdir()
    run_install(make_checkout(base / "checkout"), root, "--no-venv")
    # Inside the root, not linked from outside: systemd-analyze --root resolves links within the root.
    make_launcher_venv(root / "opt/nocturne/venv")
    add_host_units(root)
    return root


def analyze(*args):
    return subprocess.run([ANALYZE, *args], check=False, capture_output=True, text=True, timeout=120)


def exposure(output):
    m = re.search(r"Overall exposure level for nocturne\.service: (\d+\.\d) (\w+)", output)
    assert m, f"no overall exposure line in:\n{output[-2000:]}"
    return float(m.group(1)), m.group(2)


def test_installed_unit_is_the_shipped_one(installed):
    assert (installed / UNIT.lstrip("/")).read_bytes() == (REPO / "systemd/nocturne.service").read_bytes()


def test_verify_is_clean(installed):
    proc = analyze("verify", f"--root={installed}", UNIT)
    # verify exits 0 even for unknown keys and unparsable values, printing a warning: clean = no output.
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc.stdout + proc.stderr


def test_verify_catches_a_typo_and_a_missing_binary(installed, tmp_path):
    # The check above can fail: a copy of the root with a typo'd key and no ExecStart binary is reported.
    bad = tmp_path / "bad"
    shutil.copytree(installed, bad, symlinks=True)
    unit = bad / UNIT.lstrip("/")
    unit.write_text(unit.read_text().replace("ProtectKernelLogs=yes", "ProtectKernalLogs=yes"))
    shutil.rmtree(bad / "opt/nocturne/venv")
    proc = analyze("verify", f"--root={bad}", UNIT)
    out = proc.stdout + proc.stderr
    assert "Unknown key" in out and "ProtectKernalLogs" in out
    assert "/opt/nocturne/venv/bin/nocturne" in out and "not executable" in out


def test_security_exposure_is_ok(installed):
    proc = analyze("security", "--offline=true", f"--root={installed}", "nocturne.service")
    assert proc.returncode == 0, proc.stderr
    value, level = exposure(proc.stdout + proc.stderr)
    print(f"systemd-analyze security: exposure {value} {level}")
    assert value <= 2.0 and level == "OK"
    # --threshold is on the 0-100 scale: 20 = 2.0.
    assert (
        analyze(
            "security", "--offline=true", f"--root={installed}", "--threshold=20", "nocturne.service"
        ).returncode
        == 0
    )


def test_security_rating_discriminates(tmp_path):
    # A bare unit is rated far worse, so the parse above reads a real verdict.
    bare = tmp_path / "bare.service"
    bare.write_text("[Unit]\nDescription=bare\n[Service]\nExecStart=/bin/true\n")
    proc = analyze("security", "--offline=true", str(bare))
    value, level = exposure(proc.stdout.replace("bare.service", "nocturne.service"))
    assert value > 5.0 and level != "OK"


REQUIRED = [
    ("Unit", "StartLimitIntervalSec", "900"),
    ("Unit", "StartLimitBurst", "10"),
    ("Service", "Type", "notify"),
    ("Service", "NotifyAccess", "main"),
    ("Service", "WatchdogSec", "30"),
    ("Service", "Restart", "always"),
    ("Service", "RestartSec", "10"),
    ("Service", "LimitNOFILE", "4096"),
    ("Service", "ExecStartPre", "/opt/nocturne/venv/bin/nocturne config check /etc/nocturne/nocturne.toml"),
    ("Service", "ExecStart", "/opt/nocturne/venv/bin/nocturne run --config /etc/nocturne/nocturne.toml"),
    ("Service", "User", "nocturne"),
    ("Service", "SupplementaryGroups", "video dialout"),
    ("Service", "StateDirectory", "nocturne"),
    ("Service", "LogsDirectory", "nocturne"),
    ("Service", "UMask", "0077"),
    ("Service", "NoNewPrivileges", "yes"),
    ("Service", "ProtectSystem", "strict"),
    ("Service", "ProtectHome", "yes"),
    ("Service", "PrivateTmp", "yes"),
    ("Service", "DevicePolicy", "closed"),
    ("Service", "CapabilityBoundingSet", ""),
    ("Service", "AmbientCapabilities", ""),
    ("Service", "RestrictAddressFamilies", "AF_UNIX AF_INET AF_INET6"),
    ("Service", "SystemCallFilter", "@system-service"),
    ("Service", "SystemCallFilter", "~@privileged @resources"),
    ("Service", "SystemCallErrorNumber", "EPERM"),
    ("Service", "SystemCallArchitectures", "native"),
    ("Service", "MemoryDenyWriteExecute", "yes"),
    ("Service", "PrivateUsers", "yes"),
    ("Service", "ProtectProc", "invisible"),
]


@pytest.mark.parametrize("section, key, value", REQUIRED, ids=[f"{k}={v}" for _, k, v in REQUIRED])
def test_unit_sets(section, key, value):
    assert (section, key, value) in parse_unit((REPO / "systemd/nocturne.service").read_text())


def test_open_file_limit_holds_the_largest_http_server_and_the_reserve():
    # HTTP never takes the descriptors the outputs and state files need (appliance/outputs/http_status.py).
    import dataclasses

    from appliance.config import HttpSettings
    from appliance.outputs.http_status import FD_RESERVE
    limit = int({k: v for s, k, v in parse_unit((REPO / "systemd/nocturne.service").read_text())
                 if s == "Service"}["LimitNOFILE"])
    largest = next(f for f in dataclasses.fields(HttpSettings) if f.name == "max_connections").metadata["le"]
    assert largest + FD_RESERVE + 1 <= limit


def test_devices_are_only_camera_and_bedside_unit():
    allowed = [
        v for s, k, v in parse_unit((REPO / "systemd/nocturne.service").read_text()) if k == "DeviceAllow"
    ]
    assert sorted(allowed) == sorted(
        ["char-video4linux rw", "char-ttyUSB rw", "char-ttyACM rw", "/dev/nocturne-bedside rw"]
    )


def test_exec_start_pre_passes_on_the_installed_default_config(installed):
    # Run the unit's own ExecStartPre= line, re-rooted, through the installed command.
    line = next(
        v for s, k, v in parse_unit((installed / UNIT.lstrip("/")).read_text()) if k == "ExecStartPre"
    )
    argv = [
        str(installed) + a if a.startswith(("/opt/nocturne", "/etc/nocturne")) else a
        for a in shlex.split(line)
    ]
    proc = subprocess.run(argv, check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout


def test_tmpfiles_and_unit_agree_on_the_directories():
    unit = parse_unit((REPO / "systemd/nocturne.service").read_text())
    tmpfiles = [
        ln.split()
        for ln in (REPO / "systemd/nocturne.tmpfiles").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    dirs = {f[1]: (f[2], f[3], f[4]) for f in tmpfiles if f[0] == "d"}
    mode = {k: v for s, k, v in unit}
    assert dirs["/var/lib/nocturne"] == (mode["StateDirectoryMode"], "nocturne", "nocturne")
    assert dirs["/var/log/nocturne"] == (mode["LogsDirectoryMode"], "nocturne", "nocturne")
    assert dirs["/etc/nocturne"] == ("0750", "root", "nocturne")
