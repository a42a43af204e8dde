"""The webhook outbox: a job event that a webhook hears of is stored, for each of the job's
webhook URLs, as a pending delivery in the same transaction as the event itself, so an event
that commits is delivered (by an executor: :mod:`server.jobs.webhooks`) and one rolled back
never is. The body is fixed here, once: retries send the same bytes, signed anew."""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy import select

from ..db.models import Job, WebhookDelivery, new_id, utcnow
from ..vocabulary import EventKind

#: the events a webhook hears of: a query opened, a hypothesis, the job's end (succeeded,
#: failed or cancelled: the payload's ``data.status``)
KINDS = frozenset({EventKind.QUERY, EventKind.HYPOTHESIS, EventKind.FINISHED})
_CACHE_KEY = "atig.webhooks"


def job_webhooks(s, job_id: str) -> list[str]:
    """The job's webhook URLs, read once per session (a step emits many events)."""
    cache: dict[str, list[str]] = s.info.setdefault(_CACHE_KEY, {})
    if job_id not in cache:
        cache[job_id] = list(s.scalar(select(Job.webhooks).where(Job.id == job_id)) or [])
    return cache[job_id]


def payload(delivery_id: str, job_id: str, kind: str, data: dict[str, Any], at) -> str:
    """The body a receiver gets (compact JSON): which delivery, which event, of which job,
    when, and the event's data as the job's event stream has it."""
    return json.dumps({"id": delivery_id, "type": kind, "job_id": job_id,
                       "created_at": at.isoformat(timespec="milliseconds") + "Z", "data": data},
                      separators=(",", ":"), default=str)


def record(s, job_id: str, kind: str, data: dict[str, Any]) -> None:
    """Store a pending delivery of the event for each of the job's webhooks (none: nothing)."""
    if kind not in KINDS:
        return
    urls = job_webhooks(s, job_id)
    if not urls:
        return
    now = utcnow()
    for url in urls:
        delivery_id = new_id()
        s.add(WebhookDelivery(id=delivery_id, job_id=job_id, url=url, event=str(kind),
                              body=payload(delivery_id, job_id, str(kind), data, now),
                              status="pending", attempts=0, next_attempt_at=now, log=[],
                              created_at=now))
