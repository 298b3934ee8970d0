"""Decode a captured bedside byte stream into readable messages: `python -m firmware_bridge.dump FILE [--hex]`.

FILE holds raw bytes as captured from the serial line (e.g. `socat -x`, a logic analyser export, or
`cat /dev/ttyACM0 > capture.bin`), or hex text with `--hex`. Both directions may be mixed: each frame is
decoded as a unit->host message first, then as host->unit. Discarded bytes are reported with their offset.
"""

import argparse
import sys

from . import framing as F
from . import messages as M


def describe(data):
    """Lines describing every frame and every discarded span in `data` (bytes)."""
    out, buf, offset = [], bytes(data), 0
    while buf:
        n = F.check_frame(buf)
        if n == F.NEED_MORE:
            out.append("@%d: %d trailing bytes, incomplete frame" % (offset, len(buf)))
            break
        if n == F.DISCARD:
            cut = F.discard_length(buf)
            if cut > 1:
                out.append("@%d: discarded %d bytes: %s" % (offset, cut, buf[:cut].hex()))
            buf, offset = buf[cut:], offset + cut
            continue
        seq, mtype, payload = F.decode_frame(buf[:n])
        msg = M.decode(seq, mtype, payload, "unit") or M.decode(seq, mtype, payload, "host")
        out.append("@%d: %r" % (offset, msg))
        buf, offset = buf[n:], offset + n
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m firmware_bridge.dump", description=__doc__.splitlines()[0])
    ap.add_argument("file", help="capture file ('-' for stdin)")
    ap.add_argument("--hex", action="store_true", help="the file is hex text (whitespace ignored)")
    args = ap.parse_args(argv)
    try:
        raw = sys.stdin.buffer.read() if args.file == "-" else open(args.file, "rb").read()
        data = bytes.fromhex(raw.decode("ascii").replace(" ", "").replace("\n", "")) if args.hex else raw
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        print("cannot read %s: %s" % (args.file, exc), file=sys.stderr)
        return 65
    for line in describe(data):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
