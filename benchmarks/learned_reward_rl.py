"""What the learned reward is for: training a new agent on a map it was not learned on.

For each task, a reward bundle learned by the service (``atig run --task T``: the scripted
oracle, service defaults, the 16x16 map of seed 0), and each of ``--maps`` unseen 16x16 maps
(seeds 1001, 1002, ...): PPO (stable-baselines3, ``MlpPolicy``, default hyperparameters, CPU; its
2048 samples per update come from 8 environments stepped side by side, 256 steps each, which
halves the time of a step) trained in the Gymnasium environment of that map (``atig/ProductGrid-v0``)
with the learned reward (``reward="learned"``: R divided by its range in training), with the
learned reward shaped by its own soft value on that map as a potential (``"learned-shaped"``)
and with the sparse task reward (1 on completing the task), the same seed for all three. At every
budget of ``--budgets`` the run stops, its policy is evaluated and training goes on (one run
per configuration, evaluated at the checkpoints). Success is judged by the *true* task on the
episode's event word: ``--episodes`` episodes of the stochastic policy (sampled, as the
service's rollouts sample the soft policy), from uniformly random unlabelled cells, at the
service's horizon. For reference, the success of the learned reward's own soft-optimal policy
(soft value iteration, no RL) on each map is reported too.

    .venv/bin/python -m benchmarks.learned_reward_rl --json               # tasks 1 and 3, 5 maps
    .venv/bin/python -m benchmarks.learned_reward_rl --bundle task1=runs/X/bundle --json
    .venv/bin/python -m benchmarks.learned_reward_rl --quick              # seconds: the pipeline

``--bundle TASK=DIR`` takes a bundle exported already (``atig export``); otherwise each task's
is learned first with ``atig run`` (its time is reported apart). ``--out FILE`` gets the JSON
after every run (a partial run leaves what it measured); ``--plot FILE`` draws mean success
against budget. ``--quick``: one map, 10x10, budgets of 512 and 1024 steps (256 samples per
PPO update, not 2048, so that they are), 10 episodes, and an untrained network in place of a
learned bundle (it checks the pipeline, not the reward).
Steps per second (PPO's learning, env steps over wall time) are printed per run and in total.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TASKS = ("task1", "task3")
BUDGETS = (50_000, 100_000, 200_000)
MAP_SEED0, SIZE = 1001, 16
REWARDS = ("learned", "learned-shaped", "sparse")
#: environments stepped side by side: PPO's default 2048 samples per update come as ENVS
#: rollouts of 2048 / ENVS steps (the policy's forward pass, most of the time of a single
#: environment's step, then runs once for ENVS of them); every other hyperparameter is SB3's
ENVS, PPO_SAMPLES = 8, 2048
#: --quick only: 256 samples per update instead of 2048, so a budget of 512 is 512 steps
QUICK_PPO = {"n_steps": 32}


def learn_bundle(task: str, out: Path) -> tuple[Path, float]:
    """A bundle learned by the service's main job (``atig run``), and the wall time it took."""
    t0 = time.monotonic()
    runs = out / f"run-{task}"
    subprocess.run([sys.executable, "-m", "client.cli", "run", "--task", task, "--out", str(runs)],
                   check=True, stdout=subprocess.DEVNULL)
    bundles = sorted(runs.glob("*/bundle"))
    if not bundles:
        raise RuntimeError(f"atig run --task {task} left no bundle in {runs}")
    return bundles[-1], time.monotonic() - t0


def untrained_bundle(task: str, out: Path) -> Path:
    """A bundle of an untrained (seeded) network with the true task's DFA (``--quick``)."""
    import torch

    from server.learning.bundle import make_bundle
    from server.learning.dfa import load_task
    from server.learning.mapgen import generate_map
    from server.learning.product import dfa_memory
    from server.learning.reward_net import RewardNet

    world, dfa = generate_map(10, 10, 0), load_task(task)
    torch.manual_seed(0)
    net = RewardNet.for_world(dfa_memory(dfa).feature_dim, world)
    return make_bundle(world, dfa_memory(dfa), dfa, net.state_dict(), 0.95,
                       {"method": "untrained (--quick)"}).write(out / f"untrained-{task}")


def completes(task, word) -> bool:
    """Whether some prefix of ``word`` completes ``task`` (completion is permanent)."""
    q = task.initial
    for e in word:
        if q in task.accepting:
            return True
        q = int(task.transitions[q, e])
    return q in task.accepting


def evaluate(model, envs, task, seed: int) -> dict:
    """Success by the true task of one sampled episode in each of ``envs``, side by side."""
    episodes = len(envs)
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    alive = np.ones(episodes, dtype=bool)
    words: list[tuple[int, ...]] = [()] * episodes
    lengths = np.zeros(episodes, dtype=np.int64)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions, _ = model.predict(obs[idx], deterministic=False)
        for i, a in zip(idx, actions, strict=True):
            o, _, term, trunc, info = envs[i].step(int(a))
            obs[i], words[i] = o, info["word"]
            lengths[i] += 1
            alive[i] = not (term or trunc)
    ok = [completes(task, w) for w in words]
    return {"success": float(np.mean(ok)), "mean_length": float(lengths.mean())}


def planner_success(bundle, grid, task, episodes: int, seed: int) -> float:
    """Success by the true task of the learned reward's own soft-optimal policy (no RL)."""
    m = bundle.map(grid)
    pol = bundle.soft_policy(m)
    rng = np.random.default_rng(seed)
    h, w = m.shape
    horizon = 4 * (h + w) + 50
    free = np.flatnonzero((m.labels.reshape(-1) < 0) & ~m.blocked.reshape(-1))
    ok = 0
    for _ in range(episodes):
        cell = int(rng.choice(free))
        q = bundle.start_memory(m, divmod(cell, w))
        word: list[int] = []
        for _ in range(horizon):
            if bundle.accepts(q):
                break
            a = int(rng.choice(m.n_moves, p=pol[q, cell]))
            e = int(m.events[cell, a])
            cell = int(m.next_cell[cell, a])
            if e >= 0:
                word.append(e)
                q = bundle.step_memory(q, e)
        ok += completes(task, word)
    return ok / episodes


def one_run(bundle_dir: Path, task_name: str, map_seed: int, size: int, reward: str,
            budgets: tuple[int, ...], episodes: int, seed: int, ppo: dict | None = None,
            n_envs: int = ENVS, on_checkpoint=None) -> dict:
    """One PPO run, evaluated at every budget; ``on_checkpoint(run)`` sees it grow."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from client.gym_env import ProductGridEnv
    from client.reward_bundle import load
    from server.learning.dfa import load_task
    from server.learning.mapgen import generate_map

    torch.set_num_threads(1)
    bundle = load(bundle_dir)
    grid = generate_map(size, size, map_seed).grid
    task = load_task(task_name)

    def make_env() -> ProductGridEnv:
        return ProductGridEnv(bundle, grid, reward=reward)

    hyper = {"n_steps": PPO_SAMPLES // n_envs, **(ppo or {})}
    model = PPO("MlpPolicy", make_vec_env(make_env, n_envs=n_envs, seed=seed), seed=seed,
                device="cpu", verbose=0, **hyper)
    eval_envs = [make_env() for _ in range(episodes)]
    run: dict = {"task": task_name, "map_seed": map_seed, "reward": reward, "seed": seed,
                 "checkpoints": [], "env_steps": 0, "learn_seconds": 0.0, "steps_per_second": 0.0}
    learn_s, done = 0.0, 0
    for b in budgets:
        t0 = time.monotonic()
        model.learn(total_timesteps=b - done, reset_num_timesteps=done == 0)
        learn_s += time.monotonic() - t0
        done = b
        ev = evaluate(model, eval_envs, task, seed=10_000 + seed)
        run["checkpoints"].append({"steps": b, **ev})
        run.update(env_steps=int(model.num_timesteps), learn_seconds=round(learn_s, 1),
                   steps_per_second=round(model.num_timesteps / learn_s, 1))
        if on_checkpoint is not None:
            on_checkpoint(run)
    return run


def summarise(runs: list[dict]) -> dict:
    out: dict = {}
    for r in runs:
        for c in r["checkpoints"]:
            out.setdefault(r["task"], {}).setdefault(r["reward"], {}).setdefault(
                str(c["steps"]), []).append(c["success"])
    return {t: {k: {b: {"mean": round(float(np.mean(v)), 3), "maps": len(v)}
                    for b, v in by.items()} for k, by in rs.items()} for t, rs in out.items()}


def target_met(summary: dict, tasks) -> dict:
    """Per task and learned reward: the budgets where its mean is >= 0.9 and the sparse
    reward's < 0.5."""
    met = {}
    for t in tasks:
        s = summary.get(t, {})
        sparse = s.get("sparse", {})
        met[t] = {k: [b for b, v in s.get(k, {}).items()
                      if v["mean"] >= 0.9 and b in sparse and sparse[b]["mean"] < 0.5]
                  for k in REWARDS if k != "sparse"}
    return met


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(result["summary"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=True):
        for kind, style in (("learned", "o-"), ("learned-shaped", "^-"), ("sparse", "s--")):
            by = result["summary"][t].get(kind, {})
            xs = sorted(by, key=int)
            if not xs:
                continue
            ax.plot([int(x) for x in xs], [by[x]["mean"] for x in xs], style,
                    label=f"{kind} reward ({'/'.join(str(by[x]['maps']) for x in xs)} maps)")
        planner = list(result["planner"].get(t, {}).values())
        if planner:
            ax.axhline(float(np.mean(planner)), color="black", lw=0.8, ls="-.",
                       label="planning with the learned reward (no RL)")
        ax.axhline(0.9, color="grey", lw=0.6, ls=":")
        budgets = sorted({int(b) for by in result["summary"][t].values() for b in by})
        ax.set_xticks(budgets, [f"{b:.0e}".replace("e+0", "e") for b in budgets])
        ax.set_title(f"{t}: PPO on unseen maps")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("success (true task)")
        ax.set_ylim(-0.03, 1.03)
        ax.legend(loc="upper left", bbox_to_anchor=(0.0, 0.88), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def merge(args: argparse.Namespace) -> int:
    parts = [json.loads(f.read_text()) for f in args.merge]
    result = {**parts[0], "runs": [r for p in parts for r in p["runs"]],
              "planner": {k: v for p in parts for k, v in p["planner"].items()},
              "bundles": {k: v for p in parts for k, v in p["bundles"].items()},
              "wall_seconds": max(p.get("wall_seconds", 0) for p in parts),
              "parts": [str(f) for f in args.merge]}
    tasks = list(result["planner"])
    result["config"] = {**result["config"], "tasks": tasks}
    result["summary"] = summarise(result["runs"])
    result["target_met_at"] = target_met(result["summary"], tasks)
    steps = sum(r["env_steps"] for r in result["runs"])
    result["steps_per_second"] = round(steps / max(sum(r["learn_seconds"] for r in result["runs"]), 1e-9), 1)
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.plot:
        plot(result, args.plot)
    print(json.dumps(result if args.json else result["summary"], indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--maps", type=int, default=5)
    p.add_argument("--size", type=int, default=SIZE)
    p.add_argument("--budgets", type=int, nargs="+", default=list(BUDGETS))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--rewards", nargs="+", default=list(REWARDS), choices=REWARDS)
    p.add_argument("--bundle", action="append", default=[], metavar="TASK=DIR")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", type=Path, default=None, help="write the JSON here after every run")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                   help="no runs: merge results written by --out (say, one process per task), "
                        "print and plot them")
    args = p.parse_args(argv)
    if args.merge:
        return merge(args)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.quick:
        args.maps, args.size, args.budgets, args.episodes = 1, 10, [512, 1024], 10
    t_start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="learned-reward-rl-"))
    given = dict(b.split("=", 1) for b in args.bundle)
    bundles, bundle_seconds = {}, {}
    for t in args.tasks:
        if t in given:
            bundles[t] = Path(given[t])
        elif args.quick:
            bundles[t] = untrained_bundle(t, work)
        else:
            bundles[t], bundle_seconds[t] = learn_bundle(t, work)
            print(f"{t}: bundle learned by atig run in {bundle_seconds[t]:.0f} s", file=sys.stderr)
    from client.reward_bundle import load
    from server.learning.dfa import load_task
    from server.learning.mapgen import generate_map

    seeds = [MAP_SEED0 + i for i in range(args.maps)]
    result: dict = {"config": {"tasks": args.tasks, "map_seeds": seeds, "size": args.size,
                               "budgets": args.budgets, "episodes": args.episodes,
                               "ppo": "stable-baselines3 PPO, MlpPolicy, default hyperparameters"
                                      f" but {ENVS} environments x n_steps "
                                      f"{QUICK_PPO['n_steps'] if args.quick else PPO_SAMPLES // ENVS}",
                               "quick": args.quick},
                    "bundles": {t: {"dir": str(d), "provenance": load(d).card.get("provenance")}
                                for t, d in bundles.items()},
                    "bundle_seconds": bundle_seconds, "planner": {}, "runs": []}
    for t in args.tasks:
        b, task = load(bundles[t]), load_task(t)
        result["planner"][t] = {str(s): planner_success(b, generate_map(args.size, args.size, s).grid,
                                                        task, args.episodes, seed=s) for s in seeds}
    def record(run: dict) -> None:
        if not result["runs"] or result["runs"][-1] is not run:
            result["runs"].append(run)
        c = run["checkpoints"][-1]
        print(f"{run['task']} map {run['map_seed']} {run['reward']:7s}: {c['steps']}: "
              f"{c['success']:.2f} · {run['steps_per_second']:.0f} steps/s", file=sys.stderr)
        result["summary"] = summarise(result["runs"])
        result["target_met_at"] = target_met(result["summary"], args.tasks)
        result["wall_seconds"] = round(time.monotonic() - t_start, 1)
        steps = sum(r["env_steps"] for r in result["runs"])
        learn = sum(r["learn_seconds"] for r in result["runs"])
        result["steps_per_second"] = round(steps / max(learn, 1e-9), 1)
        if args.out:
            args.out.write_text(json.dumps(result, indent=2) + "\n")

    for i, s in enumerate(seeds):  # map by map, so that a partial run covers both tasks
        for t in args.tasks:
            for kind in args.rewards:
                one_run(bundles[t], t, s, args.size, kind, tuple(args.budgets), args.episodes,
                        seed=i, ppo=QUICK_PPO if args.quick else None, on_checkpoint=record)
    total_steps = sum(r["env_steps"] for r in result["runs"])
    total_learn = sum(r["learn_seconds"] for r in result["runs"])
    print(f"PPO: {total_steps} env steps in {total_learn:.0f} s of learning, "
          f"{result['steps_per_second']:.0f} steps/s; wall time {result['wall_seconds']:.0f} s",
          file=sys.stderr)
    if args.plot:
        plot(result, args.plot)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for t, rs in result["summary"].items():
            for kind, by in rs.items():
                print(f"{t} {kind:7s} " + " ".join(f"{b}: {v['mean']:.2f}" for b, v in by.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
