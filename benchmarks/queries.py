"""Questions put to the demonstrator: our learner against AALpy 2.0.0, same perfect teacher.

    python -m benchmarks.queries [--json] [--algorithm kv|lstar]

Targets: the paper's tasks 1..3 and random minimal DFAs of 10, 20 and 50 states over 4
symbols (5 seeds each). The equivalence oracle is perfect for every learner: a shortest word
on which the hypothesis and the target differ (product BFS, ``DFA.counterexample``); its
work is not counted. "hypotheses" is the number of equivalence queries, the final (correct)
hypothesis included — in the real system each one is an IRL training round.

How questions are counted, and what one question tells:

* AALpy: a question is a membership query that reaches the SUL, i.e. every reset of the
  wrapped DFA SUL (``pre()``), which counts plain queries that missed AALpy's cache and the
  adaptive (ADS) queries of L#; this equals AALpy's own ``queries_learning`` (the CacheSUL's
  count). The wrapped SUL's ``num_queries`` alone misses the adaptive ones. One DFA query
  reveals the accept bit of every prefix of its word (the SUL steps through it and the cache
  keeps every prefix).
* Ours on the random DFAs (general languages, task shortcuts off): each answer carries the
  same information, the label of every prefix (``Answer(prefix_labels=...)``,
  ``prefix_informative=True``).
* Ours on the tasks: the domain's answers — a True answer says where the task completed
  (``completed_at``) and completion is permanent (a word with a completed prefix is True
  unasked, a False word makes its prefixes False). AALpy has no such shortcut.

AALpy's L# orders its work by a process-global node id counter; it is reset before every run
so the counts are reproducible.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from server.learning.dfa import DFA, task1, task2, task3
from server.learning.knowledge import Knowledge
from server.learning.world import PAPER, Word
from testkit.oracles import perfect_oracle, run_learner
from testkit.taskgen import random_dfa

N_SYMBOLS = PAPER.n_symbols  # the paper's tasks
LEARNERS = ("ours", "aalpy-lstar-rs", "aalpy-kv", "aalpy-lsharp")


@dataclass(frozen=True)
class Result:
    target: str
    learner: str
    questions: int
    hypotheses: int
    correct: bool


def targets() -> list[tuple[str, DFA, bool]]:
    """(name, DFA, task-like) for every benchmark target."""
    out: list[tuple[str, DFA, bool]] = [
        ("task1", task1(), True), ("task2", task2(), True), ("task3", task3(), True)]
    for n in (10, 20, 50):
        for s in range(5):
            out.append((f"random{n}-s{s}",
                        random_dfa(n, N_SYMBOLS, np.random.default_rng(s + 100 * n)), False))
    return out


def run_ours(name: str, target: DFA, task_like: bool, algorithm: str) -> Result:
    answer, equivalence = perfect_oracle(target, task_like, prefix_labels=not task_like)
    run = run_learner(N_SYMBOLS, Knowledge(task_like=task_like), answer, equivalence,
                      prefix_informative=True, algorithm=algorithm)
    return Result(name, "ours", run.questions, run.hypotheses, run.dfa.equivalent(target))


# -- AALpy -----------------------------------------------------------------------------------
def run_aalpy(name: str, target: DFA, learner: str) -> Result:
    from aalpy.automata import Dfa, DfaState
    from aalpy.base import Oracle
    from aalpy.learning_algs import run_KV, run_Lsharp, run_Lstar
    from aalpy.learning_algs.deterministic.ObservationTree import MealyNode, MooreNode
    from aalpy.SULs import DfaSUL

    def to_aalpy(d: DFA) -> Dfa:
        states = [DfaState(q, q in d.accepting) for q in range(d.n_states)]
        for q in range(d.n_states):
            for a in range(d.n_symbols):
                states[q].transitions[a] = states[d.step(q, a)]
        return Dfa(states[d.initial], states)

    def from_aalpy(h: Dfa) -> DFA:
        idx = {id(s): i for i, s in enumerate(h.states)}
        t = np.array([[idx[id(s.transitions[a])] for a in range(N_SYMBOLS)] for s in h.states],
                     dtype=np.int64)
        acc = frozenset(idx[id(s)] for s in h.states if s.is_accepting)
        return DFA(t, acc, idx[id(h.initial_state)])

    class CountingSUL(DfaSUL):
        """Counts every query that reaches the system (one reset each)."""

        def __init__(self, automaton: Dfa) -> None:
            super().__init__(automaton)
            self.resets = 0

        def pre(self) -> None:
            self.resets += 1
            super().pre()

    class PerfectOracle(Oracle):
        """A shortest counterexample by product BFS; asks the SUL nothing."""

        def __init__(self, alphabet: list[int], sul: DfaSUL) -> None:
            super().__init__(alphabet, sul)
            self.hypotheses = 0

        def find_cex(self, hypothesis: Dfa) -> Word | None:
            self.hypotheses += 1
            return target.counterexample(from_aalpy(hypothesis))

    MooreNode._id_counter = 0
    MealyNode._id_counter = 0
    alphabet = list(range(N_SYMBOLS))
    sul = CountingSUL(to_aalpy(target))
    oracle = PerfectOracle(alphabet, sul)
    runs: dict[str, Callable[[], Dfa]] = {
        "aalpy-lstar-rs": lambda: run_Lstar(alphabet, sul, oracle, "dfa", cex_processing="rs",
                                            print_level=0),
        "aalpy-kv": lambda: run_KV(alphabet, sul, oracle, "dfa", cex_processing="rs",
                                   print_level=0),
        "aalpy-lsharp": lambda: run_Lsharp(alphabet, sul, oracle, "dfa", print_level=0),
    }
    try:
        correct = from_aalpy(runs[learner]()).equivalent(target)
    except SystemExit:  # AALpy ends the process on answers it finds inconsistent
        correct = False
    return Result(name, learner, sul.resets, oracle.hypotheses, correct)


# -- output ----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON object a line")
    ap.add_argument("--algorithm", default="kv", choices=("kv", "lstar"),
                    help="our learner's algorithm (default kv)")
    args = ap.parse_args(argv)
    results: list[Result] = []
    for name, target, task_like in targets():
        row = [run_ours(name, target, task_like, args.algorithm)]
        row += [run_aalpy(name, target, learner) for learner in LEARNERS[1:]]
        results += row
        if args.json:
            for r in row:
                print(json.dumps({"target": r.target, "learner": r.learner,
                                  "questions": r.questions, "correct": r.correct,
                                  "hypotheses": r.hypotheses}), flush=True)
    if not args.json:
        print_table(results, args.algorithm)
    return 0 if all(r.correct for r in results) else 1


def print_table(results: list[Result], algorithm: str) -> None:
    by = {(r.target, r.learner): r for r in results}
    names = list(dict.fromkeys(r.target for r in results))
    print("Membership questions (equivalence queries) to learn each target exactly,")
    print("perfect equivalence oracle (shortest counterexample) for every learner.")
    print(f"ours = server.learning.lstar.LStar(algorithm={algorithm!r}); tasks: task-like")
    print("answers (completed_at, completion permanent); random DFAs: shortcuts off, each")
    print("answer gives every prefix's label, as one AALpy DFA query does.")
    print("AALpy 2.0.0: questions = queries reaching the SUL (cache misses, ADS queries too).")
    print()
    head = f"{'target':<14}" + "".join(f"{learner:>18}" for learner in LEARNERS)
    print(head)
    print("-" * len(head))

    def cell(r: Result) -> str:
        return f"{r.questions} ({r.hypotheses}){'' if r.correct else ' WRONG'}"

    for name in names:
        print(f"{name:<14}" + "".join(f"{cell(by[name, learner]):>18}" for learner in LEARNERS))
    for n in (10, 20, 50):
        group = [x for x in names if x.startswith(f"random{n}-")]
        if not group:
            continue
        means = []
        for learner in LEARNERS:
            q = np.mean([by[x, learner].questions for x in group])
            h = np.mean([by[x, learner].hypotheses for x in group])
            means.append(f"{q:.1f} ({h:.1f})")
        print(f"{f'mean random{n}':<14}" + "".join(f"{m:>18}" for m in means))


if __name__ == "__main__":
    sys.exit(main())
