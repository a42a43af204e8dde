"""Complete task inference on tasks the project never saw: exact DFAs with and without the
"another way?" question, next to AALpy's L# with a perfect equivalence oracle.

Seeded random tasks from :mod:`testkit.taskgen` (disjunctions of sequences of
different lengths, any-order sets with and without forbidden types, counting, avoid-until,
combinations; up to 16 states), each on one of several 16x16 maps, each learned in-process by
the session the service runs (service defaults) with the scripted demonstrator, once with the
``alternative`` query and once without. The reference in the same run: AALpy 2.0.0's L# with a
perfect equivalence oracle on the same task (its membership questions; needs
``bash scripts/setup.sh --bench``).

    .venv/bin/python -m benchmarks.task_family --json --markdown docs/task_family.md  # 50 tasks
    .venv/bin/python -m benchmarks.task_family --tasks 10
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

MAPS = 4


def make_tasks(n: int, seed: int, map_of=None, maps: int = MAPS) -> list[tuple[int, object]]:
    """(map seed, task) pairs: tasks over the map's world's alphabet that their map lets a
    demonstrator complete (from one of every 7th cell one can stand on). ``map_of(seed)``: the
    training maps (16x16 maps of the paper's world by default)."""
    from server.learning.demonstrator import shortest_completion
    from server.learning.mapgen import generate_map
    from testkit.taskgen import generate_task

    if map_of is None:
        def map_of(s: int):
            return generate_map(16, 16, s)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        map_seed = len(out) % maps
        world = map_of(map_seed)
        task = generate_task(rng, n_symbols=world.n_symbols)
        free = np.flatnonzero(~world.blocked.reshape(-1))
        if any(shortest_completion(world, task.dfa, world.cell(int(c))) is not None
               for c in free[::7]):
            out.append((map_seed, task))
    return out


def run_one(k: int, map_seed: int, task, with_alternative: bool) -> dict:

    from server.learning.atig import AtigParams, run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.mapgen import generate_map
    from server.threads import apply_torch_threads
    apply_torch_threads()
    world = generate_map(16, 16, map_seed)
    base = AtigParams()
    params = replace(base, seed=k, training=replace(base.training, seed=k),
                     alternative_query=with_alternative)
    demonstrator = ScriptedDemonstrator(world, task.dfa, seed=k + 10_000)
    res = run_atig(world, demonstrator, params)
    alternatives = sum(1 for it in res.counterexamples if it.source.startswith("alternative"))
    return {"task": task.description, "states": task.dfa.n_states, "family": task.family,
            "questions": res.effort.answers, "alternatives": alternatives,
            "dfa_exact": res.dfa is not None and res.dfa.equivalent(task.dfa),
            "with_alternative_query": with_alternative, "succeeded": res.succeeded,
            "confirmed_by": res.confirmed_by}


def lsharp_questions(task) -> int | None:
    try:
        from benchmarks.queries import run_aalpy
    except ImportError:
        return None
    try:
        return run_aalpy("task", task.dfa, "aalpy-lsharp").questions
    except ModuleNotFoundError:
        return None


def markdown(rows: list[dict], summary: list[dict], args: argparse.Namespace) -> str:
    """The summary and every row, as the Markdown of ``docs/task_family.md``."""
    out = [f"# `benchmarks/task_family.py --json --tasks {args.tasks} --seed {args.seed}`", "",
           f"Service defaults; 16x16 maps ({MAPS} of them); L#: AALpy's L# with a perfect "
           "equivalence oracle on the same task (its membership questions).", "",
           "| alternative query | tasks | exact DFA | questions (mean) | L# questions (mean, "
           "perfect equivalence oracle) | exact by family |", "|---|---|---|---|---|---|"]
    for s in summary:
        fams = ", ".join(f"{f} {v}" for f, v in s["by_family"].items())
        out.append(f"| {'with' if s['with_alternative_query'] else 'without'} | {s['tasks']} | "
                   f"{s['dfa_exact']} ({s['exact_share']:.0%}) | {s['questions_mean']} | "
                   f"{s['lsharp_questions_mean']} | {fams} |")
    out += ["", "| task | family | states | alternative query | questions | L# | exact | "
            "what the DFA rests on |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['task']} | {r['family']} | {r['states']} | "
                   f"{r['with_alternative_query']} | {r['questions']} | {r['lsharp_questions']} | "
                   f"{r['dfa_exact']} | {r['confirmed_by']} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", metavar="FILE", help="also write the tables as Markdown here")
    args = ap.parse_args(argv)
    tasks = make_tasks(args.tasks, args.seed)
    jobs = [(k, ms, t, alt) for k, (ms, t) in enumerate(tasks) for alt in (True, False)]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_one, *j) for j in jobs]
        for i, f in enumerate(futures, 1):
            row = f.result()
            rows.append(row)
            print(f"[{i}/{len(jobs)}] {row['family']} ({row['states']} states) "
                  f"{'with' if row['with_alternative_query'] else 'without'}: exact "
                  f"{row['dfa_exact']}, {row['questions']} questions", file=sys.stderr, flush=True)
    lsharp = [lsharp_questions(t) for _, t in tasks]
    for row in rows:
        k = next(i for i, (_, t) in enumerate(tasks) if t.description == row["task"])
        row["lsharp_questions"] = lsharp[k]
        if args.json:
            print(json.dumps(row))
    summary = []
    for alt in (True, False):
        rs = [r for r in rows if r["with_alternative_query"] == alt]
        ls = [r["lsharp_questions"] for r in rs if r["lsharp_questions"] is not None]
        summary.append({
            "with_alternative_query": alt, "tasks": len(rs),
            "dfa_exact": sum(r["dfa_exact"] for r in rs),
            "exact_share": round(sum(r["dfa_exact"] for r in rs) / max(len(rs), 1), 3),
            "questions_mean": round(float(np.mean([r["questions"] for r in rs])), 1),
            "lsharp_questions_mean": round(float(np.mean(ls)), 1) if ls else None,
            "by_family": {f: f"{sum(r['dfa_exact'] for r in rs if r['family'] == f)}/"
                             f"{sum(1 for r in rs if r['family'] == f)}"
                          for f in sorted({r["family"] for r in rs})},
        })
    if args.json:
        print(json.dumps({"summary": summary}))
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(markdown(rows, summary, args))
    if not args.json:
        for s in summary:
            print(s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
