"""A UDP link that only its peer can talk to.

pymavlink's UDP links accept datagrams from anyone: ``udpout:`` sends from a socket bound to
0.0.0.0 at an ephemeral port and parses whatever arrives there; ``udpin:`` adds every sender to
its clients, parses what it sends and answers it too. On an unsigned link (loopback, by
default) a stranger's heartbeat was taken as the autopilot's (issue 18). Here:

- ``udpout:HOST:PORT``: the socket is bound to the address of the interface HOST is reached
  through (loopback for 127.0.0.1, not every interface) and connected to HOST:PORT, so the
  kernel delivers only the peer's datagrams;
- ``udpin:`` (a listening link, whose peer is not known in advance): once ``pin()`` is called
  for the peer that was accepted (the autopilot's first heartbeat, or the GCS's), datagrams
  from anyone else are dropped and the client list is cut to it. A peer silent for
  REPIN_AFTER_S (a restarted client comes back from a new port) frees the link for the next
  one to be accepted. Before a pin, and after such a silence, whoever comes first is taken:
  signing is the protection there.

TCP links are one connection to one peer already; serial links have no strangers.
"""

from __future__ import annotations

import socket
import threading
import time


# How long a pinned peer may be silent before another may take its place: the ArduSub GCS
# failsafe's 5 s, after which the vehicle has given that peer up anyway.
REPIN_AFTER_S = 5.0


class _PeerSocket:
    """The UDP socket of a listening pymavlink link: records the sender of each datagram and,
    once pinned, drops those of anyone but the peer (a socket.socket takes no new attributes,
    hence the wrapper)."""

    def __init__(self, sock: socket.socket, repin_after_s: float = REPIN_AFTER_S):
        self._sock = sock
        self.repin_after_s = repin_after_s
        self.last_from = None
        self.peer = None
        self.heard = 0.0
        self.dropped = 0

    def recvfrom(self, n):
        while True:
            data, addr = self._sock.recvfrom(n)
            now = time.monotonic()
            if self.peer is not None and addr != self.peer:
                if now - self.heard <= self.repin_after_s:
                    self.dropped += 1
                    continue              # a stranger: not parsed, not answered
                self.peer = None          # the peer is gone: the next one accepted takes over
            if addr == self.peer:
                self.heard = now
            self.last_from = addr
            return data, addr

    def __getattr__(self, name):
        return getattr(self._sock, name)


def _udp_socket(conn):
    port = getattr(conn, "port", None)
    sock = port._sock if isinstance(port, _PeerSocket) else port
    return sock if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM else None


def restrict_to_peer(conn, endpoint, repin_after_s: float = REPIN_AFTER_S) -> None:
    """Right after the link is opened (nothing sent yet): an outgoing UDP link bound to the
    interface its peer is reached through and connected to the peer; a listening one records
    who sends, for ``pin``."""
    sock = _udp_socket(conn)
    if sock is None or endpoint.transport != "udp" or endpoint.broadcast:
        return
    if endpoint.listens:
        conn.port = _PeerSocket(sock, repin_after_s)
        return
    peer = socket.getaddrinfo(endpoint.host, endpoint.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect(peer)                      # no packet: the kernel only picks the route
        local = probe.getsockname()[0]
    sock.bind((local, 0))
    sock.connect(peer)                           # the kernel drops everyone else's datagrams


def pin(conn) -> tuple | None:
    """A listening UDP link: the sender of the datagram just read (the peer just accepted) is
    the only one heard and answered from now on (until it is silent for REPIN_AFTER_S). Returns
    that address (None: nothing to pin, or already pinned to it)."""
    port = getattr(conn, "port", None)
    if not isinstance(port, _PeerSocket) or port.last_from is None or port.peer == port.last_from:
        return None
    port.peer, port.heard = port.last_from, time.monotonic()
    if hasattr(conn, "clients"):
        conn.clients = {port.peer}
        conn.clients_last_alive = {port.peer: time.time()}
    return port.peer


class _SnapshotSet(set):
    """A set whose iteration runs over a copy taken under a lock that its changes take too:
    pymavlink's udpin connection adds each sender to ``clients`` in recv() while write() loops
    over it, and a reader thread beside a writer thread then raised "Set changed size during
    iteration" in the writer (vehicle-sim's stream thread died of it in the suite). A copy
    without the lock was not enough: the GIL can change hands while list() walks the set (the
    suite's race test found it once the adder yielded)."""

    def __init__(self, *args):
        super().__init__(*args)
        self._lock = threading.Lock()

    def __iter__(self):
        with self._lock:
            return iter(list(set.__iter__(self)))

    def add(self, item):
        with self._lock:
            set.add(self, item)

    def discard(self, item):
        with self._lock:
            set.discard(self, item)

    def remove(self, item):
        with self._lock:
            set.remove(self, item)

    def update(self, *others):
        with self._lock:
            set.update(self, *others)

    def clear(self):
        with self._lock:
            set.clear(self)


def thread_safe_clients(conn) -> None:
    """Make a pymavlink UDP server connection's client set safe for one reader and one writer
    thread (no-op for other connections)."""
    clients = getattr(conn, "clients", None)
    if isinstance(clients, set) and not isinstance(clients, _SnapshotSet):
        conn.clients = _SnapshotSet(clients)
