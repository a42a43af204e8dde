"""Shared request helpers: the database, the runner, 404s."""

from __future__ import annotations

import numpy as np
from fastapi import HTTPException, Request, status

from ..db.models import Job, MapRow
from ..db.session import Database
from ..jobs.runner import JobRunner
from ..learning.world import GridMap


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
