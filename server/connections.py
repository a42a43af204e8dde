"""The HTTP connection layer (uvicorn's h11 protocol, guarded): what a socket may hold.

uvicorn closes a keep-alive connection idle between requests (``timeout_keep_alive``) but
gives a request's head all the time it wants: a socket that sends nothing, or half a
request, was held for ever, and 1,100 of them exhausted a 1,024 open-file limit and locked
every client out. This is done here rather than in a proxy in front, because ``atig serve``
is also run bare (``atig run``, the by-hand install; the compose file puts nginx in front
as well, which bounds the same things again):

* a request's head must be complete within :attr:`header_timeout` seconds of the connection
  opening (or of the previous response): otherwise the connection is closed;
* at most :attr:`max_connections` connections are open (by default well under the process's
  open-file limit, with room for its database connections and files): one more evicts the
  connection that has waited longest without a request in progress, so that idle sockets
  never shut out a client; if every connection is busy with a request, the new one gets 503;
* uvicorn's own plain-text 400 for a malformed request is JSON, like every other error.
"""

from __future__ import annotations

import json
import resource
import time

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

#: open files kept for what isn't a client connection (database connections, logs, files)
RESERVED_FILES = 128


def default_max_connections() -> int:
    """Most client connections under this process's open-file limit, less the reserve."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return 4096
    return max(16, min(4096, soft - RESERVED_FILES))


def _json_response(status: int, reason: bytes, detail: str) -> list[h11.Event]:
    body = json.dumps({"detail": detail}).encode()
    return [h11.Response(status_code=status, reason=reason,
                         headers=[(b"content-type", b"application/json"),
                                  (b"content-length", str(len(body)).encode()),
                                  (b"connection", b"close")]),
            h11.Data(data=body), h11.EndOfMessage()]


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a request-head timeout and a connection cap."""

    #: seconds a connection may take to send a whole request head
    header_timeout: float = 10.0
    #: open connections (None: :func:`default_max_connections`)
    max_connections: int | None = None

    @classmethod
    def configure(cls, header_timeout: float, max_connections: int | None) -> None:
        cls.header_timeout = header_timeout
        cls.max_connections = max_connections

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._waiting_since: float | None = time.monotonic()
        self._head_timer = self.loop.call_later(self.header_timeout, self._head_timed_out)
        cap = self.max_connections or default_max_connections()
        if len(self.connections) > cap:
            idle = [c for c in self.connections if isinstance(c, GuardedH11Protocol)
                    and c is not self and c._waiting_since is not None]
            if idle:
                min(idle, key=lambda c: c._waiting_since or 0.0)._close()
            else:
                self._refuse(503, b"Service Unavailable", "too many connections; try again")

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.cycle is not None and not self.cycle.response_complete:
            self._waiting_since = None  # a request is in progress: never evicted

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self.transport.is_closing():
            return
        self._waiting_since = time.monotonic()
        self._head_timer.cancel()
        self._head_timer = self.loop.call_later(self.header_timeout, self._head_timed_out)

    def connection_lost(self, exc: Exception | None) -> None:
        self._head_timer.cancel()
        super().connection_lost(exc)

    def _head_timed_out(self) -> None:
        # no request head completed since the timer was set (h11 holds a partial one IDLE)
        if self.conn.their_state is h11.IDLE and (self.cycle is None
                                                   or self.cycle.response_complete):
            self._close()

    def _close(self) -> None:
        self._waiting_since = None
        if not self.transport.is_closing():
            self.transport.close()

    def _refuse(self, status: int, reason: bytes, detail: str) -> None:
        for event in _json_response(status, reason, detail):
            self.transport.write(self.conn.send(event))
        self._close()

    def send_400_response(self, msg: str) -> None:
        for event in _json_response(400, b"Bad Request", f"invalid HTTP request ({msg})"):
            self.transport.write(self.conn.send(event))
