"""Shared request helpers: the database, the runner, 404s, path and id types."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import HTTPException, Path, Request, status

from ..db.models import Job, MapRow
from ..db.session import Database
from ..jobs.runner import JobRunner
from ..learning.world import GridMap
from ..settings import Settings

#: the largest integer a database column holds (ids, iterations); larger ones are refused
MAX_DB_INT = 2**63 - 1
ID_PATTERN = r"^[0-9A-Za-z_-]{1,64}$"
#: a job's, a map's or a query's id as it appears in a path
IdPath = Annotated[str, Path(min_length=1, max_length=64, pattern=ID_PATTERN)]


def settings_of(request: Request) -> Settings:
    return request.app.state.settings


def db_of(request: Request) -> Database:
    return request.app.state.db


def runner_of(request: Request) -> JobRunner | None:
    return request.app.state.runner


def get_job(s, job_id: str) -> Job:
    job = s.get(Job, job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id!r}")
    return job


def get_map(s, map_id: str) -> MapRow:
    m = s.get(MapRow, map_id)
    if m is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no map {map_id!r}")
    return m


def world_of(m: MapRow) -> GridMap:
    return GridMap(np.asarray(m.grid), slip=m.slip)
