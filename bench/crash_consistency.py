"""Crash consistency of the durable-record path: a power cut after every file operation of N events.

    python -m bench.crash_consistency --events 200 [--json out.json]

Runs the daemon's own record path (sequencer + state writer, event log, MQTT outbox, latch) through a
recording file layer (tests/crashsim.py), rebuilds the state a power cut leaves after each operation (only
fsync'd data; a name only after its directory's fsync), runs the daemon's recovery on each and counts: failed
start-ups, reused seq, acknowledged alarms lost. Then, with 10 events, each fsync of the path removed in turn:
how many crash points notice it (0 means that fsync is not what protects the record).
"""

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

from tests import crashsim

DROPS = {
    "outbox entry fsync": lambda op, p: op == "fsync" and "mqtt-outbox" in p,
    "outbox directory fsync": lambda op, p: op == "fsync_dir" and p.endswith("mqtt-outbox"),
    "event log fsync": lambda op, p: op == "fsync" and p.endswith("events.jsonl"),
    "latch fsync": lambda op, p: op == "fsync" and "alarm-latch" in p,
    "seq.json fsync": lambda op, p: op == "fsync" and "seq.json" in p,
    "state directory fsync": lambda op, p: op == "fsync_dir" and p.endswith("state"),
}


def _count(failed, prefix):
    return sum(1 for vs in failed.values() if any(v.startswith(prefix) for v in vs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=200)
    ap.add_argument("--json", help="write the figures here too")
    ap.add_argument("--drops-only", action="store_true", help="only the removed-fsync part")
    args = ap.parse_args(argv)
    logging.disable(logging.CRITICAL)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        t0 = time.monotonic()
        fs = crashsim.run_workload(Path(d) / "run", 0 if args.drops_only else args.events)
        failed, n = crashsim.sweep(fs, Path(d) / "img")
        alarms = sum(1 for op in fs.ops if op[0] == "mark" and op[1] == "acked" and op[2].get("event") == "alarm")
        out["full"] = {"events": 0 if args.drops_only else args.events, "alarms": alarms, "crash_points": n,
                       "failed_start_ups": _count(failed, "start-up failed"),
                       "points_with_reused_seq": _count(failed, "seq reused"),
                       "points_with_lost_acknowledged_alarm": _count(failed, "acknowledged alarm"),
                       "points_with_forgotten_standing_alarm": _count(failed, "the standing alarm"),
                       "points_failing_any_check": len(failed), "seconds": round(time.monotonic() - t0, 1)}
        print(json.dumps(out["full"]))
        out["fsync_removed"] = {}
        for i, (name, drop) in enumerate(DROPS.items()):
            fs = crashsim.run_workload(Path(d) / f"drop{i}", 10, drop=drop)   # (no file name in the path)
            failed, n = crashsim.sweep(fs, Path(d) / "img")
            kinds = sorted({v.split(":")[0] for vs in failed.values() for v in vs})
            out["fsync_removed"][name] = {"points": n, "failing": len(failed), "checks": kinds}
            print(f"{name} removed: {len(failed)} of {n} points fail: {', '.join(kinds) or '-'}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0 if not out["full"]["points_failing_any_check"] else 1


if __name__ == "__main__":
    sys.exit(main())
