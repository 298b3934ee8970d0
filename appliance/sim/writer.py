"""The only writer that may store grey camera frames: for SYNTHETIC recordings made by the simulator.

The daemon's `RecordingWriter` refuses image streams (privacy: no camera image ever reaches disk). The
simulator's grey frames are rendered from a made-up bedroom, so storing them is harmless and lets the
camera-rate motion channel be tested end to end; `meta.json` then says `"synthetic": true` (set by the
base class when a grey stream is declared), and readers refuse `gray.npy` anywhere else.
"""

from ..recording import RecordingWriter


class SyntheticRecordingWriter(RecordingWriter):
    """`RecordingWriter` that also accepts a `gray` stream ((Hg, Wg) uint8 per frame)."""

    allows_images = True

    def __init__(self, path, intrinsics, fps, meta=None, streams=None, **kw):
        meta = {**(meta or {}), "source": "nocturne-sim"}
        super().__init__(path, intrinsics, fps, meta=meta, streams=streams, **kw)
