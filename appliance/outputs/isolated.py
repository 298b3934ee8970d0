"""Each output behind its own queue and thread, so one that blocks, raises or dies delays nobody else.

The alarm bus hands every event to every output's `IsolatedOutput.publish`, which only appends to that
output's queue (bounded: `MAX_QUEUED`). The output's own delivery thread calls the real `publish`. A publish
that raises is logged and the event retried, `MAX_TRIES` times at most (then given up for that output, loudly);
one that blocks longer than
`BLOCKED_S`, a dead delivery thread, or a queue that overflowed make `health()` not OK, which the
supervisor raises as the output's fault on the other outputs.
"""

import collections
import logging
import threading
import time

from .base import Output, OutputHealth

logger = logging.getLogger(__name__)

MAX_QUEUED = 10000      # events waiting for one output; beyond, its oldest are dropped (and it is a fault)
BLOCKED_S = 2.0         # one publish call taking longer than this: the output is stuck
RETRY_S = 0.5           # wait before offering an event again to an output whose publish raised
MAX_TRIES = 5           # a publish that raises this often for one event gives that event up (a fault)
RAISED_HOLD_S = 30.0    # health stays not OK this long after a publish raised


class IsolatedOutput(Output):
    """Wrap `inner` (an `Output`): same name, commands and attributes; its publishes run on its own thread."""

    def __init__(self, inner, max_queued=MAX_QUEUED):
        super().__init__(inner.on_command)
        self.inner = inner
        self.name = inner.name
        self.max_queued = int(max_queued)
        self._q = collections.deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread = None
        self._busy_since = None
        self._raised_at = -1e18
        self._raised = ""
        self.dropped = 0
        self.published = 0

    def __getattr__(self, attr):    # only for what this class lacks: the inner output's own attributes
        if attr == "inner":
            raise AttributeError(attr)
        return getattr(self.inner, attr)

    def start(self):
        self.inner.start()
        self._thread = threading.Thread(target=self._run, name=f"nocturne-out-{self.name}", daemon=True)
        self._thread.start()

    def publish(self, event):
        with self._cond:
            if len(self._q) >= self.max_queued:
                self._q.popleft()
                self.dropped += 1
                if self.dropped in (1, 10, 100) or self.dropped % 1000 == 0:
                    logger.error("output %s is not taking events: %d dropped for it", self.name, self.dropped)
            self._q.append(event)
            self._cond.notify_all()

    def _run(self):
        tries, last = 0, None
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._q or self._stop, timeout=0.5)
                if not self._q:
                    if self._stop:
                        return
                    continue
                event = self._q[0]
                self._busy_since = time.monotonic()
            ok = True
            try:
                self.inner.publish(event)
            except Exception as exc:  # noqa: BLE001 - a thread boundary: report, keep the event, go on
                ok = False
                self._raised_at, self._raised = time.monotonic(), f"publish raised {type(exc).__name__}: {exc}"
                logger.exception("output %s failed to accept event seq %s", self.name, event.get("seq"))
            with self._cond:
                self._busy_since = None
                tries = 0 if ok else (tries + 1 if last is event else 1)
                last = event
                if ok or tries >= MAX_TRIES:
                    if self._q and self._q[0] is event:
                        self._q.popleft()
                    if ok:
                        self.published += 1
                    else:   # it refuses this event for good: it must not block every later one
                        self.dropped += 1
                        logger.error("output %s refused event seq %s %d times; given up for this output",
                                     self.name, event.get("seq"), tries)
                        tries = 0
                elif self._stop:
                    return
                else:
                    self._cond.wait(RETRY_S)

    def health(self):
        now = time.monotonic()
        try:
            h = self.inner.health()
        except Exception as exc:  # noqa: BLE001
            h = OutputHealth(self.name, False, f"health() raised {exc}")
        ok, detail = h.ok, h.detail
        busy = self._busy_since
        problem = ""
        if self._thread is not None and not self._thread.is_alive() and not self._stop:
            problem = "its delivery thread died"
        elif busy is not None and now - busy > BLOCKED_S:
            problem = f"publish blocked for {now - busy:.1f} s"
        elif now - self._raised_at < RAISED_HOLD_S:
            problem = self._raised
        elif self.dropped:
            problem = f"{self.dropped} event(s) dropped: the output did not take them"
        if problem:
            ok, detail = False, f"{problem}; {detail}" if detail else problem
        return OutputHealth(h.name, ok, detail, h.pending + len(self._q), h.last_delivery_wall)

    def stop(self, timeout=5.0):
        """Hand what is queued to the output (within most of `timeout`), then stop it."""
        deadline = time.monotonic() + timeout
        with self._cond:
            self._cond.wait_for(lambda: not self._q, max(0.0, 0.6 * timeout))
            self._stop = True
            self._cond.notify_all()
        if self._q:
            logger.error("output %s: %d event(s) not handed over at shutdown", self.name, len(self._q))
        if self._thread is not None:
            self._thread.join(max(0.05, min(0.5, deadline - time.monotonic())))
        self.inner.stop(timeout=max(0.05, deadline - time.monotonic()))


def isolate(outputs):
    """Each output of `outputs` wrapped once (an already isolated one is kept)."""
    return [o if isinstance(o, IsolatedOutput) else IsolatedOutput(o) for o in outputs]


def journal_first(outputs, event):
    """Durable before published: the outputs that keep a journal (the event log) write the event before any
    output is handed it (a page-cache write, so it survives the process being killed; their own thread
    fsyncs it). A journal that fails is reported by its output's health; the event still goes out."""
    for out in outputs:
        append = getattr(out, "append_now", None)
        if append is None:
            continue
        try:
            append(event)
        except Exception:  # noqa: BLE001 - a thread boundary: the alarm must still go out
            logger.exception("journal %s failed for event seq %s", getattr(out, "name", "?"), event.get("seq"))
