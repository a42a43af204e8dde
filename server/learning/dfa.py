"""Complete deterministic finite automata over the alphabet {0, ..., n_symbols - 1}.

States are integers 0..n-1 internally; ``names`` keeps the task file's state names. The
task JSON format (DESIGN.md) is ``{"states", "initial", "accepting", "transitions"}`` with
transitions keyed by state name, then by the symbol as a string.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .world import PAPER, Replay, ReplayError, Word, World


class DFAFormatError(ValueError):
    """A task file that is not a complete DFA."""


@dataclass(frozen=True, eq=False)
class DFA:
    #: transitions[q, a] = next state
    transitions: np.ndarray
    accepting: frozenset[int]
    initial: int = 0
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.transitions, dtype=np.int64)
        if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 1:
            raise DFAFormatError("transitions must be a non-empty (states x symbols) table")
        if t.min() < 0 or t.max() >= t.shape[0]:
            raise DFAFormatError("a transition leads to a state that does not exist")
        if not 0 <= self.initial < t.shape[0]:
            raise DFAFormatError("the initial state does not exist")
        if any(not 0 <= q < t.shape[0] for q in self.accepting):
            raise DFAFormatError("an accepting state does not exist")
        t = t.copy()
        t.setflags(write=False)
        object.__setattr__(self, "transitions", t)
        object.__setattr__(self, "accepting", frozenset(int(q) for q in self.accepting))
        if self.names is not None and len(self.names) != t.shape[0]:
            raise DFAFormatError("one name per state")

    @classmethod
    def reject_all(cls, n_symbols: int) -> DFA:
        """The one-state DFA that accepts nothing."""
        return cls(np.zeros((1, n_symbols), dtype=np.int64), frozenset())

    # -- basics ---------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return int(self.transitions.shape[0])

    @property
    def n_symbols(self) -> int:
        return int(self.transitions.shape[1])

    def name(self, q: int) -> str:
        return self.names[q] if self.names is not None else f"q{q}"

    def step(self, q: int, symbol: int) -> int:
        return int(self.transitions[q, symbol])

    def run(self, word: Iterable[int], start: int | None = None) -> int:
        q = self.initial if start is None else start
        t = self.transitions
        for a in word:
            q = int(t[q, a])
        return q

    def accepts(self, word: Iterable[int]) -> bool:
        return self.run(word) in self.accepting

    def first_acceptance(self, word: Sequence[int]) -> int | None:
        """Length of the shortest accepted prefix of ``word`` (None if there is none)."""
        q = self.initial
        if q in self.accepting:
            return 0
        for i, a in enumerate(word):
            q = int(self.transitions[q, a])
            if q in self.accepting:
                return i + 1
        return None

    def completes(self, word: Sequence[int]) -> bool:
        """Whether ``word`` completes the task this DFA describes: completion is permanent,
        so some prefix of it is accepted."""
        return self.first_acceptance(word) is not None

    def first_disagreement(self, words: Iterable[Word],
                           truth: Callable[[Word], bool | None]) -> Word | None:
        """The first of ``words`` whose known judgement (``truth``; None where unknown) is
        not whether this DFA says it completes the task; None if there is none."""
        return next((w for w in words if (t := truth(w)) is not None and t != self.completes(w)),
                    None)

    @property
    def accepting_mask(self) -> np.ndarray:
        m = np.zeros(self.n_states, dtype=bool)
        m[list(self.accepting)] = True
        return m

    def accepting_absorbing(self) -> bool:
        """Every accepting state loops to itself on every symbol (completion is permanent)."""
        return all((self.transitions[q] == q).all() for q in self.accepting)

    # -- structure ------------------------------------------------------------------------
    def reachable(self) -> list[int]:
        seen = [self.initial]
        mark = {self.initial}
        queue = deque(seen)
        while queue:
            q = queue.popleft()
            for a in range(self.n_symbols):
                r = int(self.transitions[q, a])
                if r not in mark:
                    mark.add(r)
                    seen.append(r)
                    queue.append(r)
        return seen

    def minimise(self) -> DFA:
        """The minimal equivalent DFA (Moore partition refinement on the reachable part).

        States are renumbered in breadth-first order from the initial state, so two
        equivalent DFAs minimise to identical tables.
        """
        reach = self.reachable()
        index = {q: i for i, q in enumerate(reach)}
        t = np.array([[index[int(self.transitions[q, a])] for a in range(self.n_symbols)]
                      for q in reach], dtype=np.int64)
        block = np.array([1 if q in self.accepting else 0 for q in reach], dtype=np.int64)
        while True:
            sig = np.concatenate([block[:, None], block[t]], axis=1)
            _, new = np.unique(sig, axis=0, return_inverse=True)
            new = new.reshape(-1)
            if len(np.unique(new)) == len(np.unique(block)):
                block = new
                break
            block = new
        # quotient, then canonical BFS order
        n_blocks = int(block.max()) + 1
        qt = np.zeros((n_blocks, self.n_symbols), dtype=np.int64)
        for i in range(len(reach)):
            qt[block[i]] = block[t[i]]
        acc = {int(block[i]) for i, q in enumerate(reach) if q in self.accepting}
        names = None
        if self.names is not None:
            first: dict[int, str] = {}
            for i, q in enumerate(reach):
                first.setdefault(int(block[i]), self.names[q])
            names = tuple(first[b] for b in range(n_blocks))
        quotient = DFA(qt, frozenset(acc), int(block[0]), names)
        return quotient._canonical()

    def _canonical(self) -> DFA:
        order = self.reachable()
        index = {q: i for i, q in enumerate(order)}
        t = np.array([[index[int(self.transitions[q, a])] for a in range(self.n_symbols)]
                      for q in order], dtype=np.int64)
        names = tuple(self.names[q] for q in order) if self.names is not None else None
        return DFA(t, frozenset(index[q] for q in self.accepting if q in index), 0, names)

    def counterexample(self, other: DFA) -> Word | None:
        """A shortest word on which the two DFAs disagree, or None if they are equivalent."""
        if other.n_symbols != self.n_symbols:
            raise ValueError("the DFAs have different alphabets")
        start = (self.initial, other.initial)
        parent: dict[tuple[int, int], tuple[tuple[int, int], int] | None] = {start: None}
        queue = deque([start])
        while queue:
            p = queue.popleft()
            if (p[0] in self.accepting) != (p[1] in other.accepting):
                word: list[int] = []
                while parent[p] is not None:
                    p, a = parent[p]  # type: ignore[misc]
                    word.append(a)
                return tuple(reversed(word))
            for a in range(self.n_symbols):
                r = (int(self.transitions[p[0], a]), int(other.transitions[p[1], a]))
                if r not in parent:
                    parent[r] = (p, a)
                    queue.append(r)
        return None

    def equivalent(self, other: DFA) -> bool:
        return self.counterexample(other) is None

    # -- files ----------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        names = [self.name(q) for q in range(self.n_states)]
        return {
            "states": names,
            "initial": names[self.initial],
            "accepting": [names[q] for q in sorted(self.accepting)],
            "transitions": {
                names[q]: {str(a): names[int(self.transitions[q, a])]
                           for a in range(self.n_symbols)}
                for q in range(self.n_states)
            },
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], n_symbols: int | None = None,
                  symbols: Sequence[str] | None = None) -> DFA:
        """Parse a task file; DFAFormatError says exactly what is wrong.

        ``symbols`` (a world's region names) fixes the alphabet and lets a move's symbol be
        named by region as well as by index; ``n_symbols`` fixes it by size; with neither the
        alphabet is the indices of the initial state's moves (0..N-1).
        """
        if not isinstance(data, Mapping):
            raise DFAFormatError("a task file is a JSON object")
        for key in ("states", "initial", "accepting", "transitions"):
            if key not in data:
                raise DFAFormatError(f"missing {key!r}")
        states = data["states"]
        if (not isinstance(states, list) or not states
                or not all(isinstance(s, str) and s for s in states)):
            raise DFAFormatError("'states' must be a non-empty list of state names")
        if len(set(states)) != len(states):
            raise DFAFormatError("state names must be unique")
        index = {s: i for i, s in enumerate(states)}
        initial = data["initial"]
        if not isinstance(initial, str) or initial not in index:
            raise DFAFormatError(f"initial state {initial!r} is not in 'states'")
        accepting = data["accepting"]
        if not isinstance(accepting, list) or any(not isinstance(a, str) or a not in index
                                                      for a in accepting):
            raise DFAFormatError("'accepting' must list states from 'states'")
        trans = data["transitions"]
        if not isinstance(trans, Mapping):
            raise DFAFormatError("'transitions' must map each state to its moves")
        names = list(symbols) if symbols is not None else []
        if symbols is not None:
            n_symbols = len(names)
        elif n_symbols is None:
            n_symbols = _alphabet_size(trans)
        table = np.zeros((len(states), n_symbols), dtype=np.int64)
        for s in states:
            moves = trans.get(s)
            if not isinstance(moves, Mapping):
                raise DFAFormatError(f"no transitions for state {s!r}")
            moves = _by_index(s, moves, names)
            extra = set(moves) - {str(a) for a in range(n_symbols)}
            if extra:
                raise DFAFormatError(
                    f"state {s!r} has moves on unknown symbols {sorted(extra)}"
                    + (f" (the world's regions: {', '.join(names)}; symbols 0..{n_symbols - 1})"
                       if names else f" (the alphabet is 0..{n_symbols - 1})"))
            for a in range(n_symbols):
                target = moves.get(str(a))
                if target is None:
                    raise DFAFormatError(
                        f"state {s!r} has no move on symbol {a} (DFA not complete)")
                if not isinstance(target, str) or target not in index:
                    raise DFAFormatError(f"state {s!r} on {a} goes to unknown state {target!r}")
                table[index[s], a] = index[target]
        extra_states = set(trans) - set(index)
        if extra_states:
            raise DFAFormatError(f"transitions for unknown states {sorted(extra_states)}")
        return cls(table, frozenset(index[a] for a in accepting), index[initial], tuple(states))

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2)

    @classmethod
    def load(cls, path: str | Path, symbols: Sequence[str] | None = None) -> DFA:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise DFAFormatError(f"{path}: not JSON ({exc})") from None
        return cls.from_json(data, symbols=symbols)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.dumps() + "\n")

    def moves(self, q: int) -> dict[int, list[int]]:
        """State ``q``'s moves with parallel ones merged: next state -> the symbols that go
        there (one drawn edge each)."""
        out: dict[int, list[int]] = {}
        for a in range(self.n_symbols):
            out.setdefault(int(self.transitions[q, a]), []).append(a)
        return out

    def to_dot(self, symbol_names: Sequence[str] | None = None, title: str | None = None,
               direction: str = "LR", graph_attrs: str = "", font_size: int | None = None) -> str:
        """Graphviz DOT: accepting states double circles, parallel edges merged into one label.
        Nodes are named by index (``n0``...) and labelled with the state's name, so any name
        comes back intact; the start arrow comes from ``__start``."""
        sym = list(symbol_names) if symbol_names is not None else [
            f"R{a}" for a in range(self.n_symbols)]
        font = f'fontname="Helvetica"{f", fontsize={font_size}" if font_size else ""}'
        lines = ["digraph DFA {", f"  rankdir={direction};"]
        if title:
            lines.append(f"  label={dot_quote(title)}; labelloc=t;")
        if graph_attrs:
            lines.append(f"  graph [{graph_attrs}];")
        lines += [f"  node [shape=circle, {font}];", f"  edge [{font}];",
                  '  __start [shape=point, label=""];']
        for q in range(self.n_states):
            shape = "doublecircle" if q in self.accepting else "circle"
            lines.append(f"  n{q} [shape={shape}, label={dot_quote(self.name(q))}];")
        lines.append(f"  __start -> n{self.initial};")
        for q in range(self.n_states):
            for r, syms in self.moves(q).items():
                lines.append(f"  n{q} -> n{r} [label={dot_quote(','.join(sym[a] for a in syms))}];")
        lines.append("}")
        return "\n".join(lines) + "\n"


def dead_end(dfa: DFA, word: Sequence[int]) -> int | None:
    """For a word ``dfa`` does not complete: the index of the event after which no
    continuation completes it (None: it still could, the word just stops short)."""
    live = set(dfa.accepting)  # the states from which some word reaches acceptance
    grew = True
    while grew:
        grew = False
        for q in range(dfa.n_states):
            if q not in live and any(int(r) in live for r in dfa.transitions[q]):
                live.add(q)
                grew = True
    q = dfa.initial
    for i, a in enumerate(word):
        q = int(dfa.transitions[q, a])
        if q not in live:
            return i
    return None


def check_completes(task: DFA, rep: Replay, world: World = PAPER) -> None:
    """ReplayError unless the replayed demonstration's word completes ``task``: at the step
    after which it no longer could, or at its last step for a word that stops short."""
    if task.completes(rep.word):
        return
    names = [world.symbol_name(k) for k in rep.word]
    dead = dead_end(task, rep.word)
    if dead is None:
        step, why = len(rep.step_events) - 1, "it stops before the task is complete"
    else:
        step = rep.step_events.index(dead) if dead in rep.step_events else -1
        why = f"entering region {names[dead]} (subgoal {dead + 1}) leaves no way to complete it"
    raise ReplayError(step, f"the task rejects its word {names}: {why}")


def _alphabet_size(trans: Mapping[str, Any]) -> int:
    """1 + the largest symbol index any move names (keys that aren't indices name regions,
    which only a world can resolve)."""
    top = -1
    for moves in trans.values():
        if not isinstance(moves, Mapping):
            continue
        for key in moves:
            try:
                top = max(top, int(key))
            except (TypeError, ValueError):
                raise DFAFormatError(f"symbol {key!r} is not an index; region names need "
                                     "the map's world") from None
    if top < 0:
        raise DFAFormatError("the task has no moves")
    return top + 1


def _by_index(state: str, moves: Mapping[str, Any], names: list[str]) -> dict[str, Any]:
    """A state's moves keyed by symbol index, region names turned into their indices."""
    out: dict[str, Any] = {}
    for key, target in moves.items():
        k = str(names.index(key)) if key in names else str(key)
        if k in out:
            raise DFAFormatError(f"state {state!r} has two moves on symbol {k}")
        out[k] = target
    return out


def dot_quote(text: str) -> str:
    """A DOT string literal that Graphviz shows as ``text`` (entities and escapes kept)."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("&", "&amp;") + '"'


# -- the paper's tasks ----------------------------------------------------------------------
def _task(states: list[str], accepting: list[str], moves: dict[str, dict[int, str]]) -> DFA:
    return DFA.from_json({
        "states": states, "initial": states[0], "accepting": accepting,
        "transitions": {s: {str(a): t for a, t in m.items()} for s, m in moves.items()},
    })


def _sequence_task(order: Sequence[int], reentry_ok: bool) -> DFA:
    """Visit ``order`` in order; re-entering a visited type is harmless iff ``reentry_ok``."""
    n = len(order)
    states = [f"q{i}" for i in range(n + 1)] + ["qf"]
    moves: dict[str, dict[int, str]] = {}
    for i in range(n):
        visited = set(order[:i])
        moves[f"q{i}"] = {
            a: f"q{i + 1}" if a == order[i] else (f"q{i}" if reentry_ok and a in visited else "qf")
            for a in range(PAPER.n_symbols)
        }
    moves[f"q{n}"] = {a: f"q{n}" for a in range(PAPER.n_symbols)}
    moves["qf"] = {a: "qf" for a in range(PAPER.n_symbols)}
    return _task(states, [f"q{n}"], moves)


def task1() -> DFA:
    """Visit 0,2,1 or 1,3,0 in order; re-entering a visited type changes nothing; else fail."""
    moves = {
        "q0": {0: "q1", 1: "q2", 2: "qf", 3: "qf"},
        "q1": {0: "q1", 1: "qf", 2: "q3", 3: "qf"},
        "q2": {0: "qf", 1: "q2", 2: "qf", 3: "q4"},
        "q3": {0: "q3", 1: "q5", 2: "q3", 3: "qf"},
        "q4": {0: "q5", 1: "q4", 2: "qf", 3: "q4"},
        "q5": dict.fromkeys(range(PAPER.n_symbols), "q5"),
        "qf": dict.fromkeys(range(PAPER.n_symbols), "qf"),
    }
    return _task(["q0", "q1", "q2", "q3", "q4", "q5", "qf"], ["q5"], moves)


def task2() -> DFA:
    """Visit 0,1,2,3 in order; re-entering a visited type changes nothing; else fail."""
    return _sequence_task((0, 1, 2, 3), reentry_ok=True)


def task3() -> DFA:
    """Exactly 0,1,2,3,0: any other symbol, re-entries included, fails."""
    return _sequence_task((0, 1, 2, 3, 0), reentry_ok=False)


BUILTIN_TASKS = {"task1": task1, "task2": task2, "task3": task3}


def load_task(name_or_path: str | Path, world: World | None = None) -> DFA:
    """A built-in task by name, or a task file (its symbols by index, or by the region names
    of ``world``; DFAFormatError when its alphabet isn't the world's)."""
    if str(name_or_path) in BUILTIN_TASKS:
        dfa = BUILTIN_TASKS[str(name_or_path)]()
        if world is not None and world.n_symbols != dfa.n_symbols:
            raise DFAFormatError(f"{name_or_path} is a task over {dfa.n_symbols} region types; "
                                 f"the map's world has {world.n_symbols}")
        return dfa
    path = Path(name_or_path)
    if not path.exists():
        raise DFAFormatError(
            f"{name_or_path!r} is neither a built-in task ({', '.join(BUILTIN_TASKS)}) nor a file")
    if world is None:
        return DFA.load(path)
    dfa = DFA.load(path, symbols=world.region_names)
    return dfa
