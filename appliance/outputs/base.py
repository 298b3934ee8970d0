"""The interface every alarm output implements, and the event helpers they share."""

import dataclasses
import datetime
import time

from ..vocab import EVENTS, STATES  # noqa: F401 (re-exported for the outputs)


@dataclasses.dataclass(frozen=True)
class OutputHealth:
    """What an output reports about itself; `ok` False raises a FAULT on the other outputs."""

    name: str
    ok: bool
    detail: str = ""
    pending: int = 0          # events accepted but not yet confirmed delivered
    last_delivery_wall: str = ""


def wall_clock_iso(ts=None):
    """UTC wall-clock time as ISO 8601 with milliseconds and a Z suffix."""
    ts = time.time() if ts is None else ts
    return datetime.datetime.fromtimestamp(ts, datetime.timezone.utc).isoformat(timespec="milliseconds") \
        .replace("+00:00", "Z")


class Output:
    """Base class of an alarm output (MQTT, bedside unit, event log, HTTP status).

    `publish` is called with a plain event dict (see docs/ARCHITECTURE.md, "Alarm events") from the
    output's own delivery thread (the pipeline puts each output behind its own queue, outputs/isolated.py),
    so one that is slow delays only itself; it must still not lose the event: queue it in memory or in a
    persistent outbox and deliver it from the output's own thread. Commands that arrive
    through the output (ack, mute with duration, test) are handed to `on_command(dict)`; the pipeline
    applies each once and publishes the resulting state change to every output, including this one.
    Command dicts: {"cmd": "ack"|"mute"|"unmute"|"test", "source": name, "duration_s": float (mute only)}.
    """

    name = "output"

    def __init__(self, on_command=None):
        self.on_command = on_command or (lambda cmd: None)

    def start(self):
        """Open connections and start the output's thread; never blocks longer than a few seconds."""

    def publish(self, event):
        """Accept one event for delivery (non-blocking, never drops)."""
        raise NotImplementedError

    def health(self):
        """Current `OutputHealth`."""
        return OutputHealth(self.name, True)

    def stop(self, timeout=5.0):
        """Flush what can be flushed within `timeout` seconds and stop the thread."""
