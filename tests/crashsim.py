"""Power-cut simulation for the daemon's durable state: record every file operation, rebuild what a power cut
leaves at any point, run the daemon's own recovery on it.

`RecordingFS` is an `appliance.fsio.FileLayer`: it performs each operation on the real disk (so the code
under test runs normally) and logs it. `crash_image(k)` rebuilds the files a power cut after the first `k`
operations leaves, under the strict rules of a journaling file system without data=journal:

- a file's data survives only up to its last fsync (what was written after it is lost);
- a name (create, rename, unlink) survives only once its directory was fsync'd after it;
- everything that existed when recording began survives.

Marks (`mark(kind, **info)`) sit between operations: "handed" (a seq was given to a consumer), "acked" (a
component told its caller the record is durable). The checks compare each image with the marks before it.
Used by tests/test_crash_consistency.py and bench/crash_consistency.py.
"""

import dataclasses
import os
import shutil
from pathlib import Path

from appliance.fsio import FileLayer


@dataclasses.dataclass
class _Inode:
    cur: bytearray
    synced: bytes


class RecordingFS(FileLayer):
    """Record writes, fsyncs, renames, unlinks and directory fsyncs under `root`; `drop(op, path)` True makes
    an fsync a no-op (to show that a check notices the missing fsync)."""

    def __init__(self, root, drop=None):
        self.root = Path(root)
        self.drop = drop or (lambda op, path: False)
        self.ops = []          # ("op", args...) and ("mark", kind, info)
        self._fds = {}         # fd -> (path, append, offset)

    # --- the FileLayer interface (real operation + record)
    def open(self, path, flags, mode=0o600):
        fd = os.open(path, flags, mode)
        self._oid = getattr(self, "_oid", 0) + 1
        self._fds[fd] = [str(path), bool(flags & os.O_APPEND), 0, self._oid]
        self.ops.append(("open", str(path), bool(flags & os.O_CREAT), bool(flags & os.O_TRUNC), self._oid))
        return fd

    def write(self, fd, data):
        n = super().write(fd, data)
        rec = self._fds.get(fd)
        if rec is not None:
            self.ops.append(("write", rec[3], rec[1], rec[2], bytes(data)))
            rec[2] += len(data)
        return n

    def fsync(self, fd):
        rec = self._fds.get(fd)
        path = rec[0] if rec else "?"
        if self.drop("fsync", path):
            return
        os.fsync(fd)
        if rec is not None:
            self.ops.append(("fsync", rec[3]))

    def close(self, fd):
        self._fds.pop(fd, None)
        os.close(fd)

    def replace(self, src, dst):
        os.replace(src, dst)
        self.ops.append(("rename", str(src), str(dst)))

    def unlink(self, path):
        existed = super().unlink(path)
        if existed:
            self.ops.append(("unlink", str(path)))
        return existed

    def fsync_dir(self, path):
        if self.drop("fsync_dir", str(path)):
            return
        super().fsync_dir(path)
        self.ops.append(("fsync_dir", str(path)))

    # --- marks and images
    def mark(self, kind, **info):
        self.ops.append(("mark", kind, info))

    def begin(self):
        """Snapshot what exists now under `root` (durable by definition) and start recording afresh."""
        self.ops = []
        self._base = {}
        for dirpath, _, files in os.walk(self.root):
            for f in files:
                p = os.path.join(dirpath, f)
                with open(p, "rb") as fh:
                    self._base[p] = fh.read()
        self._base_dirs = [d for d, _, _ in os.walk(self.root)]

    def crash_image(self, k, dest):
        """Write into `dest` the files under `root` that a power cut after the first `k` operations leaves."""
        inodes = {}                   # inode id -> _Inode
        cur = {}                      # path -> inode id (current names)
        durable = {}                  # path -> inode id (names that survive)
        for i, (p, data) in enumerate(self._base.items()):
            inodes[i] = _Inode(bytearray(data), bytes(data))
            cur[p] = durable[p] = i
        nxt = len(inodes)
        opened = {}                   # open id -> inode id
        for op in self.ops[:k]:
            kind = op[0]
            if kind == "open":
                _, path, create, trunc, oid = op
                if path not in cur and create:
                    inodes[nxt] = _Inode(bytearray(), b"")
                    cur[path] = nxt
                    nxt += 1
                if path in cur:
                    opened[oid] = cur[path]
                    if trunc:
                        inodes[cur[path]].cur = bytearray()
            elif kind == "write":
                _, oid, append, offset, data = op
                node = inodes[opened[oid]]
                at = len(node.cur) if append else offset
                node.cur[at:at + len(data)] = data
            elif kind == "fsync":
                node = inodes[opened[op[1]]]
                node.synced = bytes(node.cur)
            elif kind == "rename":
                _, src, dst = op
                cur[dst] = cur.pop(src)
            elif kind == "unlink":
                cur.pop(op[1], None)
            elif kind == "fsync_dir":
                d = op[1].rstrip("/")
                for p in [p for p in durable if os.path.dirname(p) == d]:
                    del durable[p]
                for p, ino in cur.items():
                    if os.path.dirname(p) == d:
                        durable[p] = ino
        dest = Path(dest)
        if dest.exists():
            shutil.rmtree(dest)
        for d in self._base_dirs:
            (dest / os.path.relpath(d, self.root)).mkdir(parents=True, exist_ok=True)
        for p, ino in durable.items():
            out = dest / os.path.relpath(p, self.root)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(inodes[ino].synced)
        return dest

    def marks_before(self, k):
        return [op for op in self.ops[:k] if op[0] == "mark"]

    def points(self):
        """Every crash point: after each recorded file operation (marks are not points of their own)."""
        return [i for i, op in enumerate(self.ops, 1) if op[0] != "mark"] or [0]


# ------------------------------------------------------------------------------------------ the workload


PATTERN = ("warning", "alarm", "fault", "fault_clear", "test", "ack", "warning", "alarm", "mute", "clear")


def mqtt_settings():
    from appliance.config import MqttSettings
    return MqttSettings(enabled=True, host="127.0.0.1", port=9, topic_prefix="crash/test", discovery_prefix="ha")


def run_workload(root, n_events, drop=None, deliver_lag=3):
    """The daemon's durable-record path for `n_events` events, recorded: seq from the state's sequencer
    (its writer thread), the event log's line before anything else (append_now), the MQTT output's outbox,
    the latch through the state writer, then the event log's fsync; entries `deliver_lag` events old are
    delivered (removed, directory synced in a batch, as on PUBACK). Returns the `RecordingFS`."""
    from appliance import fsio
    from appliance.outputs.base import wall_clock_iso
    from appliance.outputs.eventlog import EventLogOutput
    from appliance.outputs.mqtt import MqttOutput
    from appliance.state import DurableState

    root = Path(root)
    state = root / "state"
    state.mkdir(parents=True, exist_ok=True)
    fs = RecordingFS(root, drop)
    fs.begin()
    with fsio.use(fs):
        durable = DurableState(state, eventlog=state / "events.jsonl", outbox_dirs=[state / "mqtt-outbox"])
        log = EventLogOutput(state / "events.jsonl")
        mq = MqttOutput(mqtt_settings(), state_dir=state)
        standing = None
        sent = []          # (seq, outbox entry numbers)
        for i in range(n_events):
            name = PATTERN[i % len(PATTERN)]
            state_name = {"warning": "WARNING", "alarm": "ALARM", "mute": "MUTED"}.get(name, "OK")
            if standing and name in ("fault", "fault_clear", "test", "mute"):
                state_name = "ALARM" if name != "mute" else "MUTED"
            ev = {"t": float(i), "event": name, "state": state_name, "kind": "tonic-clonic" if name in
                  ("warning", "alarm", "clear", "ack") else name, "confidence": 0.9, "features": {},
                  "source": "crashsim", "wall": wall_clock_iso()}
            seq = durable.sequencer.next()
            ev["seq"] = seq
            fs.mark("handed", seq=seq, event=name)
            log.append_now(ev)
            before = {e.n for e in mq.outbox.entries()}
            mq.publish(ev)
            fs.mark("acked", what="outbox", seq=seq, event=name)
            sent.append((seq, [e.n for e in mq.outbox.entries() if e.n not in before]))
            if name == "alarm":
                standing = {"kind": "tonic-clonic", "confidence": 0.9, "since": float(i), "seq": seq}
            elif name in ("ack", "clear"):
                standing = None
            durable.put_latch(standing)
            durable.writer.flush(10.0)
            fs.mark("acked", what="latch", standing=standing is not None, seq=seq)
            log._write(ev)
            fs.mark("acked", what="eventlog", seq=seq)
            while len(sent) > deliver_lag:       # delivered: PUBACK, then the entries go
                dseq, ns = sent.pop(0)
                fs.mark("delivered", seq=dseq)
                for n in ns:
                    mq.outbox.remove(n)
                mq.outbox.sync()
        durable.close()
    return fs


def _payload_seqs(entries):
    import json
    out = set()
    for e in entries:
        try:
            out.add(json.loads(e.payload).get("seq"))
        except ValueError:
            pass
    return out


def check_point(fs, k, workdir):
    """Recover from the power cut after operation `k`; the list of violations (empty: all held)."""
    from appliance.outputs.eventlog import read_events
    from appliance.outputs.mqtt import MqttOutput
    from appliance.outputs.outbox import Outbox
    from appliance.state import DurableState, read_latch

    img = fs.crash_image(k, workdir)
    state = img / "state"
    handed, delivered, acked = 0, set(), {"outbox": set(), "eventlog": set()}
    alarms, latch_ack = set(), None
    cleared_after = False      # an ack or clear handed out after the last acknowledged latch write
    for _, kind, info in fs.marks_before(k):
        if kind == "handed":
            handed = max(handed, info["seq"])
            if info["event"] in ("ack", "clear"):
                cleared_after = True
        elif kind == "delivered":
            delivered.add(info["seq"])
        elif kind == "acked" and info["what"] == "latch":
            latch_ack, cleared_after = info, False
        elif kind == "acked":
            acked[info["what"]].add(info["seq"])
            if info.get("event") == "alarm":
                alarms.add(info["seq"])
    bad = []
    # Each record on its own holds what it acknowledged.
    if not acked["eventlog"] <= {e.get("seq") for e in read_events(state / "events.jsonl")}:
        bad.append("event log lost acknowledged lines")
    alone = Outbox(state / "mqtt-outbox")
    if not (acked["outbox"] - delivered) <= _payload_seqs(alone.entries()):
        bad.append("outbox lost acknowledged entries")
    must_stand = latch_ack is not None and latch_ack["standing"] and not cleared_after
    copy = Path(workdir).with_name(Path(workdir).name + "-latch.json")   # read_latch sets a bad file aside
    if (state / "alarm-latch.json").exists():
        shutil.copyfile(state / "alarm-latch.json", copy)
    else:
        copy.unlink(missing_ok=True)
    on_file = read_latch(copy, [])
    if must_stand and (on_file is None or on_file.get("assumed")):
        bad.append("latch file lost the acknowledged standing alarm")
    # The daemon's recovery: start-up never fails, no seq reused, no acknowledged alarm lost.
    try:
        d = DurableState(state, eventlog=state / "events.jsonl", outbox_dirs=[state / "mqtt-outbox"],
                         writer=False, boot="after-the-power-cut")
        m = MqttOutput(mqtt_settings(), state_dir=state)
    except Exception as exc:  # noqa: BLE001 - a failed start-up is the finding
        return bad + [f"start-up failed: {type(exc).__name__}: {exc}"]
    if d.sequencer.value + 1 <= handed:
        bad.append(f"seq reused: next {d.sequencer.value + 1}, {handed} handed out")
    lost = (alarms - delivered) - _payload_seqs(m.outbox.entries())
    if lost:
        bad.append(f"acknowledged alarm(s) lost: {sorted(lost)}")
    if must_stand and d.latch is None:
        bad.append("the standing alarm was forgotten")
    return bad


def sweep(fs, workdir, every=1):
    """check_point at every crash point (or every `every`-th); {point: violations} of those that failed,
    and the number of points checked."""
    failed, n = {}, 0
    for k in fs.points()[::every]:
        n += 1
        bad = check_point(fs, k, workdir)
        if bad:
            failed[k] = bad
    return failed, n
