"""The bedside udev rule: syntax per udev(7) and what it does to a simulated device tree.

This machine has no udevadm, and the udev of Debian 12 (252) has no `udevadm verify` (it came in 254); where
`udevadm verify` exists it runs too. Otherwise the checks here are our own: a small parser for the rule
grammar (keys, operators, quoting) and a matcher with udev's rule that all ATTRS= keys of a rule must match
one and the same ancestor device. It is not udev; it checks what the rule says, not how udev executes it.
"""

import fnmatch
import os
import re
import shutil
import subprocess

import pytest

from tests.test_install import REPO, make_checkout, run_install

RULE_FILE = REPO / "systemd" / "70-nocturne-bedside.rules"

MATCH_ONLY = {
    "ACTION",
    "DEVPATH",
    "KERNEL",
    "KERNELS",
    "SUBSYSTEM",
    "SUBSYSTEMS",
    "DRIVER",
    "DRIVERS",
    "ATTRS",
    "TAGS",
    "TEST",
    "PROGRAM",
    "RESULT",
    "CONST",
}
ASSIGN_ONLY = {"OWNER", "GROUP", "MODE", "SECLABEL", "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS"}
BOTH = {"NAME", "SYMLINK", "ATTR", "SYSCTL", "ENV", "TAG"}
NEEDS_ATTR = {"ATTR", "ATTRS", "ENV", "SYSCTL", "CONST", "SECLABEL", "IMPORT"}
MATCH_OPS, ASSIGN_OPS = {"==", "!="}, {"=", "+=", "-=", ":="}
PAIR = re.compile(r'\s*([A-Z_]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"((?:[^"\\]|\\.)*)"\s*(?:,|$)')


def parse_rules(text):
    """[[(key, attr, op, value)] per rule]; ValueError naming the line for anything udev would reject."""
    rules = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, pairs = 0, []
        while pos < len(line):
            m = PAIR.match(line, pos)
            if not m:
                raise ValueError(f"line {lineno}: cannot parse at column {pos + 1}: {line[pos : pos + 30]!r}")
            key, attr, op, value = m.groups()
            if key not in MATCH_ONLY | ASSIGN_ONLY | BOTH:
                raise ValueError(f"line {lineno}: unknown key {key}")
            if key in NEEDS_ATTR and not attr:
                raise ValueError(f"line {lineno}: {key} needs {{attribute}}")
            if key in MATCH_ONLY and op not in MATCH_OPS:
                raise ValueError(f"line {lineno}: {key} is match-only, got operator {op}")
            if key in ASSIGN_ONLY and op not in ASSIGN_OPS:
                raise ValueError(f"line {lineno}: {key} is assign-only, got operator {op}")
            pairs.append((key, attr, op, value))
            pos = m.end()
        rules.append(pairs)
    return rules


def apply_rule(pairs, device):
    """What the rule assigns to `device`, or None if it does not match.

    device: {"SUBSYSTEM": str, "KERNEL": str, "parents": [{attribute: value}, ...]} (nearest parent first).
    """
    parent_keys = [(a, op, v) for k, a, op, v in pairs if k == "ATTRS"]
    for key, attr, op, value in pairs:
        if (
            op in MATCH_OPS
            and key in ("SUBSYSTEM", "KERNEL")
            and fnmatch.fnmatchcase(device.get(key, ""), value) != (op == "==")
        ):
            return None
    if parent_keys and not any(
        all(fnmatch.fnmatchcase(p.get(a, ""), v) == (op == "==") and a in p for a, op, v in parent_keys)
        for p in device["parents"]
    ):
        return None
    result = {"SYMLINK": [], "ENV": {}, "TAG": []}
    for key, attr, op, value in pairs:
        if op in ASSIGN_OPS:
            if key in ("SYMLINK", "TAG"):
                result[key].append(value)
            elif key == "ENV":
                result["ENV"][attr] = value
            else:
                result[key] = value
    return result


def cp2102(serial="0001", vid="10c4", pid="ea60"):
    return {
        "SUBSYSTEM": "tty",
        "KERNEL": "ttyUSB0",
        "parents": [
            {"port_number": "0"},
            {"bInterfaceNumber": "00"},
            {"idVendor": vid, "idProduct": pid, "serial": serial, "manufacturer": "Silicon Labs"},
            {"idVendor": "1d6b", "idProduct": "0002"},
        ],
    }


def only_rule(text):
    rules = parse_rules(text)
    assert len(rules) == 1
    return rules[0]


def test_rule_parses():
    pairs = only_rule(RULE_FILE.read_text())
    assert ("SUBSYSTEM", None, "==", "tty") in pairs


def test_bedside_adapter_gets_stable_name_group_and_mode():
    out = apply_rule(only_rule(RULE_FILE.read_text()), cp2102())
    assert out is not None
    assert out["SYMLINK"] == ["nocturne-bedside"]
    assert out["GROUP"] == "dialout" and out["MODE"] == "0660"
    # ModemManager must not probe the bedside unit with AT commands.
    assert out["ENV"] == {"ID_MM_DEVICE_IGNORE": "1"}
    assert "systemd" in out["TAG"]


@pytest.mark.parametrize(
    "device",
    [
        cp2102(vid="0403", pid="6001"),  # an FTDI adapter
        cp2102(vid="2e8a", pid="000a"),  # an RP2040's own USB port (its REPL)
        {
            "SUBSYSTEM": "usb",
            "KERNEL": "1-1",
            "parents": cp2102()["parents"][2:],
        },  # the USB device node itself
        {
            "SUBSYSTEM": "tty",
            "KERNEL": "ttyUSB0",  # vid and pid on different ancestors
            "parents": [{"idVendor": "10c4", "idProduct": "0001"}, {"idVendor": "1d6b", "idProduct": "ea60"}],
        },
    ],
)
def test_other_devices_do_not_match(device):
    assert apply_rule(only_rule(RULE_FILE.read_text()), device) is None


def test_group_of_the_rule_exists_on_debian():
    group = apply_rule(only_rule(RULE_FILE.read_text()), cp2102())["GROUP"]
    import grp

    assert grp.getgrnam(group).gr_name == group  # KeyError if Debian had no such group


@pytest.mark.skipif(os.geteuid() != 0, reason="install.sh sets owners (root:nocturne); run as root")
def test_installed_rule_with_serial_matches_only_that_adapter(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    run_install(make_checkout(tmp_path / "checkout"), root, "--no-venv", "--bedside-serial", "A1B2C3")
    pairs = only_rule((root / "etc/udev/rules.d/70-nocturne-bedside.rules").read_text())
    assert apply_rule(pairs, cp2102(serial="A1B2C3"))["SYMLINK"] == ["nocturne-bedside"]
    assert apply_rule(pairs, cp2102(serial="0001")) is None


@pytest.mark.parametrize(
    "line, message",
    [
        ('SUBSYSTEM=="tty", GROUP=="dialout"', "assign-only"),
        ('SUBSYSTEM=="tty", ATTRS{idVendor}="10c4"', "match-only"),
        ('SUBSYSTEM=="tty", SYMLNK+="nocturne-bedside"', "unknown key SYMLNK"),
        ('SUBSYSTEM=="tty", MODE=0660', "cannot parse"),
        ('SUBSYSTEM=="tty" GROUP="dialout"', "cannot parse"),
        ('SUBSYSTEM=="tty", ENV="1"', "needs {attribute}"),
    ],
)
def test_checker_rejects_broken_rules(line, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        parse_rules(line)


def _udevadm_verify():
    udevadm = shutil.which("udevadm")
    if not udevadm:
        return None
    probe = subprocess.run([udevadm, "verify", "--help"], check=False, capture_output=True, timeout=30)
    return udevadm if probe.returncode == 0 else None


@pytest.mark.skipif(
    _udevadm_verify() is None, reason="no `udevadm verify` here (udev < 254 or not installed)"
)
def test_udevadm_verify():
    proc = subprocess.run(
        [_udevadm_verify(), "verify", str(RULE_FILE)], check=False, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
