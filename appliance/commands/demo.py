"""`nocturne demo`: a simulated bedroom night with a seizure, alarms on the console, a summary and a timeline."""


def register(sub):
    p = sub.add_parser("demo", help="the built-in demo: a simulated night with a seizure (no camera, no model)")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: built-in defaults)")
    p.add_argument("--out", metavar="DIR", help="where to write the recording, events and timeline "
                                                 "(default: a new directory under the system temp dir)")
    p.add_argument("--minutes", type=float, default=4.0, help="length of the simulated night (default 4)")
    p.add_argument("--seizure", default="tonic-clonic", choices=("tonic-clonic", "clonic", "hypermotor", "none"),
                   help="seizure in the night (default tonic-clonic)")
    p.add_argument("--seizure-at", type=float, default=1.5, metavar="MIN", help="seizure onset, minutes")
    p.add_argument("--seed", type=int, default=7)
    p.set_defaults(func=run)


_SIM_SEIZURE = {"tonic-clonic": "gtcs", "clonic": "clonic", "hypermotor": "hypermotor", "none": None}


def _clock(t):
    return f"{int(t // 60):02d}:{t % 60:04.1f}"


def _say(ev):
    e = ev["event"]
    if e == "alarm":
        fired = ", ".join(ev.get("features", {}).get("fired", [])) or "-"
        return (f"[{_clock(ev['t'])}] *** ALARM: suspected {ev['kind']} seizure (confidence "
                f"{ev.get('confidence') or 0:.2f}; fired: {fired}) ***")
    if e == "warning":
        return f"[{_clock(ev['t'])}] WARNING: possible {ev['kind']} seizure (confidence {ev.get('confidence') or 0:.2f})"
    if e == "clear":
        return f"[{_clock(ev['t'])}] clear: {ev.get('kind', '')} -> {ev.get('state', 'OK')}"
    if e in ("fault", "fault_clear"):
        return f"[{_clock(ev['t'])}] {'FAULT' if e == 'fault' else 'fault cleared'}: {ev['kind']}"
    if e == "calibrated":
        return (f"[{_clock(ev['t'])}] calibrated: camera {ev.get('camera_height_above_bed_m', 0):.2f} m above the "
                f"bed, tilt {ev.get('tilt_deg', 0):.1f} deg, roll {ev.get('roll_deg', 0):.1f} deg")
    return None


def run(args):
    import json
    import sys
    import tempfile
    from pathlib import Path

    from ..config import load_or_default
    from ..errors import UsageError
    from ..replay import replay_recording, write_events, write_trace
    from ..sim import simulate
    from ..timeline import render_timeline

    if not args.minutes >= 1.0:
        raise UsageError(f"--minutes must be >= 1, got {args.minutes}")
    settings = load_or_default(args.config)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="nocturne-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    rec = out / "night"
    if rec.exists():
        raise UsageError(f"{rec} exists; choose another --out")
    seizure = _SIM_SEIZURE[args.seizure]
    at = min(args.seizure_at, max(0.5, args.minutes - 1.5))
    print(f"Simulating a {args.minutes:g}-minute night in a bedroom (camera at the foot of the bed, blanket on)"
          + (f", {args.seizure} seizure at {at:g} min" if seizure else ", no seizure") + " ...", flush=True)

    def progress(i, n):
        if sys.stdout.isatty() and (i % 100 == 0 or i == n):
            sys.stdout.write(f"\r  rendered {i}/{n} depth frames")
            sys.stdout.flush()

    simulate("night", rec, seed=args.seed, minutes=args.minutes, seizure=seizure, seizure_at_min=at if seizure
             else None, progress=progress)
    if sys.stdout.isatty():
        print()
    print("Monitoring (depth only: geometry core -> seizure detector -> alarm state machine):", flush=True)

    def show(ev):
        line = _say(ev)
        if line:
            print("  " + line, flush=True)

    res = replay_recording(rec, settings, on_event=show, progress=False)
    write_events(res.events, out / "events.jsonl")
    write_trace(res.trace, out / "trace.csv")
    truth = json.loads((rec / "truth.json").read_text())
    seizures = [e for e in truth["events"] if e.get("seizure")]
    alarms = [e for e in res.events if e["event"] == "alarm"]

    def num(row, key):
        v = row.get(key, "")
        return float(v) if v != "" else float("nan")

    png = render_timeline([r["t"] for r in res.trace], [num(r, "body_height_m") for r in res.trace],
                          [num(r, "motion_mps") for r in res.trace], [r["state"] for r in res.trace], res.events,
                          out / "timeline.png", title=f"nocturne demo: simulated night, seed {args.seed}",
                          truth_events=truth["events"])
    print("Summary:")
    print(f"  {res.frames} depth frames ({res.recording.duration_s / 60:.1f} min) analysed in {res.cpu_s:.1f} s CPU")
    for s in seizures:
        onset = s["start"]
        clonic = s.get("phases", {}).get("clonic", [None])[0]
        hit = [a for a in alarms if s["start"] - 5 <= a["t"] <= s["end"] + 30]
        if hit:
            lat = hit[0]["t"] - onset
            extra = f", {hit[0]['t'] - clonic:.1f} s after clonic onset" if clonic is not None else ""
            print(f"  seizure ({s['kind']}) at {_clock(onset)}: ALARM raised {lat:.1f} s after onset{extra}")
        else:
            print(f"  seizure ({s['kind']}) at {_clock(onset)}: NOT alarmed")
    false = [a for a in alarms if not any(s["start"] - 5 <= a["t"] <= s["end"] + 30 for s in seizures)]
    print(f"  alarms: {len(alarms)} ({len(false)} outside any seizure)")
    print(f"  events:   {out / 'events.jsonl'}")
    print(f"  trace:    {out / 'trace.csv'}")
    print(f"  timeline: {png}")
    return 0
