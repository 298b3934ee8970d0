"""install.sh's venv step for real: `python -m venv` + `pip install` of the checkout; verify on that root.

What this does not test: pip resolving and downloading numpy/onnxruntime/opencv (minutes, and the network);
the venv sees Debian's python3-setuptools/python3-wheel through --system-site-packages and pip runs with
--no-deps --no-index, so the test is offline and takes seconds. Everything else is the production path.
"""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.test_install import make_checkout, run_install
from tests.test_systemd_unit import UNIT, add_host_units, analyze

DEBIAN_PYTHON = "/usr/bin/python3"


def _debian_python_can_build():
    if not os.path.exists(DEBIAN_PYTHON):
        return False
    probe = "import sys, venv, ensurepip, setuptools, wheel; sys.exit(sys.version_info < (3, 11))"
    return (
        subprocess.run([DEBIAN_PYTHON, "-c", probe], check=False, capture_output=True, timeout=30).returncode
        == 0
    )


pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="install.sh sets owners (root:nocturne); run as root"),
    pytest.mark.skipif(
        not _debian_python_can_build(),
        reason="needs /usr/bin/python3 >= 3.11 with python3-venv, python3-setuptools, python3-wheel",
    ),
]
OFFLINE = [
    "--python",
    DEBIAN_PYTHON,
    "--system-site-packages",
    "--pip-args",
    "--no-deps --no-index --no-build-isolation",
]


@pytest.fixture(scope="module")
def venv_root(tmp_path_factory):
    base = tmp_path_factory.mktemp("venv")
    root = base / "root"
    root.mkdir()
    checkout = make_checkout(base / "checkout")
    run_install(checkout, root, *OFFLINE)
    return checkout, root


def venv_python(root):
    return root / "opt/nocturne/venv/bin/python"


def test_venv_has_the_console_script(venv_root):
    _, root = venv_root
    script = root / "opt/nocturne/venv/bin/nocturne"
    assert script.is_file() and os.access(script, os.X_OK)
    shebang = script.read_text().splitlines()[0]
    assert shebang.startswith(f"#!{root}/opt/nocturne/venv/bin/python"), shebang


def test_package_is_installed_as_a_copy_not_the_checkout(venv_root):
    checkout, root = venv_root
    proc = subprocess.run(
        [
            str(venv_python(root)),
            "-c",
            "import appliance, firmware_bridge; print(appliance.__file__); print(firmware_bridge.__file__)",
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
        env={"PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    for line in proc.stdout.split():
        assert line.startswith(f"{root}/opt/nocturne/venv/lib/"), line
    # pip built from a staged copy: nothing was written into the checkout.
    leftovers = [p.name for p in checkout.iterdir() if p.name == "build" or p.name.endswith(".egg-info")]
    assert leftovers == []


def test_installed_command_checks_the_installed_config(venv_root):
    # What ExecStartPre= runs, with the venv's own console script. `config check` needs only the standard
    # library, so it works without numpy in this offline venv.
    _, root = venv_root
    proc = subprocess.run(
        [
            str(root / "opt/nocturne/venv/bin/nocturne"),
            "config",
            "check",
            str(root / "etc/nocturne/nocturne.toml"),
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
        env={"PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK" in proc.stdout


def test_verify_is_clean_with_the_real_venv(venv_root):
    _, root = venv_root
    if not (root / "usr/lib/systemd/system").exists():
        add_host_units(root)
    proc = analyze("verify", f"--root={root}", UNIT)
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc.stdout + proc.stderr


def test_reinstall_reuses_the_venv_and_installs_the_new_code(venv_root):
    checkout, root = venv_root
    marker = checkout / "appliance" / "_install_marker.py"
    marker.write_text("VALUE = 'second install'\n")
    python_before = venv_python(root).resolve()
    try:
        run_install(checkout, root, *OFFLINE)
    finally:
        marker.unlink()
    assert venv_python(root).resolve() == python_before
    proc = subprocess.run(
        [str(venv_python(root)), "-c", "import appliance._install_marker as m; print(m.VALUE)"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
        env={"PATH": "/usr/bin:/bin"},
    )
    assert proc.stdout.strip() == "second install", proc.stderr


def test_uninstall_removes_the_venv(venv_root, tmp_path):
    checkout, root = venv_root
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, symlinks=True)
    run_install(checkout, copy, "--uninstall")
    assert not (copy / "opt/nocturne").exists()
    assert Path(copy / "etc/nocturne/nocturne.toml").is_file()
