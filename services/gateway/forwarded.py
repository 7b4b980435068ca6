"""Where a request came from: the client's address and whether it arrived over HTTPS.

The socket peer is the client, unless the peer is one of the trusted proxies (`trusted_proxies`: IP addresses
and CIDR networks). Then `X-Forwarded-For` names the client: the right-most address in the chain that is not
itself a trusted proxy. Each proxy appends the address it saw, so everything left of that entry is whatever the
client chose to write and is never believed. `X-Forwarded-Proto` is believed from a trusted proxy only.

GatewayMiddleware resolves the origin once per request and keeps it in the scope; `origin_of(request)` reads
it back (the login rate limit, the cookie's Secure flag, the access log, /metrics).
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable
from dataclasses import dataclass

from starlette.requests import HTTPConnection
from starlette.types import Scope

Network = ipaddress.IPv4Network | ipaddress.IPv6Network
Address = ipaddress.IPv4Address | ipaddress.IPv6Address
_SCOPE_KEY = "vpr.origin"


def parse_networks(entries: Iterable[str]) -> tuple[Network, ...]:
    """IP addresses or CIDR networks; ValueError naming the first entry that is neither."""
    networks = []
    for entry in entries:
        try:
            networks.append(ipaddress.ip_network(entry.strip(), strict=False))
        except ValueError:
            raise ValueError(f"{entry.strip()!r} is not an IP address or CIDR network (e.g. 10.0.0.0/8, ::1)") from None
    return tuple(networks)


def parse_address(text: str) -> Address | None:
    """An address as a proxy writes it (`203.0.113.5`, `203.0.113.5:4711`, `[2001:db8::1]:443`), or None."""
    text = text.strip()
    if text.startswith("[") and "]" in text:
        text = text[1 : text.index("]")]
    elif text.count(":") == 1:
        text = text.split(":", 1)[0]
    try:
        address = ipaddress.ip_address(text)
    except ValueError:
        return None
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped  # ::ffff:10.0.0.1 is 10.0.0.1, in the trusted list and in the limits
    return address


@dataclass(frozen=True)
class Origin:
    client: str  # the client's address (or the ASGI server's name for it when it is not an IP, e.g. "testclient")
    peer: str | None  # the socket peer, which differs from client behind a trusted proxy
    https: bool
    forwarded: bool  # the request carried X-Forwarded-For or Forwarded: it came through some proxy

    @property
    def is_loopback(self) -> bool:
        address = parse_address(self.client)
        return address is not None and address.is_loopback


def _headers(scope: Scope, name: bytes) -> list[str]:
    return [value.decode("latin-1") for key, value in scope.get("headers", ()) if key == name]


class TrustedProxies:
    def __init__(self, networks: Iterable[Network] = ()):
        self.networks = tuple(networks)

    def trusts(self, address: Address | None) -> bool:
        return address is not None and any(address in network for network in self.networks)

    def origin(self, scope: Scope) -> Origin:
        peer = scope["client"][0] if scope.get("client") else None
        https = scope.get("scheme") == "https"
        forwarded_for = _headers(scope, b"x-forwarded-for")
        forwarded = bool(forwarded_for or _headers(scope, b"forwarded"))
        peer_address = parse_address(peer) if peer else None
        if not self.trusts(peer_address):
            return Origin(str(peer_address or peer or "unknown"), peer, https, forwarded)
        client = peer_address
        hops = [hop for header in forwarded_for for hop in header.split(",")]
        for hop in reversed(hops):
            address = parse_address(hop)
            if address is None:  # not an address: the nearest trusted hop is all we know
                break
            client = address
            if not self.trusts(address):
                break
        protos = [p.strip().lower() for header in _headers(scope, b"x-forwarded-proto") for p in header.split(",")]
        if protos and protos[-1]:
            https = protos[-1] == "https"  # what the nearest proxy says it was asked with
        return Origin(str(client), peer, https, forwarded)


def resolve_origin(scope: Scope, proxies: TrustedProxies) -> Origin:
    scope[_SCOPE_KEY] = origin = proxies.origin(scope)
    return origin


def origin_of(connection: HTTPConnection) -> Origin:
    """The origin GatewayMiddleware resolved (resolved here, untrusting, for an app without the middleware)."""
    origin = connection.scope.get(_SCOPE_KEY)
    return origin if origin is not None else TrustedProxies().origin(connection.scope)


def rate_limit_client(origin: Origin) -> str:
    """The client as the login limit counts it: an IPv6 client by its /64 (one subscriber's usual allocation,
    which would otherwise hand an attacker 2^64 fresh limits), any other by its address."""
    address = parse_address(origin.client)
    if isinstance(address, ipaddress.IPv6Address):
        return str(ipaddress.ip_network(f"{address}/64", strict=False))
    return origin.client
