"""`nocturne setup [--config FILE] [--answers FILE.json]`: the technician's guided install, ending in a config file.

Walks through: camera (lists /dev/v4l/by-id and /dev/video*, or sim / file / rtsp / recording) and what it
really delivers; depth model and camera-to-mattress distance; a calibration with a depth-only preview PNG
(as `nocturne calibrate --camera`); the MQTT broker, tested as `nocturne doctor` does; the bedside unit
(/dev/nocturne-bedside, /dev/serial/by-id, ttyUSB, ttyACM), which must beep and ACK a TEST as in
`nocturne test-alarm`. Then it writes the configuration: only the keys it asked about change (comments and
every other line of the file stay), the result is validated with `appliance.config` before anything is
written, an existing file is replaced only after a yes and is kept as FILE.bak.

Interactive: each question shows its default in brackets (Enter keeps it). With stdin not a terminal it
refuses, unless `--answers FILE.json` gives the answers ({"camera": "sim", ...}; a key not given takes the
default; an unknown key is an error, so a typo cannot silently fall back to a default).
"""

import json
import os
import sys

DEFAULT_CONFIG = "/etc/nocturne/nocturne.toml"
ANSWER_KEYS = {
    "ignore_daemon": "yes/no: carry on although the daemon is running",
    "camera": "number from the list, a device path, 'sim', 'file:PATH', 'recording:DIR' or an rtsp:// URL",
    "camera_retry": "yes/no: choose another camera after one failed to open",
    "model": "depth model .onnx path ('' for none: only sim / recording sources)",
    "camera_to_mattress_m": "measured camera-to-mattress distance, m (0: metric model)",
    "calibrate": "yes/no: run a calibration now",
    "frames": "frames to calibrate on",
    "preview": "where to write the calibration preview PNG",
    "calibration_continue": "yes/no: carry on after a failed calibration",
    "mqtt_enabled": "yes/no",
    "mqtt_host": "broker host", "mqtt_port": "broker port", "mqtt_topic_prefix": "topic prefix",
    "mqtt_username": "user ('' anonymous)", "mqtt_password_file": "file holding the password",
    "mqtt_password": "the password, written to mqtt_password_file when that file does not exist",
    "mqtt_continue": "yes/no: carry on after a failed broker test",
    "bedside_port": "number from the list, a path, or 'none'",
    "bedside_heard": "yes/no: the unit beeped",
    "bedside_continue": "yes/no: carry on after a failed bedside test",
    "room": "room name shown in alarms",
    "write": "yes/no: write the configuration file",
}


def register(sub):
    p = sub.add_parser(
        "setup",
        help="guided installation: camera, calibration, broker, bedside unit; writes the config",
        description="Interactive set-up for the technician (docs/install.md). Each answer is checked on the "
        "spot (camera opened, calibration run, broker connected, bedside unit beeped); the config file "
        "is validated before it is written and an existing one is kept as FILE.bak.",
    )
    p.add_argument("--config", metavar="FILE", default=None,
                   help=f"configuration file to write (default: {DEFAULT_CONFIG})")
    p.add_argument("--answers", metavar="FILE.json",
                   help="answers for automation and tests (keys: " + ", ".join(ANSWER_KEYS) + ")")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the camera, the broker and the bedside unit (default 5)")
    p.add_argument("--dev", metavar="DIR", default="/dev", help="where to look for devices (default /dev)")
    p.set_defaults(func=run)


# ------------------------------------------------------------------------------------------ answers
class Asker:
    """Questions with defaults; answers from the terminal or from an answers dict (never both)."""

    def __init__(self, answers=None, out=None):
        self.answers = answers
        self.out = out or sys.stdout
        self.interactive = answers is None

    def say(self, text=""):
        print(text, file=self.out, flush=True)

    def ask(self, key, question, default="", check=None):
        """The answer to `question` (a str); `check(answer)` returns a value or raises ValueError(why)."""
        from ..errors import UsageError

        while True:
            prompt = f"{question} [{default}]: "
            if self.interactive:
                try:
                    text = input(prompt).strip()
                except EOFError:
                    raise UsageError("setup aborted: input closed") from None
            else:
                text = str(self.answers[key]).strip() if key in self.answers else ""
                self.say(f"{prompt}{text if key in self.answers else '(default)'}")
            text = text or str(default)
            if check is None:
                return text
            try:
                return check(text)
            except ValueError as exc:
                if not self.interactive:
                    raise UsageError(f"--answers: {key} = {text!r}: {exc}") from None
                self.say(f"  {exc}")

    def yes(self, key, question, default):
        def check(text):
            t = text.lower()
            if t in ("y", "yes", "true", "1"):
                return True
            if t in ("n", "no", "false", "0"):
                return False
            raise ValueError("answer y or n")
        return self.ask(key, question + " (y/n)", "y" if default else "n", check)


def load_answers(path):
    from ..errors import UsageError

    try:
        with open(path, encoding="utf-8") as fh:
            data = json.loads(fh.read())
    except OSError as exc:
        raise UsageError(f"--answers {path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"--answers {path}: not JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(data, dict):
        raise UsageError(f"--answers {path}: must be a JSON object of answers")
    unknown = sorted(set(data) - set(ANSWER_KEYS))
    if unknown:
        raise UsageError(f"--answers {path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(ANSWER_KEYS)}")
    return data


# ----------------------------------------------------------------------------------- TOML editing
def toml_value(v):
    """A Python scalar as TOML text."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    return json.dumps(str(v))  # JSON's string escapes are valid TOML basic-string escapes


def set_toml_values(text, updates):
    """`text` with `updates` {table: {key: value}} applied line by line; comments and other lines stay.

    A `key = ...` line (or a commented-out `# key = ...`) in the table's section is replaced; a missing key
    is added at the end of its section; a missing table is appended.
    """
    import re

    lines = text.splitlines()
    for table, values in updates.items():
        head = next((i for i, ln in enumerate(lines) if re.match(rf"^\s*\[{re.escape(table)}\]\s*(#.*)?$", ln)),
                    None)
        if head is None:
            if lines and lines[-1].strip():
                lines.append("")
            lines.append(f"[{table}]")
            head = len(lines) - 1
        for key, value in values.items():
            end = next((i for i in range(head + 1, len(lines)) if re.match(r"^\s*\[", lines[i])), len(lines))
            new = f"{key} = {toml_value(value)}"
            pat = re.compile(rf"^\s*(#\s*)?{re.escape(key)}\s*=")
            hit = [i for i in range(head + 1, end) if pat.match(lines[i])]
            live = [i for i in hit if not lines[i].lstrip().startswith("#")]
            if live or hit:
                lines[(live or hit)[0]] = new
            else:
                at = end
                while at > head + 1 and not lines[at - 1].strip():
                    at -= 1
                lines.insert(at, new)
    return "\n".join(lines) + "\n"


def validated(text, updates, source):
    """Settings parsed from `text` (ConfigError if invalid) whose updated keys hold the intended values."""
    import tomllib

    from ..config import from_dict
    from ..errors import ConfigError

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: the edited file is not valid TOML ({exc}); nothing written") from None
    settings = from_dict(data, source=source)
    for table, values in updates.items():
        for key, value in values.items():
            got = getattr(getattr(settings, table), key)
            if got != value:
                raise ConfigError(f"{source}: {table}.{key}: edited to {value!r} but reads back as {got!r} "
                                  "(a duplicate key in the file?); nothing written")
    return settings


def write_config(path, text):
    """Write `text` to `path` atomically; an existing file is copied to `path.bak` first and its mode and
    owner are kept (new files: 0640)."""
    import shutil

    path = os.fspath(path)
    st = os.stat(path) if os.path.exists(path) else None
    if st is not None:
        shutil.copy2(path, path + ".bak")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, (st.st_mode & 0o777) if st else 0o640)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if st is not None and os.geteuid() == 0:
            os.chown(tmp, st.st_uid, st.st_gid)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------- devices
def _glob(dev, *patterns):
    import glob

    out = []
    for pat in patterns:
        for p in sorted(glob.glob(os.path.join(dev, pat))):
            if p not in out:
                out.append(p)
    return out


def camera_candidates(dev):
    return _glob(dev, "v4l/by-id/*", "video*")


def bedside_candidates(dev):
    return _glob(dev, "nocturne-bedside", "serial/by-id/*", "ttyUSB*", "ttyACM*")


def parse_camera(text, candidates):
    """{table camera keys} for a camera answer; ValueError(why) if it names nothing usable."""
    t = text.strip()
    if t.isdigit():
        i = int(t)
        if not 1 <= i <= len(candidates):
            raise ValueError(f"pick 1..{len(candidates)}" if candidates else "no camera device listed")
        return {"source": "v4l2", "device": candidates[i - 1]}
    if t == "sim":
        return {"source": "sim"}
    if t.startswith(("rtsp://", "http://", "https://")):
        return {"source": "rtsp", "url": t}
    for prefix in ("file:", "recording:"):
        if t.startswith(prefix):
            path = t[len(prefix):]
            if not os.path.exists(path):
                raise ValueError(f"{path} does not exist")
            return {"source": prefix[:-1], "url": os.path.abspath(path)}
    if t.startswith("/"):
        if not os.path.exists(t):
            raise ValueError(f"{t} does not exist")
        return {"source": "v4l2", "device": t}
    raise ValueError("a number from the list, a /dev path, sim, file:PATH, recording:DIR or rtsp://...")


def _camera_default(c):
    if c.source == "v4l2":
        return c.device
    if c.source in ("file", "recording"):
        return f"{c.source}:{c.url}"
    if c.source == "rtsp":
        return c.url
    return "sim"


# ------------------------------------------------------------------------------------------- steps
def _replace(settings, table, **kw):
    import dataclasses

    return dataclasses.replace(settings, **{table: dataclasses.replace(getattr(settings, table), **kw)})


def _report_lines(asker, report):
    for c in report.checks:
        asker.say(f"  {c['status']}  {c['name']}: {c['detail']}")
    return not report.failed


def step_camera(asker, settings, updates, dev, timeout):
    from .doctor import Report, check_camera, service_identity

    while True:
        cands = camera_candidates(dev)
        asker.say("\nCamera. Devices found:" if cands else "\nCamera. No camera device found under " + dev)
        for i, p in enumerate(cands, 1):
            target = os.path.realpath(p)
            asker.say(f"  {i}. {p}" + (f" -> {target}" if target != p else ""))
        asker.say("  or: sim (simulated bedroom), file:PATH, recording:DIR, rtsp://URL")
        default = _camera_default(settings.camera)
        if settings.camera.source == "sim" and cands:
            default = "1"  # a real install: the first camera rather than the simulation
        cam = asker.ask("camera", "Camera", default, lambda t, c=cands: parse_camera(t, c))
        trial = _replace(settings, "camera", **cam)
        report = Report()
        check_camera(report, trial, service_identity(None), timeout, daemon_running=False)
        # What it really delivers (size, frame rate) is in the check's detail line.
        if _report_lines(asker, report):
            updates.setdefault("camera", {}).update(cam)
            return trial
        if not asker.yes("camera_retry", "The camera did not deliver. Choose another?", True) \
                or not asker.interactive:
            raise _abort("the camera did not deliver a frame")


def step_depth(asker, settings, updates):
    from ..depth import manifest as mf
    from ..errors import ModelError

    needs_model = settings.camera.source not in ("sim", "recording")

    def check_model(text):
        if text in ("", "none"):
            if needs_model:
                raise ValueError(f"camera.source = {settings.camera.source!r} gives images: a depth model is needed")
            return ""
        try:
            m = mf.read_manifest(text)
            mf.verify_model_file(text, m)
        except ModelError as exc:
            raise ValueError(str(exc)) from None
        return os.path.abspath(text)

    asker.say("\nDepth model (the .onnx and its .json manifest)." + ("" if needs_model else
              " Not needed: this source delivers depth; '' keeps none."))
    model = asker.ask("model", "Depth model", settings.depth.model, check_model)
    kind = mf.read_manifest(model).kind if model else "source"
    asker.say(f"  depth from: {kind if model else settings.camera.source + ' source (metric)'}")
    updates.setdefault("depth", {})["model"] = model
    settings = _replace(settings, "depth", model=model)

    def check_distance(text):
        try:
            v = float(text)
        except ValueError:
            raise ValueError("a distance in metres, e.g. 1.8") from None
        if not 0.0 <= v <= 10.0:
            raise ValueError("between 0 and 10 m")
        if kind == "relative" and not v > 0:
            raise ValueError("a relative depth model needs the measured distance (> 0 m)")
        return v

    if kind == "metric":
        asker.say("  metric model: no camera-to-mattress distance needed")
        dist = 0.0
    else:
        asker.say("Camera-to-mattress distance: measure with a tape from the lens to the mattress centre "
                  "along the camera's line of sight" + (" (0: none, the source is metric)" if not model else ""))
        dist = asker.ask("camera_to_mattress_m", "Distance in metres",
                         f"{settings.calibration.camera_to_mattress_m:g}", check_distance)
    updates.setdefault("calibration", {})["camera_to_mattress_m"] = float(dist)
    return _replace(settings, "calibration", camera_to_mattress_m=float(dist))


def step_calibrate(asker, settings, timeout):
    from ..camera_calibration import calibrate_camera
    from ..core import CoreParams

    if not asker.yes("calibrate", "\nRun a calibration now (the bed must be in view, ideally empty)?", True):
        return None

    def check_frames(text):
        n = int(text) if text.isdigit() else -1
        if n < CoreParams().calib_frames:
            raise ValueError(f"a whole number >= {CoreParams().calib_frames}")
        return n

    frames = asker.ask("frames", "Frames to calibrate on", "30", check_frames)
    preview = asker.ask("preview", "Preview PNG", os.path.join(settings.general.state_dir,
                                                                  "calibration-preview.png"))
    out, _ = calibrate_camera(settings, frames, preview=preview, timeout_s=max(timeout, 2.0))
    cam = out["camera"]
    asker.say(f"  camera delivered {cam['width']}x{cam['height']} at {cam['measured_fps']} frames/s "
              f"(reports {cam['fps']:g}); depth {cam['depth_width']}x{cam['depth_height']} from {cam['depth_from']}")
    if out["ok"]:
        asker.say(f"  calibrated: tilt {out['tilt_deg']:.1f} deg, roll {out['roll_deg']:.1f} deg, camera "
                  f"{out['camera_height_above_bed_m']:.2f} m above the bed, bed {out['bed']['length_m']:.2f} x "
                  f"{out['bed']['width_m']:.2f} m, inliers {100 * out['inlier_ratio']:.0f} %, rmse "
                  f"{1000 * out['rmse_m']:.1f} mm ({out['scale_source']})")
        asker.say(f"  preview (depth only): {out['preview']}  <- open it: the white outline must sit on the mattress")
        return out
    asker.say(f"  calibration FAILED: {out['reason']}")
    if not asker.yes("calibration_continue", "Carry on without a calibration (the daemon retries at start)?",
                     False):
        raise _abort("calibration failed: check the view (whole mattress in the picture) and run setup again")
    return out


def step_mqtt(asker, settings, updates, timeout):
    from .doctor import Report, check_broker

    m = settings.mqtt
    asker.say("\nMQTT broker (phone alerts, e.g. Home Assistant's Mosquitto).")
    enabled = asker.yes("mqtt_enabled", "Use an MQTT broker?", True)
    if not enabled:
        updates.setdefault("mqtt", {})["enabled"] = False
        return _replace(settings, "mqtt", enabled=False)

    def check_port(text):
        if not text.isdigit() or not 1 <= int(text) <= 65535:
            raise ValueError("a port number 1..65535")
        return int(text)

    def check_prefix(text):
        if not text.strip("/") or any(c in text for c in "+#"):
            raise ValueError("a topic path without + and #")
        return text

    while True:
        host = asker.ask("mqtt_host", "Broker host", m.host)
        port = asker.ask("mqtt_port", "Broker port", str(m.port), check_port)
        prefix = asker.ask("mqtt_topic_prefix", "Topic prefix", m.topic_prefix, check_prefix)
        user = asker.ask("mqtt_username", "User name ('' for anonymous)", m.username)
        if user == "''":
            user = ""
        values = {"enabled": True, "host": host, "port": port, "topic_prefix": prefix, "username": user}
        if user:
            pw_file = asker.ask("mqtt_password_file", "Password file",
                                m.password_file or "/etc/nocturne/mqtt-password")
            values["password_file"] = pw_file
            if not os.path.exists(pw_file):
                _write_password(asker, pw_file)
        m = _replace(settings, "mqtt", **values).mqtt
        report = Report()
        check_broker(report, _replace(settings, "mqtt", **values), timeout)
        if _report_lines(asker, report):
            break
        if asker.yes("mqtt_continue", "The broker test failed. Carry on anyway (no phone alerts until fixed)?",
                     False):
            break
        if not asker.interactive:
            raise _abort("the MQTT broker test failed")
    updates.setdefault("mqtt", {}).update(values)
    return _replace(settings, "mqtt", **values)


def _write_password(asker, path):
    import grp

    if asker.interactive:
        import getpass
        password = getpass.getpass(f"Password (stored in {path}, not in the config): ")
    else:
        password = str(asker.answers.get("mqtt_password", ""))
    if not password:
        asker.say(f"  no password given: {path} not written (create it before starting the service)")
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(password + "\n")
    try:
        if os.geteuid() == 0:
            os.chown(path, 0, grp.getgrnam("nocturne").gr_gid)  # the daemon reads it, nobody else
    except KeyError:
        pass
    asker.say(f"  password written to {path} (mode 0640)")


def step_bedside(asker, settings, updates, dev, timeout):
    from .test_alarm import CONFIRMED, bedside_test, next_seq, test_event

    while True:
        cands = bedside_candidates(dev)
        asker.say("\nBedside unit. Serial ports found:" if cands else "\nBedside unit. No serial port found under " + dev)
        for i, p in enumerate(cands, 1):
            target = os.path.realpath(p)
            asker.say(f"  {i}. {p}" + (f" -> {target}" if target != p else ""))
        b = settings.bedside
        default = b.port if b.enabled and os.path.exists(b.port) else (cands[0] if cands else "none")

        def check(text, cands=cands):
            if text == "none":
                return ""
            if text.isdigit():
                if not 1 <= int(text) <= len(cands):
                    raise ValueError(f"pick 1..{len(cands)}" if cands else "no port listed: give a path or none")
                return cands[int(text) - 1]
            if not os.path.exists(text):
                raise ValueError(f"{text} does not exist")
            return text

        port = asker.ask("bedside_port", "Bedside unit port ('none': no unit)", default, check)
        if not port:
            updates.setdefault("bedside", {})["enabled"] = False
            return _replace(settings, "bedside", enabled=False)
        trial = _replace(settings, "bedside", enabled=True, port=port)
        asker.say("  sending a TEST: the unit should beep (alarm sound, 3 s) ...")
        r = bedside_test(trial.bedside, test_event(next_seq(settings.general.state_dir)), timeout)
        asker.say(f"  {r['status']}: {r['detail']}")
        if r["status"] == CONFIRMED:
            if asker.yes("bedside_heard", "Did the unit beep?", True):
                break
            asker.say("  the unit ACKed but was not heard: check its volume and buzzer")
        if asker.yes("bedside_continue", "Carry on with this port anyway?", False):
            break
        if not asker.interactive:
            raise _abort("the bedside unit did not confirm the TEST")
    updates.setdefault("bedside", {}).update({"enabled": True, "port": port})
    return trial


def _abort(why):
    from ..errors import UsageError

    return UsageError(f"setup stopped: {why}; nothing written")


# -------------------------------------------------------------------------------------------------- run
def run(args):
    from ..config import load
    from ..errors import NocturneError, UsageError
    from .status import STALE_S, read_status

    if args.answers is None and not sys.stdin.isatty():
        raise UsageError("setup is interactive: run it in a terminal (sudo nocturne setup), or give the "
                         "answers with --answers FILE.json")
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    asker = Asker(load_answers(args.answers) if args.answers else None)
    path = args.config or DEFAULT_CONFIG
    if os.path.exists(path):
        settings = load(path)  # a broken file is reported by name; setup edits a valid file only
        with open(path, encoding="utf-8") as fh:
            base = fh.read()
        asker.say(f"Editing {path} (only the keys asked about change; the old file is kept as {path}.bak).")
    else:
        from ..config import Settings
        settings, base = Settings(source=path), ""
        asker.say(f"Creating {path}.")
    try:
        status, _, age = read_status(settings)
    except Exception:  # noqa: BLE001 - unreadable status: not running
        status, age = None, None
    if status is not None and age is not None and age <= STALE_S:
        asker.say(f"The daemon is running (pid {status.get('pid', '?')}): it holds the camera and the bedside "
                  "port. Stop it first: sudo systemctl stop nocturne")
        if not asker.yes("ignore_daemon", "Carry on anyway?", False):
            raise _abort("the daemon is running")

    updates = {}
    room = asker.ask("room", "Room name (shown in alarms)", settings.general.room)
    updates["general"] = {"room": room}
    settings = step_camera(asker, settings, updates, args.dev, args.timeout)
    settings = step_depth(asker, settings, updates)
    step_calibrate(asker, settings, args.timeout)
    settings = step_mqtt(asker, settings, updates, args.timeout)
    settings = step_bedside(asker, settings, updates, args.dev, args.timeout)
    if not settings.mqtt.enabled and not settings.bedside.enabled:
        asker.say("\nWARNING: neither MQTT nor a bedside unit: no alarm would reach a caregiver "
                  "(`nocturne doctor` fails this).")

    text = set_toml_values(base, updates)
    try:
        validated(text, updates, path)
    except NocturneError as exc:
        raise UsageError(f"setup: the new configuration does not validate: {exc}") from None
    asker.say(f"\nChanges to {path}:")
    for table, values in updates.items():
        for key, value in values.items():
            asker.say(f"  [{table}] {key} = {toml_value(value)}")
    exists = os.path.exists(path)
    question = f"Overwrite {path} (the old one is kept as {path}.bak)?" if exists else f"Write {path}?"
    if not asker.yes("write", question, not exists):
        asker.say("Nothing written.")
        return 1
    try:
        write_config(path, text)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror or exc} (run with sudo?)") from None
    asker.say(f"Written {path}" + (f" (previous: {path}.bak)" if exists else "") + ".")
    if settings.bedside.enabled:
        asker.say("The bedside unit sounds 'monitor lost' until the service runs: that is its fail-safe.")
    asker.say("\nNext steps:\n  sudo systemctl enable --now nocturne\n  sudo nocturne doctor        (every line "
              "PASS)\n  nocturne status             (state OK within a minute)\n  sudo nocturne test-alarm    "
              "(the phone and the bedside unit must show the TEST)")
    return 0
