"""What every demonstration must be, whatever brought it (an answer to a query, or
recorded elsewhere and handed in): replayed on the map within the limits, its event word
the one asked for, and for a job given its task, a word that completes it. One place for
the rules; :func:`check_demonstrations` says which one is wrong, at which step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import Invalid
from ..learning.dfa import DFA, check_completes
from ..learning.world import GridMap, Replay, ReplayError, check_demonstration
from ..settings import Settings
from ..vocabulary import Reason


@dataclass(frozen=True)
class GivenDemonstration:
    """A demonstration as sent: its start cell and its actions' names."""

    start: Sequence[int]
    actions: Sequence[str]


def check_demonstrations(world: GridMap, demos: Sequence[GivenDemonstration],
                         word: tuple[int, ...] | None, limits: Settings,
                         task: DFA | None = None) -> list[Replay]:
    """Replay each demonstration on the map within the limits (its word exactly ``word``, or
    for None any word with a subgoal) and, for a job given its ``task``, completing that
    task: their replays, or Invalid naming the first bad one and its step. Every
    demonstration is checked here, whatever brought it (an answer, or an upload)."""
    replays = [_replay(world, i, demo, word, limits) for i, demo in enumerate(demos)]
    if task is not None:
        for i, rep in enumerate(replays):
            _completes_task(world, task, i, rep)
    return replays


def _completes_task(world: GridMap, task: DFA, i: int, rep: Replay) -> None:
    """Invalid unless the demonstration's word completes the job's task (naming the step)."""
    try:
        check_completes(task, rep, world.world)
    except ReplayError as exc:
        raise Invalid(f"demonstration {i}: {exc}", code=Reason.DEMONSTRATION_REFUSED,
                      demonstration=i, step=exc.step, reason="the task rejects it") from None


def _replay(world: GridMap, i: int, demo: GivenDemonstration, word: tuple[int, ...] | None,
            limits: Settings) -> Replay:
    """Replay one demonstration within the limits; Invalid naming the step where it went
    wrong."""
    def refuse(step: int, reason: str, message: str) -> Invalid:
        return Invalid(f"demonstration {i}: {message}", code=Reason.DEMONSTRATION_REFUSED,
                       demonstration=i, step=step, reason=reason)

    most = limits.max_actions(world.height, world.width)
    if len(demo.actions) > most:
        raise refuse(most, "too many actions",
                     f"{len(demo.actions)} actions; at most {most} are taken on this "
                     f"{world.height}x{world.width} map")
    try:
        rep = check_demonstration(world, demo.start, demo.actions, word)
    except ReplayError as exc:
        raise refuse(exc.step, exc.reason, str(exc)) from None
    if word is None:  # a free demonstration: its word is the demonstrator's choice
        if not rep.word:
            raise refuse(max(len(demo.actions) - 1, -1), "no subgoal",
                         "it visits no region, so it completes no subgoal (a free "
                         "demonstration shows the task done)")
        if len(rep.word) > limits.max_word_length:
            # the step where the word passed the limit
            step = rep.step_events.index(limits.max_word_length) \
                if limits.max_word_length in rep.step_events else -1
            raise refuse(step, "too many subgoals",
                         f"it produces {len(rep.word)} subgoal events; at most "
                         f"{limits.max_word_length} are taken")
    return rep

