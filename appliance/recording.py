"""Depth recordings `nocturne-depth/1`: a memory-mapped streaming reader and a power-cut-safe writer.

Layout (a contract, docs/contracts.md): a directory with `meta.json`, `depth.npy` (T, H, W) float16/float32 metres
along the optical axis (0 or NaN = invalid) and `t.npy` (T,) float64 seconds, strictly increasing. Optional
top-level streams (a per-depth-frame `motion.npy` array, and `gray.npy` in synthetic recordings only) have T as
their first axis too. The optional camera-rate motion stream (the FlowFields the detector saw, N frames on
their own times) lives in the sub-directory `motion/`, described by `meta.json` key "motion"; readers that do
not know it never look into a sub-directory (docs/recording-format.md).

Why the writer survives a kill at any moment: each `.npy` file is written with a fixed-size, padded header
and frames are appended after it; the header's frame count is rewritten in place after each append, and
`meta.json` says `"complete": false` until `close()`. A reader of an incomplete recording trusts the file
sizes instead of the headers and keeps every whole frame that all streams hold. `meta.json` is written
atomically (temporary file, fsync, rename), so it is either the old or the new version, never half.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .motion_stream import FLOW_DTYPES, MOTION_DIR, MOTION_FORMAT, MotionStream, MotionWriter, field_storage
from .npyfile import (
    MAX_FRAME_BYTES,  # noqa: F401 (also importable from here)
    NpyAppender,
    check_times,
    frame_counts,
    open_regular,
    read_npy_header,
    write_json_atomic,  # also importable from here, as before
)
from .vocab import Intrinsics  # also importable from here, as before

FORMAT = "nocturne-depth/1"
IMAGE_STREAMS = frozenset({"gray"})
MAX_META_BYTES = 1 << 20


# ------------------------------------------------------------------------------------------------ writer


class RecordingWriter:
    """Streaming writer of a `nocturne-depth/1` recording (depth, optional motion field; never images).

    Parameters
    ----------
    path : directory to create (must not exist or be empty).
    intrinsics : `Intrinsics` of the depth maps.
    fps : nominal frame rate, frames/s.
    meta : extra `meta.json` keys (must not override the contract keys).
    streams : optional extra per-frame streams, ``{name: (frame_shape, dtype)}``; image streams are refused.
    dtype : depth dtype, float16 (half the disk) or float32.
    sync_every : fsync after this many frames (a power cut loses at most that many); the same count of
        motion frames for the motion stream.
    flow_dtype : dtype of the stored flow of the camera-rate motion stream (`append_motion`), float16
        (relative error <= 2^-11, half the disk) or float32 (bit-exact).
    """

    allows_images = False

    def __init__(self, path, intrinsics, fps, meta=None, streams=None, dtype=np.float16, sync_every=10,
                 flow_dtype=np.float16):
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
            raise RecordingError(f"{self.path}: exists and is not empty; refusing to overwrite a recording")
        streams = dict(streams or {})
        for name in streams:
            if name in IMAGE_STREAMS and not self.allows_images:
                raise RecordingError(f"{self.path}: stream {name!r} is a camera image; this writer stores "
                                     "depth-derived data only")
            if name in ("depth", "t"):
                raise RecordingError(f"{self.path}: stream name {name!r} is reserved")
        if np.dtype(dtype) not in (np.float16, np.float32):
            raise RecordingError(f"{self.path}: depth dtype must be float16 or float32, got {dtype}")
        if np.dtype(flow_dtype) not in FLOW_DTYPES:
            raise RecordingError(f"{self.path}: flow dtype must be float16 or float32, got {flow_dtype}")
        self.flow_dtype = np.dtype(flow_dtype)
        self._motion = None
        self.path.mkdir(parents=True, exist_ok=True)
        self.intrinsics = intrinsics
        self.meta = {**(meta or {}), "format": FORMAT, "fps": float(fps), "width": int(intrinsics.width),
                     "height": int(intrinsics.height), "fx": float(intrinsics.fx), "fy": float(intrinsics.fy),
                     "cx": float(intrinsics.cx), "cy": float(intrinsics.cy), "units": "m", "complete": False}
        if self.allows_images and IMAGE_STREAMS & set(streams):
            self.meta["synthetic"] = True
        write_json_atomic(self.path / "meta.json", self.meta)
        hw = (intrinsics.height, intrinsics.width)
        self._streams = {"depth": NpyAppender(self.path / "depth.npy", dtype, hw),
                         "t": NpyAppender(self.path / "t.npy", np.float64, ())}
        for name, (shape, sdtype) in streams.items():
            self._streams[name] = NpyAppender(self.path / f"{name}.npy", sdtype, shape)
        self.sync_every = max(1, int(sync_every))
        self.last_t = -math.inf
        self.closed = False

    def __len__(self):
        return self._streams["t"].n

    def append(self, t, depth, **extra):
        """Append one frame at time `t` (s, strictly increasing); `extra` fills the declared streams."""
        if self.closed:
            raise RecordingError(f"{self.path}: writer is closed")
        t = float(t)
        if not t > self.last_t:
            raise RecordingError(f"{self.path}: t={t} is not after the previous frame's t={self.last_t}")
        missing = set(self._streams) - {"depth", "t"} - set(extra)
        unknown = set(extra) - set(self._streams)
        if unknown:
            raise RecordingError(f"{self.path}: undeclared stream(s) {sorted(unknown)}")
        if missing:
            raise RecordingError(f"{self.path}: frame lacks stream(s) {sorted(missing)}")
        depth = np.asarray(depth)
        # Extra streams and depth first, t last: a frame exists for a reader only once its t is written.
        self._streams["depth"].append(np.where(np.isfinite(depth), depth, 0.0))
        for name, value in extra.items():
            self._streams[name].append(value)
        self._streams["t"].append(t)
        for s in self._streams.values():
            s.commit_header()
        self.last_t = t
        if len(self) % self.sync_every == 0:
            for s in self._streams.values():
                s.sync()

    @property
    def motion_frames(self):
        """Camera-rate motion frames appended so far (0 without a motion stream)."""
        return 0 if self._motion is None else len(self._motion)

    @property
    def motion_shape(self):
        """(h, w, 2) of the motion stream's flow grid, or None before the first `append_motion`."""
        return None if self._motion is None else self._motion.shape

    def append_motion(self, t, field, grid_intrinsics=None, fps=None, camera_intrinsics=None):
        """Append one camera-rate motion field at time `t` (s, the clock of `t.npy`; strictly increasing).

        Parameters
        ----------
        t : float, seconds; replaces `field.t` (in the daemon they are the same number).
        field : `appliance.motion.FlowField` (any frozen dataclass with a floating (h, w, 2) `flow` in
            flow-grid px/s and scalar attributes: bool, int, float, str; floating-point arrays).
        grid_intrinsics : optional `Intrinsics` of the flow grid (first call only: written to meta.json).
        fps : optional nominal camera rate, frames/s (first call only: written to meta.json).
        camera_intrinsics : optional `Intrinsics` of the camera image the flow grid was resized from (first
            call only: written to meta.json; the grid's follow from them when `grid_intrinsics` is None, as
            the Analyzer derives them).

        The first call fixes the stream's flow grid and fields; a field of another grid is refused
        (`RecordingError`: a new grid needs a new recording). Crash safety as for depth: every file of the
        frame is appended, `motion/t.npy` last, then the headers are rewritten.
        """
        if self.closed:
            raise RecordingError(f"{self.path}: writer is closed")
        t = float(t)
        if self._motion is None:
            # meta.json describes the stream before its files exist, so a reader of a writer killed in
            # between finds a described stream with no whole frame, never undescribed files.
            if not dataclasses.is_dataclass(field) or isinstance(field, type):
                raise RecordingError(f"{self.path / MOTION_DIR}: a motion frame must be a FlowField, "
                                     f"got {type(field).__name__}")
            flow = np.asarray(getattr(field, "flow", None))
            if flow.ndim != 3 or flow.shape[2] != 2 or flow.dtype.kind != "f":
                raise RecordingError(f"{self.path / MOTION_DIR}: a motion field's flow must be a floating-point "
                                     f"(h, w, 2) array, got {flow.dtype} {flow.shape}")
            h, w = flow.shape[:2]
            scale = float(getattr(field, "scale", math.nan))
            desc = {"format": MOTION_FORMAT, "dir": MOTION_DIR, "width": int(w), "height": int(h),
                    "units": "px/s", "dtype": self.flow_dtype.name, "frames": 0}
            if math.isfinite(scale) and scale > 0:
                desc.update(scale=scale, camera_width=round(w / scale), camera_height=round(h / scale))
            if camera_intrinsics is not None:
                c = camera_intrinsics
                desc["camera"] = {"fx": float(c.fx), "fy": float(c.fy), "cx": float(c.cx), "cy": float(c.cy),
                                  "width": int(c.width), "height": int(c.height)}
                if grid_intrinsics is None:
                    from .motion.channel import grid_intrinsics as _grid

                    grid_intrinsics = _grid(c, w, h)
            if grid_intrinsics is not None:
                desc["intrinsics"] = {"fx": float(grid_intrinsics.fx), "fy": float(grid_intrinsics.fy),
                                      "cx": float(grid_intrinsics.cx), "cy": float(grid_intrinsics.cy)}
            if fps is not None:
                desc["fps"] = float(fps)
            mw_fields = {f.name: field_storage(f.name, getattr(field, f.name)) for f in dataclasses.fields(field)
                         if f.name not in ("t", "flow")}
            desc["fields"] = {name: {"dtype": np.lib.format.dtype_to_descr(dt), "shape": list(sh), "kind": kind}
                              for name, (dt, sh, kind) in mw_fields.items()}
            self.meta["motion"] = desc
            write_json_atomic(self.path / "meta.json", self.meta)
            self._motion = MotionWriter(self.path / MOTION_DIR, field, self.flow_dtype)
        self._motion.append(t, field)
        if len(self._motion) % self.sync_every == 0:
            self._motion.sync()

    def close(self, extra_meta=None):
        """Finish the recording: final headers, fsync, `meta.json` with `complete: true`."""
        if self.closed:
            return
        for s in self._streams.values():
            s.close()
        if self._motion is not None:
            self._motion.close()
            self.meta["motion"]["frames"] = len(self._motion)
        self.meta.update(extra_meta or {})
        self.meta["complete"] = True
        self.meta["frames"] = len(self)
        write_json_atomic(self.path / "meta.json", self.meta)
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------------------------ reader

_META_NUMBERS = ("fps", "width", "height", "fx", "fy", "cx", "cy")


def _load_meta(path):
    mpath = path / "meta.json"
    try:
        with open_regular(mpath) as fh:
            raw = fh.read(MAX_META_BYTES + 1)
        if len(raw) > MAX_META_BYTES:
            raise RecordingError(f"{mpath}: larger than {MAX_META_BYTES} bytes")
        meta = json.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{mpath}: missing (is {path} a nocturne-depth/1 recording?)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{mpath}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{mpath}: not valid JSON (line {exc.lineno}, column {exc.colno}): {exc.msg}") \
            from None
    except RecursionError:
        raise RecordingError(f"{mpath}: nested too deeply") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{mpath}: must hold a JSON object")
    if meta.get("format") != FORMAT:
        raise RecordingError(f"{mpath}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    for key in _META_NUMBERS:
        if key not in meta:
            raise RecordingError(f"{mpath}: missing field {key!r} (intrinsics and size are required)")
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RecordingError(f"{mpath}: field {key!r} is {v!r}, expected a finite number")
    for key in ("fps", "fx", "fy", "width", "height"):
        if not meta[key] > 0:
            raise RecordingError(f"{mpath}: field {key!r} is {meta[key]!r}, expected > 0")
    if meta.get("units", "m") != "m":
        raise RecordingError(f"{mpath}: field 'units' is {meta.get('units')!r}, expected 'm'")
    return meta


class Recording:
    """A `nocturne-depth/1` recording opened for streaming (memory-mapped, never loaded whole).

    Attributes
    ----------
    path : Path of the directory.
    meta : dict, the whole `meta.json` (unknown keys kept).
    intrinsics : `Intrinsics`.
    fps : nominal frames/s.
    t : ndarray (T,) float64, seconds.
    depth : memory-mapped ndarray (T, H, W) float16/float32, metres; 0/NaN invalid.
    complete : False for a recording whose writer was killed (whole frames recovered).
    motion : `MotionStream` (camera-rate FlowFields on their own times) or None.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: not a directory (a recording is a directory)")
        self.meta = _load_meta(self.path)
        m = self.meta
        self.fps = float(m["fps"])
        self.intrinsics = Intrinsics(float(m["fx"]), float(m["fy"]), float(m["cx"]), float(m["cy"]),
                                     int(m["width"]), int(m["height"]))
        self.complete = bool(m.get("complete", True))
        self.synthetic = m.get("synthetic") is True
        names = ["depth", "t"] + sorted(p.stem for p in self.path.glob("*.npy") if p.stem not in ("depth", "t"))
        if "gray" in names and not self.synthetic:
            raise RecordingError(f"{self.path / 'gray.npy'}: camera images are allowed only in synthetic "
                                 "recordings (meta.json 'synthetic': true); refusing to read it")
        heads = {}
        for name in names:
            p = self.path / f"{name}.npy"
            if not p.exists():
                raise RecordingError(f"{p}: missing")
            heads[name] = read_npy_header(p)
        n = self._frame_count(heads)
        self._maps = {}
        for name, (dtype, shape, offset) in heads.items():
            self._maps[name] = np.memmap(self.path / f"{name}.npy", dtype=dtype, mode="r", offset=offset,
                                         shape=(n, *shape[1:])) if n else np.zeros((0, *shape[1:]), dtype)
        self.t = np.asarray(self._maps["t"], dtype=np.float64)
        self.depth = self._maps["depth"]
        self._validate()
        # The camera-rate motion stream: in a sub-directory, on its own clock (None when absent).
        self.motion = MotionStream(self.path, m["motion"], self.complete) if "motion" in m else None

    def _frame_count(self, heads):
        dpath = self.path / "depth.npy"
        ddtype, dshape, _ = heads["depth"]
        if len(dshape) != 3:
            raise RecordingError(f"{dpath}: shape {dshape}, expected (T, H, W)")
        if ddtype not in (np.float16, np.float32):
            raise RecordingError(f"{dpath}: dtype {ddtype}, expected float16 or float32")
        want = (self.intrinsics.height, self.intrinsics.width)
        if dshape[1:] != want:
            raise RecordingError(f"{dpath}: frames are {dshape[1]}x{dshape[2]} (H x W) but meta.json says "
                                 f"height={want[0]}, width={want[1]}")
        tdtype, tshape, _ = heads["t"]
        if len(tshape) != 1 or tdtype != np.float64:
            raise RecordingError(f"{self.path / 't.npy'}: shape {tshape} dtype {tdtype}, expected (T,) float64")
        counts = frame_counts(self.path, heads, self.complete)
        if self.complete:
            if counts["depth"] != counts["t"]:
                raise RecordingError(f"{self.path}: depth.npy has {counts['depth']} frames but t.npy has "
                                     f"{counts['t']} timestamps (shape mismatch)")
            for name, c in counts.items():
                if c != counts["t"]:
                    raise RecordingError(f"{self.path / (name + '.npy')}: {c} frames, t.npy has {counts['t']}")
        return min(counts.values())

    def _validate(self):
        tpath = self.path / "t.npy"
        if len(self.t) == 0:
            raise RecordingError(f"{self.path}: holds no frames")
        check_times(self.t, tpath)
        # A recording where no frame has a single valid pixel is useless and usually a unit mix-up.
        idx = np.unique(np.linspace(0, len(self) - 1, min(len(self), 32)).astype(int))
        if not any(self._has_valid(i) for i in idx) and not any(self._has_valid(i) for i in range(len(self))):
            raise RecordingError(f"{self.path / 'depth.npy'}: every frame is all-invalid (no pixel > 0 and "
                                 "finite) — check units and the writer")

    def _has_valid(self, i):
        d = self.depth[i]
        return bool(np.any(np.isfinite(d) & (d > 0)))

    def __len__(self):
        return len(self.t)

    @property
    def duration_s(self):
        return float(self.t[-1] - self.t[0]) if len(self) else 0.0

    @property
    def streams(self):
        """Names of the optional per-frame streams present (e.g. 'motion', 'gray')."""
        return tuple(n for n in self._maps if n not in ("depth", "t"))

    def stream(self, name):
        """Memory-mapped optional stream `name` (T, ...)."""
        try:
            return self._maps[name]
        except KeyError:
            raise RecordingError(f"{self.path}: has no stream {name!r} (has: {', '.join(self.streams) or 'none'})") \
                from None

    def frame(self, i):
        """Depth frame `i` as float32 (H, W) metres, with every invalid pixel set to NaN."""
        d = np.asarray(self.depth[i], dtype=np.float32)
        return np.where(d > 0, d, np.float32(np.nan))

    def iter_frames(self, start=0, stop=None):
        """Yield (index, t, depth float32 (H, W) with NaN invalid), streaming from disk."""
        stop = len(self) if stop is None else min(stop, len(self))
        for i in range(start, stop):
            yield i, float(self.t[i]), self.frame(i)

    def truth(self):
        """The simulator's ground truth (`truth.json`) if the recording has one, else None."""
        p = self.path / "truth.json"
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{p}: unreadable: {exc}") from None


def open_recording(path):
    """Open a recording for streaming; `RecordingError` naming the file and field on malformed input."""
    return Recording(path)
