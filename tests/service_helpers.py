"""Helpers for tests that drive a real server over HTTP."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from client.api import AtigClient
from client.oracle import FINISHED, ScriptedOracle
from server.learning.dfa import load_task
from server.learning.world import GridMap

FAST = {"max_steps": 40, "min_steps": 20, "demonstrations_per_word": 5, "seed": 0}


def start_job(url: str, admin_token: str, map_seed: int = 0, params: dict | None = None,
              size: int = 16) -> tuple[AtigClient, dict]:
    admin = AtigClient(url, admin_token)
    m = admin.generate_map(size, size, map_seed)
    job = admin.create_job(m["id"], "atig-dirl", {**FAST, **(params or {})})
    return admin, job


def wait_finished(admin: AtigClient, job_id: str, timeout: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = admin.job(job_id)
        if j["status"] in FINISHED:
            return j
        time.sleep(0.2)
    raise TimeoutError(f"job {job_id} did not finish: {admin.job(job_id)}")


def run_oracles(url: str, job: dict, task: str, n: int = 1, retry_for: float = 60.0
                ) -> tuple[list[ScriptedOracle], list[threading.Thread]]:
    oracles, threads = [], []
    for i in range(n):
        client = AtigClient(url, job["demonstrator_token"], retry_for=retry_for,
                            demonstrator=f"oracle-{i}")
        o = ScriptedOracle(client, job["id"], load_task(task), seed=0)
        t = threading.Thread(target=o.run, kwargs={"poll": 0.5}, daemon=True)
        t.start()
        oracles.append(o)
        threads.append(t)
    return oracles, threads


#: run a test on SQLite and on PostgreSQL (ids ``sqlite``, ``postgresql``): it takes the
#: ``backend`` fixture, or ``database_url`` / ``live_server``, which follow it (conftest.py)
BOTH_BACKENDS = pytest.mark.parametrize(
    "backend", ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])


def kill_process(proc: subprocess.Popen | None) -> None:
    """SIGKILL: no shutdown code runs (a crash, an OOM kill, a pulled plug)."""
    assert proc is not None
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


def stop_process(proc: subprocess.Popen | None) -> None:
    """SIGTERM, then SIGKILL if it has not ended within 30 s."""
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


# -- `atig serve` as a child process (its memory and CPU can be read from /proc) ----------
class ServeProcess:
    """`atig serve` on a free loopback port, settings from ``env``. ``db`` is a database URL
    (any SQLAlchemy URL, e.g. the ``postgres_url`` fixture's) or the path of a SQLite file;
    the server gets it as ATIG_DATABASE_URL, as a deployment passes it. ``log`` names a file
    for the server's output (default: discarded)."""

    def __init__(self, db: Path | str, token: str, env: dict[str, str] | None = None,
                 log: Path | None = None) -> None:
        from client.embedded import free_port

        self.db_url = db if isinstance(db, str) and "://" in db else f"sqlite:///{db}"
        self.token = token
        self.env = {**os.environ, "ATIG_ADMIN_TOKEN": token, "ATIG_DATABASE_URL": self.db_url,
                    **(env or {})}
        self.log = log
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> ServeProcess:
        atig = str(Path(sys.executable).with_name("atig"))
        out = open(self.log, "ab") if self.log else subprocess.DEVNULL  # noqa: SIM115
        try:
            self.proc = subprocess.Popen([atig, "serve", "--port", str(self.port),
                                          "--log-level", "warning"], env=self.env,
                                         stdout=out, stderr=subprocess.STDOUT if self.log
                                         else subprocess.DEVNULL)
        finally:
            if self.log:
                out.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"atig serve exited at start (status {self.proc.returncode})"
                                   + (f"; its output is in {self.log}" if self.log else ""))
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError(f"atig serve did not start within {timeout:.0f} s")

    def schema_version(self) -> str | None:
        """The Alembic revision the server's database is at (None: not migrated), read from
        the database itself: proof of which database the server uses."""
        from sqlalchemy import create_engine, inspect, text

        eng = create_engine(self.db_url)
        try:
            with eng.connect() as c:
                if "alembic_version" not in inspect(c).get_table_names():
                    return None
                return c.execute(text("SELECT version_num FROM alembic_version")).scalar()
        finally:
            eng.dispose()

    def kill(self) -> None:
        kill_process(self.proc)

    def stop(self) -> None:
        stop_process(self.proc)

    def restart(self) -> ServeProcess:
        self.stop()
        return self.start()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def status_kb(self, field: str) -> int:
        """A field of /proc/<pid>/status in kB (VmHWM: peak resident memory)."""
        with open(f"/proc/{self.pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
        raise KeyError(field)

    def cpu_seconds(self) -> float:
        """User + system CPU time the server has used so far."""
        with open(f"/proc/{self.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def client(self, token: str | None = None, **kw) -> AtigClient:
        return AtigClient(self.url, token or self.token, retry_for=kw.pop("retry_for", 5.0), **kw)


def raw_request(port: int, head: bytes, body: bytes = b"", read_for: float = 5.0) -> bytes:
    """Send ``head`` (request line and headers, CRLF-terminated) and ``body`` over a plain
    loopback socket; returns what came back within ``read_for`` seconds (the server may
    close early; a refused rest of the body is not an error)."""
    with socket.create_connection(("127.0.0.1", port), timeout=read_for) as s:
        with contextlib.suppress(OSError):
            s.sendall(head + body)
        return read_response(s, read_for)


def read_response(s: socket.socket, read_for: float) -> bytes:
    """Bytes from ``s`` until it closes, a whole response has come, or ``read_for`` s passed."""
    out = b""
    deadline = time.monotonic() + read_for
    while time.monotonic() < deadline:
        s.settimeout(max(deadline - time.monotonic(), 0.01))
        try:
            chunk = s.recv(65536)
        except (TimeoutError, OSError):
            break
        if not chunk:
            break
        out += chunk
        head, sep, rest = out.partition(b"\r\n\r\n")
        if sep:
            length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                           if line.lower().startswith(b"content-length:")), None)
            if length is not None and len(rest) >= length:
                break
    return out


def status_of(response: bytes) -> int | None:
    """The status code of a raw HTTP response (None if nothing came back)."""
    parts = response.split(b" ", 2)
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None


def in_and_out(world, symbols: int) -> tuple[list[int], list[str]]:
    """A demonstration whose word is ``symbols`` events: start on a region's edge cell, then
    step out of the region and back in, again and again."""
    from testkit.paper import ACTIONS

    back = {"up": "down", "down": "up", "left": "right", "right": "left"}
    for r in range(world.height):
        for c in range(world.width):
            if world.label((r, c)) is None:
                continue
            for a in ACTIONS:
                n = world.step((r, c), ACTIONS.index(a))
                if n != (r, c) and world.label(n) is None:
                    return [r, c], [a, back[a]] * (symbols - 1)
    raise ValueError("no region with an unlabelled neighbour on this map")


class HealthWatch:
    """Samples ``/api/health`` latency and the server's VmHWM every ``interval`` s from a
    separate process (so the test's own work cannot skew the figures) until the block
    ends, or ``max_s`` seconds at most."""

    def __init__(self, srv: ServeProcess, interval: float = 0.02, max_s: float = 90.0) -> None:
        self.args = [sys.executable, __file__, "--watch", srv.url, str(srv.pid), str(interval),
                     str(max_s)]
        self.latencies: list[float] = []
        self.errors: list[str] = []
        self.peak_kb = 0
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> HealthWatch:
        self.proc = subprocess.Popen(self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "started"
        return self

    def __exit__(self, *exc) -> None:
        assert self.proc is not None
        out, _ = self.proc.communicate("stop\n", timeout=30)
        import json

        got = json.loads(out)
        self.latencies, self.errors, self.peak_kb = got["latencies"], got["errors"], got["peak_kb"]

    @property
    def p99(self) -> float:
        ordered = sorted(self.latencies)
        return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def _watch(url: str, pid: int, interval: float, max_s: float) -> None:
    import json
    import select as _select

    latencies: list[float] = []
    errors: list[str] = []
    peak = 0
    deadline = time.monotonic() + max_s
    print("started", flush=True)
    with httpx.Client(base_url=url, timeout=5) as c:
        while time.monotonic() < deadline and not _select.select([sys.stdin], [], [], 0)[0]:
            t0 = time.perf_counter()
            try:
                if c.get("/api/health").status_code != 200:
                    errors.append("health not 200")
            except httpx.HTTPError as exc:
                errors.append(repr(exc))
            latencies.append(time.perf_counter() - t0)
            with open(f"/proc/{pid}/status") as f:
                peak = max([peak] + [int(line.split()[1]) for line in f
                                     if line.startswith("VmHWM:")])
            time.sleep(interval)
    print(json.dumps({"latencies": latencies, "errors": errors, "peak_kb": peak}))


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "--watch":
    _watch(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]))


def stored_job(db) -> tuple[str, str, GridMap]:
    """A new atig-dirl job (seed 0) on a stored 10x10 map: its id, the map's id and the map."""
    from server.db.models import MapRow
    from server.jobs import service
    from server.learning.mapgen import generate_map

    world = generate_map(10, 10, 1)
    with db.session() as s:
        m = MapRow(height=10, width=10, grid=world.grid.tolist(), slip=0.0, seed=1)
        s.add(m)
        s.flush()
        map_id = m.id
    view, _ = service.create_job(db, map_id, "atig-dirl", {"seed": 0}, None, lambda j: ("t", "h"))
    return view.job.id, map_id, world


@pytest.fixture(name="steps")
def job_steps(db):
    """Makes job steps on the test's database (``JobSteps``; each a process's own, as a new
    worker's), stopped after the test."""
    from server.jobs.budget import StepGuard
    from server.jobs.runner import UNBOUNDED
    from server.jobs.steps import JobSteps

    made: list[JobSteps] = []

    def make() -> JobSteps:
        made.append(JobSteps(db, StepGuard(UNBOUNDED)))
        return made[-1]

    yield make
    for s in made:
        s.guard.stop()
