"""What idle sockets can do to `atig serve` (run under a 1,024 open-file limit, as a default
Linux account has): nothing. 1,100 sockets that send nothing or half a request don't lock a
client out, and each is closed once its request head is overdue."""

from __future__ import annotations

import contextlib
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from client.embedded import free_port

pytestmark = pytest.mark.slow


@pytest.fixture
def limited_server(tmp_path, admin_token):
    """`atig serve` with ``ulimit -n 1024`` and a 2 s request-head timeout."""
    port = free_port()
    atig = str(Path(sys.executable).with_name("atig"))
    env = {**os.environ, "ATIG_ADMIN_TOKEN": admin_token, "ATIG_HEADER_TIMEOUT_SECONDS": "2",
           "ATIG_DATABASE_URL": f"sqlite:///{tmp_path / 'atig.db'}"}
    proc = subprocess.Popen(["bash", "-c", f'ulimit -n 1024 && exec "{atig}" serve --port {port} '
                             "--log-level warning"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            assert time.monotonic() < deadline and proc.poll() is None, "no server"
            time.sleep(0.2)
    with open(f"/proc/{proc.pid}/limits") as f:
        assert any(line.startswith("Max open files") and "1024" in line for line in f)
    yield port, url
    proc.terminate()
    proc.wait(timeout=30)


def _open_idle(port: int, n: int) -> list[socket.socket]:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < n + 200:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, n + 500), hard))
    socks = []
    for i in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        if i % 2:  # half a request head, the rest never comes
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")
        socks.append(s)
    return socks


def _closed(s: socket.socket) -> bool:
    s.settimeout(0.01)
    try:
        return s.recv(1) == b""
    except (TimeoutError, BlockingIOError):
        return False
    except OSError:
        return True


def test_1100_idle_sockets_do_not_lock_a_client_out_and_are_closed(limited_server):
    port, url = limited_server
    socks = _open_idle(port, 1100)
    try:
        for _ in range(5):  # at once, while every idle socket is still open or just evicted
            t0 = time.monotonic()
            r = httpx.get(f"{url}/api/health", timeout=5)
            assert r.status_code == 200 and time.monotonic() - t0 < 2.0
        time.sleep(3.0)  # past the 2 s head timeout: every idle socket has been closed
        still_open = [s for s in socks if not _closed(s)]
        assert len(still_open) == 0, f"{len(still_open)} idle sockets still open"
        assert httpx.get(f"{url}/api/health", timeout=5).status_code == 200
    finally:
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()


def test_a_request_in_progress_is_never_evicted_nor_timed_out(limited_server, admin_token):
    """A request whose head has come (its body still coming, or its answer a long poll) is
    closed neither by the head timeout nor by idle sockets arriving meanwhile."""
    port, url = limited_server
    with httpx.Client(base_url=url, timeout=10) as c:
        assert c.get("/api/health").status_code == 200
        body = b'{"x": 1}'
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            # a POST whose body arrives 3 s (past the head timeout) after its head
            s.sendall(b"POST /api/maps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      + f"Authorization: Bearer {admin_token}\r\n".encode()
                      + f"Content-Length: {len(body)}\r\n\r\n".encode())
            socks = _open_idle(port, 1000)
            try:
                time.sleep(3.0)
                s.sendall(body)
                reply = s.recv(4096)
            finally:
                for x in socks:
                    x.close()
            assert reply.startswith(b"HTTP/1.1 422"), reply[:100]  # answered, not dropped
