"""`nocturne doctor [--config FILE] [--json]`: camera, model, disk, clock, broker, bedside unit, permissions.

Each check gives PASS, WARN or FAIL with one line saying what was found; the exit code is 1 when any check
FAILs, else 0. The checks use the daemon's own components (frame source, model manifest, bedside link) so
a PASS means the daemon would get the same answer. Permissions are judged for the user the daemon runs as
(`nocturne` when it exists), not for the technician running this with sudo: root can open everything.
Nothing here writes, logs or prints a camera image; a frame is looked at only for its size.
"""

import json
import os
import sys

PASS, WARN, FAIL = "PASS", "WARN", "FAIL"
DEFAULT_CONFIG = "/etc/nocturne/nocturne.toml"
SERVICE_USER = "nocturne"
V4L_MAJOR = 81  # char-video4linux


def register(sub):
    p = sub.add_parser(
        "doctor",
        help="check the installation and print a pass/fail list",
        description="Checks configuration, camera, depth model and SHA-256, disk space, clock "
        "sync, MQTT broker, bedside unit and permissions. Exit 1 if any check fails.",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help=f"configuration file (default: {DEFAULT_CONFIG} if it exists, else built-in defaults)",
    )
    p.add_argument("--state-dir", metavar="DIR", help="override general.state_dir")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the list")
    p.add_argument(
        "--user",
        metavar="NAME",
        help=f"judge permissions for this user (default: {SERVICE_USER} if it exists, else you)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds to wait for a camera frame, the broker and the bedside unit (default 5)",
    )
    p.set_defaults(func=run)


class Report:
    """The ordered list of (name, status, detail)."""

    def __init__(self):
        self.checks = []

    def add(self, name, status, detail):
        self.checks.append({"name": name, "status": status, "detail": detail})

    @property
    def failed(self):
        return any(c["status"] == FAIL for c in self.checks)


# ---------------------------------------------------------------------------------------------- helpers
def service_identity(name):
    """(description, uid, set of gids) of the user whose permissions matter."""
    import grp
    import pwd

    if name is None:
        try:
            pw = pwd.getpwnam(SERVICE_USER)
        except KeyError:
            return (
                f"you (uid {os.getuid()}; no '{SERVICE_USER}' user here)",
                os.getuid(),
                set(os.getgroups()) | {os.getgid()},
            )
    else:
        try:
            pw = pwd.getpwnam(name)
        except KeyError:
            return None
    gids = {pw.pw_gid} | {g.gr_gid for g in grp.getgrall() if pw.pw_name in g.gr_mem}
    return f"user {pw.pw_name}", pw.pw_uid, gids


def may_access(path, uid, gids, want):
    """Whether uid/gids may `want` ('r', 'w', 'x' letters) `path` by its mode bits (ACLs are not read)."""
    st = os.stat(path)
    if uid == 0:
        return True
    if st.st_uid == uid:
        shift = 6
    elif st.st_gid in gids:
        shift = 3
    else:
        shift = 0
    bits = {"r": 4, "w": 2, "x": 1}
    return all(st.st_mode >> shift & bits[c] for c in want)


def _group_name(gid):
    import grp

    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _device_permission(report, name, path, ident):
    desc, uid, gids = ident
    st = os.stat(path)
    if may_access(path, uid, gids, "rw"):
        report.add(
            name,
            PASS,
            f"{desc} may read and write {path} (group {_group_name(st.st_gid)}, "
            f"mode {st.st_mode & 0o777:04o})",
        )
    else:
        report.add(
            name,
            FAIL,
            f"{desc} cannot read+write {path} (owner {st.st_uid}, group "
            f"{_group_name(st.st_gid)}, mode {st.st_mode & 0o777:04o}); add the user to "
            f"group {_group_name(st.st_gid)} or fix the udev rule",
        )


# ----------------------------------------------------------------------------------------------- checks
def check_camera(report, settings, ident, timeout, daemon_running):
    from ..capture import make_source
    from ..errors import NocturneError

    c = settings.camera
    if c.source == "sim":
        report.add(
            "camera: source",
            WARN,
            "camera.source = 'sim': the simulated bedroom, not a camera; this "
            "box watches no one until [camera] names the real camera",
        )
    if c.source == "v4l2":
        import stat

        if not os.path.exists(c.device):
            report.add(
                "camera: device",
                FAIL,
                f"camera.device: {c.device} does not exist (unplugged? "
                f"`ls /dev/v4l/by-id/` lists the cameras)",
            )
            return
        st = os.stat(c.device)
        if not stat.S_ISCHR(st.st_mode) or os.major(st.st_rdev) != V4L_MAJOR:
            report.add(
                "camera: device",
                FAIL,
                f"camera.device: {c.device} is not a V4L2 device (char major "
                f"{V4L_MAJOR}); the service's DeviceAllow= would refuse it",
            )
            return
        report.add("camera: device", PASS, f"{c.device} is a V4L2 device")
        _device_permission(report, "permissions: camera", c.device, ident)
        if daemon_running:
            report.add(
                "camera: frame",
                WARN,
                "not opened: the daemon is running and streams from it "
                "(`nocturne status` shows its frame rate)",
            )
            return
    source = None
    try:
        source = make_source(settings)
        info = source.open()
        frame = None
        import time

        deadline = time.monotonic() + timeout
        while frame is None and time.monotonic() < deadline:
            frame = source.read(timeout=max(0.05, deadline - time.monotonic()))
    except NocturneError as exc:
        report.add("camera: frame", FAIL, str(exc))
        return
    except Exception as exc:  # noqa: BLE001 - a driver or library failure is a finding, not a crash
        report.add("camera: frame", FAIL, f"{c.source} source failed: {type(exc).__name__}: {exc}")
        return
    finally:
        if source is not None:
            source.close()
    if frame is None:
        report.add(
            "camera: frame", FAIL, f"{info.kind} {info.name} opened but delivered no frame in {timeout:g} s"
        )
        return
    data = frame.depth if frame.depth is not None else frame.image
    what = "depth" if frame.depth is not None else "image"
    shape = "x".join(str(n) for n in getattr(data, "shape", ())[:2][::-1]) or "?"
    del frame, data  # the image goes no further than this function
    report.add(
        "camera: frame",
        PASS,
        f"{info.kind} {info.name}: {what} frame {shape} delivered; source reports "
        f"{info.width}x{info.height}@{info.fps:g}{' ' + info.fourcc if info.fourcc else ''}",
    )


def check_model(report, settings):
    from ..depth import manifest as mf
    from ..errors import ModelError

    model = settings.depth.model
    if not model:
        if settings.camera.source in ("sim", "recording"):
            report.add(
                "model",
                PASS,
                f"depth.model empty: not needed, camera.source = '{settings.camera.source}' delivers depth",
            )
        else:
            report.add(
                "model",
                FAIL,
                "depth.model is empty but a camera image needs a depth model "
                "(`nocturne model export ...`, then set [depth] model)",
            )
        return
    try:
        m = mf.read_manifest(model)
        mf.verify_model_file(model, m)
    except ModelError as exc:
        report.add("model", FAIL, str(exc))
        return
    report.add(
        "model",
        PASS,
        f"{model}: {m.kind} {m.precision} {m.input_width}x{m.input_height}, "
        f"SHA-256 {m.sha256[:12]}... matches its manifest",
    )


def check_disk(report, settings):
    import shutil
    from pathlib import Path

    state = Path(settings.general.state_dir)
    probe = state
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free_mb = shutil.disk_usage(probe).free / 1e6
    clips = Path(settings.clips.dir) if settings.clips.dir else state / "clips"
    used_mb = 0.0
    if clips.is_dir():
        for dirpath, _, files in os.walk(clips):
            for f in files:
                try:
                    used_mb += os.lstat(os.path.join(dirpath, f)).st_size / 1e6
                except OSError:
                    pass
    budget_left = max(0.0, settings.clips.max_total_mb - used_mb) if settings.clips.enabled else 0.0
    detail = (
        f"{free_mb:.0f} MB free at {probe}; clips use {used_mb:.0f} of {settings.clips.max_total_mb:.0f} MB"
    )
    # The daemon's own threshold (it raises 'disk-full' below it): one number for both.
    min_free = settings.general.min_free_mb
    if free_mb < min_free:
        report.add("disk", FAIL, detail + f"; below general.min_free_mb = {min_free:.0f} MB the daemon raises "
                                          "'disk-full' and the outbox and event log may fail")
    elif free_mb < budget_left + min_free:
        report.add("disk", WARN, detail + "; not enough for the clip budget (lower clips.max_total_mb)")
    else:
        report.add("disk", PASS, detail)


def _adjtimex_state():
    """The kernel's clock state from adjtimex(2) with no modes: 'synced', 'unsynced' or None."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        buf = ctypes.create_string_buffer(1024)  # struct timex is ~208 bytes; modes = 0 reads only
        state = libc.adjtimex(buf)
    except (OSError, AttributeError):
        return None
    if state < 0:
        return None
    return "unsynced" if state == 5 else "synced"  # TIME_ERROR: STA_UNSYNC set, nobody disciplines it


def clock_sync_state():
    """(state 'synced' | 'unsynced' | 'unknown', how it was found)."""
    import shutil
    import subprocess

    if os.path.isdir("/run/systemd/system") and shutil.which("timedatectl"):
        try:
            out = subprocess.run(
                ["timedatectl", "show", "-p", "NTPSynchronized", "--value"],
                check=False,
                capture_output=True,
                text=True,
                timeout=5,
            )
            if out.returncode == 0 and out.stdout.strip() in ("yes", "no"):
                return ("synced" if out.stdout.strip() == "yes" else "unsynced"), "timedatectl"
        except (OSError, subprocess.TimeoutExpired):
            pass
    if os.path.exists("/run/systemd/timesync/synchronized"):
        return "synced", "systemd-timesyncd (/run/systemd/timesync/synchronized)"
    if shutil.which("chronyc"):
        try:
            out = subprocess.run(
                ["chronyc", "-n", "tracking"], check=False, capture_output=True, text=True, timeout=5
            )
            for line in out.stdout.splitlines():
                if line.startswith("Leap status"):
                    ok = "Not synchronised" not in line
                    return ("synced" if ok else "unsynced"), "chronyc tracking"
        except (OSError, subprocess.TimeoutExpired):
            pass
    state = _adjtimex_state()
    if state is not None and state == "synced":
        # Only trust the kernel flag for "synced": a clock nobody disciplines and one whose daemon
        # has not told the kernel look the same.
        return state, "kernel adjtimex status (no timedatectl, timesyncd or chrony here)"
    return "unknown", "no timedatectl (with systemd running), timesyncd flag or chronyc here"


def check_clock(report, settings):
    state, how = clock_sync_state()
    tls = bool(settings.mqtt.enabled and (settings.mqtt.tls_ca_file or settings.mqtt.tls_cert_file))
    if state == "synced":
        report.add("clock", PASS, f"synchronised ({how})")
    elif state == "unsynced":
        report.add(
            "clock",
            WARN,
            f"not synchronised ({how}): alarm times will be wrong"
            + ("; TLS to the broker fails on a wrong clock" if tls else ""),
        )
    else:
        report.add("clock", WARN, f"sync state unknown: {how}")


def check_outputs(report, settings):
    if not settings.mqtt.enabled and not settings.bedside.enabled:
        report.add(
            "outputs", FAIL, "mqtt.enabled and bedside.enabled are both false: no alarm reaches a caregiver"
        )


def check_broker(report, settings, timeout):
    import socket
    import threading

    m = settings.mqtt
    if not m.enabled:
        report.add("broker", WARN, "mqtt.enabled = false: no phone alerts")
        return
    try:
        with socket.create_connection((m.host, m.port), timeout=timeout):
            pass
    except OSError as exc:
        report.add("broker", FAIL, f"TCP connect to {m.host}:{m.port} failed: {exc.strerror or exc}")
        return
    from ..errors import OutputError
    from ..outputs.mqtt_client import make_client

    try:
        # Never the daemon's client id: the broker would drop the running daemon's session for ours.
        client = make_client(m, f"nocturne-doctor-{os.getpid()}")
    except OutputError as exc:
        report.add("broker", FAIL, f"mqtt credentials/TLS files: {exc}")
        return
    done = threading.Event()
    result = {}

    def on_connect(client, userdata, flags, reason_code, properties):
        result["rc"] = reason_code
        done.set()

    client.on_connect = on_connect
    try:
        client.connect(m.host, m.port, keepalive=max(5, int(timeout) + 5))
        client.loop_start()
        answered = done.wait(timeout)
    except (OSError, ValueError) as exc:
        report.add("broker", FAIL, f"MQTT CONNECT to {m.host}:{m.port} failed: {exc}")
        return
    finally:
        try:
            client.disconnect()
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        client.loop_stop()
    if not answered:
        report.add(
            "broker",
            FAIL,
            f"{m.host}:{m.port} accepts TCP but sent no MQTT CONNACK in {timeout:g} s "
            "(not an MQTT broker, or TLS expected)",
        )
    elif result["rc"].is_failure:
        report.add("broker", FAIL, f"{m.host}:{m.port} refused the connection: {result['rc']}")
    else:
        auth = f" as {m.username}" if m.username else " anonymously"
        report.add(
            "broker",
            PASS,
            f"MQTT CONNECT to {m.host}:{m.port}{' over TLS' if m.tls_ca_file else ''}{auth} accepted",
        )


def check_bedside(report, settings, ident, timeout, daemon_running):
    import stat
    import time

    b = settings.bedside
    if not b.enabled:
        report.add("bedside", WARN, "bedside.enabled = false: no bedside unit")
        return
    if not os.path.exists(b.port):
        candidates = sorted(os.listdir("/dev/serial/by-id")) if os.path.isdir("/dev/serial/by-id") else []
        report.add(
            "bedside: port",
            FAIL,
            f"bedside.port: {b.port} does not exist (unit unplugged, or its USB ids "
            f"differ from the udev rule's: see `lsusb`, install.sh --bedside-vid/"
            f"--bedside-pid); serial ports seen: {', '.join(candidates) or 'none'}",
        )
        return
    if not stat.S_ISCHR(os.stat(b.port).st_mode):
        report.add("bedside: port", FAIL, f"bedside.port: {b.port} is not a character device")
        return
    target = os.path.realpath(b.port)
    report.add("bedside: port", PASS, f"{b.port}" + (f" -> {target}" if target != b.port else ""))
    _device_permission(report, "permissions: bedside port", b.port, ident)
    if daemon_running:
        report.add(
            "bedside: unit",
            WARN,
            "not opened: the daemon is running and holds the port (`nocturne status` shows the link)",
        )
        return
    from firmware_bridge.link import HostLink

    link = HostLink(b.port, baud=b.baud, heartbeat_s=b.heartbeat_s, link_lost_s=b.link_lost_s)
    link.start()
    try:
        deadline = time.monotonic() + timeout
        status = link.status()
        while not status.up and time.monotonic() < deadline:
            time.sleep(0.05)
            status = link.status()
    finally:
        link.stop()
    if status.up:
        report.add(
            "bedside: unit", PASS, f"the unit answered the handshake (firmware {status.unit_fw or '?'})"
        )
    else:
        report.add(
            "bedside: unit",
            FAIL,
            f"no handshake with a bedside unit on {b.port} in {timeout:g} s: {status.detail}",
        )


def check_state_dir(report, settings, ident):
    desc, uid, gids = ident
    state = settings.general.state_dir
    if not os.path.isdir(state):
        report.add(
            "permissions: state dir",
            FAIL,
            f"general.state_dir: {state} does not exist (systemd creates "
            "it at service start; install.sh's tmpfiles line at install)",
        )
        return
    if not may_access(state, uid, gids, "rwx"):
        report.add("permissions: state dir", FAIL, f"{desc} cannot write {state}")
        return
    if uid == os.getuid():
        import tempfile

        try:
            with tempfile.NamedTemporaryFile(dir=state, prefix=".doctor-"):
                pass
        except OSError as exc:
            report.add("permissions: state dir", FAIL, f"{state}: cannot create a file: {exc.strerror}")
            return
    report.add("permissions: state dir", PASS, f"{desc} may write {state}")


def check_config_readable(report, settings, ident):
    desc, uid, gids = ident
    path = settings.source
    if not os.path.isfile(path):
        return
    if may_access(path, uid, gids, "r"):
        report.add("permissions: config", PASS, f"{desc} may read {path}")
    else:
        report.add(
            "permissions: config",
            FAIL,
            f"{desc} cannot read {path}: chown root:{SERVICE_USER} and chmod 0640 it",
        )


def check_daemon(report, settings):
    """Whether the daemon is running (fresh status.json or the local HTTP endpoint), and its own verdict."""
    from .status import STALE_S, read_status

    try:
        status, where, age = read_status(settings)
    except Exception:  # noqa: BLE001 - a broken status file or endpoint means "not running" here
        status, where, age = None, "", None
    if status is None or age is None or age > STALE_S:
        report.add("daemon", WARN, "not running (no fresh status): camera and bedside unit are opened here")
        return False
    state = status.get("state", "?")
    faults = status.get("faults") or []
    detail = f"running ({where}): state {state}" + (
        f", faults {', '.join(map(str, faults))}" if faults else ""
    )
    report.add(
        "daemon",
        FAIL if state == "FAULT" or faults else WARN if state in ("ALARM", "WARNING") else PASS,
        detail,
    )
    return True


# -------------------------------------------------------------------------------------------------- run
def run(args):
    import dataclasses

    from ..config import load_or_default
    from ..errors import NocturneError, UsageError

    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    report = Report()
    config = args.config or (DEFAULT_CONFIG if os.path.isfile(DEFAULT_CONFIG) else None)
    try:
        settings = load_or_default(config)
    except NocturneError as exc:
        report.add("config", FAIL, str(exc))
        return _print(report, args.json)
    if args.state_dir:
        settings = dataclasses.replace(
            settings, general=dataclasses.replace(settings.general, state_dir=str(args.state_dir))
        )
    report.add(
        "config",
        PASS,
        f"{settings.source} loads (camera.source = {settings.camera.source!r}, "
        f"mqtt.enabled = {settings.mqtt.enabled}, bedside.enabled = {settings.bedside.enabled})",
    )
    ident = service_identity(args.user)
    if ident is None:
        raise UsageError(f"--user {args.user}: no such user")
    daemon_running = check_daemon(report, settings)

    check_outputs(report, settings)
    check_config_readable(report, settings, ident)
    check_state_dir(report, settings, ident)
    check_disk(report, settings)
    check_clock(report, settings)
    check_model(report, settings)
    check_camera(report, settings, ident, args.timeout, daemon_running)
    check_broker(report, settings, args.timeout)
    check_bedside(report, settings, ident, args.timeout, daemon_running)
    return _print(report, args.json)


def _print(report, as_json):
    if as_json:
        print(json.dumps({"ok": not report.failed, "checks": report.checks}, indent=2))
    else:
        width = max(len(c["name"]) for c in report.checks)
        for c in report.checks:
            print(f"{c['status']}  {c['name']:<{width}}  {c['detail']}")
        fails = sum(c["status"] == FAIL for c in report.checks)
        warns = sum(c["status"] == WARN for c in report.checks)
        print(f"\n{fails} failed, {warns} warnings, {len(report.checks) - fails - warns} passed")
    sys.stdout.flush()
    return 1 if report.failed else 0
