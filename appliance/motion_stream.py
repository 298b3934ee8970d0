"""The camera-rate motion stream of a recording (`motion/`, `nocturne-motion/1`): writer and reader.

The FlowFields the detector saw, on the recording clock: flow as float16/float32 px/s on the flow grid, the
other fields of each FlowField as one `.npy` per field (strings through a vocabulary, `strings.json`),
described by `meta.json` key "motion" (docs/recording-format.md). Readers of `nocturne-depth/1` that do not
know it never look into the sub-directory.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .npyfile import NpyAppender, check_times, frame_counts, read_npy_header, write_json_atomic
from .vocab import Intrinsics

MOTION_DIR = "motion"
MOTION_FORMAT = "nocturne-motion/1"
FLOW_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))
STRINGS_FILE = "strings.json"   # in motion/: the vocabulary of each string field (a FlowField's `reason`)
FIELD_KINDS = ("bool", "int", "float", "str", "array")


# -------------------------------------------------------------------------------------------------- writer


def field_storage(name, value):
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


class MotionWriter:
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
                self.fields[f.name] = field_storage(f.name, getattr(field, f.name))
        self.dir.mkdir()
        # Each string field's vocabulary; code 0 is "". It is rewritten (atomically) before the first frame
        # that uses a new string, so every code on disk has its string.
        self.strings = {n: [""] for n, (_, _, kind) in self.fields.items() if kind == "str"}
        self._codes = {n: {"": 0} for n in self.strings}
        if self.strings:
            write_json_atomic(self.dir / STRINGS_FILE, self.strings)
        self.streams = {"flow": NpyAppender(self.dir / "flow.npy", flow_dtype, self.shape)}
        for name, (dtype, shape, _) in self.fields.items():
            self.streams[name] = NpyAppender(self.dir / f"{name}.npy", dtype, shape)
        self.streams["t"] = NpyAppender(self.dir / "t.npy", np.float64, ())  # appended last: marks a whole frame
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


# -------------------------------------------------------------------------------------------------- reader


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
        want = self._field_specs(mpath, desc)
        self.complete = complete
        self.strings = {}
        heads, n = self._open_heads(want, complete)
        self._maps = {}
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
        check_times(self.t, tpath)
        self._check_string_codes()

    def _field_specs(self, mpath, desc):
        """{name: (dtype, frame shape)} of the stream's files (flow's from the grid), kinds in `self.kinds`."""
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
        return want

    def _open_heads(self, want, complete):
        """({name: npy header} of the files that hold whole frames, their frame count N)."""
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
                    heads[name] = read_npy_header(p)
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
        return heads, n

    def _check_string_codes(self):
        """Every string field holds indices into its vocabulary (`strings.json`)."""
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
        counts = frame_counts(self.path, heads, self.complete)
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
