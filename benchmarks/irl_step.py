"""Seconds per IRL gradient step and peak memory: our solver, the reference soft VI and
imitation's MCE IRL, at the service's discount.

    python -m benchmarks.irl_step [--json] [--sizes 20 40 80 160] [--task task1]
                                  [--impl ours soft-vi imitation] [--repeat N]
                                  [--imitation-python PATH]

One gradient step = soft value iteration + likelihood gradient + backward pass through the
reward network + optimiser step (Adam), on the product of an N x N map and a 7-state task DFA
(task1 or task3), with 30 shortest demonstrations of the task from random start cells. All
three run at the service's discount (``TrainingParams().gamma``, printed).

* ours: the service's IRL solver (``make_solver``'s default, ``TrainingParams().solver``)
  with the paper's CNN reward network, as the trainer runs it (gamma, vi_tol and Adam's
  learning rate from :class:`TrainingParams`). Steps are timed after warm-up steps, because
  in training soft VI is warm-started from the previous step; the figure is the median over
  the timed steps, and so are its parts: ``solver_s`` (soft VI), ``occupancy_s`` (the signed
  occupancy, the gradient's linear system) and ``network_s`` (the reward network's forward
  and backward pass); ``vi_iterations`` is the solver's sweeps (layered-vi: in whole-table
  equivalents).
* soft-vi: the same with the reference solver (red-black Gauss-Seidel + Anderson over the
  whole product, ``kind="soft-vi"``), so that every speed-up is measured in one run.
* imitation: imitation 1.0.1's tabular MCE IRL (``imitation.algorithms.mce_irl.MCEIRL``, one
  ``_train_step`` = ``mce_occupancy_measures`` (finite-horizon soft VI + forward pass of the
  occupancy, horizon 100) + backward + Adam step) on a ``seals`` ``TabularModelPOMDP`` of the
  same product MDP: a dense float64 transition tensor |Z| x |A| x |Z| (terminal product
  states made absorbing, which is how a finite-horizon tabular MDP ends an episode), each
  state observed as the same features our network sees (the flattened 7x7x6 one-hot patch and
  the DFA one-hot), imitation's default ``BasicRewardNet`` (state only, as MCE IRL requires),
  the same trajectories and discount. A size whose dense tensors are estimated above
  ``--max-dense-gib`` is reported as "can't allocate" and not attempted; without imitation
  installed (it is the ``bench`` extra) its rows say so.

Each (size, implementation) runs in a fresh subprocess, so one size's peak memory does not
hide another's; all of ours and soft-vi's run before any of imitation's, alternating
(``--repeat`` times each, so that a shared machine's load falls on both alike; the summary
takes the medians and their ratio). ``peak_mib`` is the growth of
the process's peak resident set (VmHWM) from just after the imports to the end of
the timed steps, i.e. what the problem and the steps themselves needed; ``rss_peak_mib`` is
the whole process's peak. Every time also comes divided by ``machine_ref_ms`` (the ``*_ref``
figures: the step in units of the reference workload), so that runs on different days
compare.

Maps: ``mapgen.generate_map(N, N, seed)``; the generator stops at 128 cells a side, so a 160
map is 2 x 2 generated 80 x 80 maps side by side.

Threads: every process runs torch (and its BLAS/OpenMP) on one thread. This machine has 2
cores shared with other jobs; with 2 threads a step is a little faster while the other core
is idle and many times slower whenever it is busy (the OpenMP team waits on a thread that has
no core), so one thread is the figure that means something. ``--threads`` is there to check.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import get_args

ROOT = Path(__file__).resolve().parents[1]
DEMOS = 30
#: ours: the service's default solver; soft-vi: the reference solver; imitation: MCE IRL
IMPLS = ("ours", "soft-vi", "imitation")
WORDS = {"task1": (0, 2, 1), "task3": (0, 1, 2, 3, 0)}
HORIZON = 100


def machine_reference_ms() -> float:
    """A fixed one-thread torch workload (512 x 512 products and exps over 4 MiB), in ms:
    printed next to our figures so a reader can tell a slow step from a slow moment (this
    machine's 2 cores are shared; on a quiet machine it measured about 50 ms)."""
    import torch

    a, b, x = torch.randn(512, 512), torch.randn(512, 512), torch.randn(1 << 20)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(20):
            a @ b
            torch.exp(x)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _peak_mib() -> float:
    """This process's peak resident set. Linux keeps ``ru_maxrss`` across fork and exec (a
    worker would start at its parent's peak), so its own address space's VmHWM is read
    where there is one."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# -- the problem, shared by both implementations -------------------------------------------

def build_world(size: int, seed: int):
    import numpy as np

    from server.learning.mapgen import MAX_SIZE, generate_map
    from server.learning.world import GridMap

    if size <= MAX_SIZE:
        return generate_map(size, size, seed=seed)
    sides = (size // 2, size - size // 2)
    tiles = [generate_map(sides[i], sides[j], seed=seed + 2 * i + j).grid
             for i in range(2) for j in range(2)]
    return GridMap(np.block([[tiles[0], tiles[1]], [tiles[2], tiles[3]]]))


def build_problem(size: int, task: str, seed: int):
    """Map, product MDP and 30 demonstrations as product (z, a) pairs."""
    import numpy as np

    from server.learning.dfa import load_task
    from server.learning.planner import plan
    from server.learning.product import ProductMDP, dfa_memory
    from server.learning.world import parse_action

    world = build_world(size, seed)
    memory = dfa_memory(load_task(task))
    mdp = ProductMDP(world, memory)
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(100 * DEMOS):
        if len(pairs) == DEMOS:
            break
        start = (int(rng.integers(world.height)), int(rng.integers(world.width)))
        found = plan(world, WORDS[task], start=start, rng=rng)
        if found is None:
            continue
        z, a = mdp.project(found[0], [parse_action(x) for x in found[1]])
        if len(z):
            pairs.append((z, a))
    if len(pairs) < DEMOS:
        raise RuntimeError(f"only {len(pairs)} demonstrations of {task} on a {size} map")
    return world, memory, mdp, pairs


def imitation_bytes(size: int, n_memory: int, n_actions: int = 4) -> int:
    """Estimated bytes of imitation's dense tensors: T (Z x A x Z float64) plus the
    finite-horizon Q and pi (H x Z x A) and V and D (H x Z), all float64."""
    z = size * size * n_memory
    return 8 * (z * n_actions * z + 2 * HORIZON * z * n_actions + 2 * (HORIZON + 1) * z)


# -- workers (one configuration each, in a fresh process) ----------------------------------

def run_ours(size: int, task: str, seed: int, warmup: int, steps: int,
             kind: str | None = None) -> dict:
    import torch

    from server.learning import irl
    from server.learning.reward_net import RewardNet
    from server.learning.training import TrainingParams

    base = _peak_mib()
    _, memory, mdp, pairs = build_problem(size, task, seed)
    params = TrainingParams()
    torch.manual_seed(seed)
    net = RewardNet(memory.feature_dim)
    solver = irl.make_solver(mdp, irl.DemoPairs.from_arrays(pairs), params.gamma, params.vi_tol,
                             kind=kind or params.solver)
    parts = {"solver_s": 0.0, "occupancy_s": 0.0}

    def timed(fn, part):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                parts[part] += time.perf_counter() - t0
        return call

    solver._vi = timed(solver._vi, "solver_s")
    irl.signed_occupancy_live = timed(irl.signed_occupancy_live, "occupancy_s")
    opt = torch.optim.Adam(net.parameters(), lr=params.learning_rate)
    times, iters, split = [], [], {"solver_s": [], "occupancy_s": [], "network_s": []}
    for i in range(warmup + steps):
        parts.update(solver_s=0.0, occupancy_s=0.0)
        t0 = time.perf_counter()
        opt.zero_grad()
        g = solver.accumulate_gradient(net)
        t1 = time.perf_counter()
        opt.step()
        dt = time.perf_counter() - t0
        if i >= warmup:
            times.append(dt)
            iters.append(g.iterations)
            for k in ("solver_s", "occupancy_s"):
                split[k].append(parts[k])
            split["network_s"].append(t1 - t0 - parts["solver_s"] - parts["occupancy_s"])
    peak = _peak_mib()
    reference = machine_reference_ms()  # after the peak is read: it must not count there
    return {"seconds_per_step": statistics.median(times), "times": times,
            **{k: statistics.median(v) for k, v in split.items()},
            "vi_iterations": statistics.median(iters), "states": mdp.n_states,
            "solver": kind or params.solver, "peak_mib": peak - base, "rss_peak_mib": peak,
            "machine_ref_ms": reference}


def run_imitation(size: int, task: str, seed: int, warmup: int, steps: int) -> dict:
    import numpy as np
    import torch
    from imitation.algorithms.mce_irl import MCEIRL
    from imitation.data import types
    from imitation.rewards.reward_nets import BasicRewardNet
    from seals.base_envs import TabularModelPOMDP

    from server.learning.reward_net import neighbourhoods
    from server.learning.training import TrainingParams

    params = TrainingParams()
    base = _peak_mib()
    world, memory, mdp, pairs = build_problem(size, task, seed)
    z_n, a_n, s_n = mdp.n_states, 4, mdp.n_cells
    # dense transitions; terminal (accepting) product states absorbing
    trans = np.zeros((z_n, a_n, z_n), dtype=np.float64)
    zi = np.arange(z_n)
    nxt, probs = mdp.next_state, mdp.direction_probs
    for a in range(a_n):
        for d in range(nxt.shape[1]):
            if probs[a, d] > 0:
                np.add.at(trans, (zi, a, nxt[:, d]), probs[a, d])
    term = np.flatnonzero(mdp.terminal)
    trans[term] = 0.0
    trans[term, :, term] = 1.0
    patches = neighbourhoods(world).reshape(s_n, -1).numpy()
    feats = np.concatenate([np.tile(patches, (memory.n_states, 1)),
                            np.repeat(memory.features, s_n, axis=0)], axis=1).astype(np.float32)
    init = np.zeros(z_n)
    init[mdp.initial_states(np.arange(s_n))] += 1.0
    init /= init.sum()
    env = TabularModelPOMDP(transition_matrix=trans, observation_matrix=feats,
                            reward_matrix=np.zeros(z_n), horizon=HORIZON,
                            initial_state_dist=init)
    trajs = []
    for z, a in pairs:
        last = int(nxt[z[-1], a[-1]])
        trajs.append(types.Trajectory(obs=np.append(z, last), acts=a, infos=None,
                                      terminal=True))
    torch.manual_seed(seed)
    reward_net = BasicRewardNet(env.observation_space, env.action_space, use_action=False,
                                use_next_state=False, use_done=False)
    algo = MCEIRL(trajs, env, reward_net, rng=np.random.default_rng(seed),
                  discount=params.gamma, optimizer_kwargs={"lr": params.learning_rate},
                  log_interval=None)
    obs = torch.as_tensor(env.observation_matrix, dtype=reward_net.dtype)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        algo._train_step(obs)  # one MCE IRL step: occupancy measures, backward, Adam
        dt = time.perf_counter() - t0
        if i >= warmup:
            times.append(dt)
    return {"seconds_per_step": statistics.median(times), "times": times, "states": z_n,
            "peak_mib": _peak_mib() - base, "rss_peak_mib": _peak_mib()}


def worker(args: argparse.Namespace) -> None:

    from server.threads import apply_torch_threads
    apply_torch_threads(args.threads)  # one thread: see "Threads" in the module docstring
    if args.worker == "imitation":
        out = run_imitation(args.size, args.task, args.seed, args.warmup, args.steps)
    else:
        out = run_ours(args.size, args.task, args.seed, args.warmup, args.steps,
                       args.solver if args.worker == "ours" else args.worker)
    print(json.dumps(out))


# -- driver ---------------------------------------------------------------------------------

PARTS = ("seconds_per_step", "solver_s", "occupancy_s", "network_s")


def measure(impl: str, size: int, args: argparse.Namespace) -> dict:
    from server.learning.dfa import load_task
    from server.learning.params import TrainingParams

    n_memory = load_task(args.task).n_states
    row = {"size": size, "dfa_states": n_memory, "impl": impl, "gamma": TrainingParams().gamma,
           "seconds_per_step": None, "peak_mib": None}
    python = sys.executable
    if impl == "imitation":
        need = imitation_bytes(size, n_memory)
        if need > args.max_dense_gib * 2**30:
            row["skipped"] = (f"can't allocate: dense tensors ~{need / 2**30:.0f} GiB "
                              f"(> {args.max_dense_gib:g} GiB)")
            return row
        python = args.imitation_python
        if subprocess.run([python, "-c", "import imitation, seals"],
                          capture_output=True).returncode != 0:
            row["skipped"] = f"imitation is not installed for {python}"
            return row
        warmup, steps = args.imitation_warmup, args.imitation_steps
    else:
        warmup, steps = args.warmup, args.steps
    cmd = [python, str(Path(__file__).resolve()), "--worker", impl, "--size", str(size),
           "--task", args.task, "--seed", str(args.seed), "--warmup", str(warmup),
           "--steps", str(steps), "--threads", str(args.threads)]
    if args.solver:
        cmd += ["--solver", args.solver]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    before = machine_reference_ms() if impl != "imitation" else None
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode != 0:
        row["skipped"] = "failed: " + (proc.stderr.strip().splitlines() or ["?"])[-1][:200]
        return row
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    row.update({k: round(res[k], 4) for k in PARTS if k in res})
    row.update(peak_mib=round(res["peak_mib"], 1), rss_peak_mib=round(res["rss_peak_mib"], 1),
               states=res["states"], timed_steps=len(res["times"]))
    for k in ("vi_iterations", "solver"):
        if k in res:
            row[k] = res[k]
    if before is not None:  # this process just before, the worker just after
        ref = (before + res["machine_ref_ms"]) / 2
        row["machine_ref_ms"] = round(ref, 1)
        row.update({f"{k}_ref": round(res[k] / (ref / 1e3), 3) for k in PARTS if k in res})
    return row


def summary(rows: list[dict]) -> list[dict]:
    """Per size: the medians of each part over the repeats, ours and soft-vi, and the
    speed-ups (soft-vi / ours) of the step, of solver + occupancy and of the network; the
    ``*_ref`` speed-ups take the ratio of the parts in machine-reference units (each run's
    time over the reference measured around it), which a shared machine's load changing
    between two runs moves less."""
    out = []
    for size in dict.fromkeys(r["size"] for r in rows):
        med = {}
        for impl in ("ours", "soft-vi"):
            got = [r for r in rows if r["size"] == size and r["impl"] == impl
                   and r["seconds_per_step"] is not None]
            if got:
                med[impl] = {k: round(statistics.median(r[k] for r in got), 4)
                             for k in (*PARTS, "vi_iterations", "machine_ref_ms")}
                med[impl]["solve_s"] = round(med[impl]["solver_s"] + med[impl]["occupancy_s"], 4)
                if all("machine_ref_ms" in r for r in got):
                    med[impl].update({f"{k}_ref": round(statistics.median(
                        r[f"{k}_ref"] for r in got), 3) for k in PARTS})
                    med[impl]["solve_ref"] = round(statistics.median(
                        r["solver_s_ref"] + r["occupancy_s_ref"] for r in got), 3)
        if len(med) == 2:
            a, b = med["ours"], med["soft-vi"]
            out.append({"size": size, "summary": True, "ours": a, "soft-vi": b,
                        "speedup_step": round(b["seconds_per_step"] / a["seconds_per_step"], 2),
                        "speedup_solver_occupancy": round(b["solve_s"] / a["solve_s"], 2),
                        "speedup_network": round(b["network_s"] / a["network_s"], 2)})
            if "solve_ref" in a and "solve_ref" in b:
                out[-1].update(
                    speedup_step_ref=round(b["seconds_per_step_ref"] / a["seconds_per_step_ref"], 2),
                    speedup_solver_occupancy_ref=round(b["solve_ref"] / a["solve_ref"], 2))
    return out


def main(argv: list[str] | None = None) -> None:

    from server.learning.params import Solver, TrainingParams
    from server.threads import apply_torch_threads
    apply_torch_threads()  # the machine reference runs in this process too
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON object a line")
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 40, 80, 160])
    ap.add_argument("--task", choices=sorted(WORDS), default="task1")
    ap.add_argument("--impl", nargs="+", choices=IMPLS, default=list(IMPLS))
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of each (size, ours / soft-vi), alternating")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warmup", type=int, default=10, help="untimed steps first (ours)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps (ours)")
    ap.add_argument("--imitation-warmup", type=int, default=1)
    ap.add_argument("--imitation-steps", type=int, default=3)
    ap.add_argument("--imitation-python", default=sys.executable,
                    help="interpreter with imitation 1.0.1 installed (default: this one)")
    ap.add_argument("--max-dense-gib", type=float, default=8.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--solver", choices=get_args(Solver), default=None,
                    help="the solver 'ours' runs (default: the service's, TrainingParams().solver)")
    ap.add_argument("--worker", choices=IMPLS, help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args)
        return
    params = TrainingParams()
    ours = args.solver or params.solver
    if args.json:
        print(json.dumps({"gamma": params.gamma, "ours": ours, "reference": "soft-vi"}))
    else:
        print(f"gamma {params.gamma} (the service's), ours = {ours!r}, reference = 'soft-vi'")
    rows = []

    def run(impl: str, size: int) -> None:
        row = measure(impl, size, args)
        rows.append(row)
        if args.json:
            print(json.dumps(row), flush=True)

    # ours and soft-vi alternating, size by size, then imitation: after imitation's dense
    # runs (gigabytes) this machine ran our steps up to 1.5x slower for a minute or so
    for size in args.sizes:
        for _ in range(args.repeat):
            for impl in (i for i in IMPLS if i in args.impl and i != "imitation"):
                run(impl, size)
    if "imitation" in args.impl:
        for size in args.sizes:
            run("imitation", size)
    totals = summary(rows)
    if args.json:
        for t in totals:
            print(json.dumps(t), flush=True)
        return
    rows.sort(key=lambda r: (args.sizes.index(r["size"]), IMPLS.index(r["impl"])))
    print(f"{'size':>5} {'|Z|':>7} {'impl':>10} {'s/step':>8} {'solver':>7} {'occ':>7} "
          f"{'network':>7} {'sweeps':>6} {'step/ref':>8} {'MiB':>5} {'ref ms':>6}  note")
    for r in rows:
        def f(k, fmt=".4f", r=r):
            return "-" if r.get(k) is None else format(r[k], fmt)
        z = r.get("states", r["size"] ** 2 * r["dfa_states"])
        print(f"{r['size']:>5} {z:>7} {r['impl']:>10} {f('seconds_per_step'):>8} "
              f"{f('solver_s'):>7} {f('occupancy_s'):>7} {f('network_s'):>7} "
              f"{f('vi_iterations', '.0f'):>6} {f('seconds_per_step_ref', '.2f'):>8} "
              f"{f('peak_mib', '.0f'):>5} {f('machine_ref_ms', '.0f'):>6}  {r.get('skipped', '')}")
    for t in totals:
        print(f"{t['size']:>5}: soft-vi / ours = {t['speedup_step']}x a step, "
              f"{t['speedup_solver_occupancy']}x solver + occupancy, "
              f"{t['speedup_network']}x network (medians)"
              + (f"; in machine-reference units {t['speedup_step_ref']}x a step, "
                 f"{t['speedup_solver_occupancy_ref']}x solver + occupancy"
                 if "speedup_step_ref" in t else ""))
    print("ref ms: a fixed one-thread workload timed before and after each run (about 50 on "
          "a quiet machine; more means the shared cores were busy); step/ref: the step in "
          "units of it")


if __name__ == "__main__":
    main()
