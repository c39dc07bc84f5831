"""Byte transports for the MAVLink endpoint: UDP out/in, serial, and an in-memory pair.

Every transport is non-blocking and never raises in the loop: `read(max_bytes)` returns
what is there now (possibly b""), `write(data)` sends or counts the failure. A URL picks
one (`open_link`):

    udpout:HOST:PORT      send to HOST:PORT (QGC listens on 127.0.0.1:14550), take replies
    udpin:HOST:PORT       bind HOST:PORT, reply to every peer that has sent to us
    serial:/dev/X:BAUD    or /dev/X:BAUD  (pyserial; e.g. /dev/ttyTHS1:921600)
    memory:               an in-process pair, for tests and the fuzzer
"""

from __future__ import annotations

import errno
import socket
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

DEFAULT_URL = "udpout:127.0.0.1:14550"
_MAX_UDP_PEERS = 8


class LinkError(ValueError):
    """A link URL that cannot be opened; the message says why."""


@dataclass
class LinkStats:
    rx_bytes: int = 0
    tx_bytes: int = 0
    tx_errors: int = 0
    rx_dropped_bytes: int = 0  # bytes discarded because the receive budget overflowed


class Transport(ABC):
    url = ""

    def __init__(self) -> None:
        self.stats = LinkStats()

    @abstractmethod
    def read(self, max_bytes: int) -> bytes:
        """What has arrived, at most max_bytes; b"" if nothing. Never blocks."""

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Send, or count the failure in stats.tx_errors. Never blocks, never raises."""

    def close(self) -> None:
        return None


class UdpTransport(Transport):
    """UDP, datagram at a time. `udpout` has a fixed destination; `udpin` answers whoever
    has sent to it (up to 8 peers, the most recent kept)."""

    def __init__(self, mode: str, host: str, port: int) -> None:
        super().__init__()
        self.url = f"{mode}:{host}:{port}"
        self.mode = mode
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.peers: list[tuple[str, int]] = []
        try:
            if mode == "udpin":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind((host, port))
            else:
                self.sock.bind(("0.0.0.0", 0))
                self.peers = [(socket.gethostbyname(host), port)]
        except OSError as e:
            self.sock.close()
            raise LinkError(f"{self.url}: {e.strerror or e}") from None

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def read(self, max_bytes: int) -> bytes:
        out = bytearray()
        while len(out) < max_bytes:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # ICMP port unreachable from a peer that went away: not our failure.
                continue
            if self.mode == "udpin" and addr not in self.peers:
                self.peers.append(addr)
                del self.peers[:-_MAX_UDP_PEERS]
            out += data
        self.stats.rx_bytes += len(out)
        return bytes(out)

    def write(self, data: bytes) -> None:
        for peer in self.peers:
            try:
                self.sock.sendto(data, peer)
                self.stats.tx_bytes += len(data)
            except OSError as e:
                if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                    self.stats.tx_errors += 1

    def close(self) -> None:
        self.sock.close()


class SerialTransport(Transport):
    def __init__(self, device: str, baud: int) -> None:
        super().__init__()
        self.url = f"serial:{device}:{baud}"
        try:
            import serial
        except ImportError:
            raise LinkError("serial links need pyserial: pip install skyline-gimbal[hw]") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"{self.url}: {e}") from None

    def read(self, max_bytes: int) -> bytes:
        try:
            n = min(self.port.in_waiting, max_bytes)
            data = self.port.read(n) if n else b""
        except OSError:
            return b""
        self.stats.rx_bytes += len(data)
        return data

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.stats.tx_bytes += len(data)
        except Exception:  # serial.SerialTimeoutException: a full buffer drops the frame
            self.stats.tx_errors += 1

    def close(self) -> None:
        self.port.close()


class MemoryTransport(Transport):
    """One end of an in-process pair: what `peer.write` sends, `read` returns."""

    def __init__(self, capacity_bytes: int = 1 << 20) -> None:
        super().__init__()
        self.url = "memory:"
        self.inbox: deque[bytes] = deque()
        self.inbox_bytes = 0
        self.capacity = capacity_bytes
        self.peer: MemoryTransport | None = None

    @staticmethod
    def pair() -> tuple[MemoryTransport, MemoryTransport]:
        a, b = MemoryTransport(), MemoryTransport()
        a.peer, b.peer = b, a
        return a, b

    def feed(self, data: bytes) -> None:
        """Queue bytes for `read`; past capacity they are dropped and counted."""
        if self.inbox_bytes + len(data) > self.capacity:
            self.stats.rx_dropped_bytes += len(data)
            return
        self.inbox.append(bytes(data))
        self.inbox_bytes += len(data)

    def read(self, max_bytes: int) -> bytes:
        out = bytearray()
        while self.inbox and len(out) < max_bytes:
            chunk = self.inbox.popleft()
            room = max_bytes - len(out)
            if len(chunk) > room:
                self.inbox.appendleft(chunk[room:])
                chunk = chunk[:room]
            out += chunk
            self.inbox_bytes -= len(chunk)
        self.stats.rx_bytes += len(out)
        return bytes(out)

    def write(self, data: bytes) -> None:
        self.stats.tx_bytes += len(data)
        if self.peer is not None:
            self.peer.feed(data)


def open_link(url: str) -> Transport:
    """Open a transport from its URL; LinkError with the reason if it cannot."""
    if url in ("memory", "memory:"):
        return MemoryTransport()
    kind, _, rest = url.partition(":")
    if kind in ("udpout", "udpin", "udp"):
        host, _, port = rest.rpartition(":")
        lo = 0 if kind in ("udpin", "udp") else 1  # udpin:HOST:0 binds an ephemeral port
        if not host or not port.isdigit() or not lo <= int(port) < 65536:
            raise LinkError(f"bad UDP link {url!r}: expected {kind}:HOST:PORT")
        return UdpTransport("udpin" if kind in ("udpin", "udp") else "udpout", host, int(port))
    dev = rest if kind == "serial" else url
    device, _, baud = dev.rpartition(":")
    if device.startswith("/dev/") or kind == "serial":
        if not device or not baud.isdigit():
            raise LinkError(f"bad serial link {url!r}: expected /dev/NAME:BAUD")
        return SerialTransport(device, int(baud))
    raise LinkError(
        f"unknown link {url!r}: use udpout:HOST:PORT, udpin:HOST:PORT or /dev/NAME:BAUD"
    )
