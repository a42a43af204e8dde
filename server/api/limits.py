"""The request gate: what every HTTP request must get past before its body is read.

* HEAD is answered as GET without the body, where GET is (not on event streams).
* Framing: a request with both ``Content-Length`` and ``Transfer-Encoding`` (the classic
  request-smuggling shape, and how a body once slipped past the cap) gets 400, and so does
  an unreadable ``Content-Length``.
* Size: a declared ``Content-Length`` over the cap gets 413 at once, and the bytes that
  actually arrive are counted whatever the headers say: past the cap, reading the body
  raises a 413 that the app's handler answers as JSON. (FastAPI's own
  ``max_body_size`` counts too, but replaces any answer to an over-long declared body with
  a plain-text 413, and the API promises JSON errors.)
* Text no database stores, and JSON too deep to parse (:mod:`.inputs`): 422 for a NUL in
  the query, the path or the token before the token is looked up; for one in the body (and
  400 for a body nested too deeply) once the body has come, before a route parses it.
* Authentication: an ``/api`` call (other than ``/api/health``) without a known bearer token
  gets 401 before a byte of its body is read; the principal found is handed to the
  :func:`~server.api.auth.principal` dependency, so the token is looked up once. Tokens
  once found are remembered by digest for ``cache_seconds`` (``ATIG_TOKEN_CACHE_SECONDS``),
  so a known token mostly costs no database query, and an admin token rotated by another
  process (restarted with a new ``ATIG_ADMIN_TOKEN``) stops working here within that time.

Every refusal is JSON ``{"detail": ...}``; the server then closes the connection (the
unread body is never drained).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable

from fastapi import HTTPException
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .auth import PRINCIPAL_SCOPE_KEY, Caller, digest
from .inputs import NUL_DETAIL, body_refusal, query_refusal

#: paths under /api that need no token
OPEN_API_PATHS = frozenset({"/api/health"})
#: paths under /api whose token may come in the body instead of a header: a page that closes
#: releases its query with navigator.sendBeacon, which cannot set headers; the route itself
#: authenticates that token (a request that does carry an Authorization header is checked here)
BODY_TOKEN_PATHS = re.compile(r"/api/queries/[0-9A-Za-z_-]{1,64}/release")
#: how many known tokens the gate remembers (all are forgotten when it is full)
KNOWN_TOKENS = 10_000


async def refuse(send: Send, code: int, detail: str,
                 headers: list[tuple[bytes, bytes]] | None = None) -> None:
    """Answer ``{"detail": detail}`` with ``code`` and ask the server to close the connection."""
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": code,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class RequestGate:
    """Pure ASGI middleware: framing, declared size and the bearer token, in that order.

    ``authenticate(token)`` (blocking; run in a worker thread) returns the token's
    :class:`Caller` or None.
    """

    def __init__(self, app: ASGIApp, max_bytes: int,
                 authenticate: Callable[[str], Caller | None],
                 cache_seconds: float = 5.0) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.authenticate = authenticate
        self.cache_seconds = cache_seconds
        #: token digest -> (its caller, when it was looked up)
        self._known: dict[str, tuple[Caller, float]] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if scope.get("method") == "HEAD" and not scope.get("path", "").endswith("/events"):
            # HEAD wherever GET is (an event stream's HEAD would hold the stream open)
            scope, send = {**scope, "method": "GET"}, _headers_only(send)
        lengths: list[bytes] = []
        encodings: list[bytes] = []
        authorization: bytes | None = None
        content_type: bytes | None = None
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                lengths.append(v)
            elif k == b"transfer-encoding":
                encodings.append(v)
            elif k == b"authorization" and authorization is None:
                authorization = v
            elif k == b"content-type" and content_type is None:
                content_type = v
        if lengths and encodings:
            await refuse(send, 400, "a request may carry Content-Length or Transfer-Encoding, "
                                    "not both")
            return
        if lengths:
            if len(set(lengths)) != 1 or not lengths[0].isdigit():
                await refuse(send, 400, "invalid Content-Length")
                return
            size = int(lengths[0])
            if size > self.max_bytes:
                await refuse(send, 413, f"request body of {size} bytes is over the "
                                        f"{self.max_bytes}-byte limit")
                return
        path: str = scope.get("path", "")
        if (why := query_refusal(scope.get("query_string", b""), path)) is not None:
            await refuse(send, 422, why)
            return
        if authorization is not None and b"\x00" in authorization:
            await refuse(send, 422, f"the token: {NUL_DETAIL}")
            return
        body_token = authorization is None and BODY_TOKEN_PATHS.fullmatch(path) is not None
        if path.startswith("/api/") and path not in OPEN_API_PATHS and not body_token:
            who = await self._principal(authorization)
            if who is None:
                detail = "missing bearer token" if authorization is None else "unknown token"
                await refuse(send, 401, detail, [(b"www-authenticate", b"Bearer")])
                return
            scope[PRINCIPAL_SCOPE_KEY] = who
        if scope.get("method") not in ("POST", "PUT", "PATCH", "DELETE"):
            await self.app(scope, self._counted(receive), send)
            return
        # the whole body (at most max_bytes, counted as it arrives), checked, then replayed
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client left
                await self.app(scope, _replay([message]), send)
                return
            chunks.append(message.get("body", b""))
            total += len(chunks[-1])
            if total > self.max_bytes:
                await refuse(send, 413, f"request body is over the {self.max_bytes}-byte limit")
                return
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if (refusal := body_refusal(body, content_type)) is not None:
            await refuse(send, *refusal)
            return
        await self.app(scope, _replay([{"type": "http.request", "body": body,
                                        "more_body": False}], receive), send)

    def _counted(self, receive: Receive) -> Receive:
        total = 0

        async def counted() -> Message:
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > self.max_bytes:
                    raise HTTPException(413, f"request body is over the {self.max_bytes}-byte "
                                             "limit")
            return message

        return counted

    async def _principal(self, authorization: bytes | None) -> Caller | None:
        if authorization is None:
            return None
        scheme, _, token = authorization.decode("latin-1").partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token or len(token) > 512:
            return None
        key = digest(token)
        now = time.monotonic()
        known = self._known.get(key)
        if known is not None and now - known[1] < self.cache_seconds:
            return known[0]
        who = await run_in_threadpool(self.authenticate, token)
        if who is None:
            self._known.pop(key, None)
        else:
            if len(self._known) >= KNOWN_TOKENS:
                self._known.clear()
            self._known[key] = (who, now)
        return who


def _replay(messages: list[Message], then: Receive | None = None) -> Receive:
    """A ``receive`` that gives ``messages`` first, then what ``then`` gives (a disconnect)."""
    pending = list(messages)

    async def receive() -> Message:
        if pending:
            return pending.pop(0)
        if then is None:
            return {"type": "http.disconnect"}
        return await then()

    return receive


def _headers_only(send: Send) -> Send:
    """``send`` for a HEAD answered as GET: the status and headers, no body bytes."""

    async def headers_only(message: Message) -> None:
        if message["type"] == "http.response.body":
            message = {**message, "body": b""}
        await send(message)

    return headers_only
