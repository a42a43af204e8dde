"""Schemathesis against the app's own OpenAPI schema, every operation: no 5xx, responses
match the schema, schema-valid requests are accepted (where the schema can say what valid
is), schema-invalid ones are refused.

Each generated case runs twice: as generated (ids that name nothing, so mostly 404s), and
with its ids replaced by those of a stored map, job and query, so the handlers behind the
404s run too. The stored job is cancelled, so its event stream ends and its query is closed.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import negative_data_rejection, positive_data_acceptance

from server.api.auth import digest, ensure_admin_token
from server.app import create_app
from server.db.models import Job, JobEvent, MapRow, Query
from server.learning.mapgen import generate_map
from server.settings import Settings

#: every operation fuzzed, twice per generated case (about 30 s here)
pytestmark = pytest.mark.slow

TOKEN = "schema-test-admin-token"
_DATA = Path(tempfile.mkdtemp(prefix="atig-schema-"))
app = create_app(Settings(data_dir=_DATA, admin_token=TOKEN, max_long_poll_seconds=0.2,
                          run_jobs=False))
# what the lifespan does at start, done here because schemathesis calls the app directly
app.state.db.migrate()
ensure_admin_token(app.state.db, TOKEN)
with app.state.db.session() as s:
    w = generate_map(8, 8, 1)
    s.add(MapRow(id="map1", height=8, width=8, grid=w.to_lists(), slip=0.0, seed=1))
    s.flush()
    s.add(Job(id="job1", map_id="map1", method="atig-dirl", params={}, status="cancelled",
              phase="cancelled", token_hash=digest("job1.secret"), history=[]))
    s.flush()
    s.add(JobEvent(job_id="job1", kind="finished", data={"status": "cancelled"}))
    s.add(Query(id="query1", job_id="job1", seq=1, kind="membership", key="m:0", word=[0],
                purpose="task inference", demonstrations_wanted=0, status="obsolete"))

KNOWN = {"map_id": "map1", "job_id": "job1", "query_id": "query1"}
#: rules JSON Schema can't state, so schema-valid bodies may rightly get 422 here: a grid's
#: rows of equal length, a map generator that finds no valid map for some seeds, and a job
#: list's cursor, which is one the server handed out (its next_cursor) or a 422
UNSTATED_RULES = {("POST", "/api/maps"), ("GET", "/api/jobs")}

schema = schemathesis.openapi.from_asgi("/openapi.json", app)


def _check(case, known_ids: bool) -> None:
    excluded = [positive_data_acceptance] if (case.method.upper(), case.path) in UNSTATED_RULES \
        else []
    if known_ids:
        if not case.path_parameters:
            return
        # no longer the request that was generated: a pattern-violating id became a valid one
        case.path_parameters = {k: KNOWN.get(k, v) for k, v in case.path_parameters.items()}
        excluded.append(negative_data_rejection)
    # the bearer token is passed as the caller's credentials, so the generated (garbage or
    # missing) Authorization headers are exercised by schemathesis's own auth checks
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, excluded_checks=excluded)


@schema.parametrize()
@settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_never_answers_5xx_and_matches_its_schema(case):
    _check(case, known_ids=False)
    _check(case, known_ids=True)


def test_every_operation_is_in_the_schema():
    ops = {(m.upper(), p) for p, item in app.openapi()["paths"].items() for m in item}
    for needed in (("POST", "/api/maps"), ("GET", "/api/jobs/{job_id}/events"),
                   ("POST", "/api/queries/{query_id}/answer"), ("GET", "/api/health")):
        assert needed in ops
