"""The daemon: one module per stage, started and stopped in order by `app.Pipeline`.

Where a frame goes: docs/ARCHITECTURE.md, "Where a frame goes".
"""

from ..state import LATCH_FILE, SEQ_FILE, Sequencer
from .app import STATUS_FILE, Pipeline
from .bus import EVENTLOG_FILE, build_outputs
from .messages import DepthItem, DropQueue

__all__ = ["EVENTLOG_FILE", "LATCH_FILE", "SEQ_FILE", "STATUS_FILE", "DepthItem", "DropQueue", "Pipeline",
           "Sequencer", "build_outputs"]
