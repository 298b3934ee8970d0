"""Event clips: depth (and motion field) from `pre_s` before to `post_s` after every warning/alarm, as recordings.

The analysis thread owns a `ClipRecorder`: it keeps a ring buffer of recent depth frames at float16 (half the
memory; 0.5 mm resolution at 1 m, far below the model's noise) and, on a warning or alarm, hands the buffered
frames and then each new frame to a `ClipWriter` thread through a bounded queue. `push` and `on_event` never
block and never touch the disk; if the writer falls behind, frames of the clip are dropped and counted
(analysis must not wait for an SD card). Clips are `nocturne-depth/1` recordings (depth only, never images:
`RecordingWriter` refuses image streams) with the triggering events in `meta.json`, so `nocturne replay` of a
clip shows a clinician exactly what the detector saw. Retention deletes clips older than `max_age_days` and
the oldest beyond `max_total_mb`.
"""

import collections
import errno
import json
import logging
import queue
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .recording import RecordingWriter

logger = logging.getLogger(__name__)

TRIGGERS = ("warning", "alarm")


def _clip_name(event):
    wall = str(event.get("wall", "")).replace(":", "").replace("-", "").replace(".", "")[:15] or \
        time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    kind = "".join(ch if ch.isalnum() or ch == "-" else "_" for ch in str(event.get("kind", "event")))[:40]
    return f"{wall}_seq{int(event.get('seq', 0)):08d}_{event.get('event', 'event')}_{kind}"


class ClipRecorder:
    """Ring buffer + clip triggering, called only from the analysis (owner) thread; never blocks.

    Parameters
    ----------
    writer : `ClipWriter` whose queue receives the clip jobs.
    pre_s, post_s : seconds of depth before and after the trigger event.
    fps : nominal depth frame rate (written to meta.json).
    """

    def __init__(self, writer, pre_s, post_s, fps):
        self.writer, self.pre_s, self.post_s, self.fps = writer, float(pre_s), float(post_s), float(fps)
        self.ring = collections.deque()
        self.active = None      # {"id", "end_t", "events"} while a clip is being recorded
        self._next_id = 0
        self.intrinsics = None
        self.motion_shape = None

    def push(self, t, depth, intrinsics, motion=None):
        """Add one depth frame (float32 m, NaN invalid) at source time `t` s."""
        if self.intrinsics is not None and intrinsics != self.intrinsics:
            self._finish()  # a clip holds one pinhole; a new intrinsics (re-crop) starts a new ring
            self.ring.clear()
        self.intrinsics = intrinsics
        d16 = np.asarray(depth, dtype=np.float16)
        m = None if motion is None else np.asarray(motion, dtype=np.float16)
        if m is not None and self.motion_shape is not None and m.shape != self.motion_shape:
            m = None
        if self.motion_shape is None and m is not None and not self.ring:
            self.motion_shape = m.shape
        if self.motion_shape is not None and m is None:
            m = np.zeros(self.motion_shape, np.float16)  # keep the stream aligned with depth
        self.ring.append((float(t), d16, m))
        while self.ring and self.ring[0][0] < t - self.pre_s:
            self.ring.popleft()
        if self.active is not None:
            self.writer.submit(("frame", self.active["id"], float(t), d16, m))
            if t >= self.active["end_t"]:
                self._finish()

    def on_event(self, event, t):
        """A stamped event at source time `t`; warnings/alarms start (or extend) a clip."""
        if self.active is not None:
            self.active["events"].append(event)
            if event.get("event") in TRIGGERS:
                self.active["end_t"] = max(self.active["end_t"], t + self.post_s)
                self.writer.submit(("event", self.active["id"], event))
            return
        if event.get("event") not in TRIGGERS or self.intrinsics is None:
            return
        self._next_id += 1
        self.active = {"id": self._next_id, "end_t": t + self.post_s, "events": [event]}
        meta = {"clip": True, "trigger": event, "pre_s": self.pre_s, "post_s": self.post_s}
        frames = list(self.ring)
        self.writer.submit(("open", self._next_id, _clip_name(event), self.intrinsics, self.fps, meta,
                            self.motion_shape, frames))

    def _finish(self):
        if self.active is not None:
            self.writer.submit(("close", self.active["id"], self.active["events"]))
            self.active = None

    def flush(self):
        """Close the clip in progress (shutdown): what was recorded so far is kept."""
        self._finish()

    @property
    def buffered_bytes(self):
        return sum(d.nbytes + (0 if m is None else m.nbytes) for _, d, m in self.ring)


class ClipWriter:
    """Background thread writing clip jobs to disk, then applying retention; never blocks the submitter.

    `errors` counts failed writes; `disk_full` is True while the last write failed for lack of space
    (the supervisor turns that into a 'disk-full' fault).
    """

    def __init__(self, directory, max_age_days=30.0, max_total_mb=2000.0, queue_frames=4096):
        self.dir = Path(directory)
        self.max_age_s = float(max_age_days) * 86400.0
        self.max_total_bytes = float(max_total_mb) * 1e6
        self._q = queue.Queue(maxsize=int(queue_frames))
        self._stop = threading.Event()
        self._thread = None
        self._open = {}
        self.dropped = 0
        self.errors = 0
        self.written = 0
        self.disk_full = False
        self.last_error = ""

    def start(self):
        self.dir.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._run, name="nocturne-clips", daemon=True)
        self._thread.start()

    def submit(self, job):
        try:
            self._q.put_nowait(job)
        except queue.Full:
            self.dropped += 1

    def _run(self):
        while not self._stop.is_set() or not self._q.empty():
            try:
                job = self._q.get(timeout=0.5)
            except queue.Empty:
                continue
            try:
                self._do(job)
            except (OSError, RecordingError) as exc:
                self.errors += 1
                self.last_error = str(exc)
                self.disk_full = isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)
                logger.error("event clip: %s", exc)
                self._abandon(job[1])
            except Exception:  # a bug here must not end clip writing for the rest of the night
                self.errors += 1
                logger.exception("event clip writer: unexpected error")
                self._abandon(job[1])

    def _abandon(self, clip_id):
        c = self._open.pop(clip_id, None)
        if c is not None:
            try:
                c["w"].close({"aborted": True})
            except (OSError, RecordingError):
                pass

    def _do(self, job):
        kind, clip_id = job[0], job[1]
        if kind == "open":
            _, _, name, intr, fps, meta, motion_shape, frames = job
            streams = {"motion": (motion_shape, np.float16)} if motion_shape is not None else None
            w = RecordingWriter(self.dir / name, intr, fps, meta=meta, streams=streams, dtype=np.float16,
                                sync_every=50)
            c = self._open[clip_id] = {"w": w, "first_t": None, "motion": motion_shape is not None}
            for t, d, m in frames:
                self._append(c, t, d, m)
            logger.info("event clip %s started (%d frames before the event)", name, len(frames))
        elif kind == "frame":
            c = self._open.get(clip_id)
            if c is not None:
                self._append(c, *job[2:])
        elif kind == "event":
            pass  # the full event list is written at close
        elif kind == "close":
            c = self._open.pop(clip_id, None)
            if c is not None:
                w = c["w"]
                w.close({"events": job[2], "duration_s": float(w.last_t - (c["first_t"] or w.last_t))})
                self.written += 1
                self.disk_full = False
                logger.info("event clip %s written: %d frames", w.path.name, len(w))
                self.apply_retention()

    @staticmethod
    def _append(c, t, d, m):
        w = c["w"]
        if t <= w.last_t:
            return
        if c["first_t"] is None:
            c["first_t"] = t
        if c["motion"]:
            w.append(t, d, motion=m)
        else:
            w.append(t, d)

    def apply_retention(self, now=None):
        """Delete clips older than the age limit, then the oldest until the total fits; returns deleted names."""
        now = time.time() if now is None else now
        clips = sorted(list_clips(self.dir), key=lambda c: c["mtime"])
        deleted = []
        total = sum(c["bytes"] for c in clips)
        for c in clips:
            if c["path"].name in {o["w"].path.name for o in self._open.values()}:
                continue
            if now - c["mtime"] > self.max_age_s or total > self.max_total_bytes:
                shutil.rmtree(c["path"], ignore_errors=True)
                total -= c["bytes"]
                deleted.append(c["path"].name)
        if deleted:
            logger.info("clip retention deleted %d clip(s): %s", len(deleted), ", ".join(deleted))
        return deleted

    def stop(self, timeout=3.0):
        """Write what is queued (within `timeout`), close open clips, stop the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        for cid in list(self._open):
            self._abandon(cid)

    @property
    def backlog(self):
        return self._q.qsize()


def _dir_bytes(path):
    return sum(p.stat().st_size for p in path.iterdir() if p.is_file())


def list_clips(directory):
    """Clips in `directory`, oldest first: dicts with path, name, meta, bytes, mtime, frames, trigger."""
    directory = Path(directory)
    out = []
    if not directory.is_dir():
        return out
    for p in directory.iterdir():
        mp = p / "meta.json"
        if not p.is_dir() or not mp.exists():
            continue
        try:
            meta = json.loads(mp.read_text(encoding="utf-8"))
            size = _dir_bytes(p)
            mtime = mp.stat().st_mtime
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        if not meta.get("clip"):
            continue
        out.append({"path": p, "name": p.name, "meta": meta, "bytes": size, "mtime": mtime,
                    "frames": meta.get("frames"), "trigger": meta.get("trigger", {}),
                    "complete": bool(meta.get("complete"))})
    out.sort(key=lambda c: c["name"])
    return out
