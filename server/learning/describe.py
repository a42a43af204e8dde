"""A task DFA in plain words: the ways to complete it as region sequences, and what fails where.

The service reads a task the way its rollouts do: the task is complete the first time the
DFA accepts, and completion is permanent. So accepting states are read as absorbing before
anything is said, and the DFA is minimised: equivalent DFAs get the same words.

The description is built from the minimal DFA's *progress* states (neither complete nor
failed for good). From each one, a region either comes next on some way of completing the
task, changes nothing (a self-loop), fails for good (the dead state), or leads on to a stage
that no listed way goes through. When the progress states form no cycle and the ways are few
enough to enumerate, the text is complete (``exact``); otherwise it lists the shortest ways,
says plainly that there are more, and ``exact`` is False. It never raises on a valid DFA.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .dfa import DFA
from .world import PAPER, Word, World

#: ways spelled out in the text; more are summarised
MAX_WAYS_LISTED = 6
#: ways enumerated to check the rules; past this the description is not exact
MAX_WAYS_COUNTED = 720
#: partial paths the enumeration may expand (bounds the work on large DFAs)
MAX_EXPANSIONS = 20_000
#: per-stage rules spelled out when no short rule covers them all
MAX_STAGE_LINES = 6


@dataclass(frozen=True)
class Description:
    """``text``: the task in words; ``ways``: the listed ways (region sequences, shortest
    first); ``exact``: whether the text says everything the DFA does."""

    text: str
    ways: tuple[Word, ...]
    exact: bool

    def to_dict(self) -> dict[str, Any]:
        return {"text": self.text, "ways": [list(w) for w in self.ways], "exact": self.exact}


def region_names(n_symbols: int, world: World = PAPER) -> list[str]:
    """``R0 (building)`` ... for the world's region types; ``symbol k`` beyond them."""
    return [f"R{a} ({world.region_names[a]})" if a < world.n_symbols else f"symbol {a}"
            for a in range(n_symbols)]


def short_names(n_symbols: int, world: World = PAPER) -> list[str]:
    """What a DFA drawing labels its edges with (:meth:`World.short_names`)."""
    short = world.short_names
    return [short[a] if a < len(short) else f"symbol {a}" for a in range(n_symbols)]


def permanent(dfa: DFA) -> DFA:
    """The same task with completion made permanent (every accepting state absorbing)."""
    t = np.array(dfa.transitions, dtype=np.int64)
    for q in dfa.accepting:
        t[q, :] = q
    return DFA(t, dfa.accepting, dfa.initial, dfa.names)


def _dead_states(d: DFA) -> set[int]:
    """States from which no accepting state can be reached."""
    back: dict[int, set[int]] = {q: set() for q in range(d.n_states)}
    for q in range(d.n_states):
        for a in range(d.n_symbols):
            back[d.step(q, a)].add(q)
    alive = set(d.accepting)
    queue = deque(alive)
    while queue:
        r = queue.popleft()
        for q in back[r]:
            if q not in alive:
                alive.add(q)
                queue.append(q)
    return set(range(d.n_states)) - alive


def _has_cycle(d: DFA, progress: set[int]) -> bool:
    """Whether the progress states reach each other in a cycle (self-loops don't count)."""
    colour = dict.fromkeys(progress, 0)  # 0 new, 1 on the stack, 2 done
    for root in sorted(progress):
        if colour[root]:
            continue
        stack = [(root, 0)]
        colour[root] = 1
        while stack:
            q, a = stack.pop()
            if a < d.n_symbols:
                stack.append((q, a + 1))
                r = d.step(q, a)
                if r == q or r not in progress:
                    continue
                if colour[r] == 1:
                    return True
                if colour[r] == 0:
                    colour[r] = 1
                    stack.append((r, 0))
            else:
                colour[q] = 2
    return False


def _ways(d: DFA, done: int, progress: set[int]) -> tuple[list[Word], bool]:
    """Simple paths (no state twice) from the initial state to ``done`` through progress
    states, shortest first and in symbol order; and whether the enumeration stopped early."""
    found: list[Word] = []
    queue: deque[tuple[int, Word, frozenset[int]]] = deque([(d.initial, (), frozenset({d.initial}))])
    expansions = 0
    while queue:
        q, word, seen = queue.popleft()
        expansions += 1
        if expansions > MAX_EXPANSIONS:
            return found, True
        for a in range(d.n_symbols):
            r = d.step(q, a)
            if r == done:
                found.append((*word, a))
                if len(found) > MAX_WAYS_COUNTED:
                    return found[:MAX_WAYS_COUNTED], True
            elif r in progress and r != q and r not in seen:
                queue.append((r, (*word, a), seen | {r}))
    return found, False


@dataclass
class _Stage:
    prefix: Word
    state: int
    nexts: list[int]
    loops: list[int]
    fails: list[int]
    elsewhere: list[int]


def _stages(d: DFA, ways: Sequence[Word], dead: set[int]) -> list[_Stage]:
    """What each region does at each stage the ways pass through (one stage per prefix)."""
    nexts: dict[Word, set[int]] = {}
    for w in ways:
        for i in range(len(w)):
            nexts.setdefault(w[:i], set()).add(w[i])
    out = []
    for prefix in sorted(nexts, key=lambda p: (len(p), p)):
        q = d.run(prefix)
        st = _Stage(prefix, q, sorted(nexts[prefix]), [], [], [])
        for a in range(d.n_symbols):
            r = d.step(q, a)
            if a in nexts[prefix]:
                continue
            if r == q:
                st.loops.append(a)
            elif r in dead:
                st.fails.append(a)
            else:
                st.elsewhere.append(a)
        out.append(st)
    return out


def _join(items: Sequence[str], last: str = "and") -> str:
    items = list(items)
    if len(items) <= 1:
        return "".join(items)
    return f"{', '.join(items[:-1])} {last} {items[-1]}"


def _way_words(word: Word, names: Sequence[str]) -> str:
    parts = []
    for i, a in enumerate(word):
        again = " again" if a in word[:i] else ""
        parts.append(f"{names[a]}{again}")
    return "visit " + ", then ".join(parts)


def _any_order(ways: Sequence[Word]) -> bool:
    """The ways are exactly every order of one set of distinct regions (two or more)."""
    if len(ways) < 2:
        return False
    k = len(ways[0])
    first = set(ways[0])
    if len(first) != k or k < 2:
        return False
    return (
        len(ways) == math.factorial(k)
        and all(len(w) == k and set(w) == first for w in ways)
        and len(set(ways)) == len(ways)
    )


def _stage_line(st: _Stage, short: Sequence[str]) -> str:
    def names(xs: Sequence[int]) -> str:
        return _join([short[a] for a in xs], "or")

    where = "At the start" if not st.prefix else f"After {' → '.join(short[a] for a in st.prefix)}"
    bits = []
    if st.nexts:
        bits.append(f"{names(st.nexts)} {'comes' if len(st.nexts) == 1 else 'come'} next")
    if st.loops:
        bits.append(f"{names(st.loops)} {'changes' if len(st.loops) == 1 else 'change'} nothing")
    if st.fails:
        bits.append(f"{names(st.fails)} {'fails' if len(st.fails) == 1 else 'fail'}")
    if st.elsewhere:
        bits.append(
            f"{names(st.elsewhere)} {'leads' if len(st.elsewhere) == 1 else 'lead'} to "
            "a stage not described here"
        )
    return f"{where}: {'; '.join(bits)}."


def describe(dfa: DFA, names: Sequence[str] | None = None, world: World = PAPER) -> Description:
    """The task ``dfa`` stands for, in words (see the module's docstring), with the region
    names of ``world``."""
    names = list(names) if names is not None else region_names(dfa.n_symbols, world)
    short = short_names(dfa.n_symbols, world) if len(names) == dfa.n_symbols else names
    d = permanent(dfa).minimise()
    if d.initial in d.accepting:
        return Description(
            "The task is complete from the start: every sequence of regions "
            "completes it, even visiting none at all.",
            ((),),
            True,
        )
    if not d.accepting:
        return Description(
            "Nothing completes the task: whatever regions are visited, in "
            "whatever order, it is never complete.",
            (),
            True,
        )
    done = next(iter(d.accepting))  # minimal: one absorbing accepting state
    dead = _dead_states(d)
    progress = set(d.reachable()) - dead - {done}
    cyclic = _has_cycle(d, progress)
    ways, truncated = _ways(d, done, progress)
    complete = not cyclic and not truncated
    sentences: list[str] = []
    exact = complete

    listed = ways[:MAX_WAYS_LISTED]
    if complete and _any_order(ways):
        order = _join([names[a] for a in ways[0]])
        sentences.append(f"To complete the task, visit {order}, in any order.")
    elif len(ways) == 1:
        sentences.append(f"To complete the task, {_way_words(ways[0], names)}.")
    elif complete and len(ways) == 2:
        sentences.append(
            f"To complete the task, either {_way_words(ways[0], names)}; or {_way_words(ways[1], names)}."
        )
    elif complete and len(ways) <= MAX_WAYS_LISTED:
        sentences.append(
            f"There are {len(ways)} ways to complete the task: "
            + "; ".join(_way_words(w, names) for w in ways)
            + "."
        )
    else:
        more = "more than " if not complete else ""
        shown = "; ".join(_way_words(w, names) for w in listed)
        sentences.append(
            f"There are {more}{len(ways)} ways to complete the task; the "
            f"shortest {'is' if len(listed) == 1 else 'are'}: {shown}."
        )
        exact = False
    if cyclic:
        sentences.append(
            "Some regions lead back to an earlier stage, so there are longer ways too; they are not listed."
        )

    # every enumerated way when they are all known; else only the listed ones
    stages = _stages(d, ways if complete else listed, dead)
    on = "" if complete else "On these ways, "
    visited_rule = any(st.loops for st in stages) and all(set(st.loops) == set(st.prefix) for st in stages)
    no_loops = not any(st.loops for st in stages)
    no_elsewhere = not any(st.elsewhere for st in stages)
    any_fail = any(st.fails for st in stages)
    if no_elsewhere and (visited_rule or no_loops):
        rules = []
        if visited_rule:
            rules.append("re-entering a region already visited on the way changes nothing")
        if any_fail:
            again = any(set(st.fails) & set(st.prefix) for st in stages)
            if no_loops and again:
                rules.append("entering any other region at any point fails, even one already visited")
            elif no_loops:
                rules.append("entering any other region at any point fails")
            else:
                rules.append("entering any other region fails")
        if rules:
            text = "; ".join(rules)
            sentences.append(f"{on}{text}." if on else f"{text[0].upper()}{text[1:]}.")
    else:
        lines = [_stage_line(st, short) for st in stages[:MAX_STAGE_LINES]]
        sentences.extend(lines)
        if len(stages) > MAX_STAGE_LINES:
            sentences.append(f"(And {len(stages) - MAX_STAGE_LINES} more stages not spelled out here.)")
            exact = False
    if not dead:
        sentences.append("Nothing fails for good: until the task is complete, it can still be completed.")
    return Description(" ".join(sentences), tuple(listed), exact)
