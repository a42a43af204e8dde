"""`atig run` with a world or a map of one's own: what it refuses, in one line and exit 2,
before any server starts; and a named task on a walled 8-move world learned end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from client import reward_bundle

ATIG = str(Path(sys.executable).with_name("atig"))
WORLD = {"objects": [{"name": "floor"}, {"name": "wall", "blocks": True},
                     {"name": "charger"}, {"name": "shelf"}, {"name": "dock"}],
         "regions": [{"name": "charger", "object": "charger"},
                     {"name": "shelf", "object": "shelf"}, {"name": "dock", "object": "dock"}],
         "labelling": "cell", "moves": 8}
TASK = {"states": ["q0", "q1", "q2", "qf"], "initial": "q0", "accepting": ["q2"],
        "transitions": {"q0": {"charger": "q1", "shelf": "qf", "dock": "qf"},
                        "q1": {"charger": "q1", "shelf": "qf", "dock": "q2"},
                        "q2": {"charger": "q2", "shelf": "q2", "dock": "q2"},
                        "qf": {"charger": "qf", "shelf": "qf", "dock": "qf"}}}


def run(tmp_path: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([ATIG, "run", "--out", str(tmp_path / "runs"), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path)


@pytest.fixture
def files(tmp_path):
    (tmp_path / "world.json").write_text(json.dumps(WORLD))
    (tmp_path / "task.json").write_text(json.dumps(TASK))
    return tmp_path


@pytest.mark.parametrize(("args", "words"), [
    (["--world", "world.json", "--size", "4", "4"], "--size must be 8..128 a side, got 4x4"),
    (["--size", "200", "16"], "--size must be 8..128"),
    (["--world", "world.json", "--task", "task1"], "task1 is a task over 4 region types"),
    (["--task", "task.json"], "unknown symbols ['charger', 'dock', 'shelf'] (the world's "
     "regions: building, tree, barrel, rock"),  # region names, but the paper's world
    (["--world", "missing.json"], "can't read the world file missing.json"),
    (["--map", "world.json"], "needs a \"grid\""),
    (["--world", "world.json", "--slip", "1.5"], "--slip must be in [0, 1)"),
])
def test_bad_runs_are_one_line_errors(files, args, words):
    out = run(files, *args)
    assert out.returncode == 2, out.stdout + out.stderr
    text = " ".join(out.stdout.split())
    assert words in text, text
    assert "Traceback" not in out.stdout + out.stderr


@pytest.mark.slow
def test_a_named_task_on_a_walled_map_of_ones_own(files):
    grid = [[0] * 10 for _ in range(10)]
    for r in range(8):
        grid[r][5] = 1  # a wall down the middle, open at the bottom
    grid[0][0], grid[5][2], grid[9][9] = 2, 3, 4
    (files / "map.json").write_text(json.dumps({"grid": grid, "world": WORLD}))
    out = run(files, "--map", "map.json", "--task", "task.json", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(next((files / "runs").glob("*/report.json")).read_text())
    assert report["dfa_equivalent_to_task"] and report["status"] == "succeeded"
    # the run folder holds the job's reward bundle, of this world, usable on another map of it
    bundle = reward_bundle.load(report["bundle"])
    assert bundle.card["world"]["moves"] == 8 and bundle.region_names == ("charger", "shelf", "dock")
    assert bundle.card["provenance"]["job_id"] == report["job_id"]
    other = [[0] * 12 for _ in range(9)]
    other[4][3], other[8][11] = 2, 4
    assert bundle.reward_table(bundle.map(other)).shape == (bundle.n_memory, 9, 12, 8)
