"""Each iteration's trained policy on the training map, and what its rollouts show."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .evaluate import completion_costs, default_horizon, policy_on, rollout
from .ledger import Iteration
from .params import AtigParams
from .product import ProductMDP, dfa_memory
from .training import Demonstration
from .world import GridMap, Word


class TrainedPolicies:
    """The soft policy each iteration trained (cached by iteration, as are its check words)."""

    def __init__(self, world: GridMap, params: AtigParams) -> None:
        self.world = world
        self.params = params
        self._policies: dict[int, tuple[ProductMDP, np.ndarray, int]] = {}
        self._check_cache: dict[int, tuple[list[Word], list[tuple[Word, str]]]] = {}
        #: for each demonstration asked for after training: the mean probability the policy
        #: trained before it gave its actions (how much it told the learner that was new)
        self.agreements: list[float] = []

    def policy(self, it: Iteration) -> tuple[ProductMDP, np.ndarray, int]:
        """The iteration's trained soft policy, its product MDP and the rollout horizon."""
        hit = self._policies.get(it.index)
        if hit is None:
            assert it.training is not None and it.hypothesis is not None
            tp = self.params.training
            mdp, pol = policy_on(self.world, dfa_memory(it.hypothesis), it.training.net_state,
                                 tp.gamma, tol=tp.vi_tol, warm_q=it.training.q)
            hit = (mdp, pol, tp.horizon or default_horizon(mdp))
            self._policies[it.index] = hit
        return hit

    def agreement(self, it: Iteration, demos: Sequence[Demonstration]) -> float:
        """The mean probability the iteration's policy gives the demonstrations' actions."""
        mdp, pol, _ = self.policy(it)
        probs = [pol[z, a] for d in demos for z, a in zip(*mdp.project(d.start, list(d.actions)),
                                                          strict=True)]
        return float(np.mean(probs)) if probs else 1.0

    def demonstrations_help(self) -> bool:
        """Whether another demonstration would still change the learned reward: not once the
        last one asked for was what the policy already does (the MaxEnt gradient is the
        demonstrations' occupancy minus the policy's, so a demonstration the policy predicts
        adds almost nothing to it)."""
        return not self.agreements or self.agreements[-1] < self.params.demonstration_agreement

    def failing_start(self, it: Iteration, judge: Callable[[Word], bool]) -> tuple[int, int] | None:
        """A start cell of a failing rollout of the iteration's policy (the first one)."""
        if it.training is None or it.hypothesis is None:
            return None
        mdp, pol, horizon = self.policy(it)
        rng = np.random.default_rng([self.params.seed, 13, it.index])
        ro = rollout(mdp, pol, self.params.check_rollouts, rng, horizon)
        for w, c in zip(ro.words, ro.starts, strict=True):
            if not judge(w):
                return self.world.cell(int(c))
        return None

    def check_words(self, it: Iteration) -> tuple[list[Word], list[tuple[Word, str]]]:
        """Deterministic rollouts of the iteration's trained policy.

        Returns the policy's own words (for the success ratio) and every distinct word seen
        in order of interest with its source: policy words first, then exploratory ones,
        shorter before longer.
        """
        assert it.training is not None and it.hypothesis is not None
        cached = self._check_cache.get(it.index)
        if cached is not None:
            return cached
        mdp, pol, horizon = self.policy(it)
        p = self.params
        rng = np.random.default_rng([p.seed, 11, it.index])
        own = rollout(mdp, pol, p.check_rollouts, rng, horizon).words
        hot = rollout(mdp, pol, p.explore_rollouts, rng, horizon,
                      temperature=p.explore_temperature).words
        dev = rollout(mdp, pol, p.explore_rollouts, rng, horizon, deviate=True).words
        seen: dict[Word, str] = {}
        for words, src in ((own, "policy rollout"), (dev, "exploration (forced deviation)"),
                           (hot, "exploration (hot policy)")):
            for w in sorted(set(words), key=lambda x: (len(x), x)):
                seen.setdefault(w, src)
        self._check_cache[it.index] = (own, list(seen.items()))
        return self._check_cache[it.index]

    def hard_starts(self, it: Iteration) -> list[tuple[int, int]]:
        """For each kind of start cell (off the regions, or on a region of one type): its cell
        from which the hypothesis's way takes the most moves; hardest first."""
        mdp, _, _ = self.policy(it)
        cost = completion_costs(mdp)
        labels = self.world.flat_labels
        hardest = []
        for kind in np.unique(labels):
            cells = np.nonzero(labels == kind)[0]
            c = int(cells[np.argmax(cost[cells])])
            hardest.append((-int(cost[c]), c))
        return [self.world.cell(c) for _, c in sorted(hardest)]
