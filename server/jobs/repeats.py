"""Why a word is asked again, for the person asked: their earlier answers to it (from the
stored answers, read-only: the ballot counts them, nothing here changes how) and how many more
times it may still be asked."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import or_, select

from ..db.models import AnswerRow
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..learning.votes import MAX_VOTES
from ..vocabulary import QueryKind
from .state import word_key


@dataclass(frozen=True)
class EarlierAnswer:
    #: the question's number in its job
    seq: int
    accepted: bool


@dataclass(frozen=True)
class Repeat:
    earlier: list[EarlierAnswer]
    #: the number this answer will have among the word's votes (2: the second answer)
    vote: int
    #: no word is asked more often than this
    max_votes: int = MAX_VOTES

    @property
    def at_most_left(self) -> int:
        """Answers the word may still be asked for, this one included."""
        return max(self.max_votes - self.vote + 1, 1)


def repeat_of(db: Database, query_id: str) -> Repeat | None:
    """For a query that asks a word again: the earlier answers to it, in order (None for any
    other query)."""
    with db.session() as s:
        q = s.get(QueryRow, query_id)
        if q is None or q.kind != QueryKind.CONFIRM:
            return None
        key = word_key(q.word or ())
        rows = s.execute(
            select(QueryRow.seq, AnswerRow.accepted)
            .join(AnswerRow, AnswerRow.query_id == QueryRow.id)
            .where(QueryRow.job_id == q.job_id,
                   or_(QueryRow.key == f"m:{key}", QueryRow.key.like(f"c:%:{key}")))
            .order_by(AnswerRow.id)).all()
        _, vote, _ = q.key.split(":", 2)
        return Repeat([EarlierAnswer(seq, bool(acc)) for seq, acc in rows], int(vote))
