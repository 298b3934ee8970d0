"""Event clips: depth and the camera-rate motion field from `pre_s` before to `post_s` after every warning/alarm.

The analysis thread owns a `ClipRecorder`: it keeps ring buffers of recent depth frames at float16 (half the
memory; 0.5 mm resolution at 1 m, far below the model's noise) and of the camera-rate motion fields
(`FlowField`, flow as float16), and, on a warning or alarm, hands the buffered frames and then each new frame
to a `ClipWriter` thread through a bounded queue. `push`, `push_motion` and `on_event` never block and never
touch the disk; if the writer falls behind, frames of the clip are dropped and counted (analysis must not wait
for an SD card). Clips are `nocturne-depth/1` recordings (depth-derived data only, never images:
`RecordingWriter` refuses image streams; the motion field is depth-stage output) with the triggering events in
`meta.json` and the motion fields in `motion/` (docs/recording-format.md), so `nocturne replay` of a clip
feeds the detector exactly what it saw. A change of depth geometry inside a clip continues it in a new part
(`ClipWriter`). Retention deletes clips older than `max_age_days` and the oldest beyond `max_total_mb`.
"""

import collections
import dataclasses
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
    """Ring buffers + clip triggering, called only from the analysis (owner) thread; never blocks.

    Parameters
    ----------
    writer : `ClipWriter` whose queue receives the clip jobs.
    pre_s, post_s : seconds of depth and motion before and after the trigger event.
    fps : nominal depth frame rate (written to meta.json).

    A clip holds every depth frame (`push`) and every camera-rate motion field (`push_motion`) with a time in
    [trigger - pre_s, last trigger + post_s]; the first frame of either kind after that window closes it.
    """

    def __init__(self, writer, pre_s, post_s, fps):
        self.writer, self.pre_s, self.post_s, self.fps = writer, float(pre_s), float(post_s), float(fps)
        self.ring = collections.deque()         # (t, depth float16, per-frame motion array or None, intrinsics)
        self.motion_ring = collections.deque()  # (t, FlowField with float16 flow, grid intrinsics or None)
        # Bytes held by both rings, kept by the owner thread as it changes them: the status (another
        # thread) reads this one int and never iterates the rings while they change.
        self._ring_bytes = 0
        self.active = None      # {"id", "end_t", "events"} while a clip is being recorded
        self._next_id = 0
        self.intrinsics = None
        self.camera = None      # intrinsics of the camera image, when the caller knows them
        self.motion_shape = None

    def push(self, t, depth, intrinsics, motion=None, camera=None):
        """Add one depth frame (float32 m, NaN invalid) at source time `t` s, with its `intrinsics`.

        `motion` is an optional per-depth-frame array (a recording's `motion.npy` row), kept beside depth.
        `camera` (optional) are the camera image's intrinsics: the flow grid's are derived from them.
        Depth of new intrinsics or shape (the model switched to a bed crop) is kept: the writer continues the
        clip in a new part (see `ClipWriter`).
        """
        t = float(t)
        self.intrinsics = intrinsics
        if camera is not None:
            self.camera = camera
        d16 = np.asarray(depth, dtype=np.float16)
        m = None if motion is None else np.asarray(motion, dtype=np.float16)
        if m is not None and self.motion_shape is not None and m.shape != self.motion_shape:
            m = None
        if self.motion_shape is None and m is not None and not self.ring:
            self.motion_shape = m.shape
        if self.motion_shape is not None and m is None:
            m = np.zeros(self.motion_shape, np.float16)  # keep the stream aligned with depth
        self.ring.append((t, d16, m, intrinsics))
        self._ring_bytes += _frame_bytes(d16, m)
        while self.ring and self.ring[0][0] < t - self.pre_s:
            _, od, om, _ = self.ring.popleft()
            self._ring_bytes -= _frame_bytes(od, om)
        if self._in_window(t):
            self.writer.submit(("frame", self.active["id"], t, d16, m, intrinsics))

    def push_motion(self, t, field, grid_intrinsics=None):
        """Add one camera-rate motion field (`appliance.motion.FlowField`) at source time `t` s.

        The field is kept with its flow as float16 (half the memory and disk; relative error <= 2^-11,
        far below the flow's own noise); every other attribute unchanged. `grid_intrinsics` (optional)
        are the flow grid's, written to the clip's meta.json.
        """
        t = float(t)
        compact = _compact(field)
        # The flow grid is the camera image resized (FlowTracker): the camera's pinhole goes with the field,
        # so a replay maps the grid onto (cropped) depth as the daemon's Analyzer did.
        geo = (grid_intrinsics, self.camera)
        self.motion_ring.append((t, compact, geo))
        self._ring_bytes += _field_bytes(compact)
        while self.motion_ring and self.motion_ring[0][0] < t - self.pre_s:
            self._ring_bytes -= _field_bytes(self.motion_ring.popleft()[1])
        if self._in_window(t):
            self.writer.submit(("motion", self.active["id"], t, compact, geo))

    def _in_window(self, t):
        """True if a clip is being recorded and `t` is inside it; closes the clip at the first frame after it."""
        if self.active is None:
            return False
        if t > self.active["end_t"]:
            self._finish()
            return False
        return True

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
        t0 = t - self.pre_s
        items = [("frame", ti, d, m, intr) for ti, d, m, intr in self.ring if ti >= t0] + \
                [("motion", ti, f, gi) for ti, f, gi in self.motion_ring if ti >= t0]
        items.sort(key=lambda it: (it[1], it[0] == "motion"))
        self.writer.submit(("open", self._next_id, _clip_name(event), self.fps, meta, self.motion_shape, items))

    def _finish(self):
        if self.active is not None:
            self.writer.submit(("close", self.active["id"], self.active["events"]))
            self.active = None

    def flush(self):
        """Close the clip in progress (shutdown): what was recorded so far is kept."""
        self._finish()

    @property
    def buffered_bytes(self):
        """Bytes of depth and motion held for the next clip's pre-roll (safe to read from any thread)."""
        return self._ring_bytes


def _frame_bytes(d, m):
    return d.nbytes + (0 if m is None else m.nbytes)


def _field_bytes(f):
    flow = getattr(f, "flow", None)
    return flow.nbytes if flow is not None else 0


def _compact(field):
    """The FlowField with its flow as float16 (what the clip stores); the field itself if that fails."""
    flow = getattr(field, "flow", None)
    if isinstance(flow, np.ndarray) and flow.dtype != np.float16:
        try:
            return dataclasses.replace(field, flow=flow.astype(np.float16))
        except (TypeError, ValueError):
            return field
    return field


class ClipWriter:
    """Background thread writing clip jobs to disk, then applying retention; never blocks the submitter.

    `errors` counts failed writes; `disk_full` is True while the last write failed for lack of space
    (the supervisor turns that into a 'disk-full' fault). `dropped` counts jobs refused by a full queue,
    `lost` frames that reached the thread but could not be placed in a clip (logged).

    A clip is one `nocturne-depth/1` recording, unless the depth intrinsics/shape or the flow grid change
    inside it (the model switched to a bed crop): then the recording is closed with `"next_part"` in its
    meta.json and the clip continues in `<name>_part2` (`"clip_part": 2`, `"previous_part"`), and so on.
    Every part is a valid recording that `nocturne replay` takes as it is; no frame is resampled or lost.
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
        self.lost = 0
        self.errors = 0
        self.written = 0
        self.disk_full = False
        self.disk_full_free = 0       # free bytes on the clip disk right after the write that hit ENOSPC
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
                if self.disk_full:
                    try:
                        self.disk_full_free = shutil.disk_usage(self.dir).free
                    except OSError:
                        self.disk_full_free = 0
                logger.error("event clip: %s", exc)
                self._abandon(job[1])
            except Exception:  # a bug here must not end clip writing for the rest of the night
                self.errors += 1
                logger.exception("event clip writer: unexpected error")
                self._abandon(job[1])

    def _abandon(self, clip_id):
        c = self._open.pop(clip_id, None)
        if c is None:
            return
        if c["pending"]:
            self._lose(c, len(c["pending"]), "the clip was abandoned")
        if c["w"] is not None:
            try:
                c["w"].close({"aborted": True, "events": c["events"]})
            except (OSError, RecordingError):
                pass

    def _do(self, job):
        kind, clip_id = job[0], job[1]
        if kind == "open":
            _, _, name, fps, meta, motion_shape, items = job
            c = self._open[clip_id] = {"w": None, "name": name, "fps": fps, "meta": meta, "part": 0,
                                       "parts": [], "first_t": None, "legacy": motion_shape,
                                       "pending": [], "events": [meta.get("trigger", {})]}
            for it in items:
                self._item(c, it)
            logger.info("event clip %s started (%d frames before the event)", name, len(items))
            return
        c = self._open.get(clip_id)
        if c is None:
            return
        if kind in ("frame", "motion"):
            self._item(c, (kind, *job[2:]))
        elif kind == "event":
            c["events"].append(job[2])
        elif kind == "close":
            self._open.pop(clip_id, None)
            c["events"] = job[2]
            if c["pending"]:
                self._lose(c, len(c["pending"]), "motion fields with no depth frame after them")
            if c["w"] is not None:
                self._close_part(c, {})
            self.written += 1
            self.disk_full = False
            logger.info("event clip %s written: %s", c["name"], ", ".join(c["parts"]) or "no frames")
            self.apply_retention()

    def _lose(self, c, n, why):
        self.lost += n
        logger.warning("event clip %s: %d frame(s) not written: %s", c["name"], n, why)

    def _item(self, c, it):
        if it[0] == "frame":
            _, t, d, m, intr = it
            w = c["w"]
            if w is not None and (intr != w.intrinsics or d.shape != (w.intrinsics.height, w.intrinsics.width)):
                self._next_part(c)   # a new depth geometry (bed crop): the clip goes on in a new part
            if c["w"] is None:
                self._open_part(c, intr)
            self._append_depth(c, t, d, m)
        else:
            _, t, field, grid = it
            w = c["w"]
            if w is not None and w.motion_shape is not None and np.shape(field.flow) != w.motion_shape:
                self._next_part(c)   # a new flow grid: its fields start a new part at the next depth frame
            if c["w"] is None:
                c["pending"].append((t, field, grid))   # a part needs a depth frame (its intrinsics) first
                return
            self._append_motion(c, t, field, grid)

    def _open_part(self, c, intr):
        c["part"] += 1
        k = c["part"]
        name = c["name"] if k == 1 else f"{c['name']}_part{k}"
        meta = dict(c["meta"])
        if k > 1:
            meta.update(clip_part=k, previous_part=c["parts"][-1])
        streams = {"motion": (c["legacy"], np.float16)} if c["legacy"] is not None else None
        c["w"] = RecordingWriter(self.dir / name, intr, c["fps"], meta=meta, streams=streams, dtype=np.float16,
                                 sync_every=50)
        c["first_t"] = None
        c["parts"].append(name)
        pending, c["pending"] = c["pending"], []
        for t, field, grid in pending:
            self._append_motion(c, t, field, grid)

    def _next_part(self, c):
        nxt = f"{c['name']}_part{c['part'] + 1}"
        self._close_part(c, {"next_part": nxt})
        logger.info("event clip %s: depth or flow geometry changed; continuing in %s", c["name"], nxt)

    def _close_part(self, c, extra):
        w = c["w"]
        w.close({"events": c["events"], "duration_s": float(w.last_t - (c["first_t"] or w.last_t)), **extra})
        c["w"] = None

    def _append_depth(self, c, t, d, m):
        w = c["w"]
        if t <= w.last_t:
            self._lose(c, 1, f"depth at t={t} not after t={w.last_t}")
            return
        if c["first_t"] is None:
            c["first_t"] = t
        if c["legacy"] is not None:
            w.append(t, d, motion=m)
        else:
            w.append(t, d)

    def _append_motion(self, c, t, field, geo):
        w = c["w"]
        if w._motion is not None and t <= w._motion.last_t:
            self._lose(c, 1, f"motion at t={t} not after t={w._motion.last_t}")
            return
        grid, camera = geo
        if camera is not None and w._motion is None:
            g = camera.scaled(float(field.scale))   # a camera whose resized image is not this grid: not its pinhole
            if (g.height, g.width) != tuple(np.shape(field.flow)[:2]):
                camera = None
        w.append_motion(t, field, grid_intrinsics=grid, camera_intrinsics=camera)

    def apply_retention(self, now=None):
        """Delete clips older than the age limit, then the oldest until the total fits; returns deleted names."""
        now = time.time() if now is None else now
        clips = sorted(list_clips(self.dir), key=lambda c: c["mtime"])
        deleted = []
        total = sum(c["bytes"] for c in clips)
        for c in clips:
            if c["path"].name in {n for o in self._open.values() for n in o["parts"][-1:]}:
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
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())  # motion/ is inside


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
        motion = meta.get("motion") if isinstance(meta.get("motion"), dict) else {}
        out.append({"path": p, "name": p.name, "meta": meta, "bytes": size, "mtime": mtime,
                    "frames": meta.get("frames"), "trigger": meta.get("trigger", {}),
                    "complete": bool(meta.get("complete")), "part": int(meta.get("clip_part", 1)),
                    "motion_frames": motion.get("frames")})
    out.sort(key=lambda c: c["name"])
    return out
