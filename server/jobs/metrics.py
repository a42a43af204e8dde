"""``GET /metrics``: what a monitoring stack scrapes, in the Prometheus text format (0.0.4).

Everything is read from the database, so any web process reports the whole installation (its
workers included) and two scrapes of two processes agree: jobs by status, open and leased
queries, the job queue's depth (Procrastinate's table on PostgreSQL; on the in-process
executor the jobs queued or running), and how long recent training runs took (from the
stored rows: a run starts with its "training" status event and ends with its last
checkpoint). Rendered by hand: the format is a few lines of text, not worth a dependency.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterable

from sqlalchemy import func, select, text

from ..db.models import Job, JobEvent, ModelRow, utcnow
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..vocabulary import JobStatus, QueryStatus

#: training runs that ended this long ago or less make up the step-duration summary
WINDOW = dt.timedelta(hours=1)
QUANTILES = (0.5, 0.9, 0.99)


def _quantile(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    k = (len(xs) - 1) * q
    lo, hi = math.floor(k), math.ceil(k)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _number(x: float) -> str:
    return "NaN" if math.isnan(x) else repr(float(x)) if not float(x).is_integer() else str(int(x))


def _label(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _family(name: str, kind: str, help_text: str,
            samples: Iterable[tuple[str, dict[str, str], float]]) -> list[str]:
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    for suffix, labels, value in samples:
        inner = ",".join(f'{k}="{_label(v)}"' for k, v in labels.items())
        lines.append(f"{name}{suffix}{'{' + inner + '}' if inner else ''} {_number(value)}")
    return lines


def training_runs(s, since: dt.datetime) -> list[float]:
    """Seconds of each training run that ended after ``since``, sorted."""
    ended = s.execute(select(ModelRow.job_id, ModelRow.iteration, ModelRow.updated_at)
                      .where(ModelRow.done.is_(True), ModelRow.updated_at >= since)).all()
    if not ended:
        return []
    jobs = {job_id for job_id, _, _ in ended}
    started: dict[tuple[str, int], dt.datetime] = {}
    for job_id, at, data in s.execute(
            select(JobEvent.job_id, JobEvent.created_at, JobEvent.data).where(
                JobEvent.job_id.in_(jobs), JobEvent.kind == "status",
                JobEvent.created_at >= since - dt.timedelta(days=1))):
        stage = (data or {}).get("stage") or {}
        if stage.get("doing") == "training" and stage.get("iteration") is not None:
            started.setdefault((job_id, int(stage["iteration"])), at)
    return sorted((end - started[(j, k)]).total_seconds() for j, k, end in ended
                  if (j, k) in started and end >= started[(j, k)])


def render(db: Database, deliveries: dict[str, int] | None = None) -> str:
    """The metrics, as ``text/plain; version=0.0.4``. ``deliveries``: webhook deliveries by
    outcome, where the service keeps a delivery log."""
    now = utcnow()
    with db.session() as s:
        by_status = dict(s.execute(select(Job.status, func.count()).group_by(Job.status)).all())
        open_queries = s.scalar(select(func.count()).select_from(QueryRow)
                                .where(QueryRow.status == QueryStatus.OPEN)) or 0
        leased = s.scalar(select(func.count()).select_from(QueryRow).where(
            QueryRow.status == QueryStatus.OPEN, QueryRow.lease_expires_at > now)) or 0
        queue: dict[str, int] = {}
        if db.engine.dialect.name == "postgresql" and s.scalar(
                text("SELECT to_regclass('procrastinate_jobs')")) is not None:
            queue = {st: n for st, n in s.execute(text(
                "SELECT status::text, COUNT(*) FROM procrastinate_jobs "
                "WHERE status IN ('todo', 'doing') GROUP BY status")).all()}
            queue = {"waiting": queue.get("todo", 0), "running": queue.get("doing", 0)}
        else:  # the in-process executor: a job queued or running has its step waiting or on
            queue = {"waiting": by_status.get(JobStatus.QUEUED, 0),
                     "running": by_status.get(JobStatus.RUNNING, 0)}
        runs = training_runs(s, now - WINDOW)
    lines: list[str] = []
    lines += _family("atig_jobs", "gauge", "Jobs by status.",
                     [("", {"status": str(st)}, by_status.get(st, 0)) for st in JobStatus])
    lines += _family("atig_open_queries", "gauge", "Queries open for a demonstrator.",
                     [("", {}, open_queries)])
    lines += _family("atig_leased_queries", "gauge",
                     "Open queries a demonstrator holds a live lease on.", [("", {}, leased)])
    lines += _family("atig_queue_depth", "gauge",
                     "Job steps and evaluations waiting for, or running on, an executor.",
                     [("", {"state": k}, v) for k, v in queue.items()])
    lines += _family("atig_training_run_seconds", "summary",
                     "Seconds of the training runs that ended in the last hour.",
                     [*(("", {"quantile": str(q)}, _quantile(runs, q)) for q in QUANTILES),
                      ("_sum", {}, sum(runs)), ("_count", {}, len(runs))])
    if deliveries is not None:
        lines += _family("atig_webhook_deliveries", "gauge",
                         "Webhook deliveries in the delivery log, by outcome.",
                         [("", {"outcome": k}, v) for k, v in sorted(deliveries.items())])
    return "\n".join(lines) + "\n"
