"""Local HTTP status endpoint: /status (JSON), /metrics (Prometheus), OpenSeizureDetector-compatible /data, /acceptalarm.

A stdlib `ThreadingHTTPServer` in its own thread, bound to `http.bind` (127.0.0.1 unless configured).
OpenSeizureDetector phones in "Network" mode poll `http://IP:8080/data` every 2-5 s, read at most the first
2048 bytes, parse one JSON object and treat a failed poll as a network fault; `/data` therefore answers
with one compact object always under 2048 bytes, and with alarmState 4 (FAULT) whenever the appliance's own
state cannot be read. `GET /acceptalarm` is OSD's "accept alarm" button: one acknowledge command per request.

Token (`http.token_file`): when set, every request must carry it as `?token=` or `Authorization: Bearer`.
OSD phones cannot send a token, so an installation that serves OSD phones leaves it empty and relies on
the bind address / home network instead (docs/home-assistant.md says so).
"""

import collections
import hmac
import json
import logging
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from ..errors import OutputError
from .base import STATES, Output, OutputHealth, wall_clock_iso

logger = logging.getLogger(__name__)

OSD_MAX_BYTES = 2048
# OpenSeizureDetector alarmState codes (SdData): 0 OK, 1 WARNING, 2 ALARM, 4 FAULT, 6 MUTE.
OSD_ALARM_STATE = {"OK": 0, "WARNING": 1, "ALARM": 2, "FAULT": 4, "MUTED": 6}
OSD_ALARM_PHRASE = {"OK": "OK", "WARNING": "WARNING", "ALARM": "ALARM", "FAULT": "FAULT", "MUTED": "MUTE"}


def osd_data(status, now=None):
    """The OpenSeizureDetector `/data` object for a status dict (pure).

    Carries every key OSD's `SdData.fromJSON` reads (it fails on a missing one). Fields that describe a
    wrist accelerometer have no counterpart here and are zero/false; `pSeizure` carries the detector's
    confidence, `watchConnected` means "camera and detector running", `batteryPc` is 100 (mains powered).
    `dataType` "raw" is what a watch data source sends for a data point; OSD's reader ignores it.
    """
    now = time.time() if now is None else now
    state = status.get("state") if status.get("state") in OSD_ALARM_STATE else "FAULT"
    code = OSD_ALARM_STATE[state]
    conf = status.get("confidence")
    p = float(conf) if isinstance(conf, (int, float)) and math.isfinite(conf) else 0.0
    running = state != "FAULT"
    alg_state = code if code in (0, 1, 2) else 0
    lt = time.localtime(now)
    return {
        "dataTime": time.strftime("%d-%m-%Y %H:%M:%S", lt), "dataTimeStr": time.strftime("%Y%m%dT%H%M%S", lt),
        "dataType": "raw", "alarmState": code, "alarmPhrase": OSD_ALARM_PHRASE[state],
        "alarmCause": str(status.get("kind") or "")[:64],
        "maxVal": 0, "maxFreq": 0, "specPower": 0, "roiPower": 0, "roiRatio": 0,
        "batteryPc": 100, "phoneBatteryPc": 100, "watchConnected": running, "watchAppRunning": running,
        "haveSettings": True, "sdMode": 0, "sampleFreq": 0, "analysisPeriod": 0, "alarmFreqMin": 0,
        "alarmFreqMax": 0, "alarmThresh": 0, "alarmRatioThresh": 0,
        "hrAlarmActive": False, "hrAlarmStanding": False, "adaptiveHrAlarmStanding": False,
        "averageHrAlarmStanding": False, "hrThreshMin": 0.0, "hrThreshMax": 0.0, "hr": 0.0,
        "adaptiveHrAv": 0.0, "averageHrAv": 0.0, "o2SatAlarmActive": False, "o2SatAlarmStanding": False,
        "o2SatThreshMin": 0.0, "o2Sat": 0.0, "cnnAlarmActive": False, "pSeizure": round(p, 3),
        "simpleSpec": [0] * 10, "OsdAlarmActive": True, "FlapAlarmActive": False, "CnnAlarmActive": False,
        "osdAlgState": alg_state, "flapAlgState": 0, "fallAlgState": 0, "hrAlgState": 0, "cnnAlgState": 0,
        "mlNumModels": 0, "mlModelNames": [], "mlModelProbs": [], "mlModelStates": [], "mlModelActive": [],
        "sdName": "Nocturne", "sdVersion": str(status.get("version", ""))[:16], "watchSdName": "Nocturne",
        "watchSdVersion": str(status.get("version", ""))[:16], "watchPartNo": "", "watchFwVersion": "",
        "serverOk": True,
    }


def _label(value):
    return str(value).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _num(value):
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, (int, float)) and math.isfinite(value):
        return repr(float(value)) if isinstance(value, float) else str(value)
    return None


def prometheus_text(status, counters):
    """Prometheus text exposition (format 0.0.4) of a status dict and request/event counters (pure)."""
    out = []

    def metric(name, kind, help_text, samples):
        out.append(f"# HELP {name} {help_text}")
        out.append(f"# TYPE {name} {kind}")
        for labels, value in samples:
            v = _num(value)
            if v is None:
                continue
            lab = ",".join(f'{k}="{_label(val)}"' for k, val in labels.items())
            out.append(f"{name}{{{lab}}} {v}" if lab else f"{name} {v}")

    state = status.get("state")
    metric("nocturne_up", "gauge", "1 while the status endpoint answers.", [({}, 1)])
    metric("nocturne_state", "gauge", "1 for the current alarm state, 0 for the others.",
           [({"state": s}, int(s == state)) for s in STATES])
    metric("nocturne_alarm_seq", "gauge", "Sequence number of the latest alarm-bus event.",
           [({}, status.get("seq"))])
    metric("nocturne_alarm_confidence", "gauge", "Confidence of the latest detection (0-1).",
           [({}, status.get("confidence"))])
    health = status.get("health")
    if isinstance(health, dict):
        samples = []
        for name, h in sorted(health.items()):
            ok = h.get("ok") if isinstance(h, dict) else h
            if isinstance(ok, bool):
                samples.append(({"output": name}, ok))
        metric("nocturne_output_ok", "gauge", "1 when an output or stage reports healthy.", samples)
    rates = status.get("rates")
    if isinstance(rates, dict):
        metric("nocturne_rate", "gauge", "Pipeline rates and figures reported by the daemon.",
               [({"name": k}, v) for k, v in sorted(rates.items())])
    metric("nocturne_events_total", "counter", "Alarm-bus events seen by this endpoint since start.",
           [({"event": k}, v) for k, v in sorted(counters.get("events", {}).items())])
    metric("nocturne_http_requests_total", "counter", "HTTP requests served, by path and status code.",
           [({"path": p, "code": c}, v) for (p, c), v in sorted(counters.get("requests", {}).items())])
    return "\n".join(out) + "\n"


class HttpStatusOutput(Output):
    """The HTTP status output. `status_provider()` returns the daemon's current status dict (state, kind,
    since, seq, confidence, health, rates, ...); without one, the latest published event is used."""

    name = "http"

    def __init__(self, settings, on_command=None, status_provider=None):
        super().__init__(on_command)
        self.settings = settings
        self.status_provider = status_provider
        self.token = None
        if settings.token_file:
            try:
                self.token = Path(settings.token_file).read_text(encoding="utf-8").strip()
            except (OSError, UnicodeDecodeError) as exc:
                raise OutputError(f"http.token_file: cannot read {settings.token_file}: "
                                  f"{getattr(exc, 'strerror', None) or exc}") from None
            if len(self.token) < 8:
                raise OutputError(f"http.token_file: {settings.token_file} holds a token of "
                                  f"{len(self.token)} characters; at least 8 required")
        self._lock = threading.Lock()
        self._last_event = {}
        self._since = None
        self._events = {}
        self._requests = {}
        self._seen_ids = collections.OrderedDict()
        self._server = None
        self._thread = None
        self._error = ""

    @property
    def port(self):
        """The port actually bound (0 before start)."""
        return self._server.server_address[1] if self._server else 0

    def start(self):
        if self._server is not None:
            return
        handler = type("Handler", (_Handler,), {"output": self})
        try:
            self._server = ThreadingHTTPServer((self.settings.bind, self.settings.port), handler)
        except OSError as exc:
            raise OutputError(f"http.bind/http.port: cannot listen on {self.settings.bind}:{self.settings.port}:"
                              f" {exc.strerror or exc}") from None
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.25},
                                        name="http-status", daemon=True)
        self._thread.start()
        logger.info("http status on http://%s:%d/status", self.settings.bind, self.port)

    def publish(self, event):
        """Remember the latest event (for /status without a provider) and count it; never blocks."""
        with self._lock:
            if event.get("state") != self._last_event.get("state"):
                self._since = event.get("wall") or wall_clock_iso()
            self._last_event = dict(event)
            name = str(event.get("event", "?"))
            self._events[name] = self._events.get(name, 0) + 1

    def health(self):
        ok = self._thread is not None and self._thread.is_alive()
        return OutputHealth(self.name, ok, self._error or ("serving" if ok else "not running"))

    def stop(self, timeout=5.0):
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=timeout)
        self._server = None
        self._thread = None

    # ---------------------------------------------------------------- used by the handler threads
    def status(self):
        """Current status dict; raises whatever the provider raises."""
        with self._lock:
            ev = self._last_event
            base = {"state": ev.get("state", "OK" if ev else None), "kind": ev.get("kind", ""),
                    "since": self._since, "seq": ev.get("seq"), "confidence": ev.get("confidence"),
                    "event": ev.get("event"), "wall": ev.get("wall")}
        if self.status_provider is not None:
            provided = self.status_provider()
            if not isinstance(provided, dict):
                raise TypeError(f"status_provider returned {type(provided).__name__}, not dict")
            base.update(provided)
        return base

    def counters(self):
        with self._lock:
            return {"events": dict(self._events), "requests": dict(self._requests)}

    def first_time(self, command_id):
        """True the first time a command id is seen (a retried request must not act twice)."""
        with self._lock:
            if command_id in self._seen_ids:
                return False
            self._seen_ids[command_id] = True
            while len(self._seen_ids) > 1024:
                self._seen_ids.popitem(last=False)
            return True

    def count_request(self, path, code):
        with self._lock:
            key = (path, str(code))
            self._requests[key] = self._requests.get(key, 0) + 1


class _Handler(BaseHTTPRequestHandler):
    output = None            # set by HttpStatusOutput.start
    timeout = 5              # a stalled client cannot hold a thread for long
    server_version = "Nocturne"
    sys_version = ""
    PATHS = ("/status", "/metrics", "/data", "/acceptalarm")

    def log_message(self, fmt, *args):
        logger.debug("http %s: " + fmt, self.client_address[0], *args)

    def _send(self, code, body, ctype="application/json"):
        data = body if isinstance(body, bytes) else body.encode("utf-8")
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        # OSD's web view and other local dashboards fetch /data from another origin.
        self.send_header("Access-Control-Allow-Origin", "*")
        if code == 401:
            self.send_header("WWW-Authenticate", 'Bearer realm="nocturne"')
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)
        path = urlsplit(self.path).path
        self.output.count_request(path if path in self.PATHS else "other", code)

    def _json(self, code, obj):
        self._send(code, json.dumps(obj, separators=(",", ":"), default=str, allow_nan=False))

    def _authorised(self, query):
        token = self.output.token
        if token is None:
            return True
        given = (query.get("token") or [""])[0]
        auth = self.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[7:].strip()
        return hmac.compare_digest(given.encode(), token.encode())

    def do_POST(self):
        self._json(405, {"error": "only GET is served"})

    do_PUT = do_DELETE = do_POST

    def do_GET(self):
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if url.path not in self.PATHS:
            self._json(404, {"error": f"no such path; try {', '.join(self.PATHS)}"})
            return
        if not self._authorised(query):
            self._json(401, {"error": "token required (?token= or Authorization: Bearer)"})
            return
        try:
            getattr(self, "_get_" + url.path.strip("/"))(query)
        except (BrokenPipeError, ConnectionResetError):
            return   # the client went away (OSD reads 2048 bytes and may close early)
        except Exception as exc:
            logger.exception("http %s failed", url.path)
            if url.path == "/data":
                # An OSD phone must see a fault, not a stale OK, when we cannot tell the state.
                self._json(200, osd_data({"state": "FAULT", "kind": "status-unavailable"}))
            else:
                self._json(500, {"error": f"status unavailable: {type(exc).__name__}"})

    do_HEAD = do_GET

    def _get_status(self, query):
        self._json(200, self.output.status())

    def _get_metrics(self, query):
        body = prometheus_text(self.output.status(), self.output.counters())
        self._send(200, body, "text/plain; version=0.0.4; charset=utf-8")

    def _get_data(self, query):
        body = json.dumps(osd_data(self.output.status()), separators=(",", ":"))
        if len(body.encode()) > OSD_MAX_BYTES:   # cannot happen with the fields above; never send a cut one
            body = json.dumps({"alarmState": 4, "alarmPhrase": "FAULT", "alarmCause": "data-too-long"})
        self._send(200, body)

    def _get_acceptalarm(self, query):
        cmd = {"cmd": "ack", "source": "http"}
        ids = query.get("id")
        if ids:
            cmd["id"] = ids[0][:64]
            if not self.output.first_time(cmd["id"]):
                self._json(200, {"ok": True, "cmd": "ack", "duplicate": True})
                return
        self.output.on_command(cmd)
        self._json(200, {"ok": True, "cmd": "ack"})
