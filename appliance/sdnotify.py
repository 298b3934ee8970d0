"""systemd notification protocol (sd_notify) over the NOTIFY_SOCKET unix datagram socket, stdlib only."""

import os
import socket


class Notifier:
    """Send `READY=1`, `WATCHDOG=1`, `STATUS=...`, `STOPPING=1` to systemd; a no-op outside systemd.

    The socket path comes from `NOTIFY_SOCKET` (an `@` prefix means the Linux abstract namespace). Sending
    never blocks and never raises: a monitor must not stop because its service manager went away.
    `watchdog_interval_s` is half of `WATCHDOG_USEC` when systemd asks for pings (the interval systemd's
    documentation recommends), else None.
    """

    def __init__(self, env=None):
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self.address = None
        if path:
            self.address = "\0" + path[1:] if path.startswith("@") else path
        self.watchdog_interval_s = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 2e6
        self.sent = 0
        self.errors = 0
        self._sock = None

    @property
    def enabled(self):
        return self.address is not None

    def notify(self, *assignments):
        """Send `KEY=VALUE` lines in one datagram; True if it was sent."""
        if self.address is None:
            return False
        msg = "\n".join(a.replace("\n", " ") for a in assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(msg, self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status=""):
        return self.notify("READY=1", *( [f"STATUS={status}"] if status else []))

    def watchdog(self):
        return self.notify("WATCHDOG=1")

    def status(self, text):
        return self.notify(f"STATUS={text}")

    def stopping(self, status=""):
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self):
        if self._sock is not None:
            self._sock.close()
            self._sock = None
