"""The daemon's former single module: its names now live in `appliance.daemon` (kept for outside tools)."""

from .daemon import (  # noqa: F401
                     EVENTLOG_FILE,
                     LATCH_FILE,
                     SEQ_FILE,
                     STATUS_FILE,
                     DepthItem,
                     DropQueue,
                     Pipeline,
                     Sequencer,
                     build_outputs,
)
