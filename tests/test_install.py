"""install.sh in throwaway roots: fresh layout, edited config kept, uninstall keeps data, idempotence."""

import hashlib
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOT_ONLY = pytest.mark.skipif(
    os.geteuid() != 0, reason="install.sh sets owners (root:nocturne); run as root"
)

# Every file a fresh install lays out (besides the venv) and its mode.
LAYOUT = {
    "etc/systemd/system/nocturne.service": 0o644,
    "etc/sysusers.d/nocturne.conf": 0o644,
    "etc/tmpfiles.d/nocturne.conf": 0o644,
    "etc/udev/rules.d/70-nocturne-bedside.rules": 0o644,
    "etc/nocturne/nocturne.toml": 0o640,
    "etc/nocturne/nocturne.toml.dist": 0o640,
    "opt/nocturne/docs/install.md": 0o644,
}
DIRS = {  # directory: (mode, owner user, owner group)
    "etc/nocturne": (0o750, "root", "nocturne"),
    "var/lib/nocturne": (0o750, "nocturne", "nocturne"),
    "var/lib/nocturne/clips": (0o750, "nocturne", "nocturne"),
    "var/log/nocturne": (0o750, "nocturne", "nocturne"),
}


def default_config_text():
    """The shipped default configuration: config/nocturne.toml, or what `nocturne config default` prints."""
    shipped = REPO / "config" / "nocturne.toml"
    if shipped.is_file():
        return shipped.read_text()
    from appliance.commands.config_cmd import default_toml

    return default_toml()


def make_checkout(dest, config_text=None, with_config=True):
    """A copy of the parts of the checkout install.sh reads, so a test can change the shipped default."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(REPO / "install.sh", dest / "install.sh")
    shutil.copy2(REPO / "pyproject.toml", dest / "pyproject.toml")
    for sub in ("systemd", "appliance", "firmware_bridge"):
        shutil.copytree(REPO / sub, dest / sub, ignore=shutil.ignore_patterns("__pycache__"))
    (dest / "docs").mkdir(exist_ok=True)
    if (REPO / "docs" / "install.md").is_file():
        shutil.copy2(REPO / "docs" / "install.md", dest / "docs" / "install.md")
    else:
        (dest / "docs" / "install.md").write_text("placeholder\n")
    if with_config:
        (dest / "config").mkdir(exist_ok=True)
        (dest / "config" / "nocturne.toml").write_text(
            config_text if config_text is not None else default_config_text()
        )
    return dest


def run_install(checkout, root, *args, check=True):
    env = dict(os.environ, TMPDIR=str(Path(root).parent))
    proc = subprocess.run(
        ["sh", str(Path(checkout) / "install.sh"), "--root", str(root), *args],
        check=False,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"install.sh {' '.join(args)} exited {proc.returncode}\n"
            f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
        )
    return proc


def ids_in_root(root, kind, name):
    """Numeric uid/gid of `name` in the root's /etc/passwd or /etc/group (None if absent)."""
    table = Path(root) / "etc" / ("passwd" if kind == "user" else "group")
    for line in table.read_text().splitlines():
        fields = line.split(":")
        if fields[0] == name:
            return int(fields[2])
    return None


def group_members(root, name):
    for line in (Path(root) / "etc" / "group").read_text().splitlines():
        fields = line.split(":")
        if fields[0] == name:
            return set(filter(None, fields[3].split(",")))
    return None


def snapshot(root, skip=("opt/nocturne/venv",)):
    """{relative path: (type, mode, uid, gid, content hash or link target)} of everything under root."""
    root = Path(root)
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            rel = str(path.relative_to(root))
            if any(rel == s or rel.startswith(s + "/") for s in skip):
                continue
            st = path.lstat()
            if stat.S_ISLNK(st.st_mode):
                what = ("link", os.readlink(path))
            elif stat.S_ISDIR(st.st_mode):
                what = ("dir", None)
            else:
                what = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
            out[rel] = (what, stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid)
    return out


HOST_PATHS = (
    "/etc/systemd/system/nocturne.service",
    "/etc/udev/rules.d/70-nocturne-bedside.rules",
    "/etc/nocturne",
    "/opt/nocturne",
    "/etc/passwd",
    "/etc/group",
)


def host_state(path):
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return (st.st_mode, st.st_size, st.st_mtime_ns)


@pytest.fixture
def checkout(tmp_path):
    return make_checkout(tmp_path / "checkout")


@pytest.fixture
def root(tmp_path):
    r = tmp_path / "root"
    r.mkdir()
    return r


@ROOT_ONLY
def test_fresh_install_lays_out_every_file(checkout, root):
    host = {p: host_state(p) for p in HOST_PATHS}
    proc = run_install(checkout, root, "--no-venv")
    assert {p: host_state(p) for p in HOST_PATHS} == host, "a --root install changed the host"
    for rel, mode in LAYOUT.items():
        path = root / rel
        assert path.is_file(), f"{rel} missing after install"
        assert stat.S_IMODE(path.stat().st_mode) == mode, f"{rel}: mode {oct(path.stat().st_mode)}"
    uid, gid = ids_in_root(root, "user", "nocturne"), ids_in_root(root, "group", "nocturne")
    assert uid is not None and gid is not None, (
        "systemd-sysusers did not create the nocturne user in the root"
    )
    assert {"nocturne"} <= group_members(root, "video") and {"nocturne"} <= group_members(root, "dialout")
    for rel, (mode, user, group) in DIRS.items():
        st = (root / rel).stat()
        assert stat.S_IMODE(st.st_mode) == mode, f"{rel}: mode {oct(st.st_mode)}"
        assert st.st_uid == (0 if user == "root" else uid) and st.st_gid == gid, (
            f"{rel}: owner {st.st_uid}:{st.st_gid}"
        )
    conf = root / "etc/nocturne/nocturne.toml"
    assert (conf.stat().st_uid, conf.stat().st_gid) == (0, gid)
    # The installed unit, snippets and default config are the checkout's, byte for byte.
    assert (root / "etc/systemd/system/nocturne.service").read_bytes() == (
        checkout / "systemd/nocturne.service"
    ).read_bytes()
    assert (root / "etc/sysusers.d/nocturne.conf").read_bytes() == (
        checkout / "systemd/nocturne.sysusers"
    ).read_bytes()
    assert (root / "etc/tmpfiles.d/nocturne.conf").read_bytes() == (
        checkout / "systemd/nocturne.tmpfiles"
    ).read_bytes()
    assert conf.read_text() == (checkout / "config/nocturne.toml").read_text()
    assert os.readlink(root / "usr/local/bin/nocturne") == "/opt/nocturne/venv/bin/nocturne"
    assert "installed the default configuration" in proc.stdout
    assert "Next steps" in proc.stdout and "nocturne doctor" in proc.stdout
    # Nothing was left in the checkout or in TMPDIR.
    assert sorted(p.name for p in root.parent.iterdir()) == ["checkout", "root"]


@ROOT_ONLY
def test_installed_default_config_passes_config_check(checkout, root):
    run_install(checkout, root, "--no-venv")
    proc = subprocess.run(
        [sys.executable, "-m", "appliance", "config", "check", str(root / "etc/nocturne/nocturne.toml")],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout


@ROOT_ONLY
def test_reinstall_keeps_an_edited_config_and_installs_new_default_beside_it(tmp_path, root):
    old = make_checkout(tmp_path / "v1")
    run_install(old, root, "--no-venv")
    conf = root / "etc/nocturne/nocturne.toml"
    edited = conf.read_text().replace('room = "Bedroom"', 'room = "Mia\'s room"')
    assert edited != conf.read_text(), 'default config has no room = "Bedroom" line to edit'
    conf.write_text(edited)
    new_default = default_config_text() + "\n# a later version's default\n"
    new = make_checkout(tmp_path / "v2", config_text=new_default)
    proc = run_install(new, root, "--no-venv")
    assert conf.read_text() == edited, "an edited configuration was overwritten"
    assert (root / "etc/nocturne/nocturne.toml.dist").read_text() == new_default
    assert "kept your edited" in proc.stdout


@ROOT_ONLY
def test_reinstall_updates_an_unedited_config(tmp_path, root):
    run_install(make_checkout(tmp_path / "v1"), root, "--no-venv")
    new_default = default_config_text() + "\n# a later version's default\n"
    proc = run_install(make_checkout(tmp_path / "v2", config_text=new_default), root, "--no-venv")
    assert (root / "etc/nocturne/nocturne.toml").read_text() == new_default
    assert "updated the unedited" in proc.stdout


@ROOT_ONLY
def test_a_config_without_dist_record_counts_as_edited(checkout, root):
    # An existing file we did not install (no .dist beside it): never overwrite it.
    (root / "etc/nocturne").mkdir(parents=True)
    (root / "etc/nocturne/nocturne.toml").write_text('[general]\nroom = "Nursery"\n')
    run_install(checkout, root, "--no-venv")
    assert (root / "etc/nocturne/nocturne.toml").read_text() == '[general]\nroom = "Nursery"\n'


@ROOT_ONLY
def test_uninstall_keeps_config_clips_and_logs(checkout, root):
    run_install(checkout, root, "--no-venv")
    conf = root / "etc/nocturne/nocturne.toml"
    conf.write_text(conf.read_text() + "\n# edited\n")
    clip = root / "var/lib/nocturne/clips/2026-12-13T03-12-44Z-alarm"
    clip.mkdir()
    (clip / "meta.json").write_text('{"format": "nocturne-depth/1"}')
    (root / "var/log/nocturne/events.jsonl").write_text('{"event": "alarm"}\n')
    proc = run_install(checkout, root, "--uninstall")
    for rel in (
        "etc/systemd/system/nocturne.service",
        "etc/sysusers.d/nocturne.conf",
        "etc/tmpfiles.d/nocturne.conf",
        "etc/udev/rules.d/70-nocturne-bedside.rules",
        "opt/nocturne",
        "usr/local/bin/nocturne",
    ):
        assert not os.path.lexists(root / rel), f"{rel} left after uninstall"
    assert conf.read_text().endswith("# edited\n")
    assert (clip / "meta.json").is_file() and (root / "var/log/nocturne/events.jsonl").is_file()
    assert ids_in_root(root, "user", "nocturne") is not None, "uninstall must keep the user owning the clips"
    assert "kept" in proc.stdout
    # Uninstalling twice is harmless.
    run_install(checkout, root, "--uninstall")


@ROOT_ONLY
def test_uninstall_leaves_a_foreign_command_link(checkout, root):
    run_install(checkout, root, "--no-venv")
    link = root / "usr/local/bin/nocturne"
    link.unlink()
    link.symlink_to("/home/dev/nocturne-dev/bin/nocturne")
    run_install(checkout, root, "--uninstall")
    assert os.readlink(link) == "/home/dev/nocturne-dev/bin/nocturne"


@ROOT_ONLY
def test_install_is_idempotent(checkout, root):
    run_install(checkout, root, "--no-venv")
    first = snapshot(root)
    run_install(checkout, root, "--no-venv")
    second = snapshot(root)
    assert first == second, {
        k: (first.get(k), second.get(k)) for k in set(first) | set(second) if first.get(k) != second.get(k)
    }


@ROOT_ONLY
def test_reinstall_after_uninstall_restores_everything(checkout, root):
    run_install(checkout, root, "--no-venv")
    first = snapshot(root)
    run_install(checkout, root, "--uninstall")
    run_install(checkout, root, "--no-venv")
    assert snapshot(root) == first


@ROOT_ONLY
def test_bedside_usb_ids_and_serial_are_configurable(checkout, root):
    run_install(
        checkout,
        root,
        "--no-venv",
        "--bedside-vid",
        "2E8A",
        "--bedside-pid",
        "000a",
        "--bedside-serial",
        "E6614103E7",
    )
    rule = [
        ln
        for ln in (root / "etc/udev/rules.d/70-nocturne-bedside.rules").read_text().splitlines()
        if ln and not ln.startswith("#")
    ]
    assert len(rule) == 1
    assert 'ATTRS{idVendor}=="2e8a", ATTRS{idProduct}=="000a", ATTRS{serial}=="E6614103E7",' in rule[0]
    assert "10c4" not in rule[0] and "ea60" not in rule[0]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--bedside-vid", "10c"], "--bedside-vid '10c': must be 4 hex digits"),
        (["--bedside-pid", "zz60"], "--bedside-pid 'zz60': must be 4 hex digits"),
        (["--bedside-serial", 'x", MODE="0666'], "--bedside-serial"),
        (["--frobnicate"], "unknown option '--frobnicate'"),
    ],
)
def test_bad_options_are_refused_before_anything_is_installed(checkout, root, args, message):
    proc = run_install(checkout, root, "--no-venv", *args, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert list(root.iterdir()) == []


def test_missing_root_directory_is_refused(checkout, tmp_path):
    proc = subprocess.run(
        ["sh", str(checkout / "install.sh"), "--root", str(tmp_path / "nope"), "--no-venv"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0 and "no such directory" in proc.stderr


@ROOT_ONLY
def test_without_shipped_config_the_cli_default_is_installed(tmp_path, root):
    # config/nocturne.toml absent from the checkout: install.sh asks `nocturne config default` instead.
    checkout = make_checkout(tmp_path / "checkout", with_config=False)
    run_install(checkout, root, "--no-venv", "--python", sys.executable)
    from appliance.commands.config_cmd import default_toml

    assert (root / "etc/nocturne/nocturne.toml").read_text() == default_toml()


@ROOT_ONLY
def test_venv_from_links_an_existing_venv(checkout, root, tmp_path):
    fake = tmp_path / "venv"
    (fake / "bin").mkdir(parents=True)
    (fake / "bin" / "python").symlink_to(sys.executable)
    run_install(checkout, root, "--venv-from", str(fake))
    assert os.readlink(root / "opt/nocturne/venv") == str(fake)
    run_install(checkout, root, "--uninstall")
    assert (fake / "bin" / "python").exists(), "uninstall followed the venv link and deleted its target"


@ROOT_ONLY
def test_enable_in_a_root_links_the_unit_and_uninstall_unlinks_it(checkout, root):
    proc = run_install(checkout, root, "--no-venv", "--enable")
    wants = root / "etc/systemd/system/multi-user.target.wants/nocturne.service"
    assert os.readlink(wants) == "/etc/systemd/system/nocturne.service", proc.stderr
    run_install(checkout, root, "--uninstall")
    assert not os.path.lexists(wants)
