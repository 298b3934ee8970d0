"""Supervision: stage threads with heartbeats, restart with back-off and a rate limit, fault bookkeeping.

A `Stage` is one pipeline thread. Its body loops `while stage.running(gen)` and calls `stage.beat()` at
least once per loop turn (every blocking call in it has a timeout shorter than the stage's
`heartbeat_timeout_s`). The `RestartPolicy` decides when a crashed or stalled stage may be restarted:
back-off doubling from 0.5 s, at most 5 restarts in 60 s; beyond that the stage is reported failing (a FAULT)
and retried every 30 s for as long as it takes. A hung Python thread cannot be killed: a stalled stage is
*abandoned* (its generation is bumped, so if it ever wakes up it sees `running(gen)` False and leaves
without touching anything) and a fresh thread takes over.

`FaultSet` turns "is this cause present now?" into raise/clear transitions, so every fault clears by itself
when its cause goes and nothing is raised twice.
"""

import collections
import logging
import threading
import time

logger = logging.getLogger(__name__)


class RateMeter:
    """Events per second over a sliding window of `window_s` seconds (monotonic clock)."""

    def __init__(self, window_s=10.0):
        self.window_s = float(window_s)
        self._times = collections.deque()
        self.total = 0
        self.created = time.monotonic()

    def add(self, n=1, now=None):
        now = time.monotonic() if now is None else now
        self._times.append((now, n))
        self.total += n
        self._trim(now)

    def _trim(self, now):
        # Also called from the status reader's thread: the deque may empty under us.
        try:
            while self._times and self._times[0][0] < now - self.window_s:
                self._times.popleft()
        except IndexError:
            pass

    def count(self, now=None, window_s=None):
        now = time.monotonic() if now is None else now
        self._trim(now)
        w = self.window_s if window_s is None else window_s
        return sum(n for t, n in list(self._times) if t >= now - w)

    def rate(self, now=None, window_s=None):
        """Events/s over the window (over the meter's age while it is younger than the window)."""
        now = time.monotonic() if now is None else now
        w = self.window_s if window_s is None else window_s
        return self.count(now, w) / max(1e-3, min(w, now - self.created))


class LatencyWindow:
    """The last `n` latencies (seconds) and their percentiles."""

    def __init__(self, n=2000):
        self._v = collections.deque(maxlen=n)

    def add(self, seconds):
        self._v.append(float(seconds))

    def percentiles(self, qs=(50, 95, 99)):
        v = sorted(self._v)
        if not v:
            return {f"p{q}": None for q in qs}
        return {f"p{q}": v[min(len(v) - 1, round(q / 100.0 * (len(v) - 1)))] for q in qs}

    def values(self):
        return list(self._v)


class RestartPolicy:
    """Back-off and rate limit for restarting one stage (5 restarts per 60 s, then slow retries).

    `next_delay(now)` is the wait before the next restart; `failing(now)` is True while the rate limit is
    exceeded (the supervisor raises a FAULT for it).
    """

    def __init__(self, max_restarts=5, window_s=60.0, base_s=0.5, max_backoff_s=8.0, slow_retry_s=30.0):
        self.max_restarts, self.window_s = int(max_restarts), float(window_s)
        self.base_s, self.max_backoff_s, self.slow_retry_s = float(base_s), float(max_backoff_s), float(slow_retry_s)
        self.history = collections.deque()
        self.total = 0

    def _recent(self, now):
        while self.history and self.history[0] < now - self.window_s:
            self.history.popleft()
        return len(self.history)

    def failing(self, now):
        return self._recent(now) >= self.max_restarts

    def next_delay(self, now):
        n = self._recent(now)
        if n >= self.max_restarts:
            return self.slow_retry_s
        return min(self.max_backoff_s, self.base_s * (2 ** n)) if n else 0.0

    def record(self, now):
        self.history.append(now)
        self.total += 1


class Stage:
    """One supervised pipeline thread.

    Parameters
    ----------
    name : short stage name ("capture", "depth", ...), also the thread name suffix.
    body : callable(stage, gen) running the loop; returns when `stage.running(gen)` is False.
    heartbeat_timeout_s : a heartbeat older than this means the stage is stalled.
    setup, teardown : optional callables run in the thread before / after the body (open / close a device).
    restart_on_stall : False for a stage that owns state a second thread must not touch (the analysis
        thread owns the analyzer; a stall there is reported, and if it never ends the systemd watchdog
        restarts the process). A crashed stage is always restarted.
    """

    def __init__(self, name, body, heartbeat_timeout_s, setup=None, teardown=None, restart_on_stall=True):
        self.name, self.body, self.heartbeat_timeout_s = name, body, float(heartbeat_timeout_s)
        self.restart_on_stall = restart_on_stall
        self.in_stall = False
        self.setup, self.teardown = setup, teardown
        self.stop_event = threading.Event()
        self.generation = 0
        self.thread = None
        self.last_beat = time.monotonic()
        self.started_at = None
        self.crashes = 0
        self.stalls = 0
        self.last_error = ""
        self.policy = RestartPolicy()
        self.rate = RateMeter(10.0)
        self.latency = LatencyWindow()
        self.restart_due = None      # monotonic time of a scheduled restart
        self.finished_gen = None     # generation whose body returned or crashed

    # -------------------------------------------------------------- called from the stage's own thread

    def running(self, gen):
        return gen == self.generation and not self.stop_event.is_set()

    def beat(self):
        self.last_beat = time.monotonic()

    def done(self, latency_s=None, n=1):
        """One item processed (counts towards the stage's rate) and its processing latency."""
        self.rate.add(n)
        if latency_s is not None:
            self.latency.add(latency_s)

    def _run(self, gen):
        try:
            if self.setup is not None:
                self.setup(self, gen)
            self.body(self, gen)
        except Exception as exc:  # a thread boundary: log with context, report upward, never die silently
            if gen == self.generation:
                self.crashes += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                logger.exception("stage %s crashed", self.name)
        finally:
            if self.teardown is not None and gen == self.generation:
                try:
                    self.teardown(self, gen)
                except Exception:
                    logger.exception("stage %s: teardown failed", self.name)
            if gen == self.generation:
                self.finished_gen = gen

    # ----------------------------------------------------------------------- called from the supervisor

    def start(self):
        self.generation += 1
        self.finished_gen = None
        self.restart_due = None
        self.last_beat = time.monotonic()
        self.started_at = self.last_beat
        self.thread = threading.Thread(target=self._run, args=(self.generation,), name=f"nocturne-{self.name}",
                                       daemon=True)
        self.thread.start()

    def beat_age(self, now=None):
        return (time.monotonic() if now is None else now) - self.last_beat

    @property
    def alive(self):
        return self.thread is not None and self.thread.is_alive() and self.finished_gen is None

    def stalled(self, now=None):
        return self.alive and self.beat_age(now) > self.heartbeat_timeout_s

    def abandon(self):
        """Give up on the current thread (hung or dead); it leaves by itself if it ever wakes up."""
        self.generation += 1

    def stop(self, timeout):
        """Ask the loop to finish (after its current item) and wait up to `timeout` s; True if it ended."""
        self.stop_event.set()
        if self.thread is None:
            return True
        self.thread.join(max(0.0, timeout))
        return not self.thread.is_alive()

    def snapshot(self, now=None):
        now = time.monotonic() if now is None else now
        lat = self.latency.percentiles()
        return {"alive": self.alive, "heartbeat_age_s": round(self.beat_age(now), 3),
                "rate_hz": round(self.rate.rate(now), 3), "processed": self.rate.total,
                "latency_ms": {k: None if v is None else round(v * 1000.0, 2) for k, v in lat.items()},
                "restarts": self.policy.total, "crashes": self.crashes, "stalls": self.stalls,
                "last_error": self.last_error, "failing": self.policy.failing(now)}


def check_stage(stage, now, stopping=False):
    """One supervision step for `stage`: restart it if crashed or stalled and the policy allows.

    Returns a short description of what was done ("", "restarted", "abandoned") for the log and tests.
    """
    if stopping or stage.stop_event.is_set():
        return ""
    action = ""
    if stage.restart_due is None:
        if stage.stalled(now) and not stage.restart_on_stall:
            if not stage.in_stall:
                stage.in_stall = True
                stage.stalls += 1
                stage.last_error = f"no heartbeat for {stage.beat_age(now):.1f} s"
                logger.error("stage %s stalled (%s); it owns state, so it is not restarted", stage.name,
                             stage.last_error)
            return "stalled"
        if stage.in_stall and not stage.stalled(now):
            stage.in_stall = False
            logger.info("stage %s is running again", stage.name)
        if stage.stalled(now):
            stage.stalls += 1
            stage.last_error = f"no heartbeat for {stage.beat_age(now):.1f} s"
            logger.error("stage %s stalled (%s); abandoning its thread", stage.name, stage.last_error)
            stage.abandon()
            action = "abandoned"
        elif stage.thread is not None and not stage.alive:
            pass  # crashed or returned on its own: restart below
        else:
            return ""
        delay = stage.policy.next_delay(now)
        stage.restart_due = now + delay
        if stage.policy.failing(now):
            logger.error("stage %s failed %d times in %.0f s; retrying every %.0f s", stage.name,
                         stage.policy.max_restarts, stage.policy.window_s, delay)
    if stage.restart_due is not None and now >= stage.restart_due:
        stage.policy.record(now)
        logger.warning("restarting stage %s (restart %d)", stage.name, stage.policy.total)
        stage.start()
        action = "restarted"
    return action


class FaultSet:
    """Active fault kinds; `update(kind, present)` returns True when the fault was raised or cleared now."""

    def __init__(self):
        self.active = {}   # kind -> detail

    def update(self, kind, present, detail=""):
        # A new dict each change (never mutated in place): the status thread iterates the one it read.
        if present and kind not in self.active:
            self.active = {**self.active, kind: detail}
            return True
        if not present and kind in self.active:
            self.active = {k: v for k, v in self.active.items() if k != kind}
            return True
        if present and self.active.get(kind) != detail:
            self.active = {**self.active, kind: detail}
        return False
