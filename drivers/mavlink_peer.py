"""A UDP link that only its peer can talk to.

pymavlink's UDP links accept datagrams from anyone: ``udpout:`` sends from a socket bound to
0.0.0.0 at an ephemeral port and parses whatever arrives there; ``udpin:`` adds every sender to
its clients, parses what it sends and answers it too. On an unsigned link (loopback, by
default) a stranger's heartbeat was taken as the autopilot's (issue 18). Here:

- ``udpout:HOST:PORT``: the socket is bound to the address of the interface HOST is reached
  through (loopback for 127.0.0.1, not every interface) and connected to HOST:PORT, so the
  kernel delivers only the peer's datagrams;
- ``udpin:`` (a listening link, whose peer is not known in advance): once ``pin()`` is called
  with the peer that was accepted (the autopilot's first heartbeat, or the GCS's), the socket
  is connected to it and the client list cut to it; datagrams from anyone else are dropped by
  the kernel from then on. Before that the first sender is whoever comes first: signing is the
  protection there.

TCP links are one connection to one peer already; serial links have no strangers.
"""

from __future__ import annotations

import socket


class _RecordingSocket:
    """The UDP socket of a pymavlink link, recording the sender of the last datagram read (a
    socket.socket takes no new attributes, hence the wrapper)."""

    def __init__(self, sock: socket.socket):
        self._sock = sock
        self.last_from = None

    def recvfrom(self, n):
        data, addr = self._sock.recvfrom(n)
        self.last_from = addr
        return data, addr

    def __getattr__(self, name):
        return getattr(self._sock, name)


def _udp_socket(conn):
    port = getattr(conn, "port", None)
    sock = port._sock if isinstance(port, _RecordingSocket) else port
    return sock if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM else None


def restrict_to_peer(conn, endpoint) -> None:
    """Right after the link is opened (nothing sent yet): an outgoing UDP link bound to the
    interface its peer is reached through and connected to the peer; a listening one records
    who sends, for ``pin``."""
    sock = _udp_socket(conn)
    if sock is None or endpoint.transport != "udp" or endpoint.broadcast:
        return
    if endpoint.listens:
        conn.port = _RecordingSocket(sock)
        return
    peer = socket.getaddrinfo(endpoint.host, endpoint.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect(peer)                      # no packet: the kernel only picks the route
        local = probe.getsockname()[0]
    sock.bind((local, 0))
    sock.connect(peer)


def pin(conn) -> tuple | None:
    """A listening UDP link: from now on only the sender of the datagram just read (the peer
    just accepted) is heard and answered. Returns that address (None: nothing to pin)."""
    port = getattr(conn, "port", None)
    if not isinstance(port, _RecordingSocket) or port.last_from is None:
        return None
    addr = port.last_from
    port._sock.connect(addr)
    if hasattr(conn, "clients"):
        conn.clients = {addr}
        conn.clients_last_alive = {addr: conn.clients_last_alive.get(addr, 0.0)}
    conn.port = port._sock                       # pinned: no more recording needed
    return addr
