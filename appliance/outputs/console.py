"""An alarm output that prints every state change clearly on the console (used by `nocturne demo`)."""

import collections
import sys
import threading

from .base import Output, OutputHealth

_BANNER = {"alarm": "!!! ALARM", "warning": "!   WARNING", "fault": "?   FAULT", "fault_clear": "    fault cleared",
           "clear": "    clear", "ack": "    acknowledged", "mute": "    muted", "unmute": "    unmuted",
           "test": "    TEST ALARM", "calibrated": "    calibrated"}


def format_event(event, clock="t"):
    """One human line for an event: banner, kind, confidence, pipeline time and wall time."""
    ev = event.get("event", "?")
    parts = [_BANNER.get(ev, ev), str(event.get("kind", ""))]
    if event.get("confidence") is not None:
        parts.append(f"(confidence {float(event['confidence']):.2f})")
    t = event.get("t")
    if t is not None:
        h, rem = divmod(float(t), 3600)
        m, s = divmod(rem, 60)
        parts.append(f"at {int(h):02d}:{int(m):02d}:{s:04.1f} into the night")
    parts.append(f"[state {event.get('state', '?')}, seq {event.get('seq', '?')}, {event.get('wall', '')}]")
    return " ".join(p for p in parts if p)


class ConsoleOutput(Output):
    """Writes one line per event to `stream` (stdout); alarms and warnings stand out with a banner.

    Printing is synchronous but a terminal write is short; a closed stdout is reported through `health`.
    """

    name = "console"

    def __init__(self, stream=None, events=None, on_command=None):
        super().__init__(on_command)
        self.stream = stream or sys.stdout
        self.events = set(events) if events else None
        self._lock = threading.Lock()
        self._error = ""
        self.printed = collections.deque(maxlen=1000)  # what was shown, for the demo summary

    def publish(self, event):
        if self.events is not None and event.get("event") not in self.events:
            return
        line = format_event(event)
        with self._lock:
            self.printed.append(line)
            try:
                self.stream.write(line + "\n")
                self.stream.flush()
                self._error = ""
            except (OSError, ValueError) as exc:
                self._error = f"console: {exc}"

    def health(self):
        return OutputHealth(self.name, not self._error, self._error)
