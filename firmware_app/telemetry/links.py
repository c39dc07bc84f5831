"""Byte transports for the MAVLink endpoint: UDP out/in, serial, and an in-memory pair.

Every transport is non-blocking and never raises in the loop: `read(max_bytes)` returns
what is there now (possibly b""), `write(data)` sends or counts the failure. A URL picks
one (`open_link`):

    udpout:HOST:PORT      send to HOST:PORT (QGC listens on 127.0.0.1:14550), take replies
    udpin:HOST:PORT       bind HOST:PORT, reply to every peer that has sent to us
    tcp:HOST:PORT         connect to a TCP server (MAVProxy --out tcpin:, a SITL's 5760);
                          reconnects about once a second while it is down
    tcpin:HOST:PORT       listen on HOST:PORT; every client that connects gets the stream
    serial:/dev/X:BAUD    or /dev/X:BAUD or /dev/X,BAUD (pymavlink's form; pyserial,
                          e.g. /dev/ttyTHS1:921600)
    memory:               an in-process pair, for tests and the fuzzer

TCP writes never wait: what the socket will not take now is kept, up to 64 KiB a
connection, and a frame that does not fit is dropped and counted (stats.tx_errors), as a
full serial buffer drops it.
"""

from __future__ import annotations

import errno
import select
import socket
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

DEFAULT_URL = "udpout:127.0.0.1:14550"
_MAX_UDP_PEERS = 8
_MAX_TCP_CLIENTS = 8
_TCP_OUTBOX = 64 * 1024
_RECONNECT_CALLS = 50  # tcp: a new connect every this many reads (the 50 Hz task: ~1 s)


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


class _TcpConn:
    """One connected socket, non-blocking, with a bounded outbox."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.sock.setblocking(False)
        self.outbox = bytearray()
        self.alive = True

    def read(self, max_bytes: int) -> bytes:
        try:
            data = self.sock.recv(max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self.alive = False
            return b""
        if not data:  # orderly shutdown by the peer
            self.alive = False
        return data

    def write(self, data: bytes, stats: LinkStats) -> None:
        if len(self.outbox) + len(data) > _TCP_OUTBOX:
            stats.tx_errors += 1  # the peer is not reading: drop this frame, never wait
            self.flush(stats)
            return
        self.outbox += data
        self.flush(stats)

    def flush(self, stats: LinkStats) -> None:
        while self.outbox and self.alive:
            try:
                n = self.sock.send(self.outbox)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.alive = False
                return
            stats.tx_bytes += n
            del self.outbox[:n]

    def close(self) -> None:
        self.alive = False
        self.sock.close()


class TcpClientTransport(Transport):
    """tcp:HOST:PORT: one connection to a server; while it is down, writes are dropped
    (counted) and a new connect is tried every ~1 s of telemetry ticks, without waiting."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.url = f"tcp:{host}:{port}"
        try:
            self.addr = (socket.gethostbyname(host), port)
        except OSError as e:
            raise LinkError(f"{self.url}: {e}") from None
        self.conn: _TcpConn | None = None
        self.connects = 0
        self._pending: socket.socket | None = None
        self._calls = 0
        self._connect()

    def _connect(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        err = s.connect_ex(self.addr)
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            s.close()
            return
        self._pending = s

    def _poll_connect(self) -> None:
        s = self._pending
        if s is None:
            return
        _, w, _ = select.select([], [s], [], 0)
        if not w:
            return
        self._pending = None
        if s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
            s.close()
            return
        self.conn = _TcpConn(s)
        self.connects += 1

    def _up(self) -> bool:
        if self.conn is not None and not self.conn.alive:
            self.conn.close()
            self.conn = None
        if self.conn is None:
            self._poll_connect()
            if self.conn is None and self._pending is None and self._calls % _RECONNECT_CALLS == 0:
                self._connect()
                self._poll_connect()
        return self.conn is not None

    def read(self, max_bytes: int) -> bytes:
        self._calls += 1
        if not self._up():
            return b""
        data = self.conn.read(max_bytes)
        self.stats.rx_bytes += len(data)
        return data

    def write(self, data: bytes) -> None:
        if not self._up():
            self.stats.tx_errors += 1
            return
        self.conn.write(data, self.stats)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        if self._pending is not None:
            self._pending.close()


class TcpServerTransport(Transport):
    """tcpin:HOST:PORT: listens; every connected client (up to 8) gets what we write, and
    what any of them sends is read. A new client is accepted at the next read."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.url = f"tcpin:{host}:{port}"
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind((host, port))
            self.server.listen(_MAX_TCP_CLIENTS)
        except OSError as e:
            self.server.close()
            raise LinkError(f"{self.url}: {e.strerror or e}") from None
        self.server.setblocking(False)
        self.clients: list[_TcpConn] = []

    @property
    def local_port(self) -> int:
        return self.server.getsockname()[1]

    def _accept(self) -> None:
        while True:
            try:
                s, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(self.clients) >= _MAX_TCP_CLIENTS:
                s.close()
                continue
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients.append(_TcpConn(s))

    def read(self, max_bytes: int) -> bytes:
        self._accept()
        out = bytearray()
        for c in self.clients:
            if len(out) < max_bytes:
                out += c.read(max_bytes - len(out))
        self._drop_dead()
        self.stats.rx_bytes += len(out)
        return bytes(out)

    def write(self, data: bytes) -> None:
        for c in self.clients:
            c.write(data, self.stats)
        self._drop_dead()

    def _drop_dead(self) -> None:
        for c in [c for c in self.clients if not c.alive]:
            c.close()
            self.clients.remove(c)

    def close(self) -> None:
        for c in self.clients:
            c.close()
        self.server.close()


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
    if kind in ("tcp", "tcpin"):
        host, _, port = rest.rpartition(":")
        lo = 0 if kind == "tcpin" else 1  # tcpin:HOST:0 listens on an ephemeral port
        if not host or not port.isdigit() or not lo <= int(port) < 65536:
            raise LinkError(f"bad TCP link {url!r}: expected {kind}:HOST:PORT")
        if kind == "tcp":
            return TcpClientTransport(host, int(port))
        return TcpServerTransport(host, int(port))
    dev = rest if kind == "serial" else url
    sep = "," if "," in dev else ":"  # pymavlink writes /dev/ttyX,BAUD
    device, _, baud = dev.rpartition(sep)
    if device.startswith("/dev/") or kind == "serial":
        if not device or not baud.isdigit():
            raise LinkError(f"bad serial link {url!r}: expected /dev/NAME:BAUD or /dev/NAME,BAUD")
        return SerialTransport(device, int(baud))
    raise LinkError(
        f"unknown link {url!r}: use udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT or /dev/NAME:BAUD"
    )
