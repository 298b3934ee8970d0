"""The camera-moved watch of `appliance.core.monitor.CoreMonitor` (a mixin: it works on the monitor's state).

Doubt never withholds a frame; only evidence that the whole static image shifted raises 'camera-moved'
(see `PlaneWatch._watch_plane`).
"""

import math

import cv2
import numpy as np

from .rotation import angle_between_deg
from .viewshift import SHIFT_MIN_PX
from .viewshift import edges as _edges
from .viewshift import same_shift as _close
from .viewshift import shift_px as _shift_px

MOVED_ACCEPT_S = 4.0      # s after 'camera-moved' from which any good fit is accepted
JUMP_CONFIRM_S = 0.3      # s a jump of the whole image must stand before it is a move, not a swing
DOUBT_REFRESH_S = 20.0   # s of doubt without evidence of a move after which the mattress reference is re-fitted


class PlaneWatch:
    """The plane watch's methods; `CoreMonitor` holds the state they use."""

    def _jump_check(self, depth, t):
        """Edge image of this frame and the dilated body mask at its size; sets `_jump_t` on a jump."""
        if self.fault is not None:
            return None, None
        cur = _edges(depth)
        body = None
        if self.body is not None:
            body = cv2.dilate(self.body.view(np.uint8), np.ones((9, 9), np.uint8))
            if body.shape != cur.shape:
                body = cv2.resize(body, (cur.shape[1], cur.shape[0]), interpolation=cv2.INTER_NEAREST)
            body = body.view(bool)
        last, self._edges_prev = self._edges_prev, (t, cur)
        if last is not None and last[1].shape == cur.shape and t - last[0] <= self.params.max_dt_s:
            jump = _shift_px(last[1], cur, body)
            if self._significant(jump, cur.shape):
                # Evidence, and no speed across it; the frame is still analysed (a patient thrashing up off
                # the bed can fill enough of a small image to look like a jump).
                self._jump_t, self._jump_vec, self._jump_hits = t, jump, 0
                self._prev = None
        return cur, body

    def _significant(self, v, shape):
        """Whether a shift (dx, dy) px of an edge image of `shape` is a camera turning, not noise."""
        if v is None or math.hypot(*v) < SHIFT_MIN_PX:
            return False
        f = shape[1] / self.intrinsics.width
        ang = math.degrees(math.hypot(math.atan(v[0] / (f * self.intrinsics.fx)),
                                      math.atan(v[1] / (f * self.intrinsics.fy))))
        return ang >= self.params.moved_shift_deg

    def _watch_plane(self, t, plane, events, cur, body):
        """A frame analysed in doubt: look for evidence that the camera moved, and decide.

        Doubt (the mattress residual, a scale jump, a tilted per-frame plane) is what depth flicker, a
        lens-like distortion, a moving duvet and a seizure shaking the mattress all produce, so it never
        withholds a frame and never raises 'camera-moved' by itself. The evidence of a move is the whole
        static image shifted: a bumped camera moves everything at once, a body moves only itself and its
        bedding, and depth errors move nothing sideways (`viewshift.shift_px`). A jump between two frames that
        still stands `JUMP_CONFIRM_S` later against the view at calibration, or a shift against that view
        after `moved_confirm_s` of doubt (a bracket sagging), raises 'camera-moved' (`_confirm_moved`).
        Without it, after `DOUBT_REFRESH_S` of doubt the plane is re-fitted and adopted quietly when it is
        the same, or when two re-fits agree on a new one (a mattress settling, a roll about the optical axis
        that shifts nothing).
        """
        p = self.params
        if self._suspect_since is None:
            self._suspect_since = t
            self._watch.clear()
        self._watch.append((t, None if not plane else plane[0]))
        if self.fault is not None or cur is None:
            return
        moved = False
        if self._jump_t is not None and t - self._jump_t >= JUMP_CONFIRM_S:
            # The view after the jump stays where the jump took it (a knock), twice in a row.
            v = self._shift_from_view(cur, body)
            if v is not None and _close(v, self._jump_vec):
                self._jump_hits += 1
                moved = self._jump_hits >= 3
            else:
                self._jump_t = None    # it swung back, or it was one garbage frame: no move
        elif t - self._suspect_since >= p.moved_confirm_s and t >= self._next_evidence:
            # A slow move (a bracket sagging): shifted from the calibrated view, the same way 1 s apart.
            self._next_evidence = t + 1.0
            v = self._shift_from_view(cur, body)
            if v is not None and self._slow_vec is not None and _close(v, self._slow_vec[0]):
                self._slow_vec = (v, self._slow_vec[1] + 1)
            else:
                self._slow_vec = None if v is None else (v, 1)
            moved = self._slow_vec is not None and self._slow_vec[1] >= 3
        if moved:
            self._confirm_moved(t, events, True)
        elif t - self._suspect_since >= DOUBT_REFRESH_S or (t >= self._next_refit and self._plane_settled()):
            # The mattress plane settled at a new pose without a shift of the image (a knock that mostly
            # rolls the camera, a bed base sagging): re-fitted now and adopted when two re-fits agree.
            self._next_refit = t + 1.0
            self._confirm_moved(t, events, False)

    def _plane_settled(self):
        """Whether the per-frame mattress normals of the doubt (>= `moved_confirm_s` of it) agree with each
        other, first half against second half, and both differ from the calibration."""
        p = self.params
        if not self._watch or self._watch[-1][0] - self._watch[0][0] < p.moved_confirm_s:
            return False
        normals = [n for _, n in self._watch if n is not None]
        if len(normals) < 6:
            return False
        half = len(normals) // 2
        a, b = np.mean(normals[:half], axis=0), np.mean(normals[half:], axis=0)
        ref = self.calibration.normal
        # Re-fitting is harmless (nothing is withheld, no fault), so a settled tilt of 3/4 of the threshold
        # is enough to look.
        off = 0.75 * p.moved_angle_deg
        return (angle_between_deg(a, b) <= 0.5 * p.moved_angle_deg and angle_between_deg(a, ref) > off
                and angle_between_deg(b, ref) > off)

    def _shift_from_view(self, cur_edges, exclude=None):
        """The latest frame's significant shift (dx, dy) px against the view at calibration, or None."""
        if self._ref_depth is None:
            return None
        if self._ref_edges is None:
            self._ref_edges = _edges(self._ref_depth)
        if self._ref_edges.shape != cur_edges.shape:
            return None
        v = _shift_px(self._ref_edges, cur_edges, exclude)
        return v if self._significant(v, cur_edges.shape) else None

    def _confirm_moved(self, t, events, moved):
        """`moved`: 'camera-moved', and re-calibration on the frames after the knock. Otherwise re-fit the
        plane on the frames in doubt: the same plane -> the mattress reference is refreshed quietly (a duvet
        spread, a pillow moved); a new plane that the previous re-fit agreed with -> adopted quietly; else
        the calibration stands and the watch goes on."""
        if not moved:
            cal = self._calibrate_recent(since=self._suspect_since)
            if cal and (self._same_plane(cal, self.calibration)[0]
                        or (self._candidate is not None and self._same_plane(cal, self._candidate, loose=0.5)[0])):
                self._candidate = None
                events.append(self._adopt(cal, t, "refresh"))
                return
            self._candidate = cal or None
            self._suspect_since = t
            self._watch.clear()
            return
        since = self._jump_t if self._jump_t is not None else self._suspect_since
        cal = self._calibrate_recent(since=since)
        self.fault = "camera-moved"
        self._moved_t = t
        ev = {"t": float(t), "event": "fault", "kind": "camera-moved"}
        if cal:
            _, ang, off = self._same_plane(cal, self.calibration)
            ev.update(angle_deg=round(ang, 3), offset_m=round(off, 4))
        else:
            ev["reason"] = cal.reason
        events.append(ev)
        # Re-calibration uses only frames of the new view.
        kept = [(tt, d) for tt, d in self._frames if tt >= since]
        self._frames.clear()
        self._frames.extend(kept)
        self._candidate = cal or None
        self._last_attempt = t
        self._suspect_since = None
        self._jump_t = None
        self._ref_depth = self._ref_edges = None
        self._prev = None
