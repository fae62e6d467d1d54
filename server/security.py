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
import json
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from starlette.exceptions import HTTPException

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


# -- limits --------------------------------------------------------------------------------------------
DEFAULT_MAX_BODY_BYTES = 1 << 20  # 1 MiB: the largest body the API needs (detector settings) is < 1 kB
DOCS_PATHS = ("/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json")


@dataclass(frozen=True)
class Limits:
    """What one client may send: request body bytes, and on /ws/live message size, rate and backlog."""

    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    ws_max_message_bytes: int = 4096     # the live socket expects nothing but small control messages
    ws_max_messages_per_s: float = 20.0  # token bucket: this rate ...
    ws_burst: int = 40                   # ... with this burst; beyond it the socket is closed (1008)
    ws_queue: int = 8                    # messages waiting for a slow client; the oldest is dropped


class BodyTooLarge(HTTPException):
    """A request body exceeded the limit while it streamed in (an HTTPException, so that FastAPI's
    body parsing passes it on as a 413 instead of wrapping it in a 400)."""

    def __init__(self, max_bytes: int):
        # Connection: close -- uvicorn then closes the socket instead of draining the rest of the body
        super().__init__(413, f"request body larger than {max_bytes} bytes", headers={"Connection": "close"})


class BodyLimit:
    """ASGI middleware: a request body over ``max_bytes`` is refused (413) before it is read.

    A declared ``Content-Length`` over the limit is refused at once, without reading a byte of the
    body; a chunked (or lying) body is counted as it streams and refused at the first byte over
    the limit.  ``refused`` counts both.
    """

    def __init__(self, app: Any, max_bytes: int = DEFAULT_MAX_BODY_BYTES):
        self.app = app
        self.max_bytes = int(max_bytes)
        self.refused = 0

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None:
            try:
                n = int(declared)
            except ValueError:
                await _plain_response(send, 400, "Content-Length is not a number")
                return
            if n > self.max_bytes:
                self.refused += 1
                await _plain_response(send, 413, self._message())
                return
        seen = 0
        started = False

        async def counted_receive() -> dict:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    self.refused += 1
                    raise BodyTooLarge(self.max_bytes)
            return dict(msg)

        async def tracked_send(msg: dict) -> None:
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except BodyTooLarge:
            if not started:
                await _plain_response(send, 413, self._message())

    def _message(self) -> str:
        return f"request body larger than {self.max_bytes} bytes"


async def _plain_response(send: Callable, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class TokenBucket:
    """``rate`` events per second with ``burst`` in hand; ``take()`` is False once they are spent."""

    def __init__(self, rate: float, burst: int, now: float):
        self.rate, self.burst = float(rate), float(burst)
        self.tokens, self.t = float(burst), now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True
