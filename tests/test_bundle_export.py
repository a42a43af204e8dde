"""A finished job's bundle, exported over REST (``atig export``), loaded in a fresh process
from a copy of the loader alone (nothing of the service imported there), reproduces the
service's own success ratio on a map the job never saw, within Monte Carlo noise."""

from __future__ import annotations

import json
import math
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from service_helpers import ServeProcess, run_oracles, start_job, wait_finished

from client import reward_bundle
from client.cli import main as atig
from server.learning.bundle import FORMAT_VERSION

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
ROLLOUTS = 1000
#: run from a copy of the loader in a directory of its own: plans with the learned reward on
#: the map, rolls the soft policy out as the service does, judges by the bundle's DFA
SCRIPT = r"""
import json, sys
import numpy as np
import reward_bundle as rb

bundle = rb.load(sys.argv[1])
spec = json.load(open(sys.argv[2]))
m = bundle.map(spec)
pol = bundle.soft_policy(m)
rng = np.random.default_rng(12345)
h, w = m.shape
horizon = 4 * (h + w) + 50
free = np.flatnonzero((m.labels.reshape(-1) < 0) & ~m.blocked.reshape(-1))
ok = 0
for _ in range(int(sys.argv[3])):
    cell = int(rng.choice(free))
    q = bundle.start_memory(m, divmod(cell, w))
    for _ in range(horizon):
        if bundle.accepts(q):
            break
        a = int(rng.choice(m.n_moves, p=pol[q, cell]))
        d = a if rng.random() >= m.slip else int(rng.choice([x for x in range(m.n_moves) if x != a]))
        e, cell = int(m.events[cell, d]), int(m.next_cell[cell, d])
        q = bundle.step_memory(q, e if e >= 0 else None)
    ok += bundle.accepts(q)
project = sorted(k for k in sys.modules if k.split(".")[0] in ("server", "client", "testkit"))
print(json.dumps({"success": ok / int(sys.argv[3]), "project_modules": project}))
"""


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bundle")
    token = secrets.token_urlsafe(16)
    srv = ServeProcess(tmp / "atig.db", token, log=tmp / "serve.log").start()
    try:
        admin, job = start_job(srv.url, token, params={"max_steps": 60, "min_steps": 30})
        _, threads = run_oracles(srv.url, job, "task1")
        final = wait_finished(admin, job["id"])
        for t in threads:
            t.join(timeout=10)
        assert final["status"] == "succeeded", final
        yield srv, admin, job, tmp, token
    finally:
        srv.stop()


def test_an_exported_bundle_reproduces_the_services_success_ratio_elsewhere(finished):
    srv, admin, job, tmp, token = finished
    out = tmp / "exported"
    assert atig(["export", job["id"], str(out), "--url", srv.url, "--token", token]) == 0
    card = json.loads((out / "card.json").read_text())
    assert card["format_version"] == FORMAT_VERSION and FORMAT_VERSION in reward_bundle.SUPPORTED_VERSIONS
    assert card["provenance"]["job_id"] == job["id"] and card["provenance"]["method"] == "atig-dirl"
    assert card["provenance"]["answers"] > 0 and card["provenance"]["demonstrations"] > 0
    assert card["dfa"] == admin.hypotheses(job["id"])[-1]["dfa"]
    lo, hi = card["reward_range"]
    assert lo < hi
    # a map the job never saw, slippery, so the figure is neither 0 nor 1
    unseen = admin.generate_map(14, 14, 77, slip=0.3)
    ev = admin.evaluate(job["id"], maps=[unseen["id"]], rollouts=ROLLOUTS)
    service = ev["results"][0]["success_ratio"]
    # elsewhere: the loader copied out, a fresh interpreter, the map as GET /api/maps returns it
    alone = tmp / "elsewhere"
    alone.mkdir()
    shutil.copy(ROOT / "client" / "reward_bundle.py", alone / "reward_bundle.py")
    (alone / "map.json").write_text(json.dumps(admin.get_map(unseen["id"])))
    (alone / "run.py").write_text(SCRIPT)
    proc = subprocess.run([sys.executable, "run.py", str(out), "map.json", str(ROLLOUTS)],
                          cwd=alone, capture_output=True, text=True, timeout=300,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["project_modules"] == []
    print(f"success ratio on the unseen map: service {service:.3f}, loader elsewhere {got['success']:.3f}")
    p = (service + got["success"]) / 2
    noise = 4 * math.sqrt(max(p * (1 - p), 0.01) * 2 / ROLLOUTS)
    assert abs(got["success"] - service) <= noise, (got["success"], service, noise)


def test_a_job_without_a_model_has_no_bundle(finished, capsys):
    srv, admin, _, tmp, token = finished
    m = admin.generate_map(10, 10, 3)
    job = admin.create_job(m["id"], "atig-dirl", {})
    r = admin.http.get(f"/api/jobs/{job['id']}/model")
    assert r.status_code == 409 and "no trained model" in r.json()["detail"]
    assert atig(["export", job["id"], str(tmp / "none"), "--url", srv.url, "--token", token]) == 1
    assert "no trained model" in " ".join(capsys.readouterr().out.split())
    assert not (tmp / "none").exists()
    admin.cancel(job["id"])
