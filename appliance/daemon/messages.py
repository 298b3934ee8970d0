"""What crosses between the daemon's threads: frozen records, the bounded queue, the bed-crop board.

Nothing that one thread hands another is edited afterwards: each record here is frozen, and a record that
changes (a waiting item that gets its depth) is replaced by a new one.
"""

import collections
import dataclasses
import queue
import threading

import numpy as np

from ..capture import Frame
from ..motion import FlowField
from ..supervisor import RateMeter
from ..vocab import Intrinsics, Rect


@dataclasses.dataclass(frozen=True)
class CapturedFrame:
    """capture -> keyframes (`frame_q`): a camera or depth frame and the monotonic time it left the source."""

    frame: Frame
    captured: float


@dataclasses.dataclass(frozen=True, eq=False)
class ModelJob:
    """keyframes -> model workers (`model_q`): one keyframe image (inside the privacy zone)."""

    key_id: int
    image: np.ndarray
    intrinsics: Intrinsics


@dataclasses.dataclass(frozen=True, eq=False)
class ModelResult:
    """model worker -> keyframes: the keyframe's depth (float32 m) and its intrinsics, or None on failure."""

    key_id: int
    depth: np.ndarray | None
    intrinsics: Intrinsics | None


@dataclasses.dataclass(frozen=True, eq=False)
class Waiting:
    """An item in the keyframe stage's time-ordered line: its depth may still be with a model worker.

    `awaiting` is the key id of the model job whose result it waits for, None once it may go on.
    """

    t: float
    depth: np.ndarray | None
    intrinsics: Intrinsics
    motion: np.ndarray | FlowField | None
    captured: float
    awaiting: int | None = None
    camera: Intrinsics | None = None


@dataclasses.dataclass(frozen=True)
class DepthItem:
    """What crosses from the keyframe stage to analysis: depth-derived data only (checked on construction).

    t : source time, s. depth : (H, W) float32 metres (NaN invalid) or None (motion-only item).
    intrinsics : `Intrinsics` of depth. motion : optional floating-point motion field (an array from a
    recording, or a `FlowField`). captured : monotonic time the frame left the source (for frame-to-decision
    latency). camera : `Intrinsics` of the camera image the depth model saw (its whole frame; the depth may
    cover a crop of it), None for depth sources.
    """

    t: float
    depth: np.ndarray | None
    intrinsics: Intrinsics
    motion: np.ndarray | FlowField | None = None
    captured: float = 0.0
    camera: Intrinsics | None = None

    def __post_init__(self):
        d = self.depth
        if d is not None and not (isinstance(d, np.ndarray) and d.dtype.kind == "f"):
            raise TypeError(f"DepthItem.depth must be a floating-point ndarray (depth-derived data only), "
                            f"got {type(d).__name__} {getattr(d, 'dtype', '')}")
        m = self.motion
        if m is None:
            return
        if isinstance(m, np.ndarray):
            parts = [m]
        elif dataclasses.is_dataclass(m):  # a FlowField: check every array it carries
            parts = [v for v in (getattr(m, f.name) for f in dataclasses.fields(m)) if isinstance(v, np.ndarray)]
        else:
            parts = [None]
        for v in parts:
            if not (isinstance(v, np.ndarray) and v.dtype.kind == "f"):
                raise TypeError(f"DepthItem.motion must be a floating-point field (depth-derived data only), "
                                f"got {type(m).__name__} {getattr(v, 'dtype', '')}")


@dataclasses.dataclass(frozen=True)
class CommandMessage:
    """outputs -> analysis (`ctl_q`): a caregiver command `{"cmd": ..., "source": ..., "duration_s": ...}`."""

    cmd: dict


@dataclasses.dataclass(frozen=True)
class FaultMessage:
    """health -> analysis (`ctl_q`): a shell-observed fault raised (`active`) or cleared."""

    kind: str
    active: bool


@dataclasses.dataclass(frozen=True, eq=False)
class BedCrop:
    """One published bed crop (or the whole frame: `rect` None), with the generation that tells it apart.

    rect : `Rect` of the camera image. plane : (a, b, c), the bed as an inverse-depth plane, for a relative
    model's scale tracking. outline : (K, 2) camera pixels, the flow tracker's bed mask. mattress : (H, W) bool
    on the camera image, where a relative model fits its scale. input_hw : the crop's model input size for a
    dynamic-size model.
    """

    generation: int = 0
    rect: Rect | None = None
    plane: tuple | None = None
    outline: np.ndarray | None = None
    mattress: np.ndarray | None = None
    input_hw: tuple | None = None


class BedCropBoard:
    """The bed crop, written by analysis and read by the model workers and the keyframe stage."""

    def __init__(self):
        self._lock = threading.Lock()
        self._crop = BedCrop()
        self.changes = 0

    def current(self):
        with self._lock:
            return self._crop

    def publish(self, rect, plane=None, outline=None, mattress=None, input_hw=None):
        """Post a new crop (None: the whole frame) under the next generation."""
        with self._lock:
            self._crop = BedCrop(self._crop.generation + 1, rect, plane, outline, mattress, input_hw)
        self.changes += 1


class DropQueue:
    """A bounded queue whose `put` never blocks: when full, an old item is dropped and counted.

    `expendable(item)` (optional) marks items to drop first: on `core_q` the motion-only items go before a
    depth keyframe, since one keyframe costs a whole model call and carries the geometry.
    """

    def __init__(self, maxsize, expendable=None):
        self.maxsize = int(maxsize)
        self.expendable = expendable
        self._items = collections.deque()
        self._cond = threading.Condition()
        self._woken = False
        self.drops = RateMeter(10.0)
        self.puts = RateMeter(10.0)

    def put(self, item, wait_s=0.0):
        """Add `item`; if full, wait up to `wait_s` s for room (lossless runs), then drop an old item."""
        with self._cond:
            self.puts.add()
            if wait_s > 0 and len(self._items) >= self.maxsize:
                self._cond.wait_for(lambda: len(self._items) < self.maxsize, wait_s)
            if len(self._items) >= self.maxsize:
                victim = 0
                if self.expendable is not None:
                    victim = next((k for k, it in enumerate(self._items) if self.expendable(it)), 0)
                del self._items[victim]
                self.drops.add()
            self._items.append(item)
            self._cond.notify_all()

    def get(self, timeout):
        """The oldest item; `queue.Empty` after `timeout` s without one, or at once after a `wake`."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._woken, timeout)
            self._woken = False
            if not self._items:
                raise queue.Empty
            item = self._items.popleft()
            self._cond.notify_all()   # a lossless producer may be waiting for room
            return item

    def wake(self):
        """End the consumer's wait in `get` now (it gets an item, or `queue.Empty`): news from elsewhere."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    def qsize(self):
        return len(self._items)

    def clear(self):
        with self._cond:
            self._items.clear()

    def snapshot(self):
        return {"size": self.qsize(), "maxsize": self.maxsize, "drops": self.drops.total,
                "puts": self.puts.total, "drops_10s": self.drops.count()}
