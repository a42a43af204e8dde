"""The task family of :mod:`benchmarks.task_family` on worlds besides the paper's: generated
tasks over each world's alphabet, learned in-process by the session the service runs (service
defaults) with the scripted demonstrator, each on one of a world's training maps; the learned
reward's policy is then judged by the true task on unseen maps of that world, beside the best
any policy can do there (``doable``).

Worlds: ``paper`` (16x16, as in ``docs/task_family.md``); ``warehouse`` (walls, 6 ``cell``
region types, 8 moves, 24x24, at least 15% wall cells and two regions of every type);
``eight`` (8 ``majority`` region types, 32x32); ``minigrid`` (BabyAI-GoToLocalS8N7 seeds: keys,
balls and boxes in one walled room) and ``minigrid-rooms`` (MiniGrid-KeyCorridorS6R3 seeds: keys,
balls and doors, rooms that open only through a door); both need the optional ``minigrid``
extra. On ``minigrid-rooms`` a door lies between any two rooms' objects, so words such as
"key, then ball" can't happen there and a task that differs from another only on them can't be
told apart from it on such a map: its exact-DFA share measures that, not the learner.

    .venv/bin/python -m benchmarks.worlds --json --markdown docs/worlds.md       # 50 tasks a world
    .venv/bin/python -m benchmarks.worlds --tasks 3 --maps 2 --worlds paper warehouse
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from functools import lru_cache, partial

import numpy as np

from benchmarks.task_family import make_tasks

WORLDS = ("paper", "warehouse", "eight", "minigrid", "minigrid-rooms")
#: unseen maps of a world each task's policy is judged on, and rollouts on each
TEST_MAPS, ROLLOUTS = 5, 50
#: map seeds of the test maps start here (training maps are 0 .. --maps - 1)
TEST_SEED = 1000
#: the MiniGrid environments behind the two MiniGrid worlds
MINIGRID_ENVS = {"minigrid": "BabyAI-GoToLocalS8N7-v0",
                 "minigrid-rooms": "MiniGrid-KeyCorridorS6R3-v0"}
WALL_SHARE_MIN = 0.15


def _warehouse():
    from server.learning.worlds import World
    kinds = ("charger", "shelf", "dock", "packing", "wet floor", "lift")
    return World.from_json({
        "objects": [{"name": "floor"}, {"name": "wall", "blocks": True},
                    *({"name": k} for k in kinds)],
        "regions": [{"name": k, "object": k} for k in kinds],
        "labelling": "cell", "moves": 8})


def _eight():
    from server.learning.worlds import World
    kinds = ("pond", "field", "forest", "quarry", "yard", "depot", "garden", "roof")
    return World.from_json({
        "objects": [{"name": "grass"}, {"name": "path"}, *({"name": k} for k in kinds)],
        "regions": [{"name": k, "object": k} for k in kinds],
        "labelling": "majority", "moves": 4})


@lru_cache(maxsize=32)
def map_of(world: str, seed: int):
    """Map ``seed`` of ``world`` (the same map for the same pair, in any process)."""
    from server.learning.mapgen import generate_map
    if world == "paper":
        return generate_map(16, 16, seed)
    if world == "warehouse":
        return generate_map(24, 24, seed, world=_warehouse())
    if world == "eight":
        return generate_map(32, 32, seed, world=_eight())
    if world in MINIGRID_ENVS:
        from server.learning.minigrid_maps import minigrid_map
        return minigrid_map(MINIGRID_ENVS[world], seed)
    raise ValueError(f"unknown world {world!r}; one of {', '.join(WORLDS)}")


@lru_cache(maxsize=8)
def unseen_seeds(world: str) -> tuple[int, ...]:
    """The seeds of ``world``'s unseen test maps: the first ``TEST_MAPS`` from ``TEST_SEED``
    on whose map every region type occurs (a MiniGrid seed may lack one, and a task over a
    missing region can't be done there; the generated worlds' maps always hold them all)."""
    out, seed = [], TEST_SEED
    while len(out) < TEST_MAPS:
        m = map_of(world, seed)
        if all((m.labels == k).any() for k in range(m.n_symbols)):
            out.append(seed)
        seed += 1
    return tuple(out)


def map_facts(world: str, seeds: list[int]) -> dict:
    """What the world's maps are like: size, wall share, kinds, fewest regions of a type."""
    from server.learning.mapgen import labelled_components
    maps = [map_of(world, s) for s in seeds]
    fewest = []
    for m in maps:
        counts = [0] * m.n_symbols
        for k, _ in labelled_components(m.labels, m.world.deltas):
            counts[k] += 1
        fewest.append(min(counts))
    w = maps[0].world
    return {"size": f"{maps[0].height}x{maps[0].width}", "regions": list(w.region_names),
            "labelling": w.labelling, "moves": w.moves,
            "wall_share_min": round(min(float(m.blocked.mean()) for m in maps), 3),
            "fewest_regions_of_a_type": min(fewest)}


def doable(world: str, task) -> float:
    """The best any policy can do on the world's unseen maps: the share of rollout starts
    from which some path completes ``task`` within the rollout horizon (a map may hold every
    region type and still not allow the task's words: a door between a key and a ball)."""
    from server.learning.evaluate import completion_costs, default_horizon, unlabelled_cells
    from server.learning.product import ProductMDP, dfa_memory
    shares = []
    for s in unseen_seeds(world):
        mdp = ProductMDP(map_of(world, s), dfa_memory(task.dfa))
        costs = completion_costs(mdp)[unlabelled_cells(mdp)]
        shares.append(float((costs <= default_horizon(mdp)).mean()))
    return round(float(np.mean(shares)), 3)


def run_one(world: str, k: int, map_seed: int, task) -> dict:
    from server.learning.atig import AtigParams, run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.evaluate import success_on, task_judge
    from server.threads import apply_torch_threads
    apply_torch_threads()
    m = map_of(world, map_seed)
    base = AtigParams()
    params = replace(base, seed=k, training=replace(base.training, seed=k))
    t0 = time.perf_counter()
    res = run_atig(m, ScriptedDemonstrator(m, task.dfa, seed=k + 10_000), params)
    test = []
    if res.training is not None and res.memory is not None:
        test = list(success_on((map_of(world, s) for s in unseen_seeds(world)),
                               res.memory, res.training.net_state, params.training.gamma,
                               task_judge(task.dfa), ROLLOUTS, seed=k))
    return {"world": world, "task": task.description, "family": task.family,
            "states": task.dfa.n_states, "map_seed": map_seed,
            "questions": res.effort.answers,
            "dfa_exact": res.dfa is not None and res.dfa.equivalent(task.dfa),
            "succeeded": res.succeeded, "test_success": round(float(np.mean(test)), 3)
            if test else 0.0, "doable": doable(world, task),
            "seconds": round(time.perf_counter() - t0, 1)}


def summarise(rows: list[dict], world: str, facts: dict) -> dict:
    rs = [r for r in rows if r["world"] == world]
    return {"world": world, **facts, "tasks": len(rs),
            "dfa_exact": sum(r["dfa_exact"] for r in rs),
            "exact_share": round(sum(r["dfa_exact"] for r in rs) / max(len(rs), 1), 3),
            "questions_mean": round(float(np.mean([r["questions"] for r in rs])), 1),
            "test_success_mean": round(float(np.mean([r["test_success"] for r in rs])), 3),
            "doable_mean": round(float(np.mean([r["doable"] for r in rs])), 3),
            "seconds_per_task": round(float(np.mean([r["seconds"] for r in rs])), 1)}


def markdown(rows: list[dict], summary: list[dict], args: argparse.Namespace) -> str:
    out = [f"# `benchmarks/worlds.py --json --tasks {args.tasks} --maps {args.maps} "
           f"--seed {args.seed}`", "",
           f"Service defaults, the scripted demonstrator; test success: the learned reward's "
           f"policy on {TEST_MAPS} unseen maps of the world ({ROLLOUTS} rollouts each), judged "
           "by the true task.", "",
           "Doable: the best any policy can do there, the share of rollout starts from "
           "which some path completes the task within the horizon.", "",
           "| world | maps | tasks | exact DFA | questions (mean) | test success (mean) | "
           "doable (mean) | s/task |", "|---|---|---|---|---|---|---|---|"]
    for s in summary:
        out.append(f"| {s['world']} | {s['size']}, {len(s['regions'])} {s['labelling']} region "
                   f"types, {s['moves']} moves, walls >= {s['wall_share_min']:.0%}, >= "
                   f"{s['fewest_regions_of_a_type']} of each | {s['tasks']} | {s['dfa_exact']} "
                   f"({s['exact_share']:.0%}) | {s['questions_mean']} | "
                   f"{s['test_success_mean']:.3f} | {s['doable_mean']:.3f} | "
                   f"{s['seconds_per_task']} |")
    out += ["", "| world | task | family | states | questions | exact | test success | doable |",
            "|---|---|---|---|---|---|---|---|"]
    out += [f"| {r['world']} | {r['task']} | {r['family']} | {r['states']} | {r['questions']} "
            f"| {r['dfa_exact']} | {r['test_success']:.3f} | {r['doable']:.3f} |" for r in rows]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=50, help="generated tasks a world")
    ap.add_argument("--maps", type=int, default=4, help="training maps a world")
    ap.add_argument("--worlds", nargs="+", choices=WORLDS, default=list(WORLDS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", metavar="FILE", help="also write the tables as Markdown here")
    args = ap.parse_args(argv)
    worlds = list(args.worlds)
    if any(w in MINIGRID_ENVS for w in worlds):
        try:
            import minigrid  # noqa: F401
        except ImportError:
            print("MiniGrid worlds skipped: the optional 'minigrid' extra is not installed",
                  file=sys.stderr)
            worlds = [w for w in worlds if w not in MINIGRID_ENVS]
    facts = {w: map_facts(w, [*range(args.maps), *unseen_seeds(w)])
             for w in worlds}
    jobs = [(w, k, ms, t) for w in worlds
            for k, (ms, t) in enumerate(make_tasks(args.tasks, args.seed, partial(map_of, w),
                                                   args.maps))]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_one, *j) for j in jobs]
        for i, f in enumerate(futures, 1):
            row = f.result()
            rows.append(row)
            print(f"[{i}/{len(jobs)}] {row['world']}: {row['family']} ({row['states']} states): "
                  f"exact {row['dfa_exact']}, {row['questions']} questions, test "
                  f"{row['test_success']:.2f}, {row['seconds']} s", file=sys.stderr, flush=True)
            if args.json:
                print(json.dumps(row), flush=True)
    summary = [summarise(rows, w, facts[w]) for w in worlds]
    if args.json:
        print(json.dumps({"summary": summary}))
    else:
        for s in summary:
            print(s)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(markdown(rows, summary, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
