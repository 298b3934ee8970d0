"""Depth recordings `nocturne-depth/1`: a memory-mapped streaming reader and a power-cut-safe writer.

Layout (DESIGN §4, a contract): a directory with `meta.json`, `depth.npy` (T, H, W) float16/float32 metres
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

import ast
import dataclasses
import json
import math
import os
import stat
from pathlib import Path

import numpy as np

from .errors import RecordingError

FORMAT = "nocturne-depth/1"
_HEADER_LEN = 256          # bytes, npy v1.0; room for a shape of any realistic length
_MAGIC = b"\x93NUMPY\x01\x00"
IMAGE_STREAMS = frozenset({"gray"})
MOTION_DIR = "motion"
MOTION_FORMAT = "nocturne-motion/1"
FLOW_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))
STRINGS_FILE = "strings.json"   # in motion/: the vocabulary of each string field (a FlowField's `reason`)
FIELD_KINDS = ("bool", "int", "float", "str", "array")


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
                          int(round(self.width * sx)), int(round(self.height * sy)))

    def cropped(self, x0, y0, width, height):
        """Intrinsics of the sub-image whose top-left pixel is (`x0`, `y0`)."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))


# --------------------------------------------------------------------------------------------- npy files


def _npy_header(dtype, shape):
    d = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": tuple(shape)}
    body = repr(d).encode("latin1")
    pad = _HEADER_LEN - len(_MAGIC) - 2 - len(body) - 1
    if pad < 0:
        raise RecordingError(f"npy header too long for shape {shape}")
    body = body + b" " * pad + b"\n"
    return _MAGIC + len(body).to_bytes(2, "little") + body


MAX_FRAME_BYTES = 64 << 20     # one frame of any stream (a 4096 x 4096 float32 depth frame)
MAX_META_BYTES = 1 << 20


def _open_regular(path):
    """A binary file object of `path` if it is a regular file (a FIFO or device would hang or never end)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise RecordingError(f"{path}: not a regular file")
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _read_npy_header(path):
    """(dtype, shape, data offset) of an .npy file, or RecordingError naming the file and the problem."""
    try:
        with _open_regular(path) as fh:
            magic = fh.read(6)
            if magic != b"\x93NUMPY":
                raise RecordingError(f"{path}: not an .npy file (bad magic bytes at offset 0)")
            major = fh.read(2)[0]
            nlen = 2 if major == 1 else 4
            hlen = int.from_bytes(fh.read(nlen), "little")
            text = fh.read(hlen).decode("latin1")
            offset = 6 + 2 + nlen + hlen
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror}") from None
    except (IndexError, UnicodeDecodeError):
        raise RecordingError(f"{path}: truncated .npy header") from None
    try:
        d = ast.literal_eval(text)
        dtype, shape, fortran = np.dtype(d["descr"]), tuple(d["shape"]), d["fortran_order"]
    except (ValueError, SyntaxError, KeyError, TypeError):
        raise RecordingError(f"{path}: unreadable .npy header {text.strip()!r}") from None
    if fortran:
        raise RecordingError(f"{path}: fortran_order arrays are not supported")
    if not shape:
        raise RecordingError(f"{path}: shape {shape} has no frame axis")
    if not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2 ** 40 for x in shape):
        raise RecordingError(f"{path}: shape {shape!r} must be non-negative integers")
    if dtype.hasobject or dtype.itemsize == 0:
        raise RecordingError(f"{path}: dtype {dtype} is not a plain numeric type")
    frame = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
    if frame > MAX_FRAME_BYTES:
        raise RecordingError(f"{path}: frames of {shape[1:]} {dtype} are {frame / 2**20:.0f} MiB each; at most "
                             f"{MAX_FRAME_BYTES >> 20} MiB")
    return dtype, shape, offset


class _Stream:
    """One .npy file with a leading frame axis, appended to frame by frame."""

    def __init__(self, path, dtype, frame_shape):
        self.path, self.dtype, self.frame_shape = Path(path), np.dtype(dtype), tuple(frame_shape)
        self.n = 0
        self.fh = open(self.path, "wb")
        self.fh.write(_npy_header(self.dtype, (0, *self.frame_shape)))

    def append(self, frame):
        arr = np.asarray(frame, dtype=self.dtype)
        if arr.shape != self.frame_shape:
            raise RecordingError(f"{self.path}: frame of shape {arr.shape}, expected {self.frame_shape}")
        self.fh.seek(0, os.SEEK_END)
        self.fh.write(arr.tobytes())
        self.n += 1

    def commit_header(self):
        self.fh.flush()
        self.fh.seek(0)
        self.fh.write(_npy_header(self.dtype, (self.n, *self.frame_shape)))
        self.fh.flush()

    def sync(self):
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.commit_header()
        self.sync()
        self.fh.close()


def write_json_atomic(path, obj):
    """Write JSON to `path` so a crash leaves either the old or the new file, never a torn one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


# ------------------------------------------------------------------------------------ motion stream (writer)


def _field_storage(name, value):
    """(dtype, per-frame shape, kind) a FlowField attribute is stored with, or RecordingError.

    Every file is floating point, as all depth-derived data on disk (the privacy checks rely on it: no
    integer or byte array, which could hold a picture): a bool as 0/1, an int exactly (|v| < 2^53), a str as
    the index of the string in `motion/strings.json`.
    """
    if isinstance(value, (bool, np.bool_)):
        return np.dtype("<f4"), (), "bool"
    if isinstance(value, (int, np.integer)):
        return np.dtype("<f8"), (), "int"
    if isinstance(value, (float, np.floating)):
        return np.dtype("<f8"), (), "float"
    if isinstance(value, str):
        return np.dtype("<f4"), (), "str"
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        dt = value.dtype.newbyteorder("<") if value.dtype.byteorder == ">" else value.dtype
        return dt, value.shape, "array"
    # Privacy: an integer array in a motion frame could be a picture; only floating-point fields are stored.
    raise RecordingError(f"motion field {name!r}: {type(value).__name__} {getattr(value, 'dtype', '')} "
                         "cannot be stored (allowed: bool, int, float, str, floating-point array)")


def _encode(name, value, dtype, kind):
    arr = np.asarray(value)
    if kind == "array" and arr.dtype.kind != "f" or kind != "array" and arr.dtype.kind not in "fiub":
        raise RecordingError(f"motion field {name!r}: {value!r} does not fit the stream's {kind} field")
    return arr.astype(dtype)


class _MotionWriter:
    """The `motion/` sub-directory: one .npy per FlowField attribute, `t.npy` last (see `RecordingWriter`)."""

    def __init__(self, directory, field, flow_dtype):
        flow = np.asarray(field.flow)
        if flow.ndim != 3 or flow.shape[2] != 2 or flow.dtype.kind != "f":
            raise RecordingError(f"{directory}: a motion field's flow must be a floating-point (h, w, 2) array, "
                                 f"got {flow.dtype} {flow.shape}")
        self.dir = Path(directory)
        self.shape = flow.shape
        self.fields = {}
        for f in dataclasses.fields(field):
            if f.name not in ("t", "flow"):
                self.fields[f.name] = _field_storage(f.name, getattr(field, f.name))
        self.dir.mkdir()
        # Each string field's vocabulary; code 0 is "". It is rewritten (atomically) before the first frame
        # that uses a new string, so every code on disk has its string.
        self.strings = {n: [""] for n, (_, _, kind) in self.fields.items() if kind == "str"}
        self._codes = {n: {"": 0} for n in self.strings}
        if self.strings:
            write_json_atomic(self.dir / STRINGS_FILE, self.strings)
        self.streams = {"flow": _Stream(self.dir / "flow.npy", flow_dtype, self.shape)}
        for name, (dtype, shape, _) in self.fields.items():
            self.streams[name] = _Stream(self.dir / f"{name}.npy", dtype, shape)
        self.streams["t"] = _Stream(self.dir / "t.npy", np.float64, ())  # appended last: marks a whole frame
        self.last_t = -math.inf

    def append(self, t, field):
        flow = np.asarray(field.flow)
        if flow.shape != self.shape or flow.dtype.kind != "f":
            raise RecordingError(f"{self.dir / 'flow.npy'}: motion field {flow.dtype} {flow.shape}, the stream "
                                 f"holds floating-point {self.shape} (a new flow grid needs a new recording)")
        if not t > self.last_t:
            raise RecordingError(f"{self.dir / 't.npy'}: t={t} is not after the previous motion frame's "
                                 f"t={self.last_t}")
        # Encode everything before writing anything, so a bad value cannot leave the files misaligned.
        values, new_strings = {}, False
        for name, (dtype, shape, kind) in self.fields.items():
            if not hasattr(field, name):
                raise RecordingError(f"{self.dir}: motion frame at t={t} lacks field {name!r}")
            value = getattr(field, name)
            if kind == "str":
                if not isinstance(value, str):
                    raise RecordingError(f"motion field {name!r}: {value!r} is not a string")
                code = self._codes[name].get(value)
                if code is None:
                    code = self._codes[name][value] = len(self.strings[name])
                    self.strings[name].append(value)
                    new_strings = True
                value = code
            v = _encode(name, value, dtype, kind)
            if v.shape != shape:
                raise RecordingError(f"{self.dir / (name + '.npy')}: field {name!r} of shape {v.shape}, "
                                     f"expected {shape}")
            values[name] = v
        if new_strings:
            write_json_atomic(self.dir / STRINGS_FILE, self.strings)
        self.streams["flow"].append(flow)
        for name, v in values.items():
            self.streams[name].append(v)
        self.streams["t"].append(t)
        for st in self.streams.values():
            st.commit_header()
        self.last_t = t

    def __len__(self):
        return self.streams["t"].n

    def sync(self):
        for st in self.streams.values():
            st.sync()

    def close(self):
        for st in self.streams.values():
            st.close()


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
        self._streams = {"depth": _Stream(self.path / "depth.npy", dtype, hw),
                         "t": _Stream(self.path / "t.npy", np.float64, ())}
        for name, (shape, sdtype) in streams.items():
            self._streams[name] = _Stream(self.path / f"{name}.npy", sdtype, shape)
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
            mw_fields = {f.name: _field_storage(f.name, getattr(field, f.name)) for f in dataclasses.fields(field)
                         if f.name not in ("t", "flow")}
            desc["fields"] = {name: {"dtype": np.lib.format.dtype_to_descr(dt), "shape": list(sh), "kind": kind}
                              for name, (dt, sh, kind) in mw_fields.items()}
            self.meta["motion"] = desc
            write_json_atomic(self.path / "meta.json", self.meta)
            self._motion = _MotionWriter(self.path / MOTION_DIR, field, self.flow_dtype)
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
        with _open_regular(mpath) as fh:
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
            heads[name] = _read_npy_header(p)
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
        counts = _frame_counts(self.path, heads, self.complete)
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
        if not np.all(np.isfinite(self.t)):
            i = int(np.flatnonzero(~np.isfinite(self.t))[0])
            raise RecordingError(f"{tpath}: t[{i}] = {self.t[i]} is not finite")
        bad = np.flatnonzero(np.diff(self.t) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise RecordingError(f"{tpath}: t is not strictly increasing: t[{i}] = {self.t[i]!r} after "
                                 f"t[{i - 1}] = {self.t[i - 1]!r}")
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


# ------------------------------------------------------------------------------------ motion stream (reader)


def _decode(raw, kind, strings):
    if kind == "bool":
        return bool(raw != 0)
    if kind == "int":
        return int(raw)
    if kind == "str":
        return strings[int(raw)]
    if kind == "float":
        return float(raw)
    return np.array(raw)


class MotionStream:
    """The camera-rate motion stream of a recording (`motion/`), memory-mapped.

    Attributes
    ----------
    path : Path of the `motion/` directory.
    meta : dict, the recording's `meta.json` "motion" description.
    t : ndarray (N,) float64, seconds on the clock of the recording's `t.npy`, strictly increasing.
    flow : memory-mapped ndarray (N, h, w, 2) float16/float32, flow-grid pixels per second (u right, v down);
        NaN where the frame was gated.
    fields : {name: memory-mapped ndarray (N, ...)}, the FlowField's other attributes per frame.
    width, height : flow-grid size in pixels; scale : flow-grid pixels per camera pixel (None if unknown).
    intrinsics : `Intrinsics` of the flow grid when the writer knew them, else None.
    camera_intrinsics : `Intrinsics` of the camera image the grid was resized from, when known, else None.
    """

    def __init__(self, rec_path, desc, complete):
        self.path = Path(rec_path) / MOTION_DIR
        mpath = Path(rec_path) / "meta.json"
        self.meta = desc
        if not isinstance(desc, dict):
            raise RecordingError(f"{mpath}: field 'motion' is {desc!r}, expected an object")
        if desc.get("format") != MOTION_FORMAT:
            raise RecordingError(f"{mpath}: field 'motion.format' is {desc.get('format')!r}, expected "
                                 f"{MOTION_FORMAT!r}")
        if desc.get("dir", MOTION_DIR) != MOTION_DIR:
            raise RecordingError(f"{mpath}: field 'motion.dir' is {desc.get('dir')!r}, expected {MOTION_DIR!r}")
        for key in ("width", "height"):
            v = desc.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise RecordingError(f"{mpath}: field 'motion.{key}' is {v!r}, expected an integer > 0")
        self.width, self.height = desc["width"], desc["height"]
        scale = desc.get("scale")
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float)) or
                                  not math.isfinite(scale) or scale <= 0):
            raise RecordingError(f"{mpath}: field 'motion.scale' is {scale!r}, expected a number > 0")
        self.scale = None if scale is None else float(scale)
        self.intrinsics = self._intrinsics(mpath, "intrinsics", (self.width, self.height))
        self.camera_intrinsics = self._intrinsics(mpath, "camera", None)
        fields = desc.get("fields", {})
        if not isinstance(fields, dict):
            raise RecordingError(f"{mpath}: field 'motion.fields' is {fields!r}, expected an object")
        want = {"flow": None, "t": (np.dtype(np.float64), ())}
        self.kinds = {}
        for name, spec in fields.items():
            try:
                want[name] = (np.dtype(spec["dtype"]), tuple(int(x) for x in spec.get("shape", ())))
                kind = spec.get("kind", "array" if want[name][1] else "float")
            except (KeyError, TypeError, ValueError, AttributeError):
                raise RecordingError(f"{mpath}: field 'motion.fields.{name}' is {spec!r}, expected "
                                     "{\"dtype\": descr, \"shape\": [...], \"kind\": ...}") from None
            if name in ("flow", "t") or not name.isidentifier():
                raise RecordingError(f"{mpath}: field 'motion.fields' names {name!r}, which is reserved or not "
                                     "a name")
            if kind not in FIELD_KINDS or want[name][0].kind != "f" or kind != "array" and want[name][1]:
                raise RecordingError(f"{mpath}: field 'motion.fields.{name}' is {spec!r}: motion fields are "
                                     f"floating point, of kind {', '.join(FIELD_KINDS)} (scalars but 'array')")
            self.kinds[name] = kind
        self.complete = complete
        self.strings = {}
        self._maps = {}
        if not self.path.is_dir():
            if complete:
                raise RecordingError(f"{self.path}: missing (meta.json describes a motion stream)")
            n, heads = 0, {}     # the writer was killed between describing the stream and creating it
        else:
            heads = {}
            for name in want:
                p = self.path / f"{name}.npy"
                try:
                    if not p.exists():
                        raise RecordingError(f"{p}: missing (meta.json 'motion.fields' lists it)")
                    heads[name] = _read_npy_header(p)
                except RecordingError:
                    if complete:
                        raise
                    heads = {}   # killed while creating the files: the stream has no whole frame yet
                    break
            if heads and "str" in self.kinds.values():
                self.strings = self._load_strings(complete)
                if self.strings is None:
                    heads, self.strings = {}, {}
            n = self._frame_count(heads, want) if heads else 0
        for name, spec in want.items():
            if name in heads:
                dtype, shape, offset = heads[name]
                self._maps[name] = np.memmap(self.path / f"{name}.npy", dtype=dtype, mode="r", offset=offset,
                                             shape=(n, *shape[1:])) if n else np.zeros((0, *shape[1:]), dtype)
            else:
                dtype, shape = (np.dtype(np.float16), (self.height, self.width, 2)) if name == "flow" else spec
                self._maps[name] = np.zeros((0, *shape), dtype)
        self.t = np.asarray(self._maps["t"], dtype=np.float64)
        self.flow = self._maps["flow"]
        self.fields = {k: v for k, v in self._maps.items() if k not in ("t", "flow")}
        tpath = self.path / "t.npy"
        if not np.all(np.isfinite(self.t)):
            i = int(np.flatnonzero(~np.isfinite(self.t))[0])
            raise RecordingError(f"{tpath}: t[{i}] = {self.t[i]} is not finite")
        bad = np.flatnonzero(np.diff(self.t) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise RecordingError(f"{tpath}: t is not strictly increasing: t[{i}] = {float(self.t[i])} after "
                                 f"t[{i - 1}] = {float(self.t[i - 1])}")
        for name, kind in self.kinds.items():
            if kind == "str" and len(self):
                codes = np.asarray(self.fields[name], dtype=np.float64)
                bad = np.flatnonzero((codes != np.round(codes)) | (codes < 0) |
                                     (codes >= len(self.strings[name])) | ~np.isfinite(codes))
                if bad.size:
                    i = int(bad[0])
                    raise RecordingError(f"{self.path / (name + '.npy')}: [{i}] = {float(codes[i])} is not an index "
                                         f"into {STRINGS_FILE} {name!r} ({len(self.strings[name])} strings)")

    def _load_strings(self, complete):
        """{field: [str, ...]} from motion/strings.json; None if a killed writer left none yet."""
        p = self.path / STRINGS_FILE
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            if complete:
                raise RecordingError(f"{p}: missing (meta.json 'motion.fields' has string fields)") from None
            return None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{p}: unreadable: {exc}") from None
        for name, kind in self.kinds.items():
            if kind != "str":
                continue
            v = d.get(name) if isinstance(d, dict) else None
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise RecordingError(f"{p}: field {name!r} is {v!r}, expected a list of strings")
        return d

    def _intrinsics(self, mpath, key, size):
        v = self.meta.get(key)
        if v is None:
            return None
        try:
            w, h = size if size is not None else (v["width"], v["height"])
            nums = [float(v[k]) for k in ("fx", "fy", "cx", "cy")]
            if not all(math.isfinite(x) for x in nums) or not (nums[0] > 0 and nums[1] > 0 and w > 0 and h > 0):
                raise ValueError
            return Intrinsics(*nums, int(w), int(h))
        except (KeyError, TypeError, ValueError):
            want = "fx, fy, cx, cy" + ("" if size is not None else ", width, height")
            raise RecordingError(f"{mpath}: field 'motion.{key}' is {v!r}, expected {{{want}}} numbers") from None

    def _frame_count(self, heads, want):
        for name, (dtype, shape, _) in heads.items():
            p = self.path / f"{name}.npy"
            if name == "flow":
                if shape[1:] != (self.height, self.width, 2):
                    raise RecordingError(f"{p}: shape {shape}, expected (N, {self.height}, {self.width}, 2) "
                                         "(meta.json 'motion.height', 'motion.width')")
                if dtype not in FLOW_DTYPES:
                    raise RecordingError(f"{p}: dtype {dtype}, expected float16 or float32")
            elif (dtype, tuple(shape[1:])) != want[name]:
                raise RecordingError(f"{p}: dtype {dtype} frames {tuple(shape[1:])}, but meta.json "
                                     f"'motion.fields.{name}' says {want[name][0]} {want[name][1]}")
        counts = _frame_counts(self.path, heads, self.complete)
        if self.complete:
            for name, c in counts.items():
                if c != counts["t"]:
                    raise RecordingError(f"{self.path / (name + '.npy')}: {c} frames, motion/t.npy has "
                                         f"{counts['t']} (shape mismatch)")
            frames = self.meta.get("frames")
            if frames is not None and frames != counts["t"]:
                raise RecordingError(f"{self.path / 't.npy'}: {counts['t']} frames, meta.json 'motion.frames' "
                                     f"says {frames!r}")
        return min(counts.values())

    def __len__(self):
        return len(self.t)

    def field(self, i):
        """Motion frame `i` rebuilt as the `appliance.motion.FlowField` the writer was given.

        `t` comes from `t.npy`, `flow` is float32; attributes the stored stream lacks take the class's
        defaults (a `RecordingError` if it has none); stored attributes the class does not know are ignored.
        """
        from .motion.flow import FlowField

        kw = {"t": float(self.t[i]), "flow": np.asarray(self.flow[i], dtype=np.float32)}
        for f in dataclasses.fields(FlowField):
            if f.name in kw:
                continue
            if f.name in self.fields:
                kw[f.name] = _decode(self.fields[f.name][i], self.kinds[f.name], self.strings.get(f.name))
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise RecordingError(f"{self.path}: the stream has no field {f.name!r}, which a FlowField needs "
                                     f"(stored: {', '.join(sorted(self.fields)) or 'none'})")
        return FlowField(**kw)

    def iter_fields(self, start=0, stop=None):
        """Yield (index, t, FlowField), streaming from disk."""
        stop = len(self) if stop is None else min(stop, len(self))
        for i in range(start, stop):
            yield i, float(self.t[i]), self.field(i)


def open_recording(path):
    """Open a recording for streaming; `RecordingError` naming the file and field on malformed input."""
    return Recording(path)


def _frame_counts(directory, heads, complete):
    """Frames per stream `{name: count}` from `heads` ({name: (dtype, shape, data offset)} of DIR/name.npy).

    A complete recording must hold every frame its header declares; an incomplete one (its writer was
    killed) counts the whole frames on disk, whatever the header says.
    """
    counts = {}
    for name, (dtype, shape, offset) in heads.items():
        p = directory / f"{name}.npy"
        frame_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        whole = (p.stat().st_size - offset) // frame_bytes if frame_bytes else shape[0]
        if complete and whole < shape[0]:
            raise RecordingError(f"{p}: header says {shape[0]} frames but the file holds only {whole} "
                                 "(truncated file)")
        counts[name] = shape[0] if complete else whole
    return counts
