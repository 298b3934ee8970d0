"""`nocturne replay REC --events OUT.jsonl [--trace OUT.csv] [--config FILE] [--keyframe-fps F]`."""


def register(sub):
    p = sub.add_parser("replay", help="run calibration and the detector over a depth recording")
    p.add_argument("recording", metavar="REC", help="recording directory (nocturne-depth/1)")
    p.add_argument("--events", required=True, metavar="OUT.jsonl", help="write events here, one JSON per line")
    p.add_argument("--trace", metavar="OUT.csv", help="write the per-frame trace here")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: built-in defaults)")
    p.add_argument("--keyframe-fps", type=float, metavar="F",
                   help="use depth at most F frames/s, as the depth model delivers on a small CPU")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


def run(args):
    import sys

    from ..config import load_or_default
    from ..errors import UsageError
    from ..replay import event_line, replay_recording, write_events, write_trace

    if args.keyframe_fps is not None and not args.keyframe_fps > 0:
        raise UsageError(f"--keyframe-fps must be > 0, got {args.keyframe_fps}")
    settings = load_or_default(args.config)

    def show(ev):
        if not args.quiet and ev["event"] in ("warning", "alarm", "clear", "fault", "fault_clear"):
            print(event_line(ev), flush=True)

    res = replay_recording(args.recording, settings, keyframe_fps=args.keyframe_fps, on_event=show,
                           progress=False if args.quiet else None)
    write_events(res.events, args.events)
    if args.trace:
        write_trace(res.trace, args.trace)
    if not args.quiet:
        print(f"{res.frames} frames, {res.recording.duration_s:.1f} s of recording in {res.cpu_s:.2f} s CPU "
              f"({res.realtime_factor:.0f}x real time); {len(res.events)} events -> {args.events}",
              file=sys.stderr)
    return 0
