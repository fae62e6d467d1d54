"""Who may talk to the server: loopback binds are open, any other bind needs a bearer token.

The token travels as ``Authorization: Bearer T`` on every API call.  Browsers cannot set headers
on a WebSocket, so /ws/live also accepts the token as a subprotocol ``bearer.T`` (the way the
Kubernetes API does it); the dashboard reads the token from the URL fragment (``/#token=T``), which
never reaches the server's access log.

Without a token (loopback), a web page from another site open in the operator's browser could
still send requests to 127.0.0.1: :func:`cross_site` refuses any request whose ``Origin`` is not
the server itself (CSRF, cross-site WebSockets), and :func:`host_allowed` refuses a loopback
server reached under another host name (DNS rebinding).

Not here: applying the rules to requests (app.py does, in one middleware and one dependency).
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from dataclasses import dataclass
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "ip6-localhost")
WS_PROTOCOL_PREFIX = "bearer."


def is_loopback(host: str) -> bool:
    """True for a loopback name or address (localhost, 127.0.0.0/8, ::1; brackets allowed)."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def generate_token() -> str:
    """A fresh random bearer token (24 random bytes, URL-safe base64)."""
    return secrets.token_urlsafe(24)


@dataclass(frozen=True)
class TokenPolicy:
    """``token`` None means open access (allowed only on a loopback bind)."""

    token: str | None

    @classmethod
    def for_bind(cls, host: str, token: str | None) -> tuple[TokenPolicy, bool]:
        """The policy for a bind address and a given token; returns (policy, token_was_generated)."""
        if token:
            return cls(token), False
        if is_loopback(host):
            return cls(None), False
        return cls(generate_token()), True

    @property
    def required(self) -> bool:
        """True when requests must carry the token."""
        return self.token is not None

    def check_header(self, authorization: str | None) -> bool:
        """True when ``Authorization`` carries the right bearer token (always, without a token); constant-time
        compare.
        """
        if self.token is None:
            return True
        if not authorization:
            return False
        scheme, _, value = authorization.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), self.token.encode())

    def check_subprotocols(self, protocols: list[str]) -> str | None:
        """The offered subprotocol that carries the right token, or None."""
        if self.token is None:
            return None
        for proto in protocols:
            if proto.startswith(WS_PROTOCOL_PREFIX) and hmac.compare_digest(
                    proto[len(WS_PROTOCOL_PREFIX):].encode(), self.token.encode()):
                return proto
        return None


def _split_host(value: str) -> str:
    """'host:port' or '[v6]:port' -> host (lower case, no brackets)."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def host_allowed(bind_host: str, host_header: str | None) -> bool:
    """A loopback server answers only to loopback host names; other binds to any name."""
    if not is_loopback(bind_host) or not host_header:
        return True
    return is_loopback(_split_host(host_header))


def cross_site(origin: str | None, host_header: str | None) -> bool:
    """True when the request comes from a page of another origin (browsers always send Origin then)."""
    if not origin:
        return False  # not a browser page (curl, Prometheus, scripts)
    if origin == "null" or not host_header:
        return True  # sandboxed or file:// pages
    return urlsplit(origin).netloc.lower() != host_header.strip().lower()
