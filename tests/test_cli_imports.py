"""The light commands stay light: ``atig --help``, ``atig jobs`` and ``atig oracle`` import no
torch (about two seconds of every call) and none of the server's stack they don't use.

Each command runs in a subprocess of its own, which writes the heavy modules it ended up with
to a file at exit (``sys.modules``: whatever was imported, however)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import start_job

from client.api import AtigClient

HEAVY = ("torch", "sqlalchemy", "fastapi", "uvicorn")

#: runs the ``atig`` entry point, then writes the heavy top-level modules loaded to argv[1]
_RUN = f"""\
import atexit, json, sys
out = sys.argv.pop(1)
heavy = {HEAVY!r}
atexit.register(lambda: open(out, "w").write(json.dumps(
    sorted(m for m in sys.modules if m.split(".")[0] in heavy))))
from client.cli import main
sys.exit(main())
"""


def start_atig(args: list[str], report: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _RUN, str(report), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def heavy_modules(proc: subprocess.Popen, report: Path, timeout: float = 60.0) -> list[str]:
    output, _ = proc.communicate(timeout=timeout)
    assert report.exists(), output
    return json.loads(report.read_text())


def run_atig(args: list[str], tmp_path: Path) -> tuple[int, list[str]]:
    report = tmp_path / f"modules-{len(list(tmp_path.glob('modules-*')))}.json"
    proc = start_atig(args, report)
    mods = heavy_modules(proc, report)
    return proc.returncode, mods


@pytest.mark.parametrize("args", [["--help"], ["jobs", "--help"], ["oracle", "--help"],
                                  ["reproduce", "--help"], ["run", "--help"], ["export", "--help"]])
def test_help_imports_no_heavy_module(args, tmp_path) -> None:
    rc, mods = run_atig(args, tmp_path)
    assert rc == 0
    assert mods == []


def test_the_harness_sees_a_heavy_module_when_one_is_imported(tmp_path) -> None:
    """The check above would pass vacuously if the report missed imports: it doesn't."""
    report = tmp_path / "modules.json"
    code = _RUN.replace("from client.cli import main", "import sqlalchemy\nfrom client.cli import main")
    proc = subprocess.Popen([sys.executable, "-c", code, str(report), "--help"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert "sqlalchemy" in heavy_modules(proc, report)


def test_jobs_and_oracle_against_a_live_server_import_no_heavy_module(
        live_server, admin_token, tmp_path) -> None:
    admin, job = start_job(live_server.url, admin_token)
    # the scripted demonstrator answers (demonstrations included) until the job is cancelled
    report = tmp_path / "oracle.json"
    oracle = start_atig(["oracle", "--url", live_server.url, "--token", job["demonstrator_token"],
                         "--job", job["id"], "--task", "task1"], report)
    try:
        deadline = time.monotonic() + 120
        while admin.job(job["id"])["effort"]["demonstrations"] < 1:
            assert oracle.poll() is None and time.monotonic() < deadline, oracle.stdout.read()
            time.sleep(0.2)
    finally:
        admin.cancel(job["id"])
    assert heavy_modules(oracle, report) == []
    assert oracle.returncode == 1  # the job ended, and not as succeeded

    env_args = ["--url", live_server.url, "--token", admin_token]
    for args in (["jobs", *env_args], ["jobs", "show", job["id"], *env_args],
                 ["jobs", "watch", job["id"], *env_args]):
        rc, mods = run_atig(args, tmp_path)
        assert (rc, mods) == (0, []), args
    assert AtigClient(live_server.url, admin_token).job(job["id"])["status"] == "cancelled"
