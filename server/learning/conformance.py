"""Conformance tests of a hypothesis DFA: words to ask before believing it is the task.

Two suites:

* :func:`accepted_ways` — the ways the hypothesis completes the task from where each known
  history leaves it, most telling first. An over-general hypothesis (two stretches of history
  merged into one state) accepts ways there that the task does not; the policy, trained on
  the real ways, never takes them, so only asking shows them.
* :func:`w_method` — Chow's W-method, shortest first: access words x every word of up to
  ``extra + 1`` symbols x a characterising set. If the task's minimal DFA has at most ``extra`` states more
  than the hypothesis, a hypothesis that agrees with the task on the whole suite *is* the
  task — the guarantee a budget may cut short (the session records which).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from itertools import pairwise, product

from .dfa import DFA
from .world import Word

#: words of the repeat tier :func:`accepted_ways` yields a call (a word its caller then drops
#: as already known counts too)
REPEAT_TESTS = 1
#: ways out of a state a claim is tested by, at most (see :func:`_completions`)
MAX_WAYS = 16


def accepted_ways(hyp: DFA, known: Sequence[Word], executable: Callable[[Word], bool],
                  finer: bool = False) -> Iterator[Word]:
    """Words to test a hypothesis with, most telling first: a history u (a prefix of a known
    word, or one symbol past one) continued by a way v the hypothesis completes the task from
    where u leaves it (u + v, first accepted at its end; see :func:`_completions` for which
    ways), executable ones only.

    Each such word tests a claim of the hypothesis: that u and the shortest word reaching the
    same state ("its access word") are the same stretch of history. Two stretches of history
    the hypothesis merged wrongly show here — from one of them v does not complete the task.
    Which claims, in the order of what is most likely to split a state (a claim's first word
    comes before any claim's second, and so on):

    * only claims between histories that entered different region types, the more types
      differ the sooner: a task over regions keeps track of what was entered, so merging
      "entered 0 twice" with "entered 3" needs checking, while "entered 1, 3" taken for
      "entered 3, 1" is what L*'s own questions already weigh (asking those too cost the
      paper's task 2 a fifth more questions, all of them a yes, and none found anything in 60
      generated tasks);
    * with ``finer`` (once such a merge was found in the job), after those: histories that
      entered the same types but last entered another one (a re-entry, "0, 1, 0" taken for
      "0, 1");
    * histories that enter a type again straight after entering it more or fewer times than
      their access word ("2, 0, 2, 2" taken for "2, 0, 2"): on a map where one region type
      has several regions close together (single-cell objects), that is a way of its own,
      and a task may fail on it where the hypothesis took it for nothing new. Most tasks
      don't, so only ``REPEAT_TESTS`` of these a call (the paper's tasks 1 and 2: one
      question more each);
    * one word per claim (state, types entered) before a second word of the same claim;
    * then shorter words first.
    """
    to_accept = _shortest_completions(hyp)
    ways = _completions(hyp, to_accept, known)
    access = access_words(hyp)
    histories = {w[:k] for w in known for k in range(len(w) + 1)}
    histories |= {(*u, a) for u in histories for a in range(hyp.n_symbols)}
    claims: dict[Word, tuple[tuple[int, bool], tuple[int, frozenset[int]]]] = {}
    for u in histories:
        q = hyp.run(u)
        if q not in to_accept or hyp.completes(u):
            continue
        p = access[q]
        surprise = (len(set(u) ^ set(p)), bool(u and p and u[-1] != p[-1]))
        if not _tiered(*surprise, finer) and _repeats(u) == _repeats(p):
            continue
        for v in ways[q]:
            w = (*u, *v)
            if w not in claims or surprise > claims[w][0]:
                claims[w] = (surprise, (q, frozenset(u)))
    tested: dict[tuple[int, frozenset[int]], int] = {}
    ranked = []
    for w in sorted(claims, key=lambda w: (-claims[w][0][0], -claims[w][0][1], len(w), w)):
        (types, reentry), claim = claims[w]
        ranked.append((tested.get(claim, 0), -types, -reentry, len(w), w))
        tested[claim] = tested.get(claim, 0) + 1
    repeats = 0
    for _, types, reentry, _, w in sorted(ranked):
        if not executable(w):
            continue
        if not _tiered(-types, -reentry, finer):  # a claim about a repeat only
            repeats += 1
            if repeats > REPEAT_TESTS:
                continue
        yield w


def _tiered(types: int, reentry: bool, finer: bool) -> bool:
    """Whether a claim is one of the types-entered tiers (else only its repeats differ)."""
    return types > 0 or (finer and bool(reentry))


def _completions(hyp: DFA, shortest: dict[int, Word],
                 known: Sequence[Word]) -> dict[int, list[Word]]:
    """Ways the hypothesis completes the task from each state it has not accepted in,
    shortest first: the shortest one, the shortest through each other first symbol, and the
    rest of each known word that passes there. A claim false only on one way shows only on
    that way: "0, 0" taken for the start is right by "0, 0, 1, 2" and wrong by "0, 0" + the
    known "0, 2, 0"."""
    out: dict[int, list[Word]] = {q: [v] for q, v in shortest.items() if q not in hyp.accepting}
    for q, vs in out.items():
        for a in range(hyp.n_symbols):
            r = int(hyp.transitions[q, a])
            if r in shortest:
                vs.append((a, *shortest[r]))
    for k in known:
        end = hyp.first_acceptance(k)
        q = hyp.initial
        for i in range(end or 0):
            out[q].append(tuple(k[i:end]))
            q = hyp.step(q, k[i])
    # the shortest few: a claim's first words (all a call asks) come from its shortest ways,
    # and a job of hundreds of answers passes a state by hundreds of known words
    return {q: sorted(dict.fromkeys(vs), key=len)[:MAX_WAYS] for q, vs in out.items()}


def _repeats(u: Word) -> int:
    """How many times ``u`` enters a region type right after entering the same type."""
    return sum(a == b for a, b in pairwise(u))


def _shortest_completions(hyp: DFA) -> dict[int, Word]:
    """For each state from which the hypothesis can still accept: a shortest word that takes
    it to an accepting state (a breadth-first search backwards from the accepting ones)."""
    out: dict[int, Word] = {q: () for q in hyp.accepting}
    frontier = list(hyp.accepting)
    while frontier:
        nxt = []
        for q in range(hyp.n_states):
            if q in out:
                continue
            for a in range(hyp.n_symbols):
                r = int(hyp.transitions[q, a])
                if r in frontier:
                    out[q] = (a, *out[r])
                    nxt.append(q)
                    break
        frontier = nxt
    return out


def access_words(hyp: DFA) -> dict[int, Word]:
    """A shortest word reaching each reachable state."""
    out: dict[int, Word] = {hyp.initial: ()}
    queue = deque([hyp.initial])
    while queue:
        q = queue.popleft()
        for a in range(hyp.n_symbols):
            r = int(hyp.transitions[q, a])
            if r not in out:
                out[r] = (*out[q], a)
                queue.append(r)
    return out


def characterising_set(hyp: DFA) -> list[Word]:
    """Suffixes that tell every pair of states of a minimal DFA apart (the empty word
    included), each a shortest distinguishing word of some pair."""
    n, k = hyp.n_states, hyp.n_symbols
    acc = [q in hyp.accepting for q in range(n)]
    dist: dict[tuple[int, int], Word] = {}
    frontier = []
    for p in range(n):
        for q in range(p + 1, n):
            if acc[p] != acc[q]:
                dist[(p, q)] = ()
                frontier.append((p, q))
    while frontier:
        nxt = []
        for p in range(n):
            for q in range(p + 1, n):
                if (p, q) in dist:
                    continue
                for a in range(k):
                    r, s = sorted((int(hyp.transitions[p, a]), int(hyp.transitions[q, a])))
                    if r != s and (r, s) in dist:
                        dist[(p, q)] = (a, *dist[(r, s)])
                        nxt.append((p, q))
                        break
        frontier = nxt
    return sorted({(), *dist.values()}, key=lambda w: (len(w), w))


def w_method(hyp: DFA, extra: int) -> list[Word]:
    """The W-method suite for up to ``extra`` states more than ``hyp`` (minimised first)."""
    h = hyp.minimise()
    middles = [m for d in range(extra + 2) for m in product(range(h.n_symbols), repeat=d)]
    suffixes = characterising_set(h)
    suite = {(*p, *m, *w) for p in access_words(h).values() for m in middles for w in suffixes}
    return sorted(suite, key=lambda w: (len(w), w))
