"""Helpers for tests that drive a real server over HTTP."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from client.api import AtigClient
from client.oracle import FINISHED, ScriptedOracle
from server.learning.dfa import load_task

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


# -- `atig serve` as a child process (its memory and CPU can be read from /proc) ----------
class ServeProcess:
    """`atig serve` on a free loopback port with a SQLite file, settings from ``env``."""

    def __init__(self, db_path: Path, token: str, env: dict[str, str] | None = None) -> None:
        from client.embedded import free_port

        self.db_url = f"sqlite:///{db_path}"
        self.token = token
        self.env = {**os.environ, "ATIG_ADMIN_TOKEN": token, **(env or {})}
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> ServeProcess:
        atig = str(Path(sys.executable).with_name("atig"))
        self.proc = subprocess.Popen([atig, "serve", "--port", str(self.port), "--database-url",
                                      self.db_url, "--log-level", "warning"], env=self.env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("atig serve exited at start")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("atig serve did not start within 60 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)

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
    from server.learning.world import ACTIONS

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
