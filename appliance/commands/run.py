"""`nocturne run [--config FILE]`: the monitor daemon (systemd Type=notify; SIGTERM stops it cleanly)."""


def register(sub):
    p = sub.add_parser("run", help="run the monitor daemon",
                       description="Run the monitor: capture -> depth -> detector -> alarm outputs, until SIGTERM "
                                   "(or the end of a recording / simulated night).")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: built-in defaults)")
    p.add_argument("--state-dir", metavar="DIR", help="override general.state_dir")
    p.add_argument("--speed", type=float, default=1.0,
                   help="play a recording or the simulated source this many times faster (tests, soak); "
                        "ignored for cameras")
    p.add_argument("--loop", action="store_true", help="start a recording or video file over at its end")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of wall time")
    p.set_defaults(func=run)


def settings_from_args(args):
    """Settings from --config with --state-dir applied (shared with status/events)."""
    import dataclasses

    from ..config import load_or_default
    settings = load_or_default(getattr(args, "config", None))
    if getattr(args, "state_dir", None):
        settings = dataclasses.replace(
            settings, general=dataclasses.replace(settings.general, state_dir=str(args.state_dir)))
    return settings


def run(args):
    import signal
    import threading
    import time

    from ..capture import make_source
    from ..daemon import Pipeline
    from ..errors import UsageError
    from ..logsetup import LogSetup

    if not args.speed > 0:
        raise UsageError(f"--speed must be > 0, got {args.speed}")
    settings = settings_from_args(args)
    logs = LogSetup(settings.general.log_level).start()
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    speed = args.speed if settings.camera.source in ("recording", "file", "sim") else 1.0
    pipeline = None
    try:
        source = make_source(settings, speed=speed, loop=args.loop)
        pipeline = Pipeline(settings, source=source, speed=speed)
        pipeline.start()
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.wait(0.2):
            if pipeline.finished.is_set():
                # a recording or simulated night ended: let the last frames reach a decision
                stop.wait(1.0)
                break
            if end is not None and time.monotonic() >= end:
                break
        return 0
    finally:
        if pipeline is not None:
            pipeline.stop()
        logs.stop()
