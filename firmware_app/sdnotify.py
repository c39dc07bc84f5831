"""systemd's notify protocol, from the loop: READY once the drivers are up, then a
watchdog ping from the tick, so a hung loop stops pinging and systemd restarts it
(`Type=notify`, `WatchdogSec=` in deploy/skyline-gimbal.service).

A few lines of our own instead of a dependency: a datagram to the AF_UNIX socket named by
$NOTIFY_SOCKET (a path, or `@name` in the abstract namespace). Without that variable
(not started by systemd) every call does nothing. A send that fails is counted, never
raised into the loop: the watchdog then fires, which is the point.
"""

from __future__ import annotations

import os
import socket


class SystemdNotifier:
    def __init__(self, environ=None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET") or ""
        self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        # systemd asks for a ping at least every WATCHDOG_USEC; its manual advises half.
        ok = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        self.watchdog_ns = int(usec) * 1000 // 2 if ok else 0
        self.errors = 0
        self.sent = 0
        self._next_ns = 0
        self._sock = None
        if self.address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self.errors += 1

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _send(self, msg: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(msg.encode(), self.address)
            self.sent += 1
            return True
        except OSError:  # the manager is gone, or its queue is full: never block the loop
            self.errors += 1
            return False

    def ready(self, status: str = "") -> bool:
        return self._send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> bool:
        return self._send("STOPPING=1")

    def status(self, text: str) -> bool:
        return self._send(f"STATUS={text}")

    def tick(self, now_ns: int) -> None:
        """From the loop, every tick: a WATCHDOG=1 when one is due."""
        if self.watchdog_ns and now_ns >= self._next_ns:
            self._next_ns = now_ns + self.watchdog_ns
            self._send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
