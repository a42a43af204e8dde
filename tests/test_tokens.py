"""A rotated admin token stops working in every web process within ATIG_TOKEN_CACHE_SECONDS:
two `atig serve` on one database, one restarted with a new ATIG_ADMIN_TOKEN; the other kept
taking the old one (remembered) until it restarted."""

from __future__ import annotations

import time

import httpx
import pytest
from service_helpers import ServeProcess

pytestmark = pytest.mark.slow


def test_a_rotated_admin_token_stops_working_in_every_web_process(tmp_path):
    old, new = "old-admin-token-" + "x" * 8, "new-admin-token-" + "y" * 8
    env = {"ATIG_RUN_JOBS": "false", "ATIG_TOKEN_CACHE_SECONDS": "1"}
    a = ServeProcess(tmp_path / "atig.db", old, env=env).start()
    b = ServeProcess(tmp_path / "atig.db", old, env=env).start()
    try:
        for srv in (a, b):
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code == 200  # looked up, and remembered
        b.stop()
        b.env["ATIG_ADMIN_TOKEN"] = new
        b.start()  # the rotation: b stores the new token's digest
        rotated = time.monotonic()
        while True:
            code = httpx.get(f"{a.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code
            if code == 401:
                break
            assert code == 200 and time.monotonic() - rotated < 3.0, "the old token lives on"
            time.sleep(0.1)
        for srv in (a, b):
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {new}"},
                             timeout=10).status_code == 200
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code == 401
    finally:
        a.stop()
        b.stop()
