"""Replay a depth recording through calibration, the core, the detector and the alarm machine, on its own clock.

This is the batch twin of the daemon's analysis thread: the same `Analyzer`, fed from a memory-mapped
recording as fast as the CPU allows. `--keyframe-fps F` keeps only the depth frames a small CPU's depth
model would deliver (at most F per second), to show what the detector sees on the target box.

Motion, in order of preference: the recording's stored camera-rate motion stream (`motion/`, what the daemon's
detector saw: an event clip), else flow computed from `gray.npy` (synthetic recordings), else none (the core's
depth-difference speeds). Depth and motion are merged on the recording's clock; a depth frame and a motion
frame with the same time go to the Analyzer in one call, as the daemon's DepthItem carries them.
"""

import dataclasses
import math
import sys
import time

import numpy as np

from .analysis import Analyzer
from .config import Settings
from .core.bedcrop import bed_crop, crop_changed, outline_mask
from .motion import FlowTracker
from .recording import open_recording

TRACE_HEAD = ("t", "state", "body_height_m", "motion_mps")


@dataclasses.dataclass
class ReplayResult:
    """What a replay produced: events (dicts), trace rows (dicts), frames used, CPU seconds, the recording."""

    events: list
    trace: list
    frames: int
    cpu_s: float
    recording: object

    @property
    def realtime_factor(self):
        return self.recording.duration_s / self.cpu_s if self.cpu_s > 0 else math.inf


def keyframe_indices(t, keyframe_fps):
    """Indices of the frames kept when depth arrives at most `keyframe_fps` times per second."""
    if not keyframe_fps:
        return range(len(t))
    period, last, keep = 1.0 / float(keyframe_fps), -math.inf, []
    for i, ti in enumerate(t):
        # A tolerance of 2 % of the period keeps exact-multiple timestamps (10 fps -> 5 fps) from aliasing.
        if ti - last >= period * 0.98:
            keep.append(i)
            last = ti
    return keep


class _Progress:
    """A one-line progress bar on a terminal (stderr); silent when stderr is not a terminal."""

    def __init__(self, total, enabled=None):
        self.total, self.enabled = max(1, total), sys.stderr.isatty() if enabled is None else enabled
        self.last = 0.0

    def update(self, i, force=False):
        now = time.monotonic()
        if not self.enabled or (not force and now - self.last < 0.2):
            return
        self.last = now
        frac = min(1.0, i / self.total)
        bar = "#" * int(frac * 40)
        sys.stderr.write(f"\rreplay [{bar:<40}] {frac * 100:5.1f}% {i}/{self.total} frames")
        if force:
            sys.stderr.write("\n")
        sys.stderr.flush()


def merged_order(depth_t, motion_t):
    """Time-ordered (depth index or None, motion index or None) pairs; equal times pair up.

    depth_t : (K,) seconds of the depth frames to use; motion_t : (N,) seconds of the motion frames.
    Both strictly increasing. Ties are exact: the daemon stamps a keyframe and its flow field with one time.
    """
    out, i, j = [], 0, 0
    while i < len(depth_t) or j < len(motion_t):
        td = depth_t[i] if i < len(depth_t) else math.inf
        tm = motion_t[j] if j < len(motion_t) else math.inf
        if td == tm:
            out.append((i, j))
            i, j = i + 1, j + 1
        elif td < tm:
            out.append((i, None))
            i += 1
        else:
            out.append((None, j))
            j += 1
    return out


def replay_recording(path, settings=None, keyframe_fps=None, on_event=None, progress=None, use_gray=True,
                     use_motion=True, follow_parts=True):
    """Replay the recording at `path`; returns a `ReplayResult`.

    Parameters
    ----------
    path : recording directory (`nocturne-depth/1`).
    settings : appliance.config.Settings (defaults when None).
    keyframe_fps : keep at most this many depth frames per second (None: every frame).
    on_event : optional callable(event dict), called as events happen (the CLI prints alarms with it).
    progress : True/False to force the terminal progress bar on or off (None: on when stderr is a tty).
    use_gray : drive the motion channel from `gray.npy` when a synthetic recording has one (and no stored
        motion stream is used).
    use_motion : drive the motion channel from the recording's stored motion stream (`motion/`) when it
        has one; False replays depth (and gray) only, as a recording without the stream.
    follow_parts : an event clip continued in further parts (`meta.json` "next_part": the depth geometry
        changed mid-clip) is replayed part after part through one Analyzer, told each part's intrinsics as
        the daemon's was (needs `Analyzer.set_intrinsics`; without it only the first part is replayed).
    """
    settings = settings or Settings()
    rec = open_recording(path)
    analyzer = Analyzer(settings, rec.intrinsics)
    parts = [rec]
    while follow_parts and hasattr(analyzer, "set_intrinsics") and parts[-1].meta.get("next_part"):
        nxt = parts[-1].path.parent / str(parts[-1].meta["next_part"])
        if not nxt.is_dir():
            break   # retention deleted it, or it was never finished: replay what exists
        parts.append(open_recording(nxt))
    bar = _Progress(sum(_steps(r, keyframe_fps, use_gray, use_motion) for r in parts), progress)
    events, trace, frames = [], [], 0
    cpu0 = time.process_time()
    for k, part in enumerate(parts):
        if k:
            analyzer.set_intrinsics(part.intrinsics)
        frames = _replay_part(part, analyzer, keyframe_fps, use_gray, use_motion, on_event, bar, events, trace,
                              frames)
    bar.update(frames, force=True)
    return ReplayResult(events, trace, frames, time.process_time() - cpu0, rec)


def _steps(rec, keyframe_fps, use_gray, use_motion):
    idx = keyframe_indices(rec.t, keyframe_fps)
    if use_motion and rec.motion is not None and len(rec.motion):
        return len(merged_order(rec.t[list(idx)], rec.motion.t))
    return len(rec) if use_gray and "gray" in rec.streams else len(idx)


def _replay_part(rec, analyzer, keyframe_fps, use_gray, use_motion, on_event, bar, events, trace, n0):
    """Feed one recording to `analyzer`, appending to `events` and `trace`; returns the running step count."""
    idx = keyframe_indices(rec.t, keyframe_fps)
    if use_motion and rec.motion is not None and len(rec.motion):
        steps = _motion_steps(rec, analyzer, idx)
    else:
        steps = _depth_steps(rec, idx, use_gray, analyzer)
    n = n0
    for t, depth, field in steps:
        for ev in analyzer.process(t, depth, motion=field) if field is not None else analyzer.process(t, depth):
            events.append(ev)
            if on_event:
                on_event(ev)
        if analyzer.last_signals is not None:
            trace.append(analyzer.trace_row())
        n += 1
        bar.update(n)
    return n


def _motion_steps(rec, analyzer, idx):
    """(t, depth or None, FlowField or None): depth keyframes `idx` and the stored motion stream, merged."""
    mot = rec.motion
    # The flow grid is the camera image resized; the depth may cover a bed crop or a padded square. The
    # daemon's Analyzer knows the camera's intrinsics; give the replay's the same (the grid's when only they
    # were stored: the grid of a grid is itself).
    camera = mot.camera_intrinsics or mot.intrinsics
    set_intr = getattr(analyzer, "set_intrinsics", None)
    if camera is not None and set_intr is not None:
        set_intr(rec.intrinsics, camera)
    keys = list(idx)
    for a, b in merged_order(rec.t[keys], mot.t):
        depth = rec.frame(keys[a]) if a is not None else None
        field = mot.field(b) if b is not None else None
        yield (float(rec.t[keys[a]]) if a is not None else float(mot.t[b])), depth, field


def _depth_steps(rec, idx, use_gray, analyzer=None):
    """(t, depth or None, FlowField or None) from depth keyframes, with flow from `gray.npy` when used."""
    # Synthetic recordings with grey frames drive the camera-rate motion channel at every frame; depth is
    # used only at the keyframes. Depth-only recordings are replayed keyframe by keyframe.
    gray = rec.stream("gray") if (use_gray and "gray" in rec.streams) else None
    tracker = FlowTracker() if gray is not None else None
    order = range(len(rec)) if gray is not None else idx
    keys = set(idx)
    roi = (None, None)
    for i in order:
        t = float(rec.t[i])
        depth = rec.frame(i) if i in keys else None
        field = tracker.update(np.asarray(gray[i]), t) if tracker is not None else None
        yield t, depth, field
        # The consumer has processed this step: after a keyframe, give the tracker the bed region the
        # daemon's would get (the grey frames and the depth share the camera's view and intrinsics here).
        if field is not None and depth is not None and analyzer is not None:
            new = _bed_outline(analyzer, rec.intrinsics, roi)
            if new is not roi:
                roi = new
                tracker.set_roi(None if new[1] is None else
                                outline_mask(new[1], field.scale, field.flow.shape[:2]))


def _bed_outline(analyzer, camera, current):
    """(rect, outline) of the bed crop the daemon publishes after a depth frame, or `current` if unchanged.

    `core.bedcrop` makes the crop for both (a daemon with a depth model: `[depth] crop_to_bed`); no switch
    for a change within `crop_changed`'s tolerance, as in the daemon's analysis stage.
    """
    ds = analyzer.settings.depth
    points = analyzer.bed_box_points(ds.crop_above_bed_m) if ds.crop_to_bed else None
    rect, outline, _ = bed_crop(points, camera, ds.crop_margin)
    return (rect, outline) if crop_changed(current[0], rect, camera) else current


def _jsonable(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist"):
        return _jsonable(v.tolist())
    return v


def event_line(ev):
    """One JSON line for the events file: `t`, `event`, `kind` first (docs/contracts.md), finite numbers only."""
    import json

    head = {"t": round(float(ev["t"]), 3), "event": ev["event"], "kind": ev.get("kind", "")}
    rest = {k: v for k, v in ev.items() if k not in head}
    return json.dumps(_jsonable({**head, **rest}), sort_keys=False)


def write_events(events, path):
    with open(path, "w", encoding="utf-8") as fh:
        for ev in events:
            fh.write(event_line(ev) + "\n")


def write_trace(rows, path):
    import csv

    cols = list(TRACE_HEAD)
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
