"""API load: 8 concurrent demonstrators leasing and answering on one job.

A real server (uvicorn on loopback, a SQLite file in WAL mode) with the job runner off, and
one job pre-filled with membership queries whose words come from random walks on the map,
so demonstrators never run dry. Each demonstrator leases (no wait) and answers — half the
answers accepted with the walk as the demonstration (replayed and checked by the server),
half rejected. Prints answers per second and p50/p99 latencies of lease and answer, beside
the same percentiles of `GET /api/health` measured in the same run as a floor.

    .venv/bin/python -m benchmarks.api_load [--seconds 30] [--demonstrators 8] [--json]
"""

from __future__ import annotations

import argparse
import json
import secrets
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from client.embedded import EmbeddedServer
from server.db.models import Query
from server.learning.world import GridMap, replay


def _pct(xs: list[float], p: float) -> float:
    if not xs:
        return float("nan")
    return float(np.percentile(np.asarray(xs) * 1000.0, p))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--demonstrators", type=int, default=8)
    ap.add_argument("--queries", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    token = secrets.token_urlsafe(16)
    with tempfile.TemporaryDirectory() as tmp, EmbeddedServer(Path(tmp), token, run_jobs=False) as srv:
        admin = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        m = admin.post("/api/maps", json={"generate": {"height": 16, "width": 16, "seed": 0}}).json()
        job = admin.post("/api/jobs", json={"map_id": m["id"]}).json()
        world = GridMap(np.asarray(m["grid"]))
        rng = np.random.default_rng(0)
        walks: dict[str, tuple[list[int], list[str]]] = {}
        with srv.app.state.db.session() as s:
            for i in range(args.queries):
                word: list[int] = []
                while not word:  # a yes to the empty word needs a confirmation: walk again
                    start = [int(rng.integers(0, 16)), int(rng.integers(0, 16))]
                    actions = [world.world.actions[int(a)] for a in rng.integers(
                        0, world.world.n_actions, size=int(rng.integers(5, 40)))]
                    word = list(replay(world, start, actions).word)
                key = f"m:{','.join(map(str, word))}:{i}"
                q = Query(job_id=job["id"], seq=i + 1, kind="membership", key=key, word=word,
                          purpose="load test", demonstrations_wanted=1)
                s.add(q)
                s.flush()
                walks[q.id] = (start, actions)
        stop = time.monotonic() + args.seconds
        lease_lat: list[float] = []
        answer_lat: list[float] = []
        health_lat: list[float] = []
        answers = [0]
        lock = threading.Lock()

        def demonstrator(i: int) -> None:
            c = httpx.Client(base_url=srv.url, timeout=30,
                             headers={"Authorization": f"Bearer {job['demonstrator_token']}"})
            mine_l, mine_a, n = [], [], 0
            while time.monotonic() < stop:
                t0 = time.perf_counter()
                r = c.post(f"/api/jobs/{job['id']}/queries/lease", params={"demonstrator": f"d{i}"})
                mine_l.append(time.perf_counter() - t0)
                if r.status_code == 204:
                    break
                q = r.json()
                start, actions = walks[q["id"]]
                accept = (n % 2) == 0
                body = {"accepted": accept,
                        "demonstrations": [{"start": start, "actions": actions}] if accept else []}
                t0 = time.perf_counter()
                r = c.post(f"/api/queries/{q['id']}/answer", json=body)
                mine_a.append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
                n += 1
            with lock:
                lease_lat.extend(mine_l)
                answer_lat.extend(mine_a)
                answers[0] += n

        def health() -> None:
            c = httpx.Client(base_url=srv.url, timeout=30)
            while time.monotonic() < stop:
                t0 = time.perf_counter()
                c.get("/api/health")
                health_lat.append(time.perf_counter() - t0)
                time.sleep(0.01)

        failures: list[BaseException] = []

        def guarded(i: int) -> None:
            try:
                demonstrator(i)
            except BaseException as e:  # a refused answer is the benchmark's failure, not noise
                failures.append(e)
                raise

        threads = [threading.Thread(target=guarded, args=(i,)) for i in range(args.demonstrators)]
        threads.append(threading.Thread(target=health))
        t_start = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.monotonic() - t_start
        if failures:
            raise SystemExit(f"{len(failures)} demonstrator(s) failed: {failures[0]}")
        with srv.app.state.db.session() as s:
            from sqlalchemy import func, select

            from server.db.models import AnswerRow
            stored = s.scalar(select(func.count()).select_from(AnswerRow))
    result = {
        "demonstrators": args.demonstrators, "seconds": round(elapsed, 1), "answers": answers[0],
        "answers_stored": stored, "answers_per_second": round(answers[0] / elapsed, 1),
        "lease_p50_ms": round(_pct(lease_lat, 50), 2), "lease_p99_ms": round(_pct(lease_lat, 99), 2),
        "answer_p50_ms": round(_pct(answer_lat, 50), 2), "answer_p99_ms": round(_pct(answer_lat, 99), 2),
        "reference_health_p50_ms": round(_pct(health_lat, 50), 2),
        "reference_health_p99_ms": round(_pct(health_lat, 99), 2),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.demonstrators} demonstrators, {elapsed:.1f} s: {answers[0]} answers "
          f"({result['answers_per_second']}/s), {stored} stored")
    print(f"{'':18}{'p50 ms':>10}{'p99 ms':>10}")
    for name, xs in (("lease", lease_lat), ("answer", answer_lat),
                     ("health (reference)", health_lat)):
        print(f"{name:18}{_pct(xs, 50):>10.2f}{_pct(xs, 99):>10.2f}")


if __name__ == "__main__":
    main()
