"""Timeline picture of a replay or demo night: body height, motion, alarm state and events (drawn with OpenCV)."""

import math

import numpy as np

STATE_COLOURS = {  # BGR
    "OK": (200, 230, 200), "WARNING": (80, 200, 255), "ALARM": (60, 60, 230),
    "FAULT": (200, 200, 200), "MUTED": (230, 200, 160), "": (245, 245, 245),
}
EVENT_COLOURS = {"warning": (0, 140, 255), "alarm": (0, 0, 220), "clear": (0, 150, 0),
                 "fault": (90, 90, 90), "fault_clear": (150, 150, 150), "calibrated": (160, 100, 0)}


def _finite(a):
    a = np.asarray(a, dtype=float)
    return a[np.isfinite(a)]


def render_timeline(t, body_height_m, motion_mps, states, events, path, title="", truth_events=()):
    """Write a PNG timeline.

    Parameters
    ----------
    t : array (N,) seconds.
    body_height_m, motion_mps : arrays (N,) (NaN where undefined).
    states : sequence of N state names.
    events : iterable of event dicts with "t", "event", "kind".
    path : output PNG path.
    truth_events : optional simulator truth events (dicts with start, end, kind, seizure) drawn as bands.
    """
    import cv2

    t = np.asarray(t, dtype=float)
    W, H, left, right = 1400, 560, 90, 20
    img = np.full((H, W, 3), 255, np.uint8)
    if len(t) == 0:
        cv2.putText(img, "no frames", (left, H // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 0, 0), 2)
        cv2.imwrite(str(path), img)
        return path
    t0, t1 = float(t[0]), float(max(t[-1], t[0] + 1e-3))

    def x_of(tt):
        return int(left + (np.clip(tt, t0, t1) - t0) / (t1 - t0) * (W - left - right))

    panels = [("height m", np.asarray(body_height_m, float), 60, 230), ("motion m/s", np.asarray(motion_mps, float),
                                                                        250, 420)]
    cv2.putText(img, title[:150], (left, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for ev in truth_events:
        colour = (210, 210, 255) if ev.get("seizure") else (235, 235, 235)
        cv2.rectangle(img, (x_of(ev["start"]), 50), (x_of(ev["end"]), 430), colour, -1)
        cv2.putText(img, str(ev.get("kind", ""))[:18], (x_of(ev["start"]) + 2, 445 + 12 * (hash(ev["kind"]) % 3)),
                    cv2.FONT_HERSHEY_PLAIN, 0.9, (90, 90, 90), 1)
    for label, y, top, bottom in panels:
        vals = _finite(y)
        lo, hi = (0.0, 1.0) if vals.size == 0 else (min(0.0, float(np.percentile(vals, 0.5))),
                                                    float(np.percentile(vals, 99.5)))
        hi = hi if hi > lo else lo + 1e-3
        cv2.rectangle(img, (left, top), (W - right, bottom), (120, 120, 120), 1)
        cv2.putText(img, label, (5, top + 15), cv2.FONT_HERSHEY_PLAIN, 1.0, (0, 0, 0), 1)
        cv2.putText(img, f"{hi:.3g}", (5, top + 32), cv2.FONT_HERSHEY_PLAIN, 0.9, (80, 80, 80), 1)
        cv2.putText(img, f"{lo:.3g}", (5, bottom - 3), cv2.FONT_HERSHEY_PLAIN, 0.9, (80, 80, 80), 1)
        # Decimate to one min/max pair per pixel column so long nights stay readable and fast.
        cols = np.array([x_of(tt) for tt in t])
        ys = np.where(np.isfinite(y), bottom - (np.clip(y, lo, hi) - lo) / (hi - lo) * (bottom - top), np.nan)
        for c in np.unique(cols):
            seg = ys[cols == c]
            seg = seg[np.isfinite(seg)]
            if seg.size:
                cv2.line(img, (int(c), int(seg.min())), (int(c), int(seg.max())), (160, 60, 0), 1)
    # State band.
    for i in range(len(t)):
        x0 = x_of(t[i])
        x1 = x_of(t[i + 1]) if i + 1 < len(t) else W - right
        cv2.rectangle(img, (x0, 470), (max(x0, x1), 500), STATE_COLOURS.get(states[i] if i < len(states) else "",
                                                                            (245, 245, 245)), -1)
    cv2.putText(img, "state", (5, 490), cv2.FONT_HERSHEY_PLAIN, 1.0, (0, 0, 0), 1)
    shown = [ev for ev in events if ev.get("t") is not None]
    for i, ev in enumerate(shown):
        colour = EVENT_COLOURS.get(ev.get("event"), (0, 0, 0))
        x = x_of(float(ev["t"]))
        cv2.line(img, (x, 50), (x, 505), colour, 2 if ev.get("event") == "alarm" else 1)
        # Alternate label rows so events close in time (a warning and its alarm) stay readable.
        cv2.putText(img, f"{ev.get('event')}:{ev.get('kind', '')}"[:28], (x + 3, 518 + 13 * (i % 2)),
                    cv2.FONT_HERSHEY_PLAIN, 0.9, colour, 1)
    # Time axis in minutes.
    span = t1 - t0
    step = max(1.0, 10 ** math.floor(math.log10(max(span / 60.0, 1e-3))) * 60.0)
    tick = math.ceil(t0 / step) * step
    while tick <= t1:
        x = x_of(tick)
        cv2.line(img, (x, 430), (x, 436), (0, 0, 0), 1)
        cv2.putText(img, f"{tick / 60.0:.0f} min" if step >= 60 else f"{tick:.0f} s", (x - 15, 548),
                    cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1)
        tick += step
    cv2.imwrite(str(path), img)
    return path
