"""`python -m firmware_bridge.unit --port /dev/pts/N`: run the reference firmware on CPython against a tty."""

import argparse
import sys
import threading

from . import firmware
from .hal_cpython import CPythonHal


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m firmware_bridge.unit", description=__doc__)
    ap.add_argument("--port", required=True, help="tty the unit talks on (e.g. a pty slave /dev/pts/N)")
    ap.add_argument("--baud", type=int, default=115200)
    args = ap.parse_args(argv)
    try:
        hal = CPythonHal(args.port, args.baud)
    except OSError as exc:
        print("cannot open %s: %s" % (args.port, exc.strerror), file=sys.stderr)
        return 74
    threading.Thread(target=hal.read_stdin, args=(sys.stdin,), daemon=True, name="stdin").start()
    unit = firmware.Unit(hal)
    try:
        unit.run(should_stop=hal.stop.is_set)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
