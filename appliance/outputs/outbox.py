"""Persistent on-disk outbox: messages that survive a daemon restart or a power cut until the broker PUBACKs them.

One file per message, named by a monotonically increasing entry number, written atomically (temporary file,
fsync, rename, fsync of the directory), so after any crash the directory holds only whole messages and their
order is the order of the numbers. An entry is removed only after delivery was confirmed; a removal that a
power cut undoes makes the message go out twice, never not at all (at-least-once: consumers de-duplicate
by the event's `seq`).
"""

import dataclasses
import json
import logging
import os
import stat
import threading
import time
import zlib
from pathlib import Path

from .. import fsio

logger = logging.getLogger(__name__)

_SUFFIX = ".msg"
_ACCEPTED = "accepted-"


@dataclasses.dataclass(frozen=True)
class Entry:
    """One queued message; `n` orders entries, `key` groups entries where only the newest matters."""

    n: int
    topic: str
    payload: str
    qos: int = 1
    retain: bool = False
    key: str = ""
    durable: bool = True


_HEADER = ("n", "topic", "qos", "retain", "key", "payload")
MAX_TOPIC_BYTES = 65535
MAX_ENTRY_BYTES = 1 << 20     # an entry is one event or state message: a few kB
SET_ASIDE = "corrupt"


def _sum(body):
    """CRC-32 over every field of the entry (header and payload), in a canonical form."""
    canon = json.dumps([body.get(k) for k in _HEADER], separators=(",", ":"), ensure_ascii=True)
    return zlib.crc32(canon.encode("utf-8"))


def _encode(entry):
    body = {"n": entry.n, "topic": entry.topic, "qos": entry.qos, "retain": entry.retain, "key": entry.key,
            "payload": entry.payload}
    body["sum"] = _sum(body)
    return (json.dumps(body, separators=(",", ":")) + "\n").encode("utf-8")


def check_entry(n, topic, payload, qos, retain, key):
    """'' if a message can be published as it stands, else why not (MQTT's own rules, and ours)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        return f"entry number {n!r} is not a positive integer"
    if not isinstance(topic, str) or not topic:
        return f"topic {topic!r} is empty or not a string"
    if any(c in topic for c in "#+\0"):
        return f"topic {topic[:80]!r} contains a wildcard (+, #) or NUL"
    if len(topic.encode("utf-8", "surrogatepass")) > MAX_TOPIC_BYTES:
        return "topic is longer than MQTT allows"
    if isinstance(qos, bool) or qos not in (0, 1, 2):
        return f"qos {qos!r} is not 0, 1 or 2"
    if not isinstance(retain, bool):
        return f"retain {retain!r} is not true/false"
    if not isinstance(key, str):
        return f"key {key!r} is not a string"
    if not isinstance(payload, str):
        return f"payload is a {type(payload).__name__}, not a string"
    return ""


def _decode(raw):
    if len(raw) > MAX_ENTRY_BYTES:
        raise ValueError(f"{len(raw)} bytes; an entry is at most {MAX_ENTRY_BYTES}")
    body = json.loads(raw.decode("utf-8"))
    if not isinstance(body, dict):
        raise ValueError(f"entry is a JSON {type(body).__name__}, not an object")  # noqa: TRY004 (bad data)
    missing = [k for k in _HEADER if k not in body]
    if missing:
        raise ValueError(f"missing field(s) {', '.join(missing)}")
    if "sum" in body:
        if body["sum"] != _sum(body):
            raise ValueError("checksum mismatch (header or payload damaged)")
    elif "crc32" in body:   # written by an older version: its checksum covers the payload only
        if not isinstance(body["payload"], str) or zlib.crc32(body["payload"].encode("utf-8")) != body["crc32"]:
            raise ValueError("payload checksum mismatch")
    else:
        raise ValueError("no checksum")
    why = check_entry(body["n"], body["topic"], body["payload"], body["qos"], body["retain"], body["key"])
    if why:
        raise ValueError(why)
    return Entry(body["n"], body["topic"], body["payload"], body["qos"], body["retain"], body["key"])


class Outbox:
    """Ordered, durable message queue in `directory` (thread-safe).

    `append` returns only after the entry is on disk (when `fsync` is true) or already delivered, so a
    message accepted before a SIGKILL or power cut is still there afterwards. If the disk refuses the write the entry is kept in memory
    (`durable=False`) and `error` says why: an alarm is never dropped because a disk is full.
    """

    def __init__(self, directory, *, fsync=True, fs=None):
        self.dir = Path(directory)
        self.fsync = fsync
        self.fs = fs or fsio.current()
        self.error = ""
        self.problems = []       # what was set aside and why (newest last), for health and status
        self.set_aside = 0
        self.set_aside_mono = 0.0  # monotonic time of the last one
        self._lock = threading.Lock()
        self._entries = {}       # n -> Entry, insertion (= n) order
        self._dir_dirty = False
        self.accepted_seq = None   # highest event seq ever accepted here (None: never recorded)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.error = f"outbox directory {self.dir} cannot be created: {exc.strerror}"
            logger.error("%s", self.error)
        self._load()
        self._next = max(self._entries, default=0) + 1

    def _load(self):
        """Read the queued entries; anything that cannot be published faithfully is set aside, never fatal."""
        try:
            if not self.dir.is_dir():
                return
            paths = sorted(self.dir.iterdir())
        except OSError as exc:
            self._report(f"outbox directory {self.dir} unreadable: {exc.strerror or exc}")
            return
        for path in paths:
            name = path.name
            if name.startswith(".") and name.endswith(".tmp"):
                # A write that never reached its rename: the caller was never told it was accepted.
                try:
                    path.unlink(missing_ok=True)
                except OSError:
                    pass
                continue
            if name.startswith(_ACCEPTED):
                try:
                    v = int(name[len(_ACCEPTED):])
                    self.accepted_seq = max(self.accepted_seq or 0, v)
                except ValueError:
                    pass
                continue
            if not name.endswith(_SUFFIX):
                continue
            try:
                st = path.lstat()
                if not stat.S_ISREG(st.st_mode):
                    raise ValueError("not a regular file")
                if st.st_size > MAX_ENTRY_BYTES:
                    raise ValueError(f"{st.st_size} bytes; an entry is at most {MAX_ENTRY_BYTES}")
                with open(path, "rb") as fh:
                    raw = fh.read(MAX_ENTRY_BYTES + 1)
                entry = _decode(raw)
                if f"{entry.n:012d}{_SUFFIX}" != name:
                    raise ValueError("entry number does not match the file name")
            except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError, RecursionError) as exc:
                self._set_aside_file(path, str(exc))
                continue
            self._entries[entry.n] = entry
        self._entries = dict(sorted(self._entries.items()))
        if self._entries:
            logger.info("outbox %s: %d undelivered message(s) from before the restart", self.dir,
                        len(self._entries))

    def _report(self, problem):
        logger.error("%s", problem)
        self.problems.append(problem)
        del self.problems[:-20]

    def _set_aside_file(self, path, why):
        """Move a file out of the queue into `corrupt/` (kept as evidence), or out of the way if that fails."""
        bad = self.dir / SET_ASIDE
        where = "left in place, ignored"
        try:
            if bad.exists() and not bad.is_dir():   # something else sits where the directory belongs
                bad = self.dir / f"{SET_ASIDE}.{os.getpid()}.d"
            bad.mkdir(exist_ok=True)
            os.replace(path, bad / path.name)
            where = f"moved to {bad}"
        except OSError as exc:
            try:
                path.unlink()
                where = f"deleted ({bad} unusable: {exc.strerror or exc})"
            except OSError:
                pass
        self.set_aside += 1
        self.set_aside_mono = time.monotonic()
        self._report(f"outbox entry {path} set aside ({why}); {where}")

    def set_aside_entry(self, n, why):
        """Take entry `n` out of the queue because it cannot be published (it would block every later one)."""
        with self._lock:
            entry = self._entries.pop(n, None)
        if entry is None:
            return False
        if entry.durable:
            self._set_aside_file(self._path(n), why)
        else:
            self.set_aside += 1
            self.set_aside_mono = time.monotonic()
            self._report(f"outbox entry {n} (memory only) set aside: {why}")
        return True

    def _path(self, n):
        return self.dir / f"{n:012d}{_SUFFIX}"

    def _mark_accepted(self, seq):
        old = self.accepted_seq
        fd = self.fs.open(self.dir / f"{_ACCEPTED}{seq:016d}", os.O_WRONLY | os.O_CREAT, 0o600)
        self.fs.close(fd)
        self.accepted_seq = seq
        if old is not None and old != seq:
            self.fs.unlink(self.dir / f"{_ACCEPTED}{old:016d}")

    def _fsync_dir(self):
        self.fs.fsync_dir(self.dir)

    def _write_tmp(self, entry):
        tmp = self.dir / f".{entry.n:012d}.tmp"
        fd = self.fs.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            self.fs.write(fd, _encode(entry))
            if self.fsync:
                self.fs.fsync(fd)
        finally:
            self.fs.close(fd)
        return tmp

    @staticmethod
    def peek_max_seq(directory):
        """The highest event `seq` queued in `directory` or recorded as accepted (0 if none; unreadable skipped)."""
        best = 0
        try:
            names = list(Path(directory).iterdir())
        except OSError:
            return 0
        paths = [p for p in names if p.name.endswith(_SUFFIX)]
        for p in names:      # the highest seq it ever accepted, delivered or not
            if p.name.startswith(_ACCEPTED) and p.name[len(_ACCEPTED):].isdigit():
                best = max(best, int(p.name[len(_ACCEPTED):]))
        for p in paths:
            try:
                if not stat.S_ISREG(p.lstat().st_mode):
                    continue
                with open(p, "rb") as fh:
                    body = json.loads(fh.read(MAX_ENTRY_BYTES).decode("utf-8"))
                seq = json.loads(body["payload"]).get("seq")
            except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
                continue
            if isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq < 2 ** 53:
                best = max(best, seq)
        return best

    def append(self, topic, payload, *, qos=1, retain=False, key=""):
        """Queue one message durably; returns its `Entry` (never raises for a disk problem)."""
        return self.append_many([(topic, payload, qos, retain, key)])[0]

    def append_many(self, messages, on_queued=None, seq=None):
        """Queue (topic, payload, qos, retain, key) messages in order; return their entries once durable.

        The entries are numbered and visible to `entries()` first, then `on_queued(entries)` is called, then they
        are written: a sender may put them on the wire while the fsync runs, so the disk never delays an
        alarm. One that is delivered (removed) before its write finished is simply not kept on disk.
        Files are written and fsync'd, then renamed, then the directory is fsync'd once for the batch.
        `seq` (optional): the event these messages carry; the highest accepted is kept as the name of an empty
        file (`accepted-<seq>`), made durable by the same directory fsync: start-up compares it with the
        event log to re-queue what a crash kept from the outbox (`MqttOutput`).
        """
        for m in messages:
            if not isinstance(m[1], str):
                raise TypeError(f"`payload` must be str, got {type(m[1]).__name__}")
            why = check_entry(1, m[0], m[1], m[2], m[3], m[4])
            if why:
                raise ValueError(f"outbox: message refused: {why}")
        with self._lock:
            entries = []
            for topic, payload, qos, retain, key in messages:
                entry = Entry(self._next, topic, payload, qos, retain, key)
                self._next += 1
                self._entries[entry.n] = entry
                entries.append(entry)
        if on_queued is not None:
            on_queued(entries)
        tmps = []
        try:
            for entry in entries:
                tmps.append(self._write_tmp(entry))
            with self._lock:
                for entry, tmp in zip(entries, tmps):
                    if entry.n in self._entries:
                        self.fs.replace(tmp, self._path(entry.n))
                    else:
                        self.fs.unlink(tmp)     # already delivered while we were writing it
            if seq is not None and seq > (self.accepted_seq or 0):
                self._mark_accepted(seq)
            if self.fsync:
                self._fsync_dir()
            with self._lock:
                if self.error.startswith("outbox write"):
                    self.error = ""
        except OSError as exc:
            for tmp in tmps:
                try:
                    tmp.unlink(missing_ok=True)
                except OSError:
                    pass
            with self._lock:
                self.error = f"outbox write to {self.dir} failed: {exc.strerror or exc}"
                logger.error("%s; message kept in memory only", self.error)
                for i, entry in enumerate(entries):
                    entries[i] = dataclasses.replace(entry, durable=False)
                    if entry.n in self._entries:
                        self._entries[entry.n] = entries[i]
        return entries

    def entries(self):
        """Snapshot of the queued entries, oldest first."""
        with self._lock:
            return list(self._entries.values())

    def superseded(self, entry):
        """Older entries with the same non-empty `key` as `entry` (only the newest of them matters)."""
        if not entry.key:
            return []
        with self._lock:
            return [e for e in self._entries.values() if e.key == entry.key and e.n < entry.n]

    def remove(self, n):
        """Forget entry `n` (delivered or superseded); True if it was queued.

        Not fsync'd here (`sync()` does it for a batch): a removal that a power cut undoes only makes the
        message go out once more, which consumers de-duplicate by `seq`.
        """
        with self._lock:
            entry = self._entries.pop(n, None)
            if entry is None:
                return False
            if entry.durable:
                try:
                    self.fs.unlink(self._path(n))
                    self._dir_dirty = True
                except OSError as exc:
                    logger.warning("outbox: cannot remove %s: %s (it may be sent again)", self._path(n), exc)
            return True

    def sync(self):
        """Make earlier removals durable with one directory fsync (no-op when there were none)."""
        with self._lock:
            if not (self._dir_dirty and self.fsync):
                return
            self._dir_dirty = False
            try:
                self._fsync_dir()
            except OSError as exc:
                logger.warning("outbox: directory sync failed: %s", exc)

    def __len__(self):
        with self._lock:
            return len(self._entries)
