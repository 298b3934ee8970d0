"""An alarm output that appends every event as one JSON line to a log file (fsynced, size-rotated)."""

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path

from .. import fsio
from .base import Output, OutputHealth, wall_clock_iso

logger = logging.getLogger(__name__)


class EventLogOutput(Output):
    """Events as JSON lines in `path`; rotated to `path.1` beyond `max_bytes`.

    `publish` only enqueues (an unbounded queue: events are rare and must never be dropped); the writer
    thread appends and fsyncs each line, so an event in the log survives a power cut right after it.

    `append_now(event)` is the alarm bus's first step, before any output hears of the event: the line is
    written (no fsync: a page-cache write, so a slow disk does not hold the alarm) and survives the process
    being killed; the later `publish` of the same event only makes it durable against a power cut (one fsync
    for every line written since the last). `synced_seq` is the highest seq known to be on the disk.
    """

    name = "eventlog"

    def __init__(self, path, max_bytes=10_000_000, on_command=None):
        super().__init__(on_command)
        self.path = Path(path)
        self.fs = fsio.current()
        self.max_bytes = int(max_bytes)
        self._q = queue.Queue()
        self._stop = threading.Event()
        self._thread = None
        self._error = ""
        self._written = 0
        self._last_wall = ""
        self._wlock = threading.Lock()
        self._torn = False          # the last write failed: it may have left a partial line
        self._journaled = set()     # seqs written by append_now, not yet fsync'd
        self._durable = set()       # seqs written by append_now and fsync'd, their publish still to come
        self.synced_seq = 0

    def start(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._run, name="nocturne-eventlog", daemon=True)
        self._thread.start()

    def append_now(self, event):
        """Write the event's line now (no fsync); False if the disk refused it (publish then retries)."""
        line = json.dumps(event, sort_keys=True, default=str) + "\n"
        with self._wlock:
            try:
                self._append(line, sync=False)
            except OSError as exc:
                self._error = f"{self.path}: {exc.strerror or exc}"
                return False
            if isinstance(event.get("seq"), int):
                self._journaled.add(event["seq"])
        return True

    def publish(self, event):
        self._q.put(dict(event))

    def health(self):
        return OutputHealth(self.name, not self._error, self._error, self._q.qsize(), self._last_wall)

    def _append(self, line, sync):
        fs = self.fs
        if self._torn:   # a write cut short (disk full) may have left half a line: never glue onto it
            line = "\n" + line
        if self.path.exists() and self.path.stat().st_size + len(line) > self.max_bytes:
            fs.replace(self.path, self.path.with_name(self.path.name + ".1"))
        fd = fs.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            fs.write(fd, line.encode("utf-8"))
            self._torn = False
            if sync:
                fs.fsync(fd)
        except OSError:
            self._torn = True
            raise
        finally:
            fs.close(fd)

    def _sync(self):
        fd = self.fs.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            self.fs.fsync(fd)
        finally:
            self.fs.close(fd)

    def _write(self, event):
        seq = event.get("seq")
        try:
            with self._wlock:
                if seq in self._durable:
                    self._durable.discard(seq)     # an earlier fsync covered its line
                elif seq in self._journaled:
                    self._sync()       # written by append_now: only its fsync is due, and it covers them all
                    self._durable |= self._journaled
                    self._journaled = set()
                    self._durable.discard(seq)
                else:
                    self._append(json.dumps(event, sort_keys=True, default=str) + "\n", sync=True)
        except OSError as exc:
            self._error = f"{self.path}: {exc.strerror or exc}"
            return False
        self._error = ""
        self._written += 1
        self._last_wall = wall_clock_iso()
        if isinstance(seq, int):
            self.synced_seq = max(self.synced_seq, seq)
        return True

    def _run(self):
        pending = None
        while not self._stop.is_set() or pending is not None or not self._q.empty():
            if pending is None:
                try:
                    pending = self._q.get(timeout=0.5)
                except queue.Empty:
                    continue
            if self._write(pending):
                pending = None
            elif self._stop.is_set():
                logger.error("event log %s unwritable at shutdown; %d event(s) not logged", self.path,
                             1 + self._q.qsize())
                return
            else:
                time.sleep(1.0)  # disk full or read-only: keep the event and retry, never drop it

    def stop(self, timeout=5.0):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)


def read_events(path, limit=None):
    """Events of an event log (and its rotated predecessor), oldest first; torn last lines are skipped."""
    path = Path(path)
    out = []
    for p in (path.with_name(path.name + ".1"), path):
        try:
            text = p.read_text(encoding="utf-8")
        except (FileNotFoundError, UnicodeDecodeError):
            continue
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out[-limit:] if limit else out
