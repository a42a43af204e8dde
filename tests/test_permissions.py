"""Who may call what, declared in each route's signature (``AdminDep``, ``JobCallerDep``,
``MapReaderDep``), and the executor every process has, even one that runs no jobs. No live
server: the app in this process, through Starlette's test client."""

from __future__ import annotations

import inspect

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from server.api.auth import admin, job_caller, map_reader, principal
from server.app import create_app
from server.jobs.dispatcher import QueueDispatcher
from server.jobs.executor import Executor, IdleExecutor
from server.jobs.runner import JobRunner
from server.settings import Settings

TOKEN = "permissions-test-admin-token"
#: routes under /api that name no permission dependency, and why
PUBLIC = {("GET", "/api/health")}  # liveness: no token
#: any known token; the rule is the service's (the query's job is known once it is read)
ANY_CALLER = {("GET", "/api/params"), ("POST", "/api/queries/{query_id}/answer"),
              ("POST", "/api/queries/{query_id}/withdraw")}
#: the token may come in the body: the route finds the caller, the service checks the job
BODY_TOKEN = {("POST", "/api/queries/{query_id}/release")}
PERMISSIONS = {admin, job_caller, map_reader}


def _calls(dependant) -> set:
    found = set()
    for d in dependant.dependencies:
        found |= {d.call} | _calls(d)
    return found


def _flat(routes):
    """The routes, those of included routers among them (held apart in newer FastAPIs)."""
    for r in routes:
        inner = getattr(r, "original_router", None)
        yield from _flat(inner.routes) if inner is not None else (r,)


def _api_routes(app) -> list[tuple[str, str, set]]:
    return [(method, r.path, _calls(r.dependant)) for r in _flat(app.routes)
            if isinstance(r, APIRoute) and r.path.startswith("/api") for method in r.methods]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    data = tmp_path_factory.mktemp("permissions")
    return create_app(Settings(data_dir=data, admin_token=TOKEN, run_jobs=False))


def test_every_api_route_declares_who_may_call_it(app):
    routes = _api_routes(app)
    assert len(routes) > 15
    for method, path, calls in routes:
        key = (method, path)
        if key in PUBLIC:
            assert principal not in calls, key
        elif key in ANY_CALLER or key in BODY_TOKEN:
            assert not calls & PERMISSIONS, key
            assert (principal in calls) == (key in ANY_CALLER), key
        else:
            assert calls & PERMISSIONS, f"{method} {path} declares no permission"
        if "{job_id}" in path:
            assert calls & {admin, job_caller}, key
        if "{map_id}" in path:
            assert calls & {admin, map_reader}, key


def test_a_token_reaches_only_its_own_job_and_map(app):
    with TestClient(app) as http:
        assert isinstance(app.state.executor, IdleExecutor)
        as_admin = {"Authorization": f"Bearer {TOKEN}"}
        maps = [http.post("/api/maps", json={"generate": {"height": 8, "width": 8, "seed": s}},
                          headers=as_admin).json()["id"] for s in (1, 2)]
        mine, theirs = (http.post("/api/jobs", json={"map_id": m}, headers=as_admin).json()
                        for m in maps)
        as_demo = {"Authorization": f"Bearer {mine['demonstrator_token']}"}
        assert http.get(f"/api/jobs/{mine['id']}", headers=as_demo).status_code == 200
        assert http.get(f"/api/maps/{maps[0]}", headers=as_demo).status_code == 200
        refused = 0
        for method, path, calls in _api_routes(app):
            if not calls & PERMISSIONS:
                continue
            url = path.format(job_id=theirs["id"], map_id=maps[1], iteration=0,
                              evaluation_id="e1")
            body = {"maps": [maps[1]]} if path.endswith("/evaluations") else None
            r = http.request(method, url, headers=as_demo, json=body)
            detail = ("this needs the admin token" if admin in calls
                      else "this token is for another job")
            assert (r.status_code, r.json()) == (403, {"detail": detail}), (method, path)
            refused += 1
        assert refused > 12
        assert app.state.executor.wakeups is None  # long polls poll: nothing here wakes them


@pytest.mark.parametrize("kind", [JobRunner, QueueDispatcher, IdleExecutor])
def test_each_executor_keeps_the_whole_contract(kind):
    for name, member in inspect.getmembers(Executor):
        if name.startswith("_") or not callable(member):
            continue
        theirs = getattr(kind, name)
        assert inspect.iscoroutinefunction(theirs) == inspect.iscoroutinefunction(member), name
        assert list(inspect.signature(theirs).parameters) == \
            list(inspect.signature(member).parameters), (kind.__name__, name)
    assert "wakeups" in Executor.__annotations__
