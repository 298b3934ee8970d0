"""The few file operations durable state goes through (open, write, fsync, rename, unlink, directory fsync).

The state writer, the outbox and the event log call these instead of `os` directly, so a test can put a
layer between them and the disk: one that delays fsync (a worn SD card) or one that records every call and
rebuilds what a power cut would leave (tests/test_crash_consistency.py).
"""

import os


class FileLayer:
    """The real thing: thin wrappers over `os`."""

    def open(self, path, flags, mode=0o600):
        return os.open(path, flags, mode)

    def write(self, fd, data):
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        return len(data)

    def fsync(self, fd):
        os.fsync(fd)

    def close(self, fd):
        os.close(fd)

    def replace(self, src, dst):
        os.replace(src, dst)

    def unlink(self, path):
        """Remove `path`; True if it existed."""
        try:
            os.unlink(path)
            return True
        except FileNotFoundError:
            return False

    def fsync_dir(self, path):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


REAL = FileLayer()


class SlowFsync(FileLayer):
    """The real disk with every fsync (file and directory) taking `delay_s` longer: a slow SD card."""

    def __init__(self, delay_s):
        self.delay_s = float(delay_s)

    def fsync(self, fd):
        import time
        time.sleep(self.delay_s)
        os.fsync(fd)

    def fsync_dir(self, path):
        import time
        time.sleep(self.delay_s)
        super().fsync_dir(path)


_current = REAL


def current():
    """The layer durable state uses (the real disk, unless a test or bench chose another with `use`)."""
    return _current


class use:
    """`with fsio.use(SlowFsync(0.5)):` everything built inside writes through that layer."""

    def __init__(self, layer):
        self.layer = layer

    def __enter__(self):
        global _current
        self._old, _current = _current, self.layer
        return self.layer

    def __exit__(self, *exc):
        global _current
        _current = self._old
