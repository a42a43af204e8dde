"""What the server says is defined once, in ``server.vocabulary``: the lease schema, the job
schema and the browser's module come from it; every phase a step writes reads back as the
same structured phase; the refusals the pages act on carry their codes."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import BOTH_BACKENDS, stored_job
from sqlalchemy import select

from server.api.errors import domain_error
from server.api.jobs import job_out
from server.app import create_app
from server.db.models import HypothesisRow, MapRow, Query
from server.db.session import Database
from server.errors import Invalid
from server.jobs import queries, service
from server.jobs.queries import GivenAnswer, GivenDemonstration
from server.jobs.service import Caller
from server.learning.dfa import DFA
from server.learning.planner import plan
from server.settings import Settings
from server.vocabulary import (
    FINISHED,
    KINDS,
    UNFINISHED,
    Doing,
    JobStatus,
    Phase,
    QueryKind,
    Reason,
    es_module,
)
from testkit.paper import N_SYMBOLS

ROOT = Path(__file__).resolve().parents[1]
ADMIN = Caller(admin=True)


def test_the_vocabulary_imports_nothing_heavy():
    """The client and the command line import it: no torch, web framework or database."""
    code = ("import sys, server.vocabulary; print(sorted({m.split('.')[0] for m in sys.modules}"
            " & {'torch', 'numpy', 'fastapi', 'starlette', 'sqlalchemy', 'pydantic', 'httpx'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_statuses_and_kinds():
    assert set(FINISHED) | set(UNFINISHED) == set(JobStatus)
    assert not set(FINISHED) & set(UNFINISHED)
    assert set(KINDS) == set(QueryKind)
    # the word-less kinds are those whose yes must show the task done
    assert {k for k in QueryKind if not k.spec.word} == {QueryKind.DEMONSTRATE,
                                                          QueryKind.ALTERNATIVE}
    assert [k for k in QueryKind if k.spec.hypothesis] == [QueryKind.ALTERNATIVE]
    assert [k for k in QueryKind if k.spec.no is None] == [QueryKind.DEMONSTRATE]


@pytest.mark.parametrize("phase", [
    Phase(Doing.QUEUED), Phase(Doing.STARTING), Phase(Doing.RESUMING), Phase(Doing.FAILED),
    Phase(Doing.CANCELLED), Phase(Doing.TRAINING, iteration=3),
    Phase(Doing.FINISHED, reason="success ratio 0.95 above kappa 0.9"),
    *(Phase.asking(k, "task inference") for k in QueryKind),
    Phase.asking(QueryKind.MEMBERSHIP, "conformance test (W-method)"),
])
def test_every_phase_reads_back_from_its_text(phase):
    assert Phase.parse(phase.text) == phase
    assert Phase.of(JobStatus.RUNNING, phase.text) == phase


def test_the_phase_texts_are_those_on_the_wire():
    assert Phase.asking(QueryKind.DEMONSTRATE).text == "waiting for a demonstration"
    assert Phase.asking(QueryKind.CONFIRM).text == "waiting for answers (asked again)"
    assert Phase.asking(QueryKind.ALTERNATIVE).text == "waiting for an answer (another way?)"
    assert Phase(Doing.TRAINING, iteration=2).text == "training the reward network (iteration 2)"
    # a text no phase writes (or one cut short) says what the status says
    assert Phase.of(JobStatus.WAITING, "waiting for answers (a purpose cut sh…") == Phase(
        Doing.ASKING)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    return create_app(Settings(data_dir=tmp_path_factory.mktemp("vocabulary"),
                               admin_token="vocabulary-admin", run_jobs=False))


def test_the_schemas_take_their_enums_from_the_vocabulary(app):
    schemas = app.openapi()["components"]["schemas"]
    assert schemas["QueryKind"]["enum"] == [k.value for k in QueryKind]
    assert schemas["LeaseOut"]["properties"]["kind"] == {"$ref": "#/components/schemas/QueryKind"}
    assert schemas["JobStatus"]["enum"] == [s.value for s in JobStatus]
    assert schemas["Reason"]["enum"] == [r.value for r in Reason]
    assert "stage" in schemas["JobOut"]["required"]
    assert schemas["Doing"]["enum"] == [d.value for d in Doing]


def test_the_browser_gets_the_vocabulary_from_the_server(app):
    with TestClient(app) as client:
        r = client.get("/static/vocabulary.js")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
    assert r.text == es_module()
    consts = dict(re.findall(r"export const (\w+) = Object\.freeze\((.*)\);", r.text))
    assert json.loads(consts["FINISHED"]) == list(FINISHED)
    assert json.loads(consts["QueryKind"]) == {k.name: k.value for k in QueryKind}
    assert json.loads(consts["KINDS"])["alternative"]["no"] == KINDS[QueryKind.ALTERNATIVE].no


def _literals(text: str) -> set[str]:
    """Quoted lowercase words (a name in a comment's backticks is not a copy)."""
    return set(re.findall(r"""["']([a-z]+)["']""", text))


def test_no_copy_of_the_statuses_or_kinds_in_the_client_or_the_pages():
    """The pages and the client name statuses and kinds through the vocabulary only."""
    names = {s.value for s in JobStatus} | {k.value for k in QueryKind}
    files = [*(ROOT / "web").rglob("*.js"), *(ROOT / "web").glob("*.html"),
             *(ROOT / "client").glob("*.py")]
    found = {str(f.relative_to(ROOT)): _literals(f.read_text()) & names for f in files}
    assert not {f: n for f, n in found.items() if n}


# -- the service: the structured phase, and the refusals' codes ------------------------------
def _query(db: Database, job_id: str, kind: QueryKind, word, **more) -> str:
    with db.session() as s:
        seq = len(list(s.scalars(select(Query.id).where(Query.job_id == job_id)))) + 1
        q = Query(job_id=job_id, seq=seq, kind=kind, key=f"{kind}:x", word=word, purpose="test",
                  demonstrations_wanted=0, status="open", **more)
        s.add(q)
        s.flush()
        return q.id


def _refusal(db: Database, query_id: str, body: GivenAnswer) -> dict:
    """The refusal of ``body`` as the API sends it."""
    with pytest.raises(Invalid) as err:
        queries.answer(db, query_id, body, ADMIN, None, Settings())
    response = asyncio.run(domain_error(None, err.value))  # type: ignore[arg-type]
    assert response.status_code == 422
    return json.loads(response.body)


@BOTH_BACKENDS
def test_a_job_says_its_phase_for_programs(db):
    job_id, _, _ = stored_job(db)
    out = job_out(service.read_job(db, job_id)).model_dump(mode="json")
    assert (out["phase"], out["stage"]["doing"]) == ("queued", "queued")
    assert service.cancel_job(db, job_id)
    out = job_out(service.read_job(db, job_id)).model_dump(mode="json")
    assert (out["status"], out["phase"], out["stage"]["doing"]) == ("cancelled", "cancelled",
                                                                     "cancelled")


@BOTH_BACKENDS
def test_the_refusals_the_pages_act_on_carry_their_codes(db):
    job_id, map_id, _ = stored_job(db)
    # a yes to the empty word wants confirming
    empty = _query(db, job_id, QueryKind.MEMBERSHIP, [])
    body = _refusal(db, empty, GivenAnswer(accepted=True))
    assert body["code"] == Reason.CONFIRMATION_NEEDED and "confirmed" in body["detail"]["message"]
    assert queries.answer(db, empty, GivenAnswer(accepted=True, confirmed=True), ADMIN, None,
                          Settings()).new
    # a demonstration that does not replay says which one and where
    with db.session() as s:
        world = service.world_of(s.get(MapRow, map_id))
    cell = next((r, c) for r in range(world.height) for c in range(world.width)
                if world.label((r, c)) is None)
    free = _query(db, job_id, QueryKind.DEMONSTRATE, None)
    body = _refusal(db, free, GivenAnswer(accepted=True, demonstrations=[
        GivenDemonstration(start=cell, actions=[])]))
    assert body["code"] == Reason.DEMONSTRATION_REFUSED
    assert body["detail"]["demonstration"] == 0 and body["detail"]["reason"] == "no subgoal"
    # another way that the named hypothesis already has
    found = plan(world, (0,))
    assert found is not None
    start, actions = found
    anything = DFA(np.ones((2, N_SYMBOLS), dtype=np.int64), frozenset({1}))  # any subgoal will do
    with db.session() as s:
        h = HypothesisRow(job_id=job_id, iteration=0, dfa=anything.to_json())
        s.add(h)
        s.flush()
        hyp = h.id
    alt = _query(db, job_id, QueryKind.ALTERNATIVE, None, hypothesis_id=hyp)
    body = _refusal(db, alt, GivenAnswer(accepted=True, demonstrations=[
        GivenDemonstration(start=start, actions=actions)]))
    assert body["code"] == Reason.ALREADY_ACCEPTED and body["detail"]["hypothesis"] == 0
    # a refusal nobody acts on keeps its plain detail, without a code
    body = _refusal(db, alt, GivenAnswer(accepted=False, completed_at=1))
    assert set(body) == {"detail"} and isinstance(body["detail"], str)
