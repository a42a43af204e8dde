"""Whether a trained hypothesis holds. What each iteration's policy does on the training map
(:class:`TrainedPolicies`); the words its rollouts visit — its own, hotter ones and ones with
a forced deviation, since a decisive policy rarely leaves the demonstrated path to show that
a hypothesis is wrong — asked where unknown (a bounded number per iteration), give the
success ratio and may disagree with the hypothesis; below kappa, a bounded search of
one-symbol edits of the positive words (:class:`ConjectureCheck`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from .dfa import DFA
from .evaluate import completion_costs, default_horizon, policy_on, rollout, success_ratio
from .ledger import Iteration
from .params import AtigParams
from .product import ProductMDP, dfa_memory
from .protocol import Step
from .training import Demonstration
from .world import GridMap, Word

if TYPE_CHECKING:
    from .atig import AtigSession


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
                                 tp.gamma, tol=tp.vi_tol, warm_q=it.training.q, solver=tp.solver)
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


def shortlex(w: Word) -> tuple[int, Word]:
    return len(w), w


class ConjectureCheck:
    """The counterexample hunt for ``session``'s hypotheses; it keeps what the search asked."""

    def __init__(self, session: AtigSession) -> None:
        self.s = session
        self.searched = False
        self.search_asked: list[Word] = []

    def check(self, it: Iteration) -> Step | None:
        """The conjecture check: the rollouts' words asked where unknown (a bounded number
        per iteration, all waited for), then the success ratio; a disagreement closes ``it``."""
        s = self.s
        own, candidates = s.policies.check_words(it)
        pending = [w for w in it.check_asked if s.knowledge.lookup(w) is None]
        if pending:
            return s.ask(tuple(pending), "conjecture check")
        budget = s.params.max_check_questions - it.check_questions
        unknown = [w for w, _ in candidates if s.knowledge.lookup(w) is None]
        sources = dict(candidates)
        if unknown and budget > 0:
            batch = tuple(unknown[:budget])
            it.check_questions += len(batch)
            it.check_asked.extend(batch)
            for w in batch:
                s.asked_for.setdefault(w, f"conjecture check: {sources[w]}")
            return s.ask(batch, "conjecture check")
        hyp = it.hypothesis
        assert hyp is not None
        it.success_ratio = success_ratio(own, s.judge(hyp))
        s.refuted(hyp, sources, sources)
        return None

    def search(self, hyp: DFA) -> Step | None:
        """Bounded search: one-symbol edits of the positive words, asked where unknown."""
        s, source = self.s, "counterexample search"
        pending = [w for w in self.search_asked if s.knowledge.lookup(w) is None]
        if pending:
            return s.ask(tuple(pending), source)
        if self.searched:
            s.refuted(hyp, sorted(self.search_asked, key=shortlex), source)
            return None
        cands: dict[Word, None] = {}
        for w in s.beliefs.believed_shown() + [a.word for a in s.knowledge.answers.values() if a.accepted]:
            for i in range(len(w) + 1):
                for a in range(s.world.n_symbols):
                    cands.setdefault((*w[:i], a, *w[i:]), None)
                    if i < len(w):
                        cands.setdefault((*w[:i], a, *w[i + 1:]), None)
                if i < len(w):
                    cands.setdefault(w[:i] + w[i + 1:], None)
        ordered = sorted(cands, key=shortlex)
        if s.refuted(hyp, ordered, source):
            return None
        unknown = [w for w in ordered if s.knowledge.lookup(w) is None]
        self.searched = True
        if unknown:
            batch = tuple(unknown[: s.params.search_questions])
            self.search_asked.extend(batch)
            return s.ask(batch, source)
        return None
