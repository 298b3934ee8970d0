"""Append-only `.npy` files that survive a kill, atomic JSON, and frame counts of possibly torn files.

The recordings (`appliance.recording`) and their motion streams (`appliance.motion_stream`) are built on
these: each `.npy` file has a fixed-size, padded header and frames appended after it; the header's frame
count is rewritten in place after each append, and a reader of an incomplete recording trusts the file
sizes instead (`frame_counts`).
"""

import ast
import json
import os
import stat
from pathlib import Path

import numpy as np

from .errors import RecordingError

_HEADER_LEN = 256          # bytes, npy v1.0; room for a shape of any realistic length
_MAGIC = b"\x93NUMPY\x01\x00"


def npy_header(dtype, shape):
    d = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": tuple(shape)}
    body = repr(d).encode("latin1")
    pad = _HEADER_LEN - len(_MAGIC) - 2 - len(body) - 1
    if pad < 0:
        raise RecordingError(f"npy header too long for shape {shape}")
    body = body + b" " * pad + b"\n"
    return _MAGIC + len(body).to_bytes(2, "little") + body


MAX_FRAME_BYTES = 64 << 20     # one frame of any stream (a 4096 x 4096 float32 depth frame)


def open_regular(path):
    """A binary file object of `path` if it is a regular file (a FIFO or device would hang or never end)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise RecordingError(f"{path}: not a regular file")
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_npy_header(path):
    """(dtype, shape, data offset) of an .npy file, or RecordingError naming the file and the problem."""
    try:
        with open_regular(path) as fh:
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


class NpyAppender:
    """One .npy file with a leading frame axis, appended to frame by frame."""

    def __init__(self, path, dtype, frame_shape):
        self.path, self.dtype, self.frame_shape = Path(path), np.dtype(dtype), tuple(frame_shape)
        self.n = 0
        self.fh = open(self.path, "wb")
        self.fh.write(npy_header(self.dtype, (0, *self.frame_shape)))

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
        self.fh.write(npy_header(self.dtype, (self.n, *self.frame_shape)))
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


def frame_counts(directory, heads, complete):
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


def check_times(t, path):
    """`RecordingError` naming `path` and the index unless the times `t` are finite and strictly increasing."""
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise RecordingError(f"{path}: t[{i}] = {t[i]} is not finite")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise RecordingError(f"{path}: t is not strictly increasing: t[{i}] = {float(t[i])} after "
                             f"t[{i - 1}] = {float(t[i - 1])}")
