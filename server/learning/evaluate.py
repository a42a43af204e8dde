"""A learned reward's policy on any map, vectorised Monte Carlo rollouts, success ratios.

:func:`policy_on` plans with a learned reward (soft value iteration on the product MDP of any
map) and :func:`score` measures a policy there: the one way the training loop, the conjecture
check, the service's evaluations and the experiments plan with a reward and score it.

A rollout starts at a random unlabelled cell, samples actions from the policy (optionally hotter, or
with one forced random deviation), slips as the map says, records the subgoal events it
emits, and ends at a terminal product state or the horizon. Success is judged on the
rollout's event word by the *task* (a DFA, or any word -> bool judge): completion is
permanent, so a word succeeds when some prefix completes the task. A batch of rollouts has
few distinct words; each is judged once, a DFA judge all at once (:class:`TaskJudge`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .dfa import DFA
from .irl import DEFAULT_SOLVER, DemoPairs, make_solver
from .planner import INF
from .product import Memory, ProductMDP
from .reward_net import RewardNet
from .world import NO_LABEL, GridMap, Word

Judge = Callable[[Word], bool]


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
                a[forced] = rng.integers(0, mdp.world.n_actions, size=int(forced.sum()))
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
    standable = ~mdp.world.blocked.reshape(-1)
    free = np.nonzero((mdp.world.flat_labels == NO_LABEL) & standable)[0]
    return free if len(free) else np.nonzero(standable)[0]


def completion_costs(mdp: ProductMDP) -> np.ndarray:
    """For each start cell: the fewest moves that complete the memory's task from there
    (``INF`` where none does), a breadth-first search backwards over intended moves from
    every terminal product state at once."""
    cost = np.where(mdp.terminal, 0, INF).astype(np.int64)
    nxt = mdp.next_state
    for _ in range(mdp.n_states):
        new = np.minimum(cost, 1 + cost[nxt].min(axis=1))  # never above INF, 0 stays 0
        if np.array_equal(new, cost):
            break
        cost = new
    return cost[mdp.initial_states(np.arange(mdp.n_cells))]


@dataclass(frozen=True)
class TaskJudge:
    """Success under a known task: some prefix of the word is accepted."""

    task: DFA

    def __call__(self, word: Sequence[int]) -> bool:
        return self.task.completes(word)

    def many(self, words: Sequence[Word]) -> np.ndarray:
        """The judgement of every word at once: the DFA run over the words side by side."""
        n = len(words)
        longest = max((len(w) for w in words), default=0)
        padded = np.full((n, longest), -1, dtype=np.int64)
        for i, w in enumerate(words):
            padded[i, : len(w)] = w
        trans = np.asarray(self.task.transitions, dtype=np.int64)
        accepting = self.task.accepting_mask
        q = np.full(n, self.task.initial, dtype=np.int64)
        done = accepting[q].copy()
        for t in range(longest):
            sym = padded[:, t]
            live = sym >= 0
            q[live] = trans[q[live], sym[live]]
            done |= accepting[q]
        return done


def task_judge(task: DFA) -> TaskJudge:
    """Success under a known task: some prefix of the word is accepted."""
    return TaskJudge(task)


class CachedJudge:
    """A judge that remembers its verdicts: for one that does not change its mind while it is
    used (a session's knowledge does not change while a reward is trained)."""

    def __init__(self, judge: Judge) -> None:
        self.judge = judge
        self.verdicts: dict[Word, bool] = {}

    def __call__(self, word: Word) -> bool:
        return bool(self.many([tuple(word)])[0])

    def many(self, words: Sequence[Word]) -> np.ndarray:
        new = [w for w in dict.fromkeys(words) if w not in self.verdicts]
        if new:
            self.verdicts.update(zip(new, judge_words(new, self.judge).tolist(), strict=True))
        return np.fromiter((self.verdicts[w] for w in words), dtype=bool, count=len(words))


def judge_words(words: Iterable[Word], judge: Judge) -> np.ndarray:
    """``judge`` on each of ``words``: each distinct word once, all at once where the judge
    can (a ``many(words)`` method)."""
    words = list(words)
    distinct = list(dict.fromkeys(words))
    many = getattr(judge, "many", None)
    if many is not None:
        verdict = dict(zip(distinct, np.asarray(many(distinct), dtype=bool).tolist(), strict=True))
    else:
        verdict = {w: bool(judge(w)) for w in distinct}
    return np.fromiter((verdict[w] for w in words), dtype=bool, count=len(words))


def success_ratio(words: Sequence[Word], judge: Judge) -> float:
    """The fraction of ``words`` that complete the task, as ``judge`` says."""
    if not words:
        return 0.0
    return float(judge_words(words, judge).mean())


# -- planning with a learned reward and scoring the policy ------------------------------------
def policy_on(world: GridMap, memory: Memory, reward: RewardNet | Mapping[str, torch.Tensor],
              gamma: float, tol: float = 1e-5, warm_q: torch.Tensor | None = None,
              solver: str = DEFAULT_SOLVER) -> tuple[ProductMDP, np.ndarray]:
    """The soft-optimal policy of a learned reward on ``world``: its product MDP and the
    (Z x A) action probabilities.

    ``reward`` is the network or its state dict (what a :class:`~.training.TrainingState`
    keeps). ``warm_q`` (a training state's ``q``) warm-starts the solver where the reward was
    trained; with it, the training tolerance and solver this is the trained policy exactly.
    """
    net = reward if isinstance(reward, RewardNet) else _net_from_state(memory, reward)
    mdp = ProductMDP(world, memory)
    planner = make_solver(mdp, DemoPairs.from_arrays([]), gamma, tol, kind=solver)
    planner.set_warm_start(warm_q)
    return mdp, planner.policy(net).numpy()


def _net_from_state(memory: Memory, state: Mapping[str, torch.Tensor]) -> RewardNet:
    with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten anyway
        return RewardNet.from_state(memory.feature_dim, state)


@dataclass(frozen=True)
class Score:
    success_ratio: float
    rollouts: Rollouts


def score(mdp: ProductMDP, policy: np.ndarray, judge: Judge, n: int, rng: np.random.Generator,
          horizon: int | None = None) -> Score:
    """``n`` rollouts of ``policy`` on ``mdp`` and the fraction whose words ``judge`` accepts."""
    ro = rollout(mdp, policy, n, rng, horizon)
    return Score(success_ratio(ro.words, judge), ro)


def success_on(worlds: Iterable[GridMap], memory: Memory,
               reward: RewardNet | Mapping[str, torch.Tensor], gamma: float, judge: Judge,
               n: int, seed: int) -> Iterator[float]:
    """The success ratio of a learned reward's soft-optimal policy on each of ``worlds``, in
    turn: ``n`` rollouts each, judged by ``judge``, every map's drawn from a fresh
    ``default_rng(seed)`` (a map gets the same figure wherever it sits in the list).

    A generator, so that ``worlds`` may be built lazily and a caller can do something between
    two maps (restart a step's clock, say)."""
    net = reward if isinstance(reward, RewardNet) else _net_from_state(memory, reward)
    for world in worlds:
        mdp, pol = policy_on(world, memory, net, gamma)
        yield score(mdp, pol, judge, n, np.random.default_rng(seed)).success_ratio
