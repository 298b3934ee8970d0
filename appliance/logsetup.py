"""Logging through a QueueHandler to one writer thread; journald-friendly lines `<level> component: message`.

The alarm path must never wait on a slow terminal or disk, so every logger call only enqueues a record; one
`QueueListener` thread formats and writes. Under systemd (`JOURNAL_STREAM` set) the level is the syslog
priority prefix `<N>` that journald turns into the entry's priority; on a terminal it is the level name.
"""

import logging
import logging.handlers
import os
import queue
import sys

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class _LineFormatter(logging.Formatter):
    def __init__(self, journald):
        super().__init__()
        self.journald = journald

    def format(self, record):
        component = record.name
        component = component.removeprefix("appliance.")
        msg = record.getMessage()
        if record.exc_info:
            msg += " | " + self.formatException(record.exc_info).replace("\n", " | ")
        msg = msg.replace("\n", " | ")  # one record = one journal line
        level = f"<{_PRIORITY.get(record.levelno, 6)}>" if self.journald else record.levelname.lower()
        return f"{level} {component}: {msg}"


class LogSetup:
    """The process's logging: `start()` installs the queue handler, `stop()` flushes and removes it."""

    def __init__(self, level="info", stream=None):
        self.level = getattr(logging, str(level).upper(), logging.INFO)
        self.stream = stream or sys.stderr
        self.queue = queue.SimpleQueue()
        self.listener = None
        self._handler = None

    def start(self):
        journald = bool(os.environ.get("JOURNAL_STREAM"))
        out = logging.StreamHandler(self.stream)
        out.setFormatter(_LineFormatter(journald))
        self.listener = logging.handlers.QueueListener(self.queue, out, respect_handler_level=False)
        self.listener.start()
        self._handler = logging.handlers.QueueHandler(self.queue)
        root = logging.getLogger()
        root.addHandler(self._handler)
        root.setLevel(self.level)
        return self

    def stop(self):
        if self._handler is not None:
            logging.getLogger().removeHandler(self._handler)
            self._handler = None
        if self.listener is not None:
            self.listener.stop()  # drains the queue, then joins the writer thread
            self.listener = None
