"""A scripted demonstrator that knows the task: answers membership questions (truthfully, or
with a given chance of a slip, as a person would) and hands in shortest-path demonstrations
from random start cells."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from .dfa import DFA
from .knowledge import Answer
from .planner import plan, planner_for
from .world import Demonstration, GridMap, Word, emits, replay


class ScriptedDemonstrator:
    def __init__(self, world: GridMap, task: DFA, demonstrations_per_word: int = 10,
                 seed: int = 0, noise: float = 0.0, slipped_requests: int = 0) -> None:
        if not 0.0 <= noise < 0.5:
            raise ValueError(f"noise is a chance of a wrong answer below one half, not {noise}")
        self.world = world
        self.task = task
        self.n = demonstrations_per_word
        self.seed = seed
        #: the chance that an answer is flipped (independently each time, so a word asked
        #: again is answered afresh); demonstrations are never wrong — the map checks them
        self.noise = noise
        #: the first this many free-demonstration requests are answered with a slip: each
        #: route stops before the move that would complete the task (a word it rejects)
        self.slipped_requests = slipped_requests
        self._slips = np.random.default_rng([seed, 3])
        self.questions = 0
        self.slips = 0
        self.free_demonstrations = 0

    def answer(self, word: Sequence[int],
               n: int | None = None) -> tuple[Answer, list[Demonstration]]:
        """The answer to ``word`` and, when it is a yes, ``n`` demonstrations. With ``noise``
        the answer is flipped now and then: a slipped yes is a bare click (no demonstrations,
        no ``completed_at``), a slipped no is a plain no."""
        self.questions += 1
        w = tuple(int(a) for a in word)
        k = self.task.first_acceptance(w)
        truth = k is not None and plan(self.world, w) is not None
        if self.noise and self._slips.random() < self.noise:
            self.slips += 1
            return Answer(w, not truth), []
        if not truth:
            return Answer(w, False), []
        demos = self.demonstrations(w, self.n if n is None else n)
        return Answer(w, True, completed_at=k), demos

    def _rng(self, *key: int) -> np.random.Generator:
        # a function of the question, not of the order questions come in: a run interrupted
        # and resumed sees the same demonstrations as an uninterrupted one
        return np.random.default_rng([self.seed, *key])

    def demonstrations(self, word: Word, n: int) -> list[Demonstration]:
        """``n`` shortest demonstrations of ``word`` from random start cells."""
        out: list[Demonstration] = []
        rng = self._rng(1, len(word), *word)
        cells = rng.permutation(self.world.n_cells)
        for c in cells:
            if len(out) >= n:
                break
            found = plan(self.world, word, start=self.world.cell(int(c)), rng=rng)
            if found is not None:
                out.append(Demonstration.of(found[0], found[1], self.world.world))
        return out

    def alternative(self, hypothesis: DFA, n: int = 1) -> list[Demonstration]:
        """The answer to "is there a way the hypothesis misses?": demonstrations of a
        shortest executable word of the task that the hypothesis rejects, or none."""
        word = shortest_missed_way(self.world, self.task, hypothesis)
        if word is None:
            return []
        return self.demonstrations(word, n)

    def demonstrate(self, n: int | None = None, key: int | None = None,
                    start: tuple[int, int] | None = None) -> list[Demonstration]:
        """Free demonstrations: the task done by a shortest route from random start cells
        (the first from ``start`` when the learner suggests one and the task can be done
        from there).

        ``key`` names the request (the same key, the same demonstrations); by default the
        k-th call is request k.
        """
        self.free_demonstrations += 1
        n = self.n if n is None else n
        out: list[Demonstration] = []
        rng = self._rng(2, self.free_demonstrations if key is None else key)
        cells = list(rng.permutation(self.world.n_cells))
        if start is not None and self.world.inside(start):
            cells.insert(0, self.world.index(start))
        for c in cells:
            if len(out) >= n:
                break
            path = shortest_completion(self.world, self.task, self.world.cell(int(c)), rng)
            if path is not None and self.free_demonstrations <= self.slipped_requests:
                path = stopped_short(self.world, self.world.cell(int(c)), path)
            if path is not None:
                out.append(Demonstration.of(self.world.cell(int(c)), path, self.world.world))
        return out


def stopped_short(world: GridMap, start: tuple[int, int], path: list[str]) -> list[str] | None:
    """``path`` cut before the move that adds its word's last event: the route of a person
    who stopped one subgoal early (None when the word has no event to drop)."""
    rep = replay(world, start, path)
    if not rep.word:
        return None
    last = len(rep.word) - 1  # (emitted by no move when the start cell emits it: nothing left)
    return path[:next((i for i, e in enumerate(rep.step_events) if e == last), 0)]


def shortest_missed_way(world: GridMap, task: DFA, hypothesis: DFA,
                        max_length: int = 32) -> Word | None:
    """A shortest word the map can execute that completes ``task`` and that ``hypothesis``
    rejects — completion being permanent for both (a word counts as accepted once a prefix
    is) — or None. A breadth-first search over (map reach, task state, hypothesis state)."""
    graph = planner_for(world).graph
    start = -1  # no subgoal yet: any component may come first
    t0, h0 = task.initial, hypothesis.initial
    if t0 in task.accepting:
        return None if h0 in hypothesis.accepting else ()
    seen = {(start, t0, h0, h0 in hypothesis.accepting)}
    queue: deque[tuple[int, int, int, bool, Word]] = deque(
        [(start, t0, h0, h0 in hypothesis.accepting, ())])
    while queue:
        reach, qt, qh, h_done, word = queue.popleft()
        if len(word) >= max_length:
            continue
        for a in range(task.n_symbols):
            r2 = graph.first[a] if reach == start else graph.step(reach, a)
            if not r2:
                continue
            t2, h2 = int(task.transitions[qt, a]), int(hypothesis.transitions[qh, a])
            done2 = h_done or h2 in hypothesis.accepting
            w2 = (*word, a)
            if t2 in task.accepting:
                if not done2:
                    return w2
                continue  # the hypothesis completed this way already
            key = (r2, t2, h2, done2)
            if key not in seen:
                seen.add(key)
                queue.append((r2, t2, h2, done2, w2))
    return None


def shortest_completion(world: GridMap, task: DFA, start: tuple[int, int],
                        rng: np.random.Generator | None = None) -> list[str] | None:
    """Shortest action list from ``start`` that completes ``task`` (BFS over map x DFA)."""
    labels = world.labels
    q0 = task.initial
    e0 = emits(labels, None, start)
    if e0 is not None:
        q0 = task.step(q0, e0)
    if q0 in task.accepting:
        return []
    parent: dict[tuple[tuple[int, int], int], tuple[tuple[tuple[int, int], int], int] | None] = {
        (start, q0): None}
    queue = deque([(start, q0)])
    order = list(range(world.n_actions))
    while queue:
        cell, q = queue.popleft()
        if rng is not None:
            rng.shuffle(order)
        for a in order:
            c2 = world.step(cell, a)
            e = emits(labels, cell, c2)
            q2 = task.step(q, e) if e is not None else q
            key = (c2, q2)
            if key in parent:
                continue
            parent[key] = ((cell, q), a)
            if q2 in task.accepting:
                actions = []
                node = key
                while parent[node] is not None:
                    node, act = parent[node]  # type: ignore[misc]
                    actions.append(world.actions[act])
                return actions[::-1]
            queue.append(key)
    return None
