"""A person's effort and mistakes: what a job costs its demonstrator, and what it learns, when
answers slip.

For each paper task, each noise level (the chance that an answer is flipped, independently
each time it is asked) and each seed: a job on its own 16x16 training map with the service's
default parameters, driven in-process through the same session the service runs, by the seeded
noisy scripted demonstrator. Reported per job: answers (every click, free demonstrations
included), demonstrations, actions (key presses), whether the learned DFA is the task, and the
test success on unseen maps judged by the true task. The reference in the same run is the
noise-free row of each task and seed.

    .venv/bin/python -m benchmarks.effort --json            # 3 tasks x 3 noise levels x 10 seeds
    .venv/bin/python -m benchmarks.effort --seeds 3 --noise 0 0.05
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from server.learning.atig import AtigParams

TASKS = ("task1", "task2", "task3")
TEST_SEED_OFFSET = 500
KAPPA = AtigParams().kappa


def run_one(task_name: str, noise: float, seed: int, test_maps: int, rollouts: int) -> dict:

    from server.learning.atig import AtigParams, run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.dfa import load_task
    from server.learning.evaluate import rollout, success_ratio, task_judge
    from server.learning.mapgen import generate_map
    from server.learning.training import build_net, plan_policy
    from server.threads import apply_torch_threads
    apply_torch_threads()
    task = load_task(task_name)
    world = generate_map(16, 16, seed)
    defaults = AtigParams()
    params = replace(defaults, seed=seed, training=replace(defaults.training, seed=seed))
    demonstrator = ScriptedDemonstrator(world, task, seed=seed + 10_000, noise=noise)
    t0 = time.perf_counter()
    res = run_atig(world, demonstrator, params)
    seconds = time.perf_counter() - t0
    test = []
    if res.training is not None and res.memory is not None:
        net = build_net(res.memory, params.training.seed, world)
        net.load_state_dict(res.training.net_state)
        for j in range(test_maps):
            map_seed = seed * 1000 + TEST_SEED_OFFSET + j
            mdp, policy = plan_policy(net, generate_map(16, 16, map_seed), res.memory,
                                      params.training.gamma)
            ro = rollout(mdp, policy.numpy(), rollouts, np.random.default_rng([map_seed, 1]))
            test.append(success_ratio(ro.words, task_judge(task)))
    e = res.effort
    return {"task": task_name, "noise": noise, "seed": seed, "answers": e.answers,
            "demonstrations": e.demonstrations, "actions": e.actions,
            "minutes_estimate": e.minutes_estimate, "slips": demonstrator.slips,
            "dfa_exact": res.dfa is not None and res.dfa.equivalent(task),
            "succeeded": res.succeeded, "test_mean": float(np.mean(test)) if test else 0.0,
            "seconds": round(seconds, 1)}


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for task in sorted({r["task"] for r in rows}):
        base = [r for r in rows if r["task"] == task and r["noise"] == 0]
        base_answers = float(np.mean([r["answers"] for r in base])) if base else None
        for noise in sorted({r["noise"] for r in rows}):
            rs = [r for r in rows if r["task"] == task and r["noise"] == noise]
            if not rs:
                continue
            answers = float(np.mean([r["answers"] for r in rs]))
            out.append({
                "task": task, "noise": noise, "jobs": len(rs),
                "dfa_exact": sum(r["dfa_exact"] for r in rs),
                "answers_mean": round(answers, 1), "answers_max": max(r["answers"] for r in rs),
                "answers_vs_noise_free": None if not base_answers else round(answers / base_answers, 2),
                "actions_max": max(r["actions"] for r in rs),
                "test_mean": round(float(np.mean([r["test_mean"] for r in rs])), 3),
                # the service can't see the test maps: a success it reports rests on the
                # training map, judged by what it believes; this counts where they part
                "succeeded_but_test_at_or_below_kappa": sum(
                    r["succeeded"] and r["test_mean"] <= KAPPA for r in rs),
            })
    return out


def markdown(rows: list[dict], summary: list[dict]) -> str:
    """The summary table, then every row (what docs/effort.md holds)."""
    out = ["| task | noise | exact DFA | answers (mean / max) | x noise-free | actions (max) "
           "| test success | succeeded but test <= kappa |", "|---|---|---|---|---|---|---|---|"]
    for r in summary:
        out.append(f"| {r['task']} | {r['noise']:g} | {r['dfa_exact']}/{r['jobs']} | "
                   f"{r['answers_mean']} / {r['answers_max']} | {r['answers_vs_noise_free'] or 0:.2f} | "
                   f"{r['actions_max']} | {r['test_mean']:.3f} | "
                   f"{r['succeeded_but_test_at_or_below_kappa']} |")
    out += ["", "| task | noise | seed | answers | demonstrations | actions | minutes | slips "
            "| exact | succeeded | test |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["task"], r["noise"], r["seed"])):
        out.append(f"| {r['task']} | {r['noise']:g} | {r['seed']} | {r['answers']} | "
                   f"{r['demonstrations']} | {r['actions']} | {r['minutes_estimate']:.1f} | "
                   f"{r['slips']} | {r['dfa_exact']} | {r['succeeded']} | {r['test_mean']:.3f} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.05, 0.10])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--test-maps", type=int, default=10)
    ap.add_argument("--rollouts", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="rows as JSON lines, then the summary")
    ap.add_argument("--markdown", metavar="FILE", help="also write the tables as Markdown here")
    ap.add_argument("--from-json", metavar="FILE",
                    help="no runs: read the rows a --json run printed, and report them")
    args = ap.parse_args(argv)
    jobs = [(t, n, s) for t in args.tasks for n in args.noise for s in range(1, args.seeds + 1)]
    rows: list[dict] = []
    if args.from_json:
        with open(args.from_json) as f:
            rows = [r for line in f if line.strip() and "summary" not in (r := json.loads(line))]
        jobs = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_one, t, n, s, args.test_maps, args.rollouts) for t, n, s in jobs]
        for k, f in enumerate(futures, 1):
            row = f.result()
            rows.append(row)
            print(f"[{k}/{len(jobs)}] {row['task']} noise {row['noise']:g} seed {row['seed']}: "
                  f"{row['answers']} answers, exact {row['dfa_exact']}, test {row['test_mean']:.3f}",
                  file=sys.stderr, flush=True)
            if args.json:
                print(json.dumps(row), flush=True)
    summary = summarise(rows)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(f"# `benchmarks/effort.py --json --seeds {args.seeds} --test-maps {args.test_maps}`\n\n"
                    "Every job, service defaults, 16x16 training maps (map seed = seed), test "
                    f"success on {args.test_maps} unseen maps judged by the true task; `slips` are "
                    "the answers the seeded noisy demonstrator flipped.\n\n" + markdown(rows, summary))
    if args.json:
        print(json.dumps({"summary": summary}))
    else:
        print(f"{'task':6} {'noise':>5} {'exact':>7} {'answers':>8} {'max':>5} {'x clean':>8} "
              f"{'actions':>8} {'test':>6}")
        for r in summary:
            print(f"{r['task']:6} {r['noise']:5g} {r['dfa_exact']:>3}/{r['jobs']:<3} "
                  f"{r['answers_mean']:8.1f} {r['answers_max']:5d} {r['answers_vs_noise_free'] or 0:8.2f} "
                  f"{r['actions_max']:8d} {r['test_mean']:6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
