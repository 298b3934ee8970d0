"""`nocturne calibrate REC|--camera`: bed plane, tilt, roll and camera height above the bed, as JSON."""


def register(sub):
    p = sub.add_parser("calibrate", help="fit the bed plane of a recording (or the camera) and print it as JSON")
    p.add_argument("recording", metavar="REC", nargs="?", help="recording directory (nocturne-depth/1)")
    p.add_argument("--camera", action="store_true",
                   help="calibrate from the configured camera instead of a recording (config default: "
                   "/etc/nocturne/nocturne.toml if it exists)")
    p.add_argument("--preview", metavar="PNG", help="--camera: write a depth/height-map preview PNG here")
    p.add_argument("--frames", type=int, default=30, help="--camera: frames to grab (default 30)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="--camera: longest wait for one frame, s (default 10)")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: built-in defaults)")
    p.add_argument("--start", type=int, default=0, help="first frame to calibrate on (default 0)")
    p.set_defaults(func=run)


def run(args):
    import json

    from ..analysis import core_params
    from ..config import load_or_default
    from ..core import calibrate_recording
    from ..recording import open_recording
    from ..replay import _jsonable

    if args.camera or not args.recording:
        from ..errors import UsageError
        if args.camera == bool(args.recording):
            raise UsageError("calibrate: give either a recording REC or --camera, not both and not neither")
        from ..camera_calibration import run as run_camera
        return run_camera(args)
    settings = load_or_default(args.config)
    rec = open_recording(args.recording)
    cal, info = calibrate_recording(rec, core_params(settings), start=args.start)
    if not cal:
        print(json.dumps({"ok": False, "recording": str(rec.path), "reason": cal.reason}, indent=1))
        return 1
    out = {"ok": True, "recording": str(rec.path), **cal.to_dict(), "frames_used": info.get("frames_used")}
    print(json.dumps(_jsonable(out), indent=1))
    return 0
