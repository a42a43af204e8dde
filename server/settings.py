"""Service settings: environment variables with the ATIG_ prefix (or a .env file)."""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ATIG_", env_file=".env", extra="ignore")

    #: any SQLAlchemy URL; default a SQLite file under ``data_dir``
    database_url: str | None = None
    data_dir: Path = Path("atig-data")
    #: taken as the admin token when set; otherwise one is generated at first start and stored
    admin_token: str | None = None
    #: where demonstrators reach this server, e.g. ``https://atig.example.org`` (used for the
    #: ``answer_url`` of a new job); unset: the address the request arrived on (never the
    #: client's ``Host`` header)
    public_base_url: str | None = Field(None, pattern=r"^https?://[^\s/?#]+(/[^\s?#]*)?$")
    #: how long a leased query stays its holder's: short, since an open answer page renews its
    #: lease (every third of it), so only a device that vanished holds a question this long
    lease_ttl_seconds: float = Field(90.0, gt=0)
    #: a question handed back as "not sure" is not offered to the same person for this long
    unsure_hold_seconds: float = Field(120.0, ge=0)
    max_long_poll_seconds: float = Field(60.0, ge=0)
    cors_origins: list[str] = Field(default_factory=list)
    #: who runs job steps: ``inprocess`` (this process; the embedded default, any database) or
    #: ``procrastinate`` (``atig worker`` processes over PostgreSQL; ``atig serve`` only serves)
    executor: Literal["inprocess", "procrastinate"] = "inprocess"
    #: run the in-process executor in this process (off: jobs wait, e.g. for tests)
    run_jobs: bool = True
    #: a worker's heartbeat; a worker silent for ``worker_stalled_seconds`` is taken for dead
    #: and its running step goes back to the queue for another worker
    worker_heartbeat_seconds: float = Field(2.0, gt=0)
    worker_stalled_seconds: float = Field(10.0, gt=0)
    #: how often a worker looks for stalled steps and for jobs with work but no step queued
    worker_sweep_seconds: float = Field(5.0, gt=0)
    #: a worker lowers its CPU priority by this much: learning is batch work and yields the
    #: CPU to request handling where both share a machine (on a machine of its own it loses
    #: nothing). ``benchmarks/jobs_throughput.py``: /api/health p99 with two workers training
    #: was 2.5x idle at nice 10, and no slower than idle at 19
    worker_nice: int = Field(19, ge=0, le=19)
    #: how long a step waits in the queue for the worker that holds its job's session before
    #: any free worker takes it (and restores the job from the database first); 0: the
    #: oldest step always goes first (``server/jobs/queue.py``, ``FETCH_SQL``)
    worker_affinity_seconds: float = Field(0.25, ge=0, le=60)
    #: torch threads in every process that trains (serve's in-process executor, each
    #: worker's step, ``atig run``, reproduce, benchmarks; ``server/threads.py``); a worker's
    #: ``--threads`` overrides it. On two cores two threads ran this workload ~22x slower
    torch_threads: int = Field(1, ge=1)
    #: a bearer token that reads ``GET /metrics`` and nothing else (unset: the admin token)
    metrics_token: str | None = Field(None, min_length=16)

    # -- webhooks (server/jobs/webhooks.py): signed POSTs of job events, sent by the executor --
    #: URLs told of every job's events, besides those a job names itself
    webhooks: list[str] = Field(default_factory=list)
    #: the HMAC-SHA256 key of ``X-Atig-Signature``; unset: one is generated at first start and
    #: stored in the database, where every web process and worker reads it
    webhook_secret: str | None = Field(None, min_length=16)
    #: one delivery attempt, resolving the name included, ends after this long
    webhook_timeout_seconds: float = Field(5.0, gt=0, le=60)
    #: attempts per delivery before it is logged failed; the n-th retry waits
    #: ``webhook_backoff_seconds * 2**(n-1)`` (at most an hour)
    webhook_max_attempts: int = Field(6, ge=1, le=20)
    webhook_backoff_seconds: float = Field(2.0, gt=0)
    #: a payload larger than this is sent without its ``data`` (``"truncated": true``)
    webhook_max_body_bytes: int = Field(64 * 1024, ge=1024)
    #: deliver to loopback, private, link-local and other non-global addresses (checked on
    #: the resolved address at each attempt). Off by default: a job's creator must not make
    #: the server call into its own network
    webhook_allow_private: bool = False
    #: how often an executor looks for deliveries that are due
    webhook_poll_seconds: float = Field(1.0, gt=0)

    # -- limits: what one request, one demonstration and one learning step may cost ---------
    #: request bodies over this many bytes get 413 (counted as they arrive)
    max_body_bytes: int = Field(1 << 20, gt=0)
    #: a 422 lists at most this many validation errors (and says how many there were)
    max_validation_errors: int = Field(20, ge=1)
    #: the most subgoal events one demonstration may produce (the tasks need a handful)
    max_word_length: int = Field(32, ge=1)
    #: the most actions one demonstration may take: this many per cell of the map ...
    max_actions_per_cell: float = Field(4.0, gt=0)
    #: ... but never fewer than this
    min_max_actions: int = Field(256, ge=1)
    #: wall-clock budget of one learning step (a session step, a job's restore, one gradient
    #: step of training); past it the job fails with that reason
    step_time_budget_s: float = Field(300.0, gt=0)
    #: how much the server's resident memory may grow during one learning step
    step_memory_budget_mb: float = Field(2048.0, gt=0)
    #: a connection must send a whole request head within this many seconds of opening (or
    #: of its previous response), or it is closed (``server/connections.py``)
    header_timeout_seconds: float = Field(10.0, gt=0)
    #: open client connections; one more evicts the longest idle (unset: the open-file limit
    #: less a reserve)
    max_connections: int | None = Field(None, ge=1)
    #: how long a web process trusts a token it looked up: an admin token rotated elsewhere
    #: stops working here within this time
    token_cache_seconds: float = Field(5.0, ge=0)
    #: long polls (a lease with ``wait``) one token may hold at once (more get 429)
    max_long_polls_per_token: int = Field(64, ge=1)
    #: evaluations of one job that may wait at once (one more gets 429)
    max_pending_evaluations: int = Field(4, ge=1)
    #: evaluations of all jobs that may wait at once (one more gets 429)
    max_pending_evaluations_total: int = Field(32, ge=1)
    #: evaluations one executor process runs at once, each in a thread of its own beside the
    #: training (the in-process runner; on workers, each ``atig worker``)
    evaluation_slots: int = Field(1, ge=1)
    #: event streams one token may hold open at once (more get 429)
    max_streams_per_token: int = Field(8, ge=1)
    #: how often the one shared poller looks for new job events
    event_poll_seconds: float = Field(0.5, gt=0)

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.data_dir / 'atig.db').resolve()}"

    def max_actions(self, height: int, width: int) -> int:
        """The most actions one demonstration may take on an ``height`` x ``width`` map."""
        return max(self.min_max_actions, math.ceil(self.max_actions_per_cell * height * width))


@lru_cache
def get_settings() -> Settings:
    return Settings()
