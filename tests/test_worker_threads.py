"""Torch threads are decided per process: ``atig worker`` applies ``ATIG_TORCH_THREADS`` (or its
``--threads``) and says in its log how many threads torch uses in a step's thread.

The workers here run without ``OMP_NUM_THREADS`` in their environment (``scripts/test.sh``
exports it, and with it set torch would start one thread whatever the worker did): left to
itself torch takes one thread per core."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server.threads import apply_torch_threads, available_cores

ATIG = str(Path(sys.executable).with_name("atig"))
REPORT = re.compile(r"(\d+) at once, torch threads (\d+) each")
#: what would decide torch's threads behind the worker's back
HIDING = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "ATIG_TORCH_THREADS")


def _environment(db_url: str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in HIDING}
    return {**env, "ATIG_DATABASE_URL": db_url, **extra}


def _reported(procs: list[tuple[subprocess.Popen, Path]], timeout: float = 120.0
              ) -> list[tuple[int, int]]:
    """(steps at once, torch threads) from each worker's log line, once all have said it."""
    deadline = time.monotonic() + timeout
    found: dict[int, tuple[int, int]] = {}
    while len(found) < len(procs) and time.monotonic() < deadline:
        for k, (proc, log) in enumerate(procs):
            m = REPORT.search(log.read_text()) if log.exists() else None
            if m:
                found[k] = (int(m.group(1)), int(m.group(2)))
            elif proc.poll() is not None:
                pytest.fail(f"worker {k} exited ({proc.returncode}):\n{log.read_text()[-3000:]}")
        time.sleep(0.2)
    assert len(found) == len(procs), [log.read_text()[-2000:] for _, log in procs]
    return [found[k] for k in range(len(procs))]


@pytest.mark.postgres
def test_a_worker_applies_the_torch_threads_setting_without_omp_num_threads(postgres_url,
                                                                           tmp_path):
    runs = [([], {}),  # the default: one thread, whatever the cores
            ([], {"ATIG_TORCH_THREADS": "3"}),
            (["--threads", "2", "--concurrency", "2"], {"ATIG_TORCH_THREADS": "3"})]
    procs = []
    try:
        for k, (argv, extra) in enumerate(runs):
            log = tmp_path / f"w{k}.log"
            with open(log, "ab") as out:
                procs.append((subprocess.Popen(
                    [ATIG, "worker", "--name", f"w{k}", *argv],
                    env=_environment(postgres_url, **extra), stdout=out,
                    stderr=subprocess.STDOUT), log))
        assert _reported(procs) == [(1, 1), (1, 3), (2, 2)]
    finally:
        for proc, _ in procs:
            proc.terminate()
        for proc, _ in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


def test_a_worker_refuses_zero_threads_or_steps(tmp_path):
    for argv in (["--threads", "0"], ["--concurrency", "0"]):
        r = subprocess.run([ATIG, "worker", *argv], capture_output=True, text=True, timeout=120,
                           env=_environment("postgresql+psycopg://nobody@127.0.0.1:1/none"))
        assert r.returncode == 2, r.stdout + r.stderr
        assert "at least 1" in r.stdout


def test_the_threads_apply_to_threads_started_later():
    import torch

    before = torch.get_num_threads()
    try:
        assert apply_torch_threads(2) == 2
        assert apply_torch_threads(1) == 1
    finally:
        torch.set_num_threads(before)
    assert available_cores() >= 1
