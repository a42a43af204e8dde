"""A whole ATIG-DIRL job in process: where the time goes, IRL gradient steps against the rest.

    python -m benchmarks.end_to_end [--json] [--tasks task1 task3] [--sizes 16 48 96 128]
                                    [--map-seed 0] [--reference-words 8]
                                    [--solvers layered-vi soft-vi]

Each (task, size) runs ``run_atig`` to the end on ``generate_map(size, size, map_seed)`` with
the scripted demonstrator (``server.learning.demonstrator``, seed 1) and the core's default
parameters (the IRL solver: each of ``--solvers`` in turn, by default the service's), in a
fresh subprocess (so no map structure or cache carries over from one row to the next; torch's
lazy imports at the first optimiser are paid before the clock starts).
A row: ``seconds`` (the job's wall time), ``irl_seconds`` (all IRL gradient steps,
``accumulate_gradient`` of the solver, together), ``outside_irl_seconds`` (the rest),
``questions`` (put to the demonstrator), ``gradient_steps``, and where the rest went:
``planner_seconds`` (executability checks and plans), ``demonstrator_seconds`` (the scripted
demonstrator answering and demonstrating, planner calls included).

Reference, measured in the same worker right after the job: the plain BFS planner this
project used before (``testkit.planner_reference``) deciding executability of the
words the job checked — a sample of ``--reference-words`` of them, timed, and the total for all
of them extrapolated from it (``reference_executable_seconds_est``) — next to the current
planner on the same sample from a cold start (``executable_seconds_cold``, building the map's
structure included). ``machine_ref_ms`` is ``benchmarks.irl_step``'s fixed one-thread
workload timed before the row (about 50 ms on a quiet machine; more: the shared cores were
busy).

The target: outside the IRL steps at most the IRL time at every size >= 48. Progress goes to
stderr, rows to stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# -- the worker: one job, timed -------------------------------------------------------------------
class _Timer:
    """Wraps a callable and adds up the time spent in it (outermost calls only)."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.seconds = 0.0
        self.calls = 0
        self._depth = 0

    def __call__(self, *args, **kwargs):
        if self._depth:
            return self.fn(*args, **kwargs)
        self._depth += 1
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1
            self._depth -= 1


def _method_timer(cls, name: str) -> _Timer:
    """Time ``cls.name`` (a method, or a module's function) in place."""
    timer = _Timer(getattr(cls, name))

    def wrapper(*args, **kwargs):
        return timer(*args, **kwargs)

    setattr(cls, name, wrapper)
    return timer


def worker(task_name: str, size: int, map_seed: int, reference_words: int,
           solver: str) -> dict:
    import numpy as np
    import torch

    from server.threads import apply_torch_threads
    apply_torch_threads()
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # torch's lazy imports, off the clock

    from server.learning import planner, regions
    from server.learning.atig import AtigParams, run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.dfa import load_task
    from server.learning.irl import IRLObjective
    from server.learning.mapgen import generate_map
    from server.learning.params import TrainingParams
    from testkit import planner_reference

    world = generate_map(size, size, seed=map_seed)
    task = load_task(task_name)
    irl = _method_timer(IRLObjective, "accumulate_gradient")
    checked: dict[tuple[int, ...], None] = {}
    exec_fn = regions.RegionGraph.executable

    def executable(self, word):
        checked.setdefault(tuple(int(x) for x in word), None)
        return exec_fn(self, word)

    regions.RegionGraph.executable = executable
    # the planner's parts (none calls another): executability, cost-to-go tables, walks
    planner_timers = [_method_timer(regions.RegionGraph, "executable"),
                      _method_timer(planner.MapPlanner, "layers"),
                      _method_timer(planner.MapPlanner, "descend"),
                      _method_timer(planner, "planner_for")]
    demo_answer = _method_timer(ScriptedDemonstrator, "answer")
    demo_free = _method_timer(ScriptedDemonstrator, "demonstrate")
    def on_progress(kind: str, info: dict) -> None:
        if kind == "train":
            _progress(f"    {task_name} {size}x{size}: training, iteration {info['iteration']}")
        elif kind == "step":
            _progress(f"    {task_name} {size}x{size}: step {info['step']}, "
                      f"success {info['success']:.3f}")

    demonstrator = ScriptedDemonstrator(world, task, seed=1)
    t0 = time.perf_counter()
    params = AtigParams(seed=0, training=TrainingParams(solver=solver))
    result = run_atig(world, demonstrator, params, on_progress=on_progress)
    seconds = time.perf_counter() - t0
    row = {
        "task": task_name, "size": size, "solver": solver, "seconds": round(seconds, 2),
        "irl_seconds": round(irl.seconds, 2),
        "questions": result.questions,
        "outside_irl_seconds": round(seconds - irl.seconds, 2),
        "gradient_steps": irl.calls,
        "planner_seconds": round(sum(t.seconds for t in planner_timers), 3),
        "demonstrator_seconds": round(demo_answer.seconds + demo_free.seconds, 3),
        "iterations": len(result.iterations),
        "success_ratio": result.success_ratio,
        "dfa_exact": result.dfa is not None and result.dfa.equivalent(task),
        "words_checked": len(checked),
    }
    # the reference: the old BFS on a sample of the words this job checked, and ours cold
    regions.RegionGraph.executable = exec_fn
    words = list(checked)
    rng = np.random.default_rng(0)
    sample = [words[i] for i in sorted(rng.choice(len(words), min(reference_words, len(words)),
                                                  replace=False))] if words else []
    fresh = type(world)(world.grid.copy())
    planner._maps.clear()  # ours from a cold start: the map's structure is built again
    t0 = time.perf_counter()
    ours = [planner.executable(fresh, w) for w in sample]
    row["executable_seconds_cold"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    ref = [planner_reference.executable(world, w) for w in sample]
    ref_s = time.perf_counter() - t0
    assert ours == ref, "the planner and its reference disagree"
    row["reference_sample"] = len(sample)
    row["reference_executable_seconds_sample"] = round(ref_s, 3)
    row["reference_executable_seconds_est"] = (round(ref_s / len(sample) * len(words), 1)
                                               if sample else 0.0)
    return row


# -- the driver ---------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    from server.learning.params import TrainingParams

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON object a line")
    ap.add_argument("--tasks", nargs="+", default=["task1", "task3"])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 48, 96, 128])
    ap.add_argument("--map-seed", type=int, default=0)
    ap.add_argument("--reference-words", type=int, default=8,
                    help="words the old BFS planner is timed on per row (default: %(default)s)")
    ap.add_argument("--solvers", nargs="+", default=[TrainingParams().solver],
                    help="IRL solvers, one job each per (task, size), in turn")
    ap.add_argument("--worker", nargs=3, metavar=("TASK", "SIZE", "SOLVER"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        row = worker(args.worker[0], int(args.worker[1]), args.map_seed, args.reference_words,
                     args.worker[2])
        print(json.dumps(row), flush=True)
        return 0


    from benchmarks.irl_step import machine_reference_ms
    from server.threads import apply_torch_threads
    apply_torch_threads()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    runs = [(t, s, v) for s in args.sizes for t in args.tasks for v in args.solvers]
    rows = []
    for k, (task, size, solver) in enumerate(runs, 1):
        ref_ms = machine_reference_ms()
        _progress(f"[{k}/{len(runs)}] {task} {size}x{size} {solver} "
                  f"(machine reference {ref_ms:.0f} ms)")
        cmd = [sys.executable, "-m", "benchmarks.end_to_end", "--worker", task, str(size),
               solver, "--map-seed", str(args.map_seed), "--reference-words", str(args.reference_words)]
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        if proc.returncode != 0:
            row = {"task": task, "size": size, "solver": solver, "seconds": None, "irl_seconds": None,
                   "questions": None, "error": f"worker exited {proc.returncode}"}
        else:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["machine_ref_ms"] = round(ref_ms, 1)
        rows.append(row)
        if row.get("seconds") is not None:
            _progress(f"[{k}/{len(runs)}] {task} {size}x{size}: {row['seconds']:.1f} s, IRL "
                      f"{row['irl_seconds']:.1f} s, rest {row['outside_irl_seconds']:.1f} s, "
                      f"{row['questions']} questions")
        if args.json:
            print(json.dumps(row), flush=True)
    ok = all(r.get("seconds") is not None and
             (r["size"] < 48 or r["outside_irl_seconds"] <= r["irl_seconds"]) for r in rows)
    if not args.json:
        print(f"{'task':>6} {'size':>5} {'solver':>10} {'seconds':>8} {'IRL s':>7} {'rest s':>7} "
              f"{'planner s':>9} {'demo s':>7} {'questions':>9} {'steps':>5} "
              f"{'old BFS exec s (est)':>20} {'machine ms':>10}")
        for r in rows:
            if r.get("seconds") is None:
                print(f"{r['task']:>6} {r['size']:>5} {r['solver']:>10}  {r.get('error')}")
                continue
            print(f"{r['task']:>6} {r['size']:>5} {r['solver']:>10} {r['seconds']:>8.1f} "
                  f"{r['irl_seconds']:>7.1f} "
                  f"{r['outside_irl_seconds']:>7.1f} {r['planner_seconds']:>9.2f} "
                  f"{r['demonstrator_seconds']:>7.2f} {r['questions']:>9} "
                  f"{r['gradient_steps']:>5} {r['reference_executable_seconds_est']:>20.1f} "
                  f"{r['machine_ref_ms']:>10.0f}")
    _progress("target (time outside IRL steps <= IRL time at every size >= 48): "
              + ("met" if ok else "NOT met"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
