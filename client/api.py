"""A typed httpx client of the ATIG-DIRL REST API."""

from __future__ import annotations

import base64
import functools
import json
import ssl
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from server.vocabulary import FINISHED, QueryKind

__all__ = ["FINISHED", "ApiError", "AtigClient", "Lease"]
RETRYABLE = (httpx.ConnectError, httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError,
             httpx.ConnectTimeout, httpx.ReadTimeout, httpx.PoolTimeout)


class ApiError(RuntimeError):
    """An error answer: its status, its ``detail`` and, for a refusal programs act on, its
    ``code`` (a ``server.vocabulary.Reason`` value)."""

    def __init__(self, status: int, detail: Any, code: str | None = None) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
        self.code = code


@dataclass
class Lease:
    id: str
    seq: int
    kind: QueryKind
    word: tuple[int, ...] | None
    demonstrations_wanted: int
    lease_expires_at: str
    purpose: str
    reason: str | None = None
    #: where a free demonstration should start, if the learner suggests a cell
    start: tuple[int, int] | None = None
    #: the hypothesis an alternative query asks about
    hypothesis_id: int | None = None


@functools.cache
def _tls() -> ssl.SSLContext:
    """One TLS context for every client of the process: httpx builds one per client
    otherwise (loading a trust store, tens of milliseconds of CPU), even for plain HTTP, and
    a scripted run opens a client per job. Built as httpx builds its default (certifi's
    store, or SSL_CERT_FILE / SSL_CERT_DIR where set)."""
    return httpx.create_ssl_context()


class AtigClient:
    """``retry_for`` seconds of retries with backoff ride out a server restart."""

    def __init__(self, url: str, token: str, timeout: float = 30.0, retry_for: float = 60.0,
                 demonstrator: str | None = None) -> None:
        self.http = httpx.Client(base_url=url.rstrip("/"), timeout=timeout, verify=_tls(),
                                 headers={"Authorization": f"Bearer {token}"})
        self.retry_for = retry_for
        self.demonstrator = demonstrator

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> AtigClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, **kw) -> httpx.Response:
        deadline = time.monotonic() + self.retry_for
        delay = 0.2
        while True:
            try:
                r = self.http.request(method, path, **kw)
                if r.status_code < 500 and r.status_code != 429:
                    return r
                err: Exception = _error(r)
            except RETRYABLE as exc:
                err = exc
            if time.monotonic() + delay > deadline:
                raise err
            time.sleep(delay)
            delay = min(delay * 2, 5.0)

    def _json(self, method: str, path: str, ok: tuple[int, ...] = (200, 201), **kw) -> Any:
        r = self.request(method, path, **kw)
        if r.status_code not in ok:
            raise _error(r)
        return r.json() if r.content else None

    # -- maps -----------------------------------------------------------------------------
    def generate_map(self, height: int = 16, width: int = 16, seed: int = 0,
                     slip: float = 0.0) -> dict[str, Any]:
        return self._json("POST", "/api/maps", json={
            "generate": {"height": height, "width": width, "seed": seed}, "slip": slip})

    def upload_map(self, grid: list[list[int]], slip: float = 0.0) -> dict[str, Any]:
        return self._json("POST", "/api/maps", json={"grid": grid, "slip": slip})

    def create_map(self, body: dict[str, Any]) -> dict[str, Any]:
        """``POST /api/maps`` with a body of one's own (a grid or generate, world, labels,
        slip)."""
        return self._json("POST", "/api/maps", json=body)

    def get_map(self, map_id: str) -> dict[str, Any]:
        return self._json("GET", f"/api/maps/{map_id}")

    # -- jobs -----------------------------------------------------------------------------
    def create_job(self, map_id: str, method: str = "atig-dirl", params: dict | None = None,
                   demonstrations_from: str | None = None, task: dict | None = None,
                   demonstrations: list[dict] | None = None) -> dict[str, Any]:
        """``task``: the known task (task-file JSON) of an "irl" job; ``demonstrations``:
        recorded ones (``{"start", "actions"}``), there before the job asks for any."""
        body: dict[str, Any] = {"map_id": map_id, "method": method, "params": params or {}}
        if demonstrations_from:
            body["demonstrations_from"] = demonstrations_from
        if task is not None:
            body["task"] = task
        if demonstrations:
            body["demonstrations"] = demonstrations
        return self._json("POST", "/api/jobs", json=body)

    def hand_in(self, job_id: str, demonstrations: list[dict]) -> dict[str, Any]:
        """Recorded demonstrations for a running job, in bulk (all taken, or none)."""
        return self._json("POST", f"/api/jobs/{job_id}/demonstrations",
                          json={"demonstrations": demonstrations})

    def jobs_page(self, status: str | list[str] | None = None, limit: int | None = None,
                  cursor: str | None = None) -> dict[str, Any]:
        """One page of the job list, newest first: ``{"jobs": [...], "next_cursor"}``."""
        params: dict[str, Any] = {}
        if status:
            params["status"] = [status] if isinstance(status, str) else list(status)
        if limit is not None:
            params["limit"] = limit
        if cursor:
            params["cursor"] = cursor
        return self._json("GET", "/api/jobs", params=params)

    def jobs(self, status: str | list[str] | None = None) -> list[dict[str, Any]]:
        """Every job (of ``status``, if given), newest first, page by page."""
        out: list[dict[str, Any]] = []
        cursor = None
        while True:
            page = self.jobs_page(status, limit=500, cursor=cursor)
            out += page["jobs"]
            cursor = page["next_cursor"]
            if cursor is None:
                return out

    def delete_job(self, job_id: str) -> None:
        self._json("DELETE", f"/api/jobs/{job_id}", ok=(204,))

    def delete_map(self, map_id: str) -> None:
        self._json("DELETE", f"/api/maps/{map_id}", ok=(204,))

    def job(self, job_id: str) -> dict[str, Any]:
        return self._json("GET", f"/api/jobs/{job_id}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._json("POST", f"/api/jobs/{job_id}/cancel")

    def hypotheses(self, job_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/api/jobs/{job_id}/hypotheses")

    def queries(self, job_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/api/jobs/{job_id}/queries")

    def demonstrations(self, job_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/api/jobs/{job_id}/demonstrations")

    def model(self, job_id: str) -> dict[str, Any]:
        """The job's reward bundle as the server sends it: ``card`` and the weights in base64
        (docs/bundle.md)."""
        return self._json("GET", f"/api/jobs/{job_id}/model")

    def export(self, job_id: str, directory: str | Path) -> Path:
        """Write the job's reward bundle (``card.json``, ``reward.safetensors``) into
        ``directory``; load it with :mod:`client.reward_bundle`."""
        sent = self.model(job_id)
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / sent["weights_file"]).write_bytes(base64.b64decode(sent["weights_safetensors_base64"]))
        (out / "card.json").write_text(json.dumps(sent["card"], indent=2) + "\n")
        return out

    def evaluate(self, job_id: str, wait: float = 20.0, poll: float = 0.5,
                 timeout: float = 3600.0, **body) -> dict[str, Any]:
        """Evaluate the job's policy on other maps (``maps``, ``generate`` with ``count``,
        ``rollouts``) and return the finished evaluation (``status`` ``done`` or ``failed``):
        the server waits up to ``wait`` s, and a 202 (still pending) is followed by polling
        its ``Location`` every ``poll`` s, for ``timeout`` s at most."""
        # the request may take ``wait`` s on the server: a read timeout shorter than that
        # would retry the POST and store a second evaluation
        r = self.request("POST", f"/api/jobs/{job_id}/evaluations", json=body,
                         params={"wait": wait}, timeout=self.http.timeout.read + wait
                         if self.http.timeout.read is not None else None)
        if r.status_code not in (200, 202):
            raise _error(r)
        ev = r.json()
        where = r.headers.get("Location") or f"/api/jobs/{job_id}/evaluations/{ev['id']}"
        deadline = time.monotonic() + timeout
        while ev["status"] == "pending":
            if time.monotonic() > deadline:
                raise TimeoutError(f"evaluation {ev['id']} still pending after {timeout:g} s")
            time.sleep(poll)
            ev = self._json("GET", where)
        return ev

    def evaluations(self, job_id: str) -> list[dict[str, Any]]:
        """The job's evaluations, newest first (pending ones included)."""
        return self._json("GET", f"/api/jobs/{job_id}/evaluations")

    def evaluation(self, job_id: str, evaluation_id: str) -> dict[str, Any]:
        return self._json("GET", f"/api/jobs/{job_id}/evaluations/{evaluation_id}")

    def cancel_evaluation(self, job_id: str, evaluation_id: str) -> dict[str, Any]:
        """Cancel a pending evaluation (409 for one that is finished)."""
        return self._json("POST", f"/api/jobs/{job_id}/evaluations/{evaluation_id}/cancel")

    def events(self, job_id: str, after: int = 0) -> Iterator[tuple[int, str, str]]:
        """(id, event, data) from the job's Server-Sent Events stream, until it ends."""
        with self.http.stream("GET", f"/api/jobs/{job_id}/events", params={"after": after},
                              timeout=None) as r:
            if r.status_code != 200:
                raise ApiError(r.status_code, r.read().decode())
            ev_id, ev, data = 0, "message", []
            for line in r.iter_lines():
                if not line:
                    if data:
                        yield ev_id, ev, "\n".join(data)
                    ev, data = "message", []
                elif line.startswith("id:"):
                    ev_id = int(line[3:].strip())
                elif line.startswith("event:"):
                    ev = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())

    # -- queries --------------------------------------------------------------------------
    def lease(self, job_id: str, wait: float = 0.0) -> Lease | None:
        params: dict[str, Any] = {"wait": wait}
        if self.demonstrator:
            params["demonstrator"] = self.demonstrator
        r = self.request("POST", f"/api/jobs/{job_id}/queries/lease", params=params,
                         timeout=wait + 30.0)
        if r.status_code == 204:
            return None
        if r.status_code != 200:
            raise _error(r)
        d = r.json()
        return Lease(d["id"], d["seq"], QueryKind(d["kind"]), None if d["word"] is None else tuple(d["word"]),
                     d["demonstrations_wanted"], d["lease_expires_at"], d["purpose"],
                     d.get("reason"), tuple(d["start"]) if d.get("start") else None,
                     d.get("hypothesis_id"))

    def answer(self, query_id: str, accepted: bool, completed_at: int | None = None,
               demonstrations: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {"accepted": accepted, "demonstrations": demonstrations or []}
        if completed_at is not None:
            body["completed_at"] = completed_at
        params = {"demonstrator": self.demonstrator} if self.demonstrator else None
        return self._json("POST", f"/api/queries/{query_id}/answer", json=body, params=params)


def _error(r: httpx.Response) -> ApiError:
    try:
        body = r.json()
    except ValueError:
        return ApiError(r.status_code, r.text)
    if not isinstance(body, dict):
        return ApiError(r.status_code, body)
    return ApiError(r.status_code, body.get("detail", r.text), body.get("code"))
