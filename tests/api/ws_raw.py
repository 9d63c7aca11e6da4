"""A raw WebSocket client socket for the stream tests: the handshake done, nothing read after it,
so a test decides whether (and how slowly) the client ever reads."""

from __future__ import annotations

import base64
import os
import socket


def raw_ws_socket(port: int, query: str = "", rcvbuf: int | None = None, suit: str = "s1") -> socket.socket:
    """A client of ``/api/v1/suits/{suit}/stream`` on ``127.0.0.1:port`` after the handshake
    (``rcvbuf``: its kernel receive buffer, e.g. 4096 for a client that never reads)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /api/v1/suits/{suit}/stream{query} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                  f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock
