"""Random tasks of the shapes people ask for, as complete task DFAs, and random minimal DFAs
(for tests and benchmarks).

Families (each task is minimised; completion is permanent, an ordinary failure state absorbs):

* ``disjunction`` — 2-3 sequences of different lengths, any one completes the task; a
  sequence may enter a type twice ("0, 1, 0");
* ``any_order`` — visit every one of 2-4 types in any order; re-entering a visited type
  changes nothing; with ``forbidden`` types that fail the task on entry;
* ``counting`` — enter type a n times (2-3), then type b; other types change nothing;
* ``avoid_until`` — never enter type a until type b has been entered, then enter type c;
* ``combination`` — one of the above, or a disjunction of a sequence and an any-order set.

Every generated task has at most ``MAX_STATES`` states and is checked to be completable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

from server.learning.dfa import DFA
from server.learning.world import PAPER

PAPER_SYMBOLS = PAPER.n_symbols

MAX_STATES = 16
FAMILIES = ("disjunction", "any_order", "counting", "avoid_until", "combination")
#: region types a family needs at least
NEEDS = {"disjunction": 2, "any_order": 2, "counting": 2, "avoid_until": 3, "combination": 2}


@dataclass(frozen=True)
class GeneratedTask:
    family: str
    description: str
    dfa: DFA


def _from_rule(step: Callable[[tuple, int], tuple | None], start: tuple,
               accepting: Callable[[tuple], bool], n_symbols: int) -> DFA:
    """A DFA by exploring abstract states: ``step`` gives the next state, None for failure."""
    states: dict[tuple | None, int] = {start: 0}
    order: list[tuple | None] = [start]
    rows: list[list[int]] = []
    i = 0
    while i < len(order):
        st = order[i]
        row = []
        for a in range(n_symbols):
            nxt = None if st is None else (st if accepting(st) else step(st, a))
            if nxt not in states:
                states[nxt] = len(order)
                order.append(nxt)
            row.append(states[nxt])
        rows.append(row)
        i += 1
    acc = frozenset(k for s, k in states.items() if s is not None and accepting(s))
    return DFA(np.asarray(rows, dtype=np.int64), acc).minimise()


def sequences_task(seqs: Sequence[Sequence[int]], n_symbols: int = PAPER_SYMBOLS) -> DFA:
    """Any one of the sequences, in order, exactly (any other symbol fails)."""
    seqs = [tuple(s) for s in seqs]

    def step(st: tuple, a: int) -> tuple | None:
        w = (*st, a)
        return w if any(s[:len(w)] == w for s in seqs) else None

    return _from_rule(step, (), lambda st: st in seqs, n_symbols)


def any_order_task(types: Sequence[int], forbidden: Sequence[int] = (),
                   n_symbols: int = PAPER_SYMBOLS) -> DFA:
    need = frozenset(types)

    def step(st: tuple, a: int) -> tuple | None:
        if a in forbidden:
            return None
        return tuple(sorted(set(st) | {a})) if a in need else st

    return _from_rule(step, (), lambda st: set(st) >= need, n_symbols)


def counting_task(a: int, n: int, b: int, n_symbols: int = PAPER_SYMBOLS) -> DFA:
    def step(st: tuple, s: int) -> tuple | None:
        (k, done) = st
        if s == a:
            return (min(k + 1, n), done)
        if s == b:
            return (k, True) if k >= n else None
        return st

    return _from_rule(step, (0, False), lambda st: st[1], n_symbols)


def avoid_until_task(a: int, b: int, c: int, n_symbols: int = PAPER_SYMBOLS) -> DFA:
    def step(st: tuple, s: int) -> tuple | None:
        seen_b = st[0]
        if not seen_b:
            if s == a:
                return None
            return (s == b, False)
        return (True, s == c)

    return _from_rule(step, (False, False), lambda st: st[1], n_symbols)


def union(x: DFA, y: DFA) -> DFA:
    """Either task completes the union (a product; failure only when both have failed)."""
    rows, acc, index = [], set(), {}
    order = [(x.initial, y.initial)]
    index[order[0]] = 0
    i = 0
    while i < len(order):
        p, q = order[i]
        row = []
        for a in range(x.n_symbols):
            nxt = (int(x.transitions[p, a]), int(y.transitions[q, a]))
            if p in x.accepting or q in y.accepting:
                nxt = (p, q)
            if nxt not in index:
                index[nxt] = len(order)
                order.append(nxt)
            row.append(index[nxt])
        rows.append(row)
        if p in x.accepting or q in y.accepting:
            acc.add(i)
        i += 1
    return DFA(np.asarray(rows, dtype=np.int64), frozenset(acc)).minimise()


def _sequence(rng: np.random.Generator, length: int, reentry: bool,
              n_symbols: int) -> tuple[int, ...]:
    out: list[int] = []
    for _ in range(length):
        choices = [a for a in range(n_symbols) if not out or a != out[-1]]
        out.append(int(rng.choice(choices)))
    if reentry and length >= 3 and out[0] not in out[1:-1]:
        out[-1] = out[0] if out[-2] != out[0] else out[-1]
    return tuple(out)


def generate_task(rng: np.random.Generator, family: str | None = None,
                  n_symbols: int = PAPER_SYMBOLS) -> GeneratedTask:
    """One random task of ``family`` (a random family when None) over ``n_symbols`` region
    types (a world's alphabet; the paper's by default)."""
    feasible = [f for f in FAMILIES if NEEDS[f] <= n_symbols]
    if not feasible or (family is not None and NEEDS.get(family, 0) > n_symbols):
        raise ValueError(f"no {family or 'task'} family fits {n_symbols} region type(s)")
    fam = family or str(rng.choice(feasible))
    for _ in range(200):
        task = _attempt(rng, fam, n_symbols)
        if task is not None and task.dfa.n_states <= MAX_STATES and task.dfa.accepting:
            return task
    raise RuntimeError(f"could not generate a {fam} task")


def _attempt(rng: np.random.Generator, fam: str, n_sym: int) -> GeneratedTask | None:
    types = [int(t) for t in rng.permutation(n_sym)]
    if fam == "disjunction":
        k = int(rng.integers(2, 4))
        lengths = rng.choice([1, 2, 3, 4], size=k, replace=False)
        seqs = [_sequence(rng, int(n), bool(rng.random() < 0.5), n_sym) for n in lengths]
        if len(set(seqs)) < k or any(a != b and a == b[:len(a)] for a in seqs for b in seqs):
            return None
        return GeneratedTask(fam, "either " + " or ".join(",".join(map(str, s)) for s in seqs),
                             sequences_task(seqs, n_sym))
    if fam == "any_order":
        n = int(rng.integers(2, 5))
        need, rest = types[:n], types[n:]
        forbidden = rest[: int(rng.integers(0, len(rest) + 1))] if rest else []
        return GeneratedTask(fam, f"all of {sorted(need)} in any order"
                             + (f", never {sorted(forbidden)}" if forbidden else ""),
                             any_order_task(need, forbidden, n_sym))
    if fam == "counting":
        a, b = types[:2]
        n = int(rng.integers(2, 4))
        return GeneratedTask(fam, f"enter {a} {n} times, then {b}",
                             counting_task(a, n, b, n_sym))
    if fam == "avoid_until":
        a, b, c = types[:3]
        return GeneratedTask(fam, f"avoid {a} until {b}, then {c}",
                             avoid_until_task(a, b, c, n_sym))
    if fam == "combination":
        seq = _sequence(rng, int(rng.integers(2, 4)), bool(rng.random() < 0.5), n_sym)
        n = int(rng.integers(2, 4))
        need = [t for t in types if t not in seq[:1]][:n]
        other = any_order_task(need, n_symbols=n_sym)
        return GeneratedTask(fam, f"either {','.join(map(str, seq))} or all of {sorted(need)} "
                             "in any order", union(sequences_task([seq], n_sym), other))
    raise ValueError(f"unknown task family {fam!r}; one of {', '.join(FAMILIES)}")


def words_up_to(n: int, n_symbols: int = PAPER_SYMBOLS) -> list[tuple[int, ...]]:
    """Every word over the alphabet of length at most ``n`` (for small exhaustive checks)."""
    return [w for k in range(n + 1) for w in product(range(n_symbols), repeat=k)]


def random_dfa(n_states: int, n_symbols: int, rng: np.random.Generator,
               absorbing_accepting: bool = False, max_tries: int = 1000) -> DFA:
    """A random DFA that is minimal with exactly ``n_states`` states."""
    for _ in range(max_tries):
        t = rng.integers(0, n_states, size=(n_states, n_symbols))
        # a spanning tree from state 0 so everything is reachable
        for q in range(1, n_states):
            p = int(rng.integers(0, q))
            t[p, int(rng.integers(0, n_symbols))] = q
        acc = frozenset(int(q) for q in np.nonzero(rng.random(n_states) < 0.4)[0])
        if absorbing_accepting:
            # absorbing accepting states are all equivalent: a minimal DFA has at most one;
            # the last state is a leaf of the spanning tree, so it can absorb safely
            acc = frozenset({n_states - 1}) if n_states > 1 else acc
            for q in acc:
                t[q, :] = q
        d = DFA(t, acc, 0)
        if d.minimise().n_states == n_states:
            return d
    raise RuntimeError(f"no minimal random DFA with {n_states} states found")
