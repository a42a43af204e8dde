"""A person's effort and mistakes: what a job costs its demonstrator, and what it learns, when
answers slip.

For each paper task, each noise level (the chance that an answer is flipped, independently
each time it is asked) and each seed: a job on its own 16x16 training map with the service's
default parameters, driven in-process through the same session the service runs, by the seeded
noisy scripted demonstrator. Reported per job: answers (every click, free demonstrations
included), demonstrations, actions (key presses), whether the learned DFA is the task, and the
test success on unseen maps judged by the true task. The reference in the same run is the
noise-free row of each task and seed.

Besides one demonstrator at each noise level (scenario ``single``), ``--scenarios`` adds:

* ``slip``: the first free demonstration slips (each route stops one subgoal short: a word the
  task rejects), answers truthful;
* ``pair`` and ``pair-pooled``: two demonstrators on one job, taking questions in turn, one
  who never errs and one wrong on 20% of answers; ``pair`` weighs each one's votes by their
  own error rate, ``pair-pooled`` is the same pair as one voter (one pooled rate);
* ``k2``: two careful demonstrators and ``min_demonstrators`` 2.

``--reference DIR`` also runs the ``single`` noise-free rows with the code checked out in DIR
(another revision of this project), in the same run: rows of scenario ``reference``.

    .venv/bin/python -m benchmarks.effort --json            # 3 tasks x 3 noise levels x 10 seeds
    .venv/bin/python -m benchmarks.effort --seeds 3 --noise 0 0.05
    .venv/bin/python -m benchmarks.effort --noise 0 --scenarios single slip pair pair-pooled k2 \
        --reference ../before
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from server.learning.atig import AtigParams

TASKS = ("task1", "task2", "task3")
TEST_SEED_OFFSET = 500
KAPPA = AtigParams().kappa


SCENARIOS = ("single", "slip", "pair", "pair-pooled", "k2")
#: the careless member of a pair
PAIR_NOISE = 0.2


class Alternating:
    """Two demonstrators behind one voter, taking questions in turn (``pair-pooled``)."""

    def __init__(self, *members) -> None:
        self.members, self.turn = members, 0

    def _next(self):
        self.turn += 1
        return self.members[(self.turn - 1) % len(self.members)]

    def answer(self, word, n=None):
        return self._next().answer(word, n)

    def demonstrate(self, n=None, start=None):
        return self._next().demonstrate(n, start=start)

    def alternative(self, hypothesis):
        return self._next().alternative(hypothesis)


def run_one(task_name: str, noise: float, seed: int, test_maps: int, rollouts: int,
            scenario: str = "single") -> dict:

    from server.learning.atig import AtigParams, run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.dfa import load_task
    from server.learning.evaluate import rollout, success_ratio, task_judge
    from server.learning.mapgen import generate_map
    from server.learning.panel import Panel
    from server.learning.training import build_net, plan_policy
    from server.threads import apply_torch_threads
    apply_torch_threads()
    task = load_task(task_name)
    world = generate_map(16, 16, seed)
    defaults = AtigParams()
    params = replace(defaults, seed=seed, training=replace(defaults.training, seed=seed))

    def person(k: int, slipped: int = 0, chance: float = noise) -> ScriptedDemonstrator:
        return ScriptedDemonstrator(world, task, seed=seed + 10_000 * (k + 1), noise=chance,
                                    slipped_requests=slipped)

    demonstrator = person(0, slipped=1 if scenario == "slip" else 0)
    team = [demonstrator]
    if scenario in ("pair", "pair-pooled"):
        team = [person(0, chance=0.0), person(1, chance=PAIR_NOISE)]
        demonstrator = Panel({"careful": team[0], "careless": team[1]}) \
            if scenario == "pair" else Alternating(*team)
    elif scenario == "k2":
        team = [person(0), person(1)]
        demonstrator = Panel({"first": team[0], "second": team[1]})
        params = replace(params, min_demonstrators=2)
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
    return {"task": task_name, "scenario": scenario, "noise": noise, "seed": seed,
            "answers": e.answers,
            "demonstrations": e.demonstrations, "actions": e.actions,
            "minutes_estimate": e.minutes_estimate, "slips": sum(d.slips for d in team),
            "dfa_exact": res.dfa is not None and res.dfa.equivalent(task),
            "succeeded": res.succeeded, "test_mean": float(np.mean(test)) if test else 0.0,
            "seconds": round(seconds, 1)}


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    groups = sorted({(r["task"], r["scenario"], r["noise"]) for r in rows},
                    key=lambda g: (g[0], SCENARIO_ORDER.index(g[1]), g[2]))
    for task, scenario, noise in groups:
        base = [r for r in rows if r["task"] == task and r["scenario"] == "single"
                and r["noise"] == 0]
        base_answers = float(np.mean([r["answers"] for r in base])) if base else None
        rs = [r for r in rows
              if (r["task"], r["scenario"], r["noise"]) == (task, scenario, noise)]
        answers = float(np.mean([r["answers"] for r in rs]))
        out.append({
            "task": task, "scenario": scenario, "noise": noise, "jobs": len(rs),
            "dfa_exact": sum(r["dfa_exact"] for r in rs),
            "succeeded_wrong_dfa": sum(r["succeeded"] and not r["dfa_exact"] for r in rs),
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


#: the order scenarios are reported in (the reference revision's rows last)
SCENARIO_ORDER = (*SCENARIOS, "reference")


def markdown(rows: list[dict], summary: list[dict]) -> str:
    """The summary table, then every row (what docs/effort.md holds)."""
    out = ["| task | scenario | noise | exact DFA | succeeded, wrong DFA | answers (mean / max) "
           "| x noise-free | actions (max) | test success | succeeded but test <= kappa |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        out.append(f"| {r['task']} | {r['scenario']} | {r['noise']:g} | "
                   f"{r['dfa_exact']}/{r['jobs']} | {r['succeeded_wrong_dfa']} | "
                   f"{r['answers_mean']} / {r['answers_max']} | {r['answers_vs_noise_free'] or 0:.2f} | "
                   f"{r['actions_max']} | {r['test_mean']:.3f} | "
                   f"{r['succeeded_but_test_at_or_below_kappa']} |")
    out += ["", "| task | scenario | noise | seed | answers | demonstrations | actions | minutes "
            "| slips | exact | succeeded | test |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["task"], SCENARIO_ORDER.index(r["scenario"]),
                                         r["noise"], r["seed"])):
        out.append(f"| {r['task']} | {r['scenario']} | {r['noise']:g} | {r['seed']} | "
                   f"{r['answers']} | {r['demonstrations']} | {r['actions']} | "
                   f"{r['minutes_estimate']:.1f} | {r['slips']} | {r['dfa_exact']} | "
                   f"{r['succeeded']} | {r['test_mean']:.3f} |")
    return "\n".join(out) + "\n"


def reference_rows(directory: str, args: argparse.Namespace) -> list[dict]:
    """The noise-free single-demonstrator rows as the revision checked out in ``directory``
    gives them (its own copy of this benchmark, run with this interpreter)."""
    cmd = [sys.executable, "-m", "benchmarks.effort", "--json", "--noise", "0",
           "--tasks", *args.tasks, "--seeds", str(args.seeds), "--test-maps",
           str(args.test_maps), "--rollouts", str(args.rollouts), "--workers", str(args.workers)]
    done = subprocess.run(cmd, cwd=directory, capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return [{**r, "scenario": "reference"} for r in rows if "summary" not in r]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.05, 0.10],
                    help="noise levels of the single-demonstrator rows")
    ap.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=["single"])
    ap.add_argument("--reference", metavar="DIR",
                    help="also run the noise-free single rows with the checkout in DIR")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--test-maps", type=int, default=10)
    ap.add_argument("--rollouts", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="rows as JSON lines, then the summary")
    ap.add_argument("--markdown", metavar="FILE", help="also write the tables as Markdown here")
    ap.add_argument("--from-json", metavar="FILE",
                    help="no runs: read the rows a --json run printed, and report them")
    args = ap.parse_args(argv)
    jobs = [(t, sc, n, s) for t in args.tasks for sc in args.scenarios
            for n in (args.noise if sc == "single" else [0.0]) for s in range(1, args.seeds + 1)]
    rows: list[dict] = []
    if args.from_json:
        with open(args.from_json) as f:
            rows = [r for line in f if line.strip() and "summary" not in (r := json.loads(line))]
        jobs = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_one, t, n, s, args.test_maps, args.rollouts, sc)
                   for t, sc, n, s in jobs]
        for k, f in enumerate(futures, 1):
            row = f.result()
            rows.append(row)
            print(f"[{k}/{len(jobs)}] {row['task']} {row['scenario']} noise {row['noise']:g} "
                  f"seed {row['seed']}: {row['answers']} answers, exact {row['dfa_exact']}, "
                  f"test {row['test_mean']:.3f}", file=sys.stderr, flush=True)
            if args.json:
                print(json.dumps(row), flush=True)
    if args.reference:
        print(f"reference rows from {args.reference} ...", file=sys.stderr, flush=True)
        for row in reference_rows(args.reference, args):
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
    for r in rows:
        r.setdefault("scenario", "single")
    summary = summarise(rows)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(f"# `benchmarks/effort.py --json --seeds {args.seeds} --test-maps {args.test_maps}`\n\n"
                    "Every job, service defaults, 16x16 training maps (map seed = seed), test "
                    f"success on {args.test_maps} unseen maps judged by the true task; `slips` are "
                    "the answers the seeded noisy demonstrators flipped. Scenarios: see the "
                    "benchmark's docstring.\n\n" + markdown(rows, summary))
    if args.json:
        print(json.dumps({"summary": summary}))
    else:
        print(f"{'task':6} {'scenario':12} {'noise':>5} {'exact':>7} {'wrong ok':>8} "
              f"{'answers':>8} {'max':>5} {'x clean':>8} {'actions':>8} {'test':>6}")
        for r in summary:
            print(f"{r['task']:6} {r['scenario']:12} {r['noise']:5g} "
                  f"{r['dfa_exact']:>3}/{r['jobs']:<3} {r['succeeded_wrong_dfa']:8d} "
                  f"{r['answers_mean']:8.1f} {r['answers_max']:5d} "
                  f"{r['answers_vs_noise_free'] or 0:8.2f} {r['actions_max']:8d} "
                  f"{r['test_mean']:6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
