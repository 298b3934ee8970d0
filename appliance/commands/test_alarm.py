"""`nocturne test-alarm [--config FILE] [--timeout S] [--json]`: a marked TEST through every output, confirmed.

The event is `{"event": "test", "kind": "test", "test": true, ...}`: every consumer can tell it from a real
alarm. Each output is reported CONFIRMED only on proof of delivery within `--timeout`:
- MQTT: the broker's PUBACK for the event and the state (the output's outbox is empty, health pending 0);
- bedside unit: the unit's ACK of the TEST message (it then sounds the alarm pattern for 3 s);
- event log: the line is written and fsynced; console: printed.
Exit 0 when every enabled output confirmed, 1 otherwise.

Two ways, chosen by whether the daemon runs (a fresh `<state_dir>/status.json`, as `nocturne status`):
- daemon NOT running: this command opens its own connections with the daemon's own output classes
  (`MqttOutput`, `BedsideOutput`, `EventLogOutput`), so a CONFIRMED means the daemon's code path works
  with this configuration. Its MQTT client uses its own client id (the daemon's id would make the broker
  drop the daemon's session) and a throw-away outbox (an unconfirmed TEST must not be delivered hours later
  by the daemon). Side effects a technician should know: the retained `<prefix>/state` then holds this
  TEST and `<prefix>/availability` says `stopped` afterwards (true: no daemon runs); the bedside unit sounds
  *monitor lost* a few seconds after this command ends, because no monitor is running (its fail-safe).
- daemon running: the bedside port can be opened by one process only, and the daemon holds it. So the
  daemon is asked instead, over MQTT (`<prefix>/cmd/test`, the same command a phone sends): MQTT is
  CONFIRMED when the daemon's test event comes back from the broker to this command's subscriber (end to
  end); the bedside unit and event log are CONFIRMED from the daemon's status file: a status written at
  least one rewrite after the test event was emitted shows the output healthy with nothing unacknowledged
  (the bedside link counts a message pending until the unit ACKs it) and, for the bedside unit, the unit
  itself reporting that it is sounding (the TEST plays the alarm pattern for 3 s). Without `[mqtt]` the daemon cannot be
  asked (its HTTP endpoint takes no test command): the command says so and fails.
"""

import json
import os
import sys
import time

DEFAULT_CONFIG = "/etc/nocturne/nocturne.toml"
CONFIRMED, NOT_CONFIRMED, SKIPPED = "CONFIRMED", "NOT CONFIRMED", "SKIPPED"
BUSY_HINTS = ("exclusively lock", "Resource temporarily unavailable", "busy", "Errno 11", "Errno 16")


def register(sub):
    p = sub.add_parser(
        "test-alarm",
        help="send a marked TEST alarm through every output and report which confirmed delivery",
        description="Sends a TEST event (event 'test', kind 'test', test: true) through MQTT, the bedside "
        "unit, the event log and the console; reports per output whether delivery was confirmed "
        "(MQTT PUBACK, bedside ACK). Asks the running daemon (over MQTT) when one runs. Exit 1 if any "
        "enabled output did not confirm.",
    )
    p.add_argument("--config", metavar="FILE",
                   help=f"configuration file (default: {DEFAULT_CONFIG} if it exists, else built-in defaults)")
    p.add_argument("--state-dir", metavar="DIR", help="override general.state_dir")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds each output has to confirm (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the list")
    p.set_defaults(func=run)


def result(output, status, detail, latency_s=None):
    return {"output": output, "status": status, "detail": detail,
            "latency_ms": None if latency_s is None else round(latency_s * 1e3, 1)}


def test_event(seq, state="OK"):
    """The TEST event dict (docs/ARCHITECTURE.md "Alarm events"), clearly marked as a test."""
    from ..outputs.base import wall_clock_iso

    return {"seq": int(seq), "t": None, "wall": wall_clock_iso(), "event": "test", "state": state,
            "kind": "test", "confidence": None, "features": {}, "source": "cli", "test": True,
            "note": "TEST from nocturne test-alarm: not a seizure"}


def next_seq(state_dir):
    """The next event sequence number from the daemon's own sequence file (only while no daemon runs).

    Consumers de-duplicate by `seq`, so a TEST must not reuse a number; without a writable state dir the
    clock's seconds are used (far above any count the daemon reaches: it jumps ahead the same way).
    """
    from ..daemon import SEQ_FILE, Sequencer

    if os.path.isdir(state_dir) and os.access(state_dir, os.W_OK):
        return Sequencer(os.path.join(state_dir, SEQ_FILE)).next()
    return int(time.time())


def _wait(pred, timeout, step=0.02):
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(step)


# --------------------------------------------------------------------------------- own connections
def mqtt_test(mqtt_settings, event, timeout, tmpdir):
    """Publish `event` with the daemon's MqttOutput (own client id, throw-away outbox); confirmed on PUBACK."""
    import dataclasses

    from ..errors import NocturneError
    from ..outputs.mqtt import MqttOutput

    m = dataclasses.replace(mqtt_settings, client_id=f"nocturne-test-alarm-{os.getpid()}", discovery=False,
                            outbox_dir="")
    where = f"{m.host}:{m.port}"
    try:
        out = MqttOutput(m, outbox_dir=os.path.join(tmpdir, "mqtt-outbox"), fsync=False)
        out.start()
    except NocturneError as exc:
        return result("mqtt", NOT_CONFIRMED, str(exc))
    t0 = time.monotonic()
    try:
        out.publish(event)
        ok = _wait(lambda: out.health().pending == 0, timeout)
        latency = time.monotonic() - t0
        h = out.health()
    finally:
        out.stop(timeout=2.0)
    if ok:
        return result("mqtt", CONFIRMED, f"broker {where} acknowledged the TEST event (PUBACK, QoS 1) on "
                      f"{out.topics['event']}", latency)
    return result("mqtt", NOT_CONFIRMED, f"no PUBACK from {where} within {timeout:g} s: {h.detail}")


def bedside_test(bedside_settings, event, timeout, port=None):
    """Send the TEST to the unit with the daemon's BedsideOutput; confirmed when the unit ACKs it.

    Returns the result dict; its detail explains a busy port (the running daemon holds it).
    """
    import threading

    from ..errors import NocturneError
    from ..outputs.bedside import BedsideOutput

    path = port or bedside_settings.port
    if not os.path.exists(path):
        return result("bedside", NOT_CONFIRMED, f"bedside.port: {path} does not exist (unit unplugged, or "
                      "another adapter: `ls -l /dev/serial/by-id/`)")
    try:
        out = BedsideOutput(bedside_settings, port=path)
    except NocturneError as exc:
        return result("bedside", NOT_CONFIRMED, str(exc))
    acked = threading.Event()
    seq = int(event["seq"])

    def delivered(tag, latency):
        if tag == seq:
            acked.set()

    out.link.on_delivered = delivered   # the link reports each ACKed message by the tag it was sent with
    t0 = time.monotonic()
    out.start()
    try:
        up = _wait(lambda: out.link.status().up, timeout)
        if not up:
            detail = out.link.status().detail
            if any(h in detail for h in BUSY_HINTS):
                return result("bedside", NOT_CONFIRMED,
                              f"{path} is busy: another process holds it (the running daemon? "
                              f"`systemctl status nocturne`; stop it, or run test-alarm while it runs with "
                              f"[mqtt] enabled so the daemon is asked): {detail}")
            return result("bedside", NOT_CONFIRMED, f"no handshake with a bedside unit on {path} within "
                          f"{timeout:g} s: {detail}")
        out.publish(event)
        ok = acked.wait(max(0.0, timeout - (time.monotonic() - t0)))
        latency = time.monotonic() - t0
        fw = out.link.status().unit_fw
    finally:
        out.stop(timeout=2.0)
    if ok:
        return result("bedside", CONFIRMED, f"the unit on {path} (firmware {fw or '?'}) acknowledged TEST "
                      f"seq {seq}; it sounds the alarm pattern for 3 s", latency)
    return result("bedside", NOT_CONFIRMED, f"the unit on {path} answered the handshake but did not "
                  f"acknowledge TEST seq {seq} within {timeout:g} s")


def eventlog_test(state_dir, event, timeout):
    from ..daemon import EVENTLOG_FILE
    from ..outputs.eventlog import EventLogOutput

    path = os.path.join(state_dir, EVENTLOG_FILE)
    out = EventLogOutput(path)
    try:
        out.start()
    except OSError as exc:
        return result("eventlog", NOT_CONFIRMED, f"{path}: {exc.strerror or exc}")
    t0 = time.monotonic()
    out.publish(event)
    ok = _wait(lambda: out.health().pending == 0 and out._written > 0 or bool(out.health().detail), timeout)
    h = out.health()
    out.stop(timeout=1.0)
    if ok and not h.detail:
        return result("eventlog", CONFIRMED, f"written and fsynced to {path}", time.monotonic() - t0)
    return result("eventlog", NOT_CONFIRMED, h.detail or f"{path}: not written within {timeout:g} s")


def own_connections(settings, timeout, stream=None):
    """The TEST through this process's own outputs (no daemon running); the console line goes to `stream`."""
    import tempfile

    from ..outputs.console import format_event

    state_dir = settings.general.state_dir
    event = test_event(next_seq(state_dir))
    results = []
    print(format_event(event), file=stream or sys.stdout, flush=True)
    results.append(result("console", CONFIRMED, "printed above"))
    results.append(eventlog_test(state_dir, event, timeout))
    if settings.mqtt.enabled:
        with tempfile.TemporaryDirectory(prefix="nocturne-test-alarm-") as tmp:
            results.append(mqtt_test(settings.mqtt, event, timeout, tmp))
    else:
        results.append(result("mqtt", SKIPPED, "mqtt.enabled = false"))
    if settings.bedside.enabled:
        results.append(bedside_test(settings.bedside, event, timeout))
    else:
        results.append(result("bedside", SKIPPED, "bedside.enabled = false"))
    if settings.http.enabled:
        results.append(result("http", SKIPPED, "the HTTP endpoint serves status to pollers; it is not sent to"))
    return results


# ---------------------------------------------------------------------------------- daemon running
def _output_health(status, name):
    for h in status.get("outputs") or ():
        if h.get("name") == name:
            return h
    return None


def ask_daemon(settings, status, timeout):
    """Ask the running daemon for a TEST over MQTT; confirm MQTT end to end, the others from its status."""
    from ..errors import NocturneError

    enabled = {"mqtt": settings.mqtt.enabled, "bedside": settings.bedside.enabled, "eventlog": True}
    if not settings.mqtt.enabled:
        why = (f"the daemon is running (pid {status.get('pid', '?')}) and holds the bedside port; it takes a "
               "test command only over MQTT and [mqtt] is disabled: stop it (`sudo systemctl stop nocturne`) "
               "and run test-alarm again, then start it")
        return [result(n, NOT_CONFIRMED if on else SKIPPED, why if on else f"{n}.enabled = false")
                for n, on in enabled.items()]
    m = settings.mqtt
    prefix = m.topic_prefix.strip("/")
    t0 = time.monotonic()
    try:
        got = _mqtt_test_roundtrip(m, prefix, int(status.get("seq") or 0), timeout)
    except (NocturneError, OSError, ValueError) as exc:
        return [result("mqtt", NOT_CONFIRMED, f"cannot reach the broker to ask the daemon: {exc}")] + \
            [result(n, NOT_CONFIRMED, "not asked: no MQTT connection to the daemon") for n in ("bedside", "eventlog")
             if enabled[n]]
    if got["event"] is None:
        return [result("mqtt", NOT_CONFIRMED, f"{_why_no_test_event(got, m, prefix)} within {timeout:g} s")] + \
            [result(n, NOT_CONFIRMED, "the daemon published no test event to confirm against")
             for n in ("bedside", "eventlog") if enabled[n]] + \
            [result("bedside", SKIPPED, "bedside.enabled = false")] * (not enabled["bedside"])
    ev, t_seen = got["event"]
    results = [result("mqtt", CONFIRMED, f"the daemon's TEST (seq {ev['seq']}) came back from "
                      f"{m.host}:{m.port} on {prefix}/event", t_seen - t0)]
    results += _confirm_from_status(settings, ev, [n for n in ("bedside", "eventlog") if enabled[n]], t0, timeout)
    if not enabled["bedside"]:
        results.append(result("bedside", SKIPPED, "bedside.enabled = false"))
    return results


def _mqtt_test_roundtrip(m, prefix, seq_before, timeout):
    """Publish a test command on `<prefix>/cmd/test` and wait for its verdict and its test event.

    Returns {"connected": reason code or None, "accepted": the cmd_result or None, "event": (event, monotonic
    time seen) or None}; raises what the client raises when it cannot even start.
    """
    import threading
    import uuid

    from ..outputs.mqtt_client import make_client

    cid = f"test-alarm-{uuid.uuid4().hex[:12]}"
    got = {"accepted": None, "event": None, "connected": None}
    cond = threading.Condition()

    def on_connect(client, userdata, flags, rc, props):
        with cond:
            got["connected"] = rc
            cond.notify_all()
        if not rc.is_failure:
            client.subscribe([(f"{prefix}/event", 1), (f"{prefix}/cmd_result", 1)])

    def on_subscribe(client, userdata, mid, rcs, props):
        client.publish(f"{prefix}/cmd/test", json.dumps({"id": cid, "by": "nocturne test-alarm"}), qos=1)

    def on_message(client, userdata, msg):
        try:
            body = json.loads(msg.payload)
        except ValueError:
            return
        with cond:
            if msg.topic.endswith("/cmd_result") and body.get("id") == cid:
                got["accepted"] = body
            elif msg.topic.endswith("/event") and body.get("event") == "test" and \
                    int(body.get("seq") or 0) > seq_before and got["event"] is None:
                got["event"] = (body, time.monotonic())
            cond.notify_all()

    client = make_client(m, f"nocturne-test-alarm-{os.getpid()}")
    client.on_connect, client.on_subscribe, client.on_message = on_connect, on_subscribe, on_message
    client.connect_async(m.host, m.port, keepalive=30)
    client.loop_start()
    try:
        with cond:
            cond.wait_for(lambda: got["event"] is not None or (got["accepted"] or {}).get("event")
                          == "command_rejected", timeout)
    finally:
        client.disconnect()
        client.loop_stop()
    return got


def _why_no_test_event(got, m, prefix):
    if got["connected"] is None or got["connected"].is_failure:
        return f"no MQTT connection to {m.host}:{m.port} ({got['connected'] or 'no CONNACK'})"
    if got["accepted"] and got["accepted"].get("event") == "command_rejected":
        return f"the daemon rejected the test command: {got['accepted'].get('reason', got['accepted'])}"
    if got["accepted"] is None:
        return ("the daemon did not answer on cmd_result (not subscribed? the broker's ACL must let this "
                f"user publish {prefix}/cmd/test)")
    return "the daemon accepted the command but its test event did not come back"


def _confirm_from_status(settings, ev, names, t0, timeout):
    """A result per output in `names`: confirmed when the daemon's status shows it delivered the TEST."""
    from .status import read_status

    # A status file rewritten after the one that first shows the test seq reflects the bus having handed it
    # to every output (the bus delivers within milliseconds; the file is rewritten every second).
    seen_at, confirmed = None, {}
    deadline = t0 + timeout
    while time.monotonic() < deadline and len(confirmed) < len(names):
        st, _, _ = read_status(settings)
        if st and int(st.get("seq") or 0) >= int(ev["seq"]):
            if seen_at is None:
                seen_at = st.get("updated")
            elif st.get("updated") != seen_at:
                for n in names:
                    h = _output_health(st, n)
                    # The bedside unit reports the pattern it plays (its STATUS): "sounding" after the TEST
                    # is the unit's own word that it took it, not just an empty queue on our side.
                    if h and h.get("ok") and not h.get("pending") and \
                            (n != "bedside" or "sounding" in str(h.get("detail", ""))):
                        confirmed.setdefault(n, (h, time.monotonic() - t0))
        time.sleep(0.2)
    results = []
    for n in names:
        if n in confirmed:
            h, lat = confirmed[n]
            results.append(result(n, CONFIRMED, f"the daemon reports {n} healthy with nothing "
                                  f"unacknowledged after TEST seq {ev['seq']} ({h.get('detail', '')})", lat))
        else:
            st, _, _ = read_status(settings)
            h = _output_health(st or {}, n)
            results.append(result(n, NOT_CONFIRMED, f"the daemon does not report {n} delivered within "
                                  f"{timeout:g} s: {h if h else 'no such output in its status'}"))
    return results


# -------------------------------------------------------------------------------------------------- run
def run(args):
    import dataclasses

    from ..config import load_or_default
    from ..errors import UsageError
    from .status import STALE_S, read_status

    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    config = args.config or (DEFAULT_CONFIG if os.path.isfile(DEFAULT_CONFIG) else None)
    settings = load_or_default(config)
    if args.state_dir:
        settings = dataclasses.replace(
            settings, general=dataclasses.replace(settings.general, state_dir=str(args.state_dir)))
    try:
        status, where, age = read_status(settings)
    except Exception:  # noqa: BLE001 - a broken status file means "not running" here
        status, where, age = None, "", None
    running = status is not None and age is not None and age <= STALE_S
    if running:
        print(f"daemon running ({where}): asking it for the TEST over MQTT", file=sys.stderr if args.json
              else sys.stdout, flush=True)
        results = ask_daemon(settings, status, args.timeout)
    else:
        results = own_connections(settings, args.timeout, stream=sys.stderr if args.json else sys.stdout)
    failed = any(r["status"] == NOT_CONFIRMED for r in results)
    if args.json:
        print(json.dumps({"ok": not failed, "via": "daemon" if running else "own connections",
                          "results": results}, indent=2))
    else:
        for r in results:
            lat = f" ({r['latency_ms']:.0f} ms)" if r["latency_ms"] is not None else ""
            print(f"{r['status']:<13}  {r['output']:<8}  {r['detail']}{lat}")
        if not running and settings.bedside.enabled:
            print("note: no monitor is running, so the bedside unit sounds 'monitor lost' a few seconds from now "
                  "(its fail-safe); `sudo systemctl enable --now nocturne` ends it")
    sys.stdout.flush()
    return 1 if failed else 0
