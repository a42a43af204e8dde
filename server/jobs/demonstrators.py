"""Named demonstrator tokens: one per person and job, issued by the admin. Only digests are
stored, so a link can't be shown twice: issuing the name again replaces the digest, which
revokes the old link."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from ..db.models import DemonstratorToken, Job, utcnow
from ..db.session import Database
from ..errors import Conflict
from .service import TokenIssuer, get_job, voter_label


@dataclass(frozen=True)
class Issued:
    name: str
    issued_at: dt.datetime
    token: str | None = None


def issue(db: Database, job_id: str, name: str, make_token: TokenIssuer) -> Issued:
    """A new token for ``name`` on the job (the name's old token stops working)."""
    try:
        return _issue(db, job_id, name, make_token)
    except IntegrityError:  # the same name issued at the same moment elsewhere
        raise Conflict(f"a link for {name!r} was being issued at the same time: try again") from None


def _issue(db: Database, job_id: str, name: str, make_token: TokenIssuer) -> Issued:
    with db.session() as s:
        get_job(s, job_id)
        token, hashed = make_token(job_id)
        row = s.scalar(select(DemonstratorToken).where(
            DemonstratorToken.job_id == job_id, DemonstratorToken.name == name))
        if row is None:
            row = DemonstratorToken(job_id=job_id, name=name, token_hash=hashed)
            s.add(row)
        else:
            row.token_hash, row.issued_at = hashed, utcnow()
        s.flush()
        return Issued(row.name, row.issued_at, token)


@dataclass(frozen=True)
class Standing:
    """One person on a job: their link (None for the job creator's token and the admin) and
    what the session counts of them (:class:`~server.learning.ledger.VoterStats`)."""

    name: str
    issued_at: dt.datetime | None
    answers: int = 0
    demonstrations: int = 0
    #: None until they have answered
    error_rate: float | None = None
    #: their votes against what the job believes now (its final belief once finished)
    against_belief: int = 0


def listed(db: Database, job_id: str) -> list[Standing]:
    """The job's named demonstrators, in the order first issued (names, never tokens), then
    anyone else who answered (the job creator's token, the admin), each with their counts as
    of the job's last step."""
    with db.session() as s:
        job = get_job(s, job_id)
        rows = s.scalars(select(DemonstratorToken).where(DemonstratorToken.job_id == job_id)
                         .order_by(DemonstratorToken.id))
        out = {r.name: Standing(r.name, r.issued_at) for r in rows}
        ledger = s.scalar(select(Job.ledger).where(Job.id == job.id)) or {}
        for v in ledger.get("voters") or []:
            name = voter_label(v["voter"], job_id)
            out[name] = Standing(name, out[name].issued_at if name in out else None,
                                 v["answers"], v["demonstrations"], v["error_rate"],
                                 v["against"])
        return list(out.values())
