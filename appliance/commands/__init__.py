"""Sub-commands of `nocturne`: each module has register(subparsers) and keeps heavy imports inside run()."""

# Order is the order in `nocturne --help`. A module listed here that does not exist yet is skipped, so
# sub-commands can land one at a time.
COMMAND_MODULES = (
    "demo",
    "run",
    "replay",
    "calibrate",
    "simulate",
    "config_cmd",
    "model",
    "bench",
    "events",
    "status",
    "setup",
    "test_alarm",
    "doctor",
)
