"""Admission of caregiver commands: a flood from any source cannot starve detection.

Every command (MQTT, HTTP, bedside, CLI) passes `CommandGate.admit` before it reaches the analysis thread's
control queue. Per (source, command) a token bucket (`RATE_PER_S`, burst `BURST`) limits the rate; the same
command from the same source while one is still waiting for the analysis thread is a repeat and coalesced
into it (an ack, mute or test pressed twice is one); at most `MAX_PENDING` admitted commands wait for the
analysis thread at once. What is turned away is counted; many in `FLOOD_WINDOW_S` is the `command-flood` fault. An
ack is never starved by a flood of tests: each command has its own bucket.
"""

import collections
import logging
import threading
import time

logger = logging.getLogger(__name__)

RATE_PER_S = 2.0
BURST = 5
MAX_PENDING = 16
FLOOD_WINDOW_S = 10.0
FLOOD_COUNT = 20          # commands turned away in FLOOD_WINDOW_S that make it a fault


class CommandRefused(Exception):
    """The command was not admitted (rate limit, repeat, queue full); the message says which."""


class CommandGate:
    def __init__(self, rate_per_s=RATE_PER_S, burst=BURST, max_pending=MAX_PENDING):
        self.rate, self.burst, self.max_pending = float(rate_per_s), float(burst), int(max_pending)
        self._lock = threading.Lock()
        self._buckets = {}        # (source, cmd) -> [tokens, last refill monotonic]
        self._waiting = collections.Counter()   # (source, cmd, duration) admitted, not yet applied
        self.pending = 0
        self._refused = collections.deque()   # monotonic times of refusals (FLOOD_WINDOW_S)
        self.refused = collections.Counter()  # reason -> total
        self.admitted = 0

    def admit(self, cmd, now=None):
        """Raise `CommandRefused` unless `cmd` may go to the analysis thread now (then count it pending)."""
        now = time.monotonic() if now is None else now
        key = _key(cmd)
        with self._lock:
            why = ""
            b = self._buckets.setdefault(key[:2], [self.burst, now])
            b[0] = min(self.burst, b[0] + (now - b[1]) * self.rate)
            b[1] = now
            if self._waiting[key]:
                why = "repeat of one still waiting"
            elif b[0] < 1.0:
                why = "rate"
            elif self.pending >= self.max_pending:
                why = "queue full"
            if why:
                self.refused[why] += 1
                self._refused.append(now)
                while self._refused and self._refused[0] < now - FLOOD_WINDOW_S:
                    self._refused.popleft()
                n = sum(self.refused.values())
                if n in (1, 10, 100) or n % 1000 == 0:
                    logger.warning("command %s from %s not applied (%s); %d turned away so far", key[1], key[0],
                                   why, n)
                raise CommandRefused(f"{key[1]} from {key[0]} not applied: {why} (at most {self.rate:g}/s)")
            b[0] -= 1.0
            self._waiting[key] += 1
            self.pending += 1
            self.admitted += 1

    def done(self, cmd):
        """The analysis thread took admitted command `cmd`."""
        key = _key(cmd)
        with self._lock:
            self.pending = max(0, self.pending - 1)
            if self._waiting[key] > 1:
                self._waiting[key] -= 1
            else:
                self._waiting.pop(key, None)

    def flood_detail(self, now=None):
        """Why commands count as a flood now ('' if they do not)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            while self._refused and self._refused[0] < now - FLOOD_WINDOW_S:
                self._refused.popleft()
            n = len(self._refused)
        return f"{n} commands turned away in {FLOOD_WINDOW_S:g} s" if n >= FLOOD_COUNT else ""


def _key(cmd):
    return (str(cmd.get("source", "?"))[:32], str(cmd.get("cmd", "?"))[:16], cmd.get("duration_s"))
