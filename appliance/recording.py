"""Depth recordings `nocturne-depth/1`: a memory-mapped streaming reader and a power-cut-safe writer.

Layout (DESIGN §4, a contract): a directory with `meta.json`, `depth.npy` (T, H, W) float16/float32 metres
along the optical axis (0 or NaN = invalid) and `t.npy` (T,) float64 seconds, strictly increasing. Optional
streams (`motion.npy`, and `gray.npy` in synthetic recordings only) have T as their first axis too.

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
from pathlib import Path

import numpy as np

from .errors import RecordingError

FORMAT = "nocturne-depth/1"
_HEADER_LEN = 256          # bytes, npy v1.0; room for a shape of any realistic length
_MAGIC = b"\x93NUMPY\x01\x00"
IMAGE_STREAMS = frozenset({"gray"})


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


def _read_npy_header(path):
    """(dtype, shape, data offset) of an .npy file, or RecordingError naming the file and the problem."""
    try:
        with open(path, "rb") as fh:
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
    sync_every : fsync after this many frames (a power cut loses at most that many).
    """

    allows_images = False

    def __init__(self, path, intrinsics, fps, meta=None, streams=None, dtype=np.float16, sync_every=10):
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

    def close(self, extra_meta=None):
        """Finish the recording: final headers, fsync, `meta.json` with `complete: true`."""
        if self.closed:
            return
        for s in self._streams.values():
            s.close()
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
        meta = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{mpath}: missing (is {path} a nocturne-depth/1 recording?)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{mpath}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{mpath}: not valid JSON (line {exc.lineno}, column {exc.colno}): {exc.msg}") \
            from None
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
        counts = {}
        for name, (dtype, shape, offset) in heads.items():
            p = self.path / f"{name}.npy"
            frame_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
            whole = (p.stat().st_size - offset) // frame_bytes if frame_bytes else shape[0]
            if self.complete and whole < shape[0]:
                raise RecordingError(f"{p}: header says {shape[0]} frames but the file holds only {whole} "
                                     "(truncated file)")
            counts[name] = shape[0] if self.complete else whole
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


def open_recording(path):
    """Open a recording for streaming; `RecordingError` naming the file and field on malformed input."""
    return Recording(path)
