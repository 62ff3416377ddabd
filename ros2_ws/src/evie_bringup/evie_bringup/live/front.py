"""Both names of the Foxglove WebSocket protocol on one port: a subprotocol-negotiating front
for the SDK's server (ROS-free).

The protocol is offered under two subprotocol names: ``foxglove.websocket.v1`` (the
reference client ``@foxglove/ws-protocol``, Lichtblick before 1.22, PlotJuggler,
foxglove_bridge 0.8) and ``foxglove.sdk.v1`` (foxglove_bridge 3.x, the current Foxglove app).
Foxglove's stance is that they are, for now, the same protocol under two names. The SDK's
server (foxglove-sdk 0.30) answers only ``foxglove.sdk.v1`` and refuses every other handshake
with HTTP 400; it has no option to accept a second name (its ``handshake.rs`` compares the
offered names with one constant). So the SDK listens on a free loopback port and this front
owns the public one: it reads each client's HTTP upgrade request, and when the client offers
only the old name it asks the SDK for the new one and answers the client with the name the
client offered. A client that offers ``foxglove.sdk.v1`` (alone or with the other), or
neither, is passed through unchanged, so the SDK chooses, or refuses, exactly as without the
front. After the handshake the front copies bytes both ways, untouched: the SDK speaks the
protocol, the front never parses a frame.

The copy costs one extra loopback hop per write of the server: two threads a connection,
each a blocking ``recv_into`` / ``sendall`` that holds the GIL for a few microseconds
(benchmarks/bench_live.py measures it). A client that does not read blocks only its own
copying thread; the SDK behind it sees a full socket and drops that client's oldest
messages, as it would without the front.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

__all__ = ["LEGACY_SUBPROTOCOL", "SDK_SUBPROTOCOL", "SubprotocolFront", "negotiate",
           "offered_subprotocols", "rewrite_request", "rewrite_response"]

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
_HEADER = b"sec-websocket-protocol"
_END = b"\r\n\r\n"
#: [bytes] An HTTP request or response head longer than this is not a WebSocket handshake.
MAX_HEAD = 65536
#: [s] How long a client (or the SDK) may take to send its whole handshake head.
HANDSHAKE_TIMEOUT = 10.0
_CHUNK = 65536


def _header_lines(head: bytes) -> list[bytes]:
    return head[:-len(_END)].split(b"\r\n") if head.endswith(_END) else head.split(b"\r\n")


def offered_subprotocols(head: bytes) -> list[str]:
    """The subprotocol names of every ``Sec-WebSocket-Protocol`` header of an HTTP head, in
    the order offered."""
    names = []
    for line in _header_lines(head)[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == _HEADER:
            names += [v.strip().decode("latin-1") for v in value.split(b",") if v.strip()]
    return names


def negotiate(offered: list[str]) -> str | None:
    """The subprotocol to answer a client offering ``offered``: ``foxglove.sdk.v1`` if it is
    offered, else ``foxglove.websocket.v1`` if that is, else None."""
    for name in (SDK_SUBPROTOCOL, LEGACY_SUBPROTOCOL):
        if name in offered:
            return name
    return None


def _with_subprotocol(head: bytes, name: str) -> bytes:
    """``head`` with its Sec-WebSocket-Protocol headers replaced by one naming ``name``,
    where the first of them was (after the request or status line if there was none)."""
    lines, at = [], None
    for line in _header_lines(head):
        if line.partition(b":")[0].strip().lower() == _HEADER:
            at = len(lines) if at is None else at
        else:
            lines.append(line)
    lines.insert(1 if at is None else at, b"Sec-WebSocket-Protocol: " + name.encode("latin-1"))
    return b"\r\n".join(lines) + _END


def rewrite_request(head: bytes) -> tuple[bytes, str | None]:
    """The request head to send the SDK, and the subprotocol to answer the client with in
    place of the SDK's (None: pass the SDK's answer through unchanged).

    Only a client that offers ``foxglove.websocket.v1`` and not ``foxglove.sdk.v1`` is
    rewritten; every other request goes to the SDK as it came.
    """
    if negotiate(offered_subprotocols(head)) != LEGACY_SUBPROTOCOL:
        return head, None
    return _with_subprotocol(head, SDK_SUBPROTOCOL), LEGACY_SUBPROTOCOL


def rewrite_response(head: bytes, answer: str) -> bytes:
    """The SDK's response head for a client that asked for ``answer``: a successful upgrade
    (101) names ``answer``; any other response (the SDK's refusal) is passed unchanged."""
    status = _header_lines(head)[0].split(b" ")
    if len(status) < 2 or status[1] != b"101":
        return head
    return _with_subprotocol(head, answer)


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """(HTTP head up to and with its blank line, the bytes read after it); raises
    ConnectionError if the peer closes first or the head exceeds MAX_HEAD."""
    data = b""
    while (end := data.find(_END)) < 0:
        if len(data) > MAX_HEAD:
            raise ConnectionError("handshake head too long")
        chunk = sock.recv(_CHUNK)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        data += chunk
    end += len(_END)
    return data[:end], data[end:]


def _copy(src: socket.socket, dst: socket.socket) -> None:
    """Copy ``src`` to ``dst`` until ``src`` ends or either fails; then end ``dst``'s
    sending side, so the end of one direction reaches the other peer."""
    buf = bytearray(_CHUNK)
    view = memoryview(buf)
    try:
        while n := src.recv_into(buf):
            dst.sendall(view[:n])
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)


class SubprotocolFront:
    """Listens on ``host:port`` and hands every connection to the SDK's server on
    ``127.0.0.1:backend_port``, negotiating the subprotocol on its behalf (module docstring).

    Parameters
    ----------
    host : str
        Interface to listen on.
    port : int
        TCP port; 0 takes a free one (``self.port`` says which).
    backend_port : int
        The SDK server's loopback port.

    Raises
    ------
    OSError
        If ``host:port`` cannot be bound (``errno.EADDRINUSE``: the port is taken).
    """

    def __init__(self, host: str, port: int, backend_port: int) -> None:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        self._listener = socket.create_server((host, port), family=family)
        self.port = self._listener.getsockname()[1]
        self._backend = ("127.0.0.1", backend_port)
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()  # every socket of a live connection
        self._closed = False
        self._accepting = threading.Thread(target=self._accept, name="live-front", daemon=True)
        self._accepting.start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                if self._closed:
                    return
                time.sleep(0.05)  # out of descriptors, or a connection reset before accept
                continue
            threading.Thread(target=self._serve, args=(client,), name="live-front-conn",
                             daemon=True).start()

    def _track(self, sock: socket.socket) -> bool:
        with self._lock:
            if self._closed:
                return False
            self._open.add(sock)
            return True

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            if not self._track(client):
                return
            client.settimeout(HANDSHAKE_TIMEOUT)
            head, rest = _read_head(client)
            request, answer = rewrite_request(head)
            backend = socket.create_connection(self._backend, timeout=HANDSHAKE_TIMEOUT)
            if not self._track(backend):
                return
            backend.sendall(request + rest)
            head, rest = _read_head(backend)
            client.sendall((rewrite_response(head, answer) if answer else head) + rest)
            for sock in (client, backend):  # frames are small: send each at once
                sock.settimeout(None)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            back = threading.Thread(target=_copy, args=(backend, client),
                                    name="live-front-out", daemon=True)
            back.start()
            _copy(client, backend)
            back.join()
        except OSError:  # timeouts and resets included: this connection ends, nothing else
            pass
        finally:
            for sock in (client, backend):
                if sock is not None:
                    with self._lock:
                        self._open.discard(sock)
                    sock.close()

    def close(self) -> None:
        """Stop listening and end every connection (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            socks = list(self._open)
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept()
        self._listener.close()
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self._accepting.join(timeout=5.0)
