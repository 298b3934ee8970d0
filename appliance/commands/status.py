"""`nocturne status [--json]`: the running daemon's state, per-stage rates and latencies, drops, faults, last alarm."""

import json

STALE_S = 5.0   # the daemon rewrites status.json every second


def register(sub):
    p = sub.add_parser("status", help="show the running monitor's state (local)",
                       description="Reads <state_dir>/status.json, which the daemon rewrites every second; "
                                   "falls back to the local HTTP endpoint when it is enabled. Exit 0 when the "
                                   "daemon is running, 3 when it is not.")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--state-dir", metavar="DIR", help="override general.state_dir")
    p.add_argument("--json", action="store_true", help="print the status as one JSON object")
    p.set_defaults(func=run)


def _age_s(wall):
    import datetime
    try:
        then = datetime.datetime.fromisoformat(str(wall).replace("Z", "+00:00"))
    except ValueError:
        return None
    return (datetime.datetime.now(datetime.UTC) - then).total_seconds()


def read_status(settings):
    """(status dict or None, where it came from, age in s or None)."""
    from pathlib import Path
    path = Path(settings.general.state_dir) / "status.json"
    try:
        st = json.loads(path.read_text(encoding="utf-8"))
        age = _age_s(st.get("updated"))
        if age is not None and age <= STALE_S:
            return st, str(path), age
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        st, age = None, None
    if settings.http.enabled:
        import urllib.error
        import urllib.request
        host = "127.0.0.1" if settings.http.bind in ("0.0.0.0", "") else settings.http.bind
        url = f"http://{host}:{settings.http.port}/status"
        req = urllib.request.Request(url)
        if settings.http.token_file:
            try:
                token = Path(settings.http.token_file).read_text(encoding="utf-8").strip()
                req.add_header("Authorization", f"Bearer {token}")
            except OSError:
                pass
        try:
            with urllib.request.urlopen(req, timeout=2.0) as resp:
                return json.loads(resp.read().decode("utf-8")), url, 0.0
        except (OSError, urllib.error.URLError, json.JSONDecodeError, ValueError):
            pass
    return st, str(path), age


def _ms(v):
    return "-" if v is None else f"{v:.0f}"


def format_status(st):
    lines = [f"state      {st.get('state')}   (seq {st.get('seq')}, up {st.get('uptime_s', 0):.0f} s, "
             f"pid {st.get('pid')})"]
    causes = st.get("fault_causes") or {}
    faults = st.get("faults") or []
    lines.append("faults     " + (", ".join(f"{k} ({causes[k]})" if causes.get(k) else k for k in faults)
                                   if faults else "none"))
    la = st.get("last_alarm")
    lines.append("last alarm " + (f"{la.get('event')} {la.get('kind')} confidence {la.get('confidence')} at "
                                  f"{la.get('wall')} (seq {la.get('seq')})" if la else "none"))
    src = st.get("source") or {}
    info = src.get("info") or {}
    lines.append(f"source     {info.get('kind', '?')} {info.get('name', '')} {info.get('width', '?')}x"
                 f"{info.get('height', '?')}@{info.get('fps', '?')} {info.get('fourcc', '')} — "
                 f"{'open' if src.get('open') else 'NOT OPEN'}, {src.get('frame_rate_hz', 0)} frames/s"
                 f"{', ' + src['error'] if src.get('error') else ''}")
    lines.append(f"{'stage':10s} {'alive':5s} {'rate/s':>7s} {'p50 ms':>7s} {'p99 ms':>7s} {'restarts':>8s}")
    for name, s in (st.get("stages") or {}).items():
        lat = s.get("latency_ms") or {}
        lines.append(f"{name:10s} {'yes' if s.get('alive') else 'NO':5s} {s.get('rate_hz', 0):7.2f} "
                     f"{_ms(lat.get('p50')):>7s} {_ms(lat.get('p99')):>7s} {s.get('restarts', 0):8d}"
                     f"{'  ' + s['last_error'] if s.get('last_error') else ''}")
    q = st.get("queues") or {}
    lines.append("drops      " + ", ".join(f"{n} queue {v.get('drops', 0)} ({v.get('drops_10s', 0)} in 10 s)"
                                           for n, v in q.items() if "drops" in v))
    lines.append(f"latency    frame to decision {_ms(st.get('decision_latency_ms'))} ms")
    for o in st.get("outputs") or []:
        lines.append(f"output     {o.get('name'):9s} {'ok' if o.get('ok') else 'FAILING'}"
                     f"{' ' + o['detail'] if o.get('detail') else ''}"
                     f"{', ' + str(o['pending']) + ' pending' if o.get('pending') else ''}")
    c = st.get("clips")
    if c:
        lines.append(f"clips      {c.get('written')} written to {c.get('dir')}, {c.get('dropped_frames')} frames "
                     f"dropped, {c.get('errors')} errors")
    return "\n".join(lines)


def run(args):
    from .run import settings_from_args
    settings = settings_from_args(args)
    st, where, age = read_status(settings)
    running = st is not None and age is not None and age <= STALE_S
    if args.json:
        print(json.dumps({"running": running, "from": where, "age_s": age, "status": st}, indent=1,
                         default=str))
    elif st is None:
        print(f"nocturne is not running (no status at {where})")
    else:
        if not running:
            print(f"nocturne is NOT running: {where} is {age:.0f} s old; last known status:")
        print(format_status(st))
    return 0 if running else 3
