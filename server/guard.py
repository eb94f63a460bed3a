"""Who may drive the simulator: a guard in front of every HTTP request.

A page on any web site can send simple requests (a form post, text/plain) to a server on
the visitor's own machine, and a DNS name rebound to 127.0.0.1 makes the browser treat
our server as that site. So:
- the Host header must name this server (loopback names, the address it listens on, or
  one allowed in settings): a rebound name is refused (400);
- a state-changing request (anything but GET, HEAD, OPTIONS) must say it is JSON, which a
  page elsewhere cannot send without a CORS preflight that we never grant (415), and if it
  names an Origin, that origin must be this server's page or scene (403);
- with a token set (FORMATION_SIM_TOKEN, for `serve --host 0.0.0.0`), every request must
  carry it: as `?token=` (the page's link, which then sets a cookie), the cookie, or an
  `Authorization: Bearer` header (401).
The scene's websocket gets the same Host, Origin and token checks (`handshake_refusal`).
"""

from __future__ import annotations

import hmac
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from http import HTTPStatus
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from server.settings import Settings

LOOPBACK = {"127.0.0.1", "localhost", "::1"}
COOKIE = "formation_sim_token"
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}
MAX_MESSAGE = 1 << 20
"""Bytes of one message a page may send the scene's websocket (a larger one closes it, 1009)."""


def allowed_hosts(settings: Settings) -> set[str]:
    extra = {h.strip().lower() for h in settings.allowed_hosts.split(",") if h.strip()}
    return LOOPBACK | {settings.host.lower()} | extra


def hostname(value: str) -> str | None:
    """The host part of a Host header or an origin's netloc, without port or brackets;
    None if it is malformed (`[::1`: urlsplit raises, and the guard once answered 500; a
    port `abc` or 99999 was let through as the bare host)."""
    try:
        parts = urlsplit(f"//{value}")
        parts.port  # noqa: B018 - raises ValueError for a port that is not one
        return (parts.hostname or "").lower()
    except ValueError:
        return None


def origin_parts(origin: str) -> tuple[str, int] | None:
    """An Origin header's host and port (80 if none), or None if it is malformed
    (`http://127.0.0.1:abc`, `:99999`: reading the port raised, and the guard answered 500)."""
    try:
        parts = urlsplit(origin)
        return (parts.hostname or "").lower(), parts.port or 80
    except ValueError:
        return None


def is_json(content_type: str) -> bool:
    """Whether a Content-Type names JSON: the media type, any case, parameters aside
    (`Application/JSON` was refused and `application/jsonx` let through)."""
    return content_type.split(";", 1)[0].strip().lower() == "application/json"


def token_of(headers: Mapping[str, str], query: str) -> str | None:
    """The token a request carries, if any (query, cookie or bearer header)."""
    found = parse_qs(query).get("token")
    if found:
        return found[0]
    cookie = SimpleCookie(headers.get("cookie", ""))
    if COOKIE in cookie:
        return cookie[COOKIE].value
    auth = headers.get("authorization", "")
    return auth[7:] if auth.lower().startswith("bearer ") else None


def refusal(
    settings: Settings, method: str, headers: Mapping[str, str], query: str, api: bool
) -> tuple[int, str] | None:
    """Why a request is refused (status, message), or None. headers: lower-case names."""
    hosts = allowed_hosts(settings)
    host = hostname(headers.get("host", ""))
    if host is None:
        return 400, "malformed Host header"
    if "*" not in hosts and host not in hosts:
        return 400, "unknown Host: add it to FORMATION_SIM_ALLOWED_HOSTS to serve it"
    origin = headers.get("origin")
    if origin is not None and method not in SAFE_METHODS:
        parts = origin_parts(origin)
        ports = {settings.port, settings.viser_port}
        if parts is None or ("*" not in hosts and parts[0] not in hosts) or parts[1] not in ports:
            return 403, f"requests from {origin} may not control this simulator"
    if api and method not in SAFE_METHODS and not is_json(headers.get("content-type", "")):
        return 415, "state-changing requests must be JSON (Content-Type: application/json)"
    if settings.token:
        given = token_of(headers, query)
        if given is None or not hmac.compare_digest(given.encode(), settings.token.encode()):
            return 401, "this simulator needs its token: open the link `formation-sim serve` printed"
    return None


def handshake_refusal(settings: Settings, headers: Mapping[str, str], query: str) -> str | None:
    """Why the scene's websocket handshake is refused, or None: the same Host and token
    rules, and any Origin must be one of this server's."""
    reason = refusal(settings, "POST" if "origin" in headers else "GET", headers, query, api=False)
    return None if reason is None else reason[1]


class Guard:
    """ASGI middleware applying `refusal` to every HTTP request; says no page may frame
    ours, and sets the token cookie when the token came in the query (the page's link)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        query = scope.get("query_string", b"").decode("latin-1")
        api = scope["path"].startswith("/api/")
        reason = refusal(self.settings, scope["method"], headers, query, api)
        if reason is not None:
            await JSONResponse({"detail": reason[1]}, status_code=reason[0])(scope, receive, send)
            return
        cookie = None
        if self.settings.token and "token" in parse_qs(query):
            cookie = f"{COOKIE}={self.settings.token}; Path=/; HttpOnly; SameSite=Strict".encode()

        async def with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                # No page elsewhere may frame ours: a framed page's buttons (a link's "Load
                # it") could be clicked through a decoy.
                extra = [(b"x-frame-options", b"DENY"), (b"content-security-policy", b"frame-ancestors 'none'")]
                if cookie:
                    extra.append((b"set-cookie", cookie))
                message["headers"] = [*message.get("headers", []), *extra]
            await send(message)

        await self.app(scope, receive, with_headers)


@contextmanager
def guarded_handshakes(settings: Settings) -> Iterator[None]:
    """While viser's server starts inside this block, its handshakes (the scene's page and
    websocket) pass `handshake_refusal` first, and its messages are bounded (MAX_MESSAGE).
    viser (pinned) builds its server with websockets' `serve` and a `process_request` of
    its own, which runs after ours."""
    import websockets.asyncio.server as ws

    original = ws.serve

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def checked(connection: Any, request: Any) -> Any:
            headers = {k.lower(): v for k, v in request.headers.raw_items()}
            reason = handshake_refusal(settings, headers, urlsplit(request.path).query)
            if reason is not None:
                return connection.respond(HTTPStatus.FORBIDDEN, reason + "\n")
            return process_request(connection, request) if process_request is not None else None

        # viser takes messages of up to 50 MB; a page sends camera poses, clicks and GUI
        # values, and 45 MB values sent to a text box were stored and sent to every new tab.
        kwargs["max_size"] = MAX_MESSAGE
        return original(handler, *args, process_request=checked, **kwargs)

    ws.serve = serve
    try:
        yield
    finally:
        ws.serve = original
