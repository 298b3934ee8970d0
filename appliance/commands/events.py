"""`nocturne events [--json] [--log N]`: list the event clips (depth around each warning/alarm), or logged events."""

import json


def register(sub):
    p = sub.add_parser("events", help="list recorded event clips (depth only) and logged alarm events",
                       description="Lists the clips in [clips] dir (default <state_dir>/clips): each a "
                                   "nocturne-depth/1 recording that `nocturne replay` plays back.")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--state-dir", metavar="DIR", help="override general.state_dir")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--log", type=int, metavar="N", help="instead, the last N events of the event log")
    p.set_defaults(func=run)


def run(args):
    from pathlib import Path

    from ..clips import list_clips
    from ..config import resolve_path
    from ..outputs.eventlog import read_events
    from .run import settings_from_args

    settings = settings_from_args(args)
    if args.log is not None:
        events = read_events(Path(settings.general.state_dir) / "events.jsonl", limit=max(1, args.log))
        for e in events:
            if args.json:
                print(json.dumps(e, sort_keys=True))
            else:
                conf = e.get("confidence")
                print(f"{e.get('wall', '?'):24s} seq {e.get('seq', '?'):>6} {e.get('event', '?'):11s} "
                      f"{e.get('kind', ''):16s} {e.get('state', ''):8s}"
                      f"{'' if conf is None else f' confidence {conf:.2f}'}")
        if not events and not args.json:
            print("no events logged")
        return 0
    cdir = resolve_path(settings, settings.clips.dir, "clips")
    clips = list_clips(cdir)
    for c in clips:
        trig = c["trigger"] or {}
        kinds = sorted({e.get("kind", "") for e in c["meta"].get("events", [trig]) if e.get("event") in
                        ("warning", "alarm")})
        row = {"clip": str(c["path"]), "wall": trig.get("wall"), "event": trig.get("event"),
               "kind": trig.get("kind"), "kinds": kinds, "confidence": trig.get("confidence"),
               "seq": trig.get("seq"), "frames": c["frames"], "duration_s": c["meta"].get("duration_s"),
               "mb": round(c["bytes"] / 1e6, 2), "complete": c["complete"]}
        if args.json:
            print(json.dumps(row, sort_keys=True))
        else:
            dur = row["duration_s"]
            print(f"{row['wall'] or '?':24s} {row['event'] or '?':8s} {','.join(kinds) or row['kind'] or '?':20s} "
                  f"{'' if dur is None else f'{dur:6.1f} s'} {row['frames'] or 0:6d} frames {row['mb']:7.2f} MB"
                  f"{'' if row['complete'] else ' (incomplete)'}  {c['path']}")
    if not clips and not args.json:
        print(f"no event clips in {cdir}")
    return 0
