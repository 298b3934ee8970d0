"""`nocturne` entry point: builds the parser from appliance/commands and maps errors to exit codes."""

import argparse
import importlib
import sys

from . import __version__
from .commands import COMMAND_MODULES
from .errors import NocturneError


def build_parser():
    parser = argparse.ArgumentParser(
        prog="nocturne",
        description="Privacy-preserving nocturnal seizure monitor: one camera, depth only, alarms to caregivers.",
    )
    parser.add_argument("--version", action="version", version=f"nocturne {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"appliance.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"appliance.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except NocturneError as exc:
        print(f"nocturne {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
