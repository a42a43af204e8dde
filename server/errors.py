"""Domain errors: what the service's rules refuse, without saying how a transport shows it.

Each carries a message, optionally a ``code`` for programs to act on
(:class:`server.vocabulary.Reason`), and fields that say more (which demonstration, at which
step, why). ``server.api.errors`` maps each kind to its HTTP status in one place.
"""

from __future__ import annotations

from typing import Any

from .vocabulary import Reason


class DomainError(Exception):
    """A request the rules refuse: ``message`` for people, ``fields`` for programs."""

    def __init__(self, message: str, code: Reason | None = None, **fields: Any) -> None:
        super().__init__(message)
        self.message = message
        self.code = code
        self.fields = fields

    @property
    def detail(self) -> str | dict[str, Any]:
        """The message alone, or the fields with the message last."""
        return {**self.fields, "message": self.message} if self.fields else self.message


class NotFound(DomainError):
    """No such job, map, query or hypothesis."""


class Forbidden(DomainError):
    """The caller may not reach this (a token for another job)."""


class Conflict(DomainError):
    """Refused by the current state: the job ended, the query was answered or leased."""


class Busy(DomainError):
    """Too much of this is already waiting (evaluations): try again later, in about
    ``retry_after`` seconds (the answer's ``Retry-After``)."""

    retry_after: int = 5


class Invalid(DomainError):
    """Well-formed but against the rules (a demonstration that does not replay, say)."""
