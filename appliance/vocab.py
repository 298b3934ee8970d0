"""The shared vocabulary: camera geometry, the bed's region grid, alarm states, commands, alarm events.

A leaf module: it imports nothing of the project, so every layer (core, motion, detector, recording, shell,
outputs) can name these without importing another layer. The external meaning of each name is in
docs/contracts.md.
"""

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

# ------------------------------------------------------------------------------------------ geometry


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of `width` × `height`."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_fov(cls, width, height, hfov_deg):
        """Square pixels, principal point at the image centre, horizontal field of view in degrees."""
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))

    def scaled(self, sx, sy=None):
        """Intrinsics after resizing the image by `sx` (and `sy`) — pixel centres stay consistent."""
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          round(self.width * sx), round(self.height * sy))

    def cropped(self, x0, y0, width, height):
        """Intrinsics of the sub-image whose top-left pixel is (`x0`, `y0`)."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))


@dataclasses.dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle in image pixels; `x1`, `y1` exclusive."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self):
        return self.x1 - self.x0

    @property
    def height(self):
        return self.y1 - self.y0

    def intersect(self, other):
        r = Rect(max(self.x0, other.x0), max(self.y0, other.y0), min(self.x1, other.x1), min(self.y1, other.y1))
        if r.width <= 0 or r.height <= 0:
            raise ValueError(f"rectangles {self} and {other} do not overlap")
        return r


# ------------------------------------------------------------------------------------- the bed's regions

# The bed is cut in thirds along its length (head, middle, feet) and in halves across: region
# 2 * third + side, side 1 for the positive width coordinate.
REGION_THIRDS = 3
REGION_SIDES = 2
N_REGIONS = REGION_THIRDS * REGION_SIDES

# ------------------------------------------------------------------------------------------- alarm

OK, WARNING, ALARM, FAULT, MUTED = "OK", "WARNING", "ALARM", "FAULT", "MUTED"
STATES = (OK, WARNING, ALARM, FAULT, MUTED)
COMMANDS = ("ack", "mute", "unmute", "test")
EVENTS = ("calibrated", "warning", "alarm", "clear", "fault", "fault_clear", "ack", "mute", "unmute", "test")


@dataclasses.dataclass(frozen=True)
class AlarmEvent:
    """One event on its way to the outputs (its fields and meaning: docs/contracts.md, "Events").

    Built by the alarm machine, the core's calibration and the shell; `stamped` gives the dict every output
    receives, with the sequence number and wall time the shell's analysis stage adds (nowhere else).
    `extra` holds the further keys some events carry (`test`, `restored`, a calibration's figures).
    """

    t: float
    event: str
    state: str | None = None
    kind: str | None = None
    confidence: float | None = None
    features: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    source: str = "detector"
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    _FIELDS = ("t", "event", "state", "kind", "confidence", "features", "source")

    @classmethod
    def from_dict(cls, d):
        """The event of a plain dict (missing fields take their defaults; other keys go to `extra`)."""
        known = {k: d[k] for k in cls._FIELDS if k in d}
        extra = {k: v for k, v in d.items() if k not in cls._FIELDS and k not in ("seq", "wall")}
        return cls(**known, extra=extra)

    def as_dict(self):
        """The plain dict (the fields, then `extra`), as the pure parts of the monitor hand it on."""
        d = {"t": self.t, "event": self.event, "state": self.state, "kind": self.kind,
             "confidence": self.confidence, "features": dict(self.features), "source": self.source}
        d.update(self.extra)
        return d

    def stamped(self, seq, wall):
        """The dict the outputs receive: `as_dict()` with `seq` (int) and `wall` (ISO 8601 UTC)."""
        return {**self.as_dict(), "seq": int(seq), "wall": str(wall)}
