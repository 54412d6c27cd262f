"""One reading of pymavlink connection URLs for every command: which way the link goes (does it
bind a local address and wait, or reach out), to which host and port, and whether its traffic
stays on this machine (or on a serial cable).

pymavlink decides by prefix (mavutil.mavlink_connection): ``tcp:`` connects, ``tcpin:`` binds
and listens, ``udpin:`` listens, ``udpout:`` sends, ``udpbcast:`` broadcasts, ``udp:`` *listens*
(an alias of udpin), and a bare ``HOST:PORT`` listens on HOST too; a name without a colon is a
serial port. Whether a host is this machine is judged on the address, never on how it is
spelled: ``127.0.0.1.nip.io`` and ``127.attacker.example`` are other machines reached by a DNS
lookup. A name is loopback only when it is ``localhost`` and every address it resolves to is.
The other pymavlink transports (websockets, multicast, unix sockets, log files) are not used by
hippoloc and are refused in one line rather than guessed at.
"""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import dataclass

from ..errors import HippolocError

# prefix -> (transport, listens)
PREFIXES = {
    "tcp:": ("tcp", False),
    "tcpin:": ("tcp", True),
    "udpin:": ("udp", True),
    "udpout:": ("udp", False),
    "udpbcast:": ("udp", False),
    "udp:": ("udp", True),
}
UNSUPPORTED = ("uds:", "unix:", "ws:", "wss:", "wsserver:", "mcast:", "csv:")


@dataclass(frozen=True)
class MavlinkEndpoint:
    url: str
    transport: str           # "serial", "udp" or "tcp"
    listens: bool            # binds a local address and waits for a peer
    host: str | None = None
    port: int | None = None
    broadcast: bool = False

    @property
    def local(self) -> bool:
        """The traffic stays on this machine (loopback) or on a cable (serial)."""
        if self.transport == "serial":
            return True
        return not self.broadcast and host_is_loopback(self.host)


def host_is_loopback(host: str | None) -> bool:
    """An address in 127.0.0.0/8 or ::1, or ``localhost`` resolving to loopback only."""
    if not host:
        return False                       # "" binds every interface
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if host.lower() != "localhost":
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    addresses = {info[4][0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)


def parse_mavlink_url(url: str) -> MavlinkEndpoint:
    """The endpoint ``url`` names, as pymavlink will open it; one clear error for a URL
    pymavlink would misread or hippoloc does not use."""
    if not isinstance(url, str) or not url.strip():
        raise HippolocError("MAVLink URL is empty")
    if any(ord(ch) < 32 for ch in url):
        raise HippolocError(f"MAVLink URL {url!r} contains control characters")
    lowered = url.lower()
    if lowered.startswith(UNSUPPORTED):
        raise HippolocError(f"MAVLink URL {url!r}: hippoloc links by serial, udpin/udpout/udp/"
                            "udpbcast or tcp/tcpin only")
    for prefix, (transport, listens) in PREFIXES.items():
        if lowered.startswith(prefix):
            host, port = _host_port(url, url[len(prefix):])
            return MavlinkEndpoint(url, transport, listens, host, port, broadcast=prefix == "udpbcast:")
    if url.startswith("/dev/") or url.upper().startswith("COM") or ":" not in url:
        return MavlinkEndpoint(url, "serial", False)
    # a bare HOST:PORT: pymavlink opens it as UDP and listens on HOST
    host, port = _host_port(url, url)
    return MavlinkEndpoint(url, "udp", True, host, port)


def _host_port(url: str, rest: str) -> tuple[str, int]:
    parts = rest.split(":")
    if len(parts) != 2 or not parts[1].strip():
        raise HippolocError(f"MAVLink URL {url!r}: expected HOST:PORT after the prefix "
                            "(pymavlink takes no IPv6 literals)")
    host, port_text = parts[0].strip(), parts[1].strip()
    try:
        port = int(port_text)
    except ValueError:
        raise HippolocError(f"MAVLink URL {url!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise HippolocError(f"MAVLink URL {url!r}: port {port} is outside 1-65535")
    return host, port


def check_listen(url: str, allow_remote_listen: bool = False, flag: str = "--allow-remote-listen") -> MavlinkEndpoint:
    """The endpoint, or one error when it would bind an address other machines can reach."""
    ep = parse_mavlink_url(url)
    if ep.listens and not ep.local and not allow_remote_listen:
        where = ep.host or "every interface"
        raise HippolocError(f"refusing to listen on {url!r} ({where}), beyond this machine: listen "
                            f"on 127.0.0.1, or allow it with {flag}")
    return ep


def check_local(url: str, allow_remote: bool = False, flag: str = "--allow-remote-listen") -> MavlinkEndpoint:
    """The endpoint, or one error when its traffic would leave this machine at all (listening
    beyond loopback, sending to another host, broadcasting): for the test vehicle, which
    stands in for an autopilot and must not answer or reach anyone else unasked."""
    ep = check_listen(url, allow_remote, flag)
    if not ep.local and not allow_remote:
        what = "broadcast" if ep.broadcast else f"talk to {ep.host}"
        raise HippolocError(f"refusing to {what} over {url!r}, beyond this machine: use 127.0.0.1, "
                            f"or allow it with {flag}")
    return ep
