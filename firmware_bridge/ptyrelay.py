"""A bench "cable" for tests and benchmarks: two pseudo-terminals joined by a relay that can inject line noise,
emulate the byte rate of a baud setting, and be unplugged and replugged behind a stable symlink.

    host (pyserial) <-> host-side pty slave (via symlink, like /dev/serial/by-id/...)
                        host-side pty master <-> relay threads <-> unit-side pty master
                                                                   unit-side pty slave <-> firmware
"""

import os
import random
import select
import threading
import time
import tty

NOISE_KINDS = ("flip", "drop", "dup", "burst")


class _Pty:
    """A pty pair whose slave we keep open in raw mode (no echo, no line editing, no EIO on the master)."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def close(self):
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Noise:
    """Per-byte impairment with probability `rate`: a bit flip, a dropped byte, a duplicated byte, or a
    burst of 1..8 random bytes inserted before it, chosen uniformly. Seeded: the same seed, the same noise."""

    def __init__(self, rate=0.0, seed=0, kinds=NOISE_KINDS):
        if not 0.0 <= rate <= 1.0:
            raise ValueError("`rate` must be in [0, 1], got %r" % rate)
        self.rate, self.kinds = rate, tuple(kinds)
        self.rng = random.Random(seed)
        self.counts = dict.fromkeys(NOISE_KINDS, 0)
        self.bytes = 0

    def apply(self, data):
        self.bytes += len(data)
        if self.rate == 0.0:
            return data
        out = bytearray()
        rnd = self.rng.random
        for b in data:
            if rnd() >= self.rate:
                out.append(b)
                continue
            kind = self.kinds[int(rnd() * len(self.kinds))]
            self.counts[kind] += 1
            if kind == "flip":
                out.append(b ^ (1 << int(rnd() * 8)))
            elif kind == "dup":
                out += bytes((b, b))
            elif kind == "burst":
                out += bytes(self.rng.getrandbits(8) for _ in range(1 + int(rnd() * 8)))
                out.append(b)
        return bytes(out)


class PtyRelay:
    """Two ptys and a relay between them. `host_path` is the stable symlink the host opens,
    `unit_path` the pty slave the unit firmware opens. `baud` > 0 paces each direction at 10 bits/byte."""

    def __init__(self, link_path, rate=0.0, seed=0, baud=115200):
        self.link_path = link_path
        self.baud = baud
        self.noise = {"to_unit": Noise(rate, seed), "to_host": Noise(rate, seed + 1)}
        self.captured = {"to_unit": bytearray(), "to_host": bytearray()}    # clean bytes, first MiB
        self.unit = _Pty()
        self.host = None
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.threads = []
        self.replug()

    @property
    def unit_path(self):
        return self.unit.path

    def set_rate(self, rate):
        for n in self.noise.values():
            n.rate = rate

    def replug(self):
        """Create a fresh host-side pty (a new /dev/pts/N) and point the stable symlink at it."""
        with self.lock:
            if self.host is not None:
                return
            self.host = _Pty()
            tmp = self.link_path + ".tmp"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.host.path, tmp)
            os.replace(tmp, self.link_path)

    def unplug(self):
        """Close the host side: the host's open port errors, the symlink disappears, the unit hears silence."""
        with self.lock:
            if self.host is None:
                return
            if os.path.lexists(self.link_path):
                os.unlink(self.link_path)
            self.host.close()
            self.host = None

    def start(self):
        for name, src, dst in (("to_unit", "host", "unit"), ("to_host", "unit", "host")):
            t = threading.Thread(target=self._pump, args=(name, src, dst), daemon=True, name="relay-" + name)
            t.start()
            self.threads.append(t)
        return self

    def stop(self):
        self.stop_event.set()
        for t in self.threads:
            t.join(timeout=2)
        self.unplug()
        self.unit.close()

    def _fd(self, side):
        pty = self.unit if side == "unit" else self.host
        return None if pty is None else pty.master

    def _pump(self, name, src, dst):
        noise = self.noise[name]
        while not self.stop_event.is_set():
            with self.lock:
                fd = self._fd(src)
            if fd is None:
                time.sleep(0.01)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(fd, 256)
            except (OSError, ValueError):
                time.sleep(0.01)        # side closed under us (unplug) or nobody has the slave open
                continue
            if not data:
                continue
            if self.baud:
                time.sleep(len(data) * 10.0 / self.baud)    # a byte arrives only once it has been sent
            if len(self.captured[name]) < 1 << 20:
                self.captured[name] += data
            out = noise.apply(data)
            with self.lock:
                wfd = self._fd(dst)
            if wfd is not None:
                self._write_all(wfd, out)

    def _write_all(self, fd, data):
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view and time.monotonic() < deadline and not self.stop_event.is_set():
            try:
                n = os.write(fd, view)
                view = view[n:]
            except BlockingIOError:
                select.select([], [fd], [], 0.01)
            except OSError:
                return
