"""`atig reproduce --quick`: the experiment end to end on short budgets, in a tmp folder."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from experiments import plots, reproduce
from server.learning.dfa import load_task

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _quick(out) -> None:
    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    args = parser.parse_args(["--quick", "--out", str(out), "--no-progress"])
    assert reproduce.main(args) == 0


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    _quick(out)
    return out


def _without_times(x):
    """results.json less its wall-clock figures (the only thing a rerun may change)."""
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items()
                if k not in ("wall_time_s", "wall_s", "wall_time_by_gamma")}
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


@pytest.mark.slow
def test_a_rerun_with_the_same_seeds_gives_the_same_results(quick_run, tmp_path):
    """Rerun in a fresh process, with another string-hash seed (set and dict orders of
    strings change with it) and another torch thread setting in the environment."""
    env = {**os.environ, "PYTHONHASHSEED": "12345", "OMP_NUM_THREADS": "2"}
    subprocess.run([sys.executable, "-m", "experiments.reproduce", "--quick", "--out",
                    str(tmp_path), "--no-progress"], check=True, env=env, cwd=ROOT,
                   capture_output=True, timeout=300)
    first = json.loads((quick_run / "results.json").read_text())
    again = json.loads((tmp_path / "results.json").read_text())
    assert _without_times(again) == _without_times(first)


@pytest.mark.slow
def test_quick_run_writes_results_of_the_right_shape(quick_run):
    data = json.loads((quick_run / "results.json").read_text())
    for task in reproduce.TASKS:
        assert set(reproduce.METHODS) <= set(data[task])
        for method in reproduce.METHODS:
            e = data[task][method]
            for key in ("test_mean", "test_std", "train", "iterations", "questions",
                        "dfa_exact"):
                assert key in e
            assert 0.0 <= e["test_mean"] <= 1.0 and e["test_std"] >= 0.0
            assert 0.0 <= e["train"] <= 1.0
            assert len(e["per_training_map"]) == 1 and len(e["per_training_map"][0]["test"]) == 1
            assert e["per_training_map"][0]["curve"], "a training curve"
        atig = data[task]["atig-dirl"]
        # the task DFA is inferred exactly, in at most three iterations
        assert atig["dfa_exact"] is True
        assert 1 <= atig["iterations"] <= 3
        assert atig["questions"] > 0
        learned = atig["per_training_map"][0]["dfa"]
        assert learned["states"] and load_task(task).n_states == len(learned["states"])
        # the baselines trained on the very demonstrations ATIG-DIRL used
        for method in ("irl-ib", "memoryless"):
            assert data[task][method]["demonstrations"] == atig["demonstrations"]
            assert data[task][method]["iterations"] is None
        assert data[task]["wall_time_s"] > 0
    meta = data["meta"]
    assert not set(meta["training_map_seeds"]) & set(meta["test_map_seeds"])


@pytest.mark.slow
def test_quick_run_writes_report_and_small_figures(quick_run):
    md = (quick_run / "results.md").read_text()
    assert "ATIG-DIRL" in md and "IRL-IB" in md and "paper" in md
    for task in reproduce.TASKS:
        for name in (f"results-training-{task}.png", f"dfa-{task}.png"):
            assert name in md
            png = quick_run / name
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert png.stat().st_size < 300_000
    assert (quick_run / "results-test.png").stat().st_size < 300_000


def test_dfa_drawing_falls_back_to_matplotlib_without_dot(tmp_path, monkeypatch):
    monkeypatch.setattr(plots.shutil, "which", lambda name: None)
    path, how = plots.draw_dfa(load_task("task1"), tmp_path / "dfa.png", title="task 1")
    assert how == "matplotlib"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_map_seeds_are_disjoint_and_arguments_are_checked():
    train, test, robust = reproduce.map_seeds(3, 3, 10, 6)
    assert len(set(train)) == 3 and len(set(test)) == 10 and len(set(robust)) == 6
    assert not set(train) & set(test) and not set(robust) & (set(train) | set(test))
    with pytest.raises(ValueError):
        reproduce.map_seeds(0, 0, 10)
    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    assert reproduce.main(parser.parse_args(["--tasks", "nope", "--no-progress"])) == 2
