"""The skip policy (tests/skip_policy.py) fails a run on a skip that is not on its allow-list, in a real pytest run."""

import os
import subprocess
import sys

from tests import skip_policy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(tmp_path, body):
    (tmp_path / "conftest.py").write_text(
        f"import sys\nsys.path.insert(0, {ROOT!r})\n"
        "from tests.skip_policy import pytest_collectreport, pytest_runtest_logreport, pytest_sessionfinish, "
        "pytest_terminal_summary  # noqa\n")
    (tmp_path / "test_x.py").write_text("import pytest\n\n" + body)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path, check=False)


def test_a_skip_off_the_list_fails_the_run_and_is_named(tmp_path):
    r = _run(tmp_path, "def test_ok():\n    pass\n\n"
                       "def test_needs_a_tool():\n    pytest.skip('needs frobnicate (apt install frobnicate)')\n")
    assert r.returncode == 1, r.stdout
    assert "skips not on the allow-list" in r.stdout
    assert "test_x.py::test_needs_a_tool: needs frobnicate" in r.stdout


def test_a_module_level_skip_off_the_list_fails_too(tmp_path):
    r = _run(tmp_path, "pytest.importorskip('no_such_module_here')\n\ndef test_a():\n    pass\n")
    assert r.returncode == 1 and "no_such_module_here" in r.stdout, r.stdout


def test_an_allowed_skip_passes(tmp_path):
    r = _run(tmp_path, "def test_ok():\n    pass\n\n"
                       "@pytest.mark.skipif(True, reason='cannot mount a tmpfs here: mount: permission denied')\n"
                       "def test_disk_full():\n    pass\n")
    assert r.returncode == 0, r.stdout
    assert "1 passed, 1 skipped" in r.stdout and "cannot mount a tmpfs" in r.stdout   # -rs prints the reason


def test_root_only_skips_are_allowed_only_for_a_non_root_user(monkeypatch):
    reason = "install.sh sets owners (root:nocturne); run as root"
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert skip_policy.allowed(reason)
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    assert skip_policy.allowed(reason) is None       # as root (CI) the test must run
    assert skip_policy.allowed("needs onnx (to build a graph), onnxruntime, cv2") is None


def test_old_udev_is_allowed_only_when_udevadm_is_installed(monkeypatch):
    reason = "no `udevadm verify` here (udev < 254 or not installed)"
    monkeypatch.setattr(skip_policy.os.path, "exists", lambda p: False)
    monkeypatch.setattr(skip_policy.shutil, "which", lambda name: None)
    assert skip_policy.allowed(reason) is None        # tools/test.sh installs udev: a missing one is a defect
    monkeypatch.setattr(skip_policy.shutil, "which", lambda name: "/usr/bin/udevadm")
    assert skip_policy.allowed(reason)
