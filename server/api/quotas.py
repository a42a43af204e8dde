"""Per-token quotas of what a request may hold open for long: long polls of the lease route
(one demonstrator token once held 800 of them, and every other request waited behind them).
A request past its token's quota gets 429 with ``Retry-After`` (the client backs off and tries
again) instead of one more waiter."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from fastapi import HTTPException, status

#: how soon a refused long poll may try again
RETRY_AFTER_SECONDS = 1


class Quota:
    """At most ``limit`` held at once per key (one event loop: no lock needed)."""

    def __init__(self) -> None:
        self._held: dict[str, int] = {}

    @contextlib.contextmanager
    def hold(self, key: str, limit: int, what: str) -> Iterator[None]:
        n = self._held.get(key, 0)
        if n >= limit:
            raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                                f"this token already holds {limit} {what}; try again shortly",
                                headers={"Retry-After": str(RETRY_AFTER_SECONDS)})
        self._held[key] = n + 1
        try:
            yield
        finally:
            if (left := self._held.get(key, 1) - 1) > 0:
                self._held[key] = left
            else:
                self._held.pop(key, None)
