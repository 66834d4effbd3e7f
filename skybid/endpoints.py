"""Endpoint URLs, parsed up front: ``udpin://host:port``, ``udpout://host:port``, ``tcp://host:port``
(client), ``tcpin://host:port`` (server) and ``serial:///dev/ttyX:baud``. Anything else is a clear error."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class EndpointError(ValueError):
    """A connection string that skybid cannot use."""


class Scheme(enum.Enum):
    UDP_IN = "udpin"
    UDP_OUT = "udpout"
    TCP = "tcp"
    TCP_IN = "tcpin"
    SERIAL = "serial"


@dataclass(frozen=True, slots=True)
class Endpoint:
    scheme: Scheme
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def url(self) -> str:
        if self.scheme is Scheme.SERIAL:
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme.value}://{self.host}:{self.port}"


_ALIASES = {"tcpout": Scheme.TCP, "tcp": Scheme.TCP, "tcpin": Scheme.TCP_IN,
            "udpin": Scheme.UDP_IN, "udpout": Scheme.UDP_OUT, "serial": Scheme.SERIAL}


def parse_endpoint(url: str) -> Endpoint:
    """Parse a connection string.

    Raises
    ------
    EndpointError
        With a message naming the string and what is wrong with it.
    """
    if "://" not in url:
        raise EndpointError(
            f"bad endpoint {url!r}: expected udpin://host:port, udpout://host:port, tcp://host:port, "
            "tcpin://host:port or serial:///dev/ttyX:baud"
        )
    name, rest = url.split("://", 1)
    scheme = _ALIASES.get(name.lower())
    if scheme is None:
        raise EndpointError(f"bad endpoint {url!r}: unknown scheme {name!r} (use udpin, udpout, tcp, tcpin, serial)")
    if ":" not in rest:
        raise EndpointError(f"bad endpoint {url!r}: missing ':port' (or ':baud' for serial)")
    head, tail = rest.rsplit(":", 1)
    # Plain ASCII digits only: int() would also take " 14550", "+14550", "14_550" and non-ASCII digits.
    if not (tail.isascii() and tail.isdigit()):
        raise EndpointError(f"bad endpoint {url!r}: {tail!r} is not a number")
    number = int(tail)
    if scheme is Scheme.SERIAL:
        if not head.startswith("/") or number <= 0:
            raise EndpointError(f"bad endpoint {url!r}: expected serial:///dev/ttyX:baud")
        return Endpoint(scheme, device=head, baud=number)
    if not 0 <= number <= 65535:
        raise EndpointError(f"bad endpoint {url!r}: port {number} out of range")
    host = head.strip("[]") or "127.0.0.1"
    return Endpoint(scheme, host=host, port=number)

