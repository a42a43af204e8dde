"""Vectorised Monte Carlo rollouts of a product-MDP policy and success ratios.

A rollout starts at a random unlabelled cell, samples actions from the policy (optionally hotter, or
with one forced random deviation), slips as the map says, records the subgoal events it
emits, and ends at a terminal product state or the horizon. Success is judged on the
rollout's event word by the *task* (a DFA, or any word -> bool judge): completion is
permanent, so a word succeeds when some prefix completes the task.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .dfa import DFA
from .product import ProductMDP
from .world import N_ACTIONS, NO_LABEL

Word = tuple[int, ...]


@dataclass(frozen=True)
class Rollouts:
    words: list[Word]
    lengths: np.ndarray  # steps taken
    terminated: np.ndarray  # reached a terminal product state (the memory accepted)
    starts: np.ndarray  # start cell indices


def default_horizon(mdp: ProductMDP) -> int:
    h, w = mdp.world.shape
    return 4 * (h + w) + 50


def rollout(
    mdp: ProductMDP, policy: np.ndarray, n: int, rng: np.random.Generator,
    horizon: int | None = None, temperature: float = 1.0, deviate: bool = False,
    start_cells: np.ndarray | None = None,
) -> Rollouts:
    """``n`` rollouts of ``policy`` (Z x A probabilities).

    ``temperature`` > 1 flattens the policy (pi^(1/T), renormalised); ``deviate`` replaces one
    uniformly chosen step of each rollout by a uniformly random action.
    """
    horizon = default_horizon(mdp) if horizon is None else horizon
    pol = np.asarray(policy, dtype=np.float64)
    if temperature != 1.0:
        pol = np.power(np.maximum(pol, 1e-300), 1.0 / temperature)
        pol /= pol.sum(axis=1, keepdims=True)
    cdf = np.cumsum(pol, axis=1)
    cdf[:, -1] = 1.0
    S = mdp.n_cells
    if start_cells is None:
        start_cells = rng.choice(unlabelled_cells(mdp), size=n)
    z = mdp.initial_states(np.asarray(start_cells, dtype=np.int64))
    nxt = mdp.next_state
    term = mdp.terminal
    events = mdp.cell_events
    pdir = np.cumsum(mdp.direction_probs, axis=1)
    pdir[:, -1] = 1.0
    alive = ~term[z]
    lengths = np.zeros(n, dtype=np.int64)
    ev_log = np.full((n, horizon), NO_LABEL, dtype=np.int8)
    first_ev = mdp.world.flat_labels[start_cells].astype(np.int8)
    dev_step = rng.integers(0, horizon, size=n) if deviate else None
    deterministic = mdp.deterministic
    for t in range(horizon):
        if not alive.any():
            break
        idx = np.nonzero(alive)[0]
        zi = z[idx]
        u = rng.random(len(idx))
        a = (u[:, None] > cdf[zi]).sum(axis=1)
        if dev_step is not None:
            forced = dev_step[idx] == t
            if forced.any():
                a[forced] = rng.integers(0, N_ACTIONS, size=int(forced.sum()))
        if deterministic:
            d = a
        else:
            u2 = rng.random(len(idx))
            d = (u2[:, None] > pdir[a]).sum(axis=1)
        cell = zi % S
        ev_log[idx, t] = events[cell, d]
        z[idx] = nxt[zi, d]
        lengths[idx] += 1
        alive[idx] = ~term[z[idx]]
    words = []
    for i in range(n):
        row = ev_log[i, : lengths[i]]
        w = row[row != NO_LABEL].tolist()
        if first_ev[i] != NO_LABEL:
            w.insert(0, int(first_ev[i]))
        words.append(tuple(int(x) for x in w))
    return Rollouts(words, lengths, term[z], np.asarray(start_cells))


def unlabelled_cells(mdp: ProductMDP) -> np.ndarray:
    """Start cells for rollouts: cells on no region.

    A start on a region emits its event at t=0, and on a wrong region that alone fails a
    sequencing task before the agent moves; measuring the policy from there would measure the
    draw of start cells, not the policy.
    """
    free = np.nonzero(mdp.world.flat_labels == NO_LABEL)[0]
    return free if len(free) else np.arange(mdp.n_cells)


def task_judge(task: DFA) -> Callable[[Word], bool]:
    """Success under a known task: some prefix of the word is accepted."""
    return lambda w: task.first_acceptance(w) is not None


def success_ratio(words: list[Word], judge: Callable[[Word], bool]) -> float:
    if not words:
        return 0.0
    cache: dict[Word, bool] = {}
    hits = 0
    for w in words:
        v = cache.get(w)
        if v is None:
            v = bool(judge(w))
            cache[w] = v
        hits += v
    return hits / len(words)
