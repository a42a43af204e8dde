"""Named demonstrator links: the admin issues one per person (``POST``; again: a new token,
the old one revoked) and lists them (``GET``: names, never tokens)."""

from __future__ import annotations

from fastapi import APIRouter, Request, status

from ..jobs import demonstrators
from .auth import AdminDep
from .deps import DbDep, IdPath, SettingsDep
from .jobs import _issue_token, public_base
from .schemas import ERRORS, DemonstratorIn, DemonstratorIssued, DemonstratorOut

router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=ERRORS)


@router.post("/{job_id}/demonstrators", status_code=status.HTTP_201_CREATED,
             response_model=DemonstratorIssued,
             summary="Issue a named demonstrator's token and link (again: the old one is revoked)",
             description="Only the token's digest is stored, so this is the one time it is "
                         "shown; issue the name again for a new link (the old link stops "
                         "working). Answers given with it are that person's, whatever name "
                         "the caller sends.")
def issue(job_id: IdPath, body: DemonstratorIn, request: Request, who: AdminDep, db: DbDep,
          settings: SettingsDep) -> DemonstratorIssued:
    got = demonstrators.issue(db, job_id, body.name, _issue_token)
    assert got.token is not None
    return DemonstratorIssued(
        name=got.name, issued_at=got.issued_at, token=got.token,
        answer_url=f"{public_base(request, settings)}/answer/{job_id}#token={got.token}")


@router.get("/{job_id}/demonstrators", response_model=list[DemonstratorOut],
            summary="The job's demonstrators: names (no tokens), answers, demonstrations, "
                    "estimated error rates, votes against the job's belief")
def listed(job_id: IdPath, who: AdminDep, db: DbDep) -> list[DemonstratorOut]:
    return [DemonstratorOut.model_validate(d, from_attributes=True)
            for d in demonstrators.listed(db, job_id)]
