"""TCP links (tcp:, tcpin:) on loopback and pymavlink's /dev/ttyX,BAUD form on a pty: bytes
both ways, reconnection, and writes that never wait on a peer that does not read."""

from __future__ import annotations

import os
import socket
import time

import pytest

from firmware_app.clock import perf_ns
from firmware_app.telemetry.links import LinkError, open_link


def _until(fn, timeout_s=3.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = fn()
        if v:
            return v
        time.sleep(0.005)
    return fn()


def test_tcpin_serves_every_client_both_ways():
    link = open_link("tcpin:127.0.0.1:0")
    try:
        a = socket.create_connection(("127.0.0.1", link.local_port), timeout=2)
        b = socket.create_connection(("127.0.0.1", link.local_port), timeout=2)
        _until(lambda: link.read(100) == b"" and len(link.clients) == 2)
        a.sendall(b"from a")
        assert _until(lambda: link.read(100)) == b"from a"
        link.write(b"to all")
        assert a.recv(100) == b"to all" and b.recv(100) == b"to all"
        a.close()
        _until(lambda: link.read(100) == b"" and len(link.clients) == 1)
        link.write(b"still b")
        assert b.recv(100) == b"still b"
        b.close()
    finally:
        link.close()


def test_tcp_client_talks_and_reconnects_when_the_server_comes_back():
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    srv.listen(1)
    link = open_link(f"tcp:127.0.0.1:{port}")
    try:
        conn, _ = srv.accept()
        link.write(b"hello")
        assert _until(lambda: link.conn is not None)
        link.write(b"hello")
        assert b"hello" in conn.recv(100)
        conn.sendall(b"ack")
        assert _until(lambda: link.read(100)) == b"ack"
        conn.close()  # the server drops us
        assert _until(lambda: link.read(100) == b"" and link.conn is None)
        link.write(b"lost")  # down: dropped and counted, not queued without bound
        assert link.stats.tx_errors >= 1
        conn2 = None
        srv.settimeout(0.01)
        for _ in range(400):  # the 50 Hz telemetry task calls read; it reconnects by itself
            link.read(100)
            try:
                conn2, _ = srv.accept()
                break
            except TimeoutError:
                pass
        assert conn2 is not None and _until(lambda: (link.read(1), link.conn)[1] is not None)
        link.write(b"again")
        assert b"again" in conn2.recv(100)
        assert link.connects == 2
        conn2.close()
    finally:
        link.close()
        srv.close()


def test_writes_never_wait_on_a_peer_that_does_not_read():
    link = open_link("tcpin:127.0.0.1:0")
    try:
        c = socket.create_connection(("127.0.0.1", link.local_port), timeout=2)
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        _until(lambda: link.read(1) == b"" and link.clients)
        frame = b"x" * 16384
        worst = 0
        for _ in range(3000):  # 48 MB at a peer that reads nothing: past any socket buffer
            t0 = perf_ns()
            link.write(frame)
            worst = max(worst, perf_ns() - t0)
        assert link.stats.tx_errors > 0  # the outbox filled: frames were dropped
        assert worst < 20_000_000  # never blocked (20 ms: a loaded CI machine)
        assert len(link.clients[0].outbox) <= 64 * 1024
        c.close()
    finally:
        link.close()


def test_pymavlink_serial_form_on_a_pty():
    pytest.importorskip("serial")
    master, slave = os.openpty()
    try:
        link = open_link(f"{os.ttyname(slave)},115200")
        assert link.url.endswith(",115200") or link.url.endswith(":115200")
        link.write(b"\xfd\x01ping")
        assert os.read(master, 100) == b"\xfd\x01ping"
        os.write(master, b"pong")
        assert _until(lambda: link.read(100)) == b"pong"
        link.close()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("url", ["tcp:nohost", "tcp:127.0.0.1:0", "tcpin:127.0.0.1:99999"])
def test_bad_tcp_urls_are_named(url):
    with pytest.raises(LinkError, match="TCP link"):
        open_link(url)
