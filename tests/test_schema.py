"""Schemathesis against the app's own OpenAPI schema: no 5xx, responses match the schema."""

from __future__ import annotations

import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import positive_data_acceptance

from server.api.auth import ensure_admin_token
from server.app import create_app
from server.db.models import MapRow
from server.learning.mapgen import generate_map
from server.settings import Settings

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

schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_never_answers_5xx_and_matches_its_schema(case):
    # the bearer token is passed as the caller's credentials, so the generated (garbage or
    # missing) Authorization headers are exercised by schemathesis's own auth checks
    # positive_data_acceptance is left out: rules JSON Schema can't state (a grid's rows of
    # equal length, exactly one of generate/grid, completed_at within the word) rightly
    # answer 422 to some schema-valid bodies
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"},
                           excluded_checks=[positive_data_acceptance])
