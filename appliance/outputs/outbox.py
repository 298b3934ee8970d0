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
import threading
import zlib
from pathlib import Path

logger = logging.getLogger(__name__)

_SUFFIX = ".msg"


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


def _encode(entry):
    body = {"n": entry.n, "topic": entry.topic, "qos": entry.qos, "retain": entry.retain, "key": entry.key,
            "payload": entry.payload, "crc32": zlib.crc32(entry.payload.encode("utf-8"))}
    return (json.dumps(body, separators=(",", ":")) + "\n").encode("utf-8")


def _decode(raw):
    body = json.loads(raw.decode("utf-8"))
    if zlib.crc32(body["payload"].encode("utf-8")) != body["crc32"]:
        raise ValueError("payload checksum mismatch")
    return Entry(int(body["n"]), str(body["topic"]), body["payload"], int(body["qos"]), bool(body["retain"]),
                 str(body.get("key", "")))


class Outbox:
    """Ordered, durable message queue in `directory` (thread-safe).

    `append` returns only after the entry is on disk (when `fsync` is true) or already delivered, so a
    message accepted before a SIGKILL or power cut is still there afterwards. If the disk refuses the write the entry is kept in memory
    (`durable=False`) and `error` says why: an alarm is never dropped because a disk is full.
    """

    def __init__(self, directory, *, fsync=True):
        self.dir = Path(directory)
        self.fsync = fsync
        self.error = ""
        self._lock = threading.Lock()
        self._entries = {}       # n -> Entry, insertion (= n) order
        self._dir_dirty = False
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.error = f"outbox directory {self.dir} cannot be created: {exc.strerror}"
            logger.error("%s", self.error)
        self._load()
        self._next = max(self._entries, default=0) + 1

    def _load(self):
        if not self.dir.is_dir():
            return
        for path in sorted(self.dir.iterdir()):
            name = path.name
            if name.startswith(".") and name.endswith(".tmp"):
                # A write that never reached its rename: the caller was never told it was accepted.
                path.unlink(missing_ok=True)
                continue
            if not name.endswith(_SUFFIX):
                continue
            try:
                entry = _decode(path.read_bytes())
                if f"{entry.n:012d}{_SUFFIX}" != name:
                    raise ValueError("entry number does not match the file name")
            except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
                # Keep the evidence but out of the queue; a torn file cannot be delivered faithfully.
                bad = self.dir / "corrupt"
                bad.mkdir(exist_ok=True)
                path.rename(bad / name)
                logger.error("outbox entry %s is unreadable (%s); moved to %s", path, exc, bad)
                continue
            self._entries[entry.n] = entry
        self._entries = dict(sorted(self._entries.items()))
        if self._entries:
            logger.info("outbox %s: %d undelivered message(s) from before the restart", self.dir,
                        len(self._entries))

    def _path(self, n):
        return self.dir / f"{n:012d}{_SUFFIX}"

    def _fsync_dir(self):
        fd = os.open(self.dir, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _write_tmp(self, entry):
        tmp = self.dir / f".{entry.n:012d}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, _encode(entry))
            if self.fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        return tmp

    def append(self, topic, payload, *, qos=1, retain=False, key=""):
        """Queue one message durably; returns its `Entry` (never raises for a disk problem)."""
        return self.append_many([(topic, payload, qos, retain, key)])[0]

    def append_many(self, messages, on_queued=None):
        """Queue (topic, payload, qos, retain, key) messages in order; return their entries once durable.

        The entries are numbered and visible to `entries()` first, then `on_queued(entries)` is called, then they
        are written: a sender may put them on the wire while the fsync runs, so the disk never delays an
        alarm. One that is delivered (removed) before its write finished is simply not kept on disk.
        Files are written and fsync'd, then renamed, then the directory is fsync'd once for the batch.
        """
        for m in messages:
            if not isinstance(m[1], str):
                raise TypeError(f"`payload` must be str, got {type(m[1]).__name__}")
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
                        os.replace(tmp, self._path(entry.n))
                    else:
                        tmp.unlink(missing_ok=True)     # already delivered while we were writing it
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
                    self._path(n).unlink(missing_ok=True)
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
