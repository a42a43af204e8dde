"""The learner as a library: task inference and IRL on a map, in this process, without the
service (docs/library.md).

Two entry points, in the shape of AALpy's ``run_KV(alphabet, sul, eq_oracle)``: the map is
the system (its region types the alphabet), a :class:`Demonstrator` answers what the learner
asks.

* :func:`learn` — ATIG-DIRL: infers the task (L* with membership questions, free
  demonstrations and the checks before a DFA is final) and learns its reward.
* :func:`learn_reward` — IRL alone: the task is known, the demonstrations recorded; no
  question is asked.

Both return an :class:`~.atig.AtigResult`: the DFA, the success ratio, the trained network
(``result.training.net_state``) and what it cost the demonstrator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from .atig import AtigResult, AtigSession, run_atig
from .dfa import DFA, check_completes
from .evaluate import success_on, task_judge
from .params import AtigParams
from .protocol import Demonstrator, Recorded, require_demonstrator
from .world import Demonstration, GridMap, ReplayError, replay

__all__ = ["AtigParams", "AtigResult", "Demonstration", "Demonstrator", "learn",
           "learn_reward", "require_demonstrator", "success_on_maps"]

Progress = Callable[[str, dict[str, Any]], None]


def learn(world: GridMap, demonstrator: Demonstrator, params: AtigParams | None = None,
          on_progress: Progress | None = None) -> AtigResult:
    """Infer the task on ``world`` from ``demonstrator``'s answers and learn its reward
    (ATIG-DIRL, or a baseline by ``params.method``)."""
    params = params or AtigParams()
    if params.method == "irl":
        raise ValueError("method 'irl' is learn_reward(world, task, demonstrations)")
    return run_atig(world, require_demonstrator(demonstrator), params, on_progress)


def learn_reward(world: GridMap, task: DFA, demonstrations: Sequence[Demonstration],
                 params: AtigParams | None = None,
                 on_progress: Progress | None = None) -> AtigResult:
    """IRL alone: the reward on the product of ``world`` with the known ``task``, trained on
    recorded ``demonstrations`` (each must replay on the map and complete the task:
    ValueError naming the first that doesn't, and the step). No question is asked."""
    if task.n_symbols != world.n_symbols:
        raise ValueError(f"the task is over {task.n_symbols} region types; the map's world "
                         f"has {world.n_symbols}")
    if not demonstrations:
        raise ValueError("IRL needs at least one demonstration")
    for i, d in enumerate(demonstrations):
        try:
            check_completes(task, replay(world, d.start, list(d.actions)), world.world)
        except ReplayError as exc:
            raise ValueError(f"demonstration {i}: {exc}") from None
    params = replace(params or AtigParams(), method="irl")
    session = AtigSession(world, params, task)
    session.receive(Recorded(tuple(demonstrations)))
    return run_atig(world, _AsksNothing(), params, on_progress, session=session)


def success_on_maps(result: AtigResult, maps: Sequence[GridMap], task: DFA | None = None,
                    rollouts: int = 200, seed: int = 0,
                    params: AtigParams | None = None) -> list[float]:
    """The success ratio of the learned reward's soft-optimal policy on each of ``maps``
    (maps it may never have seen, of the same world): ``rollouts`` each, judged by ``task``
    (default: the result's DFA)."""
    judge_by = task if task is not None else result.dfa
    if judge_by is None or result.training is None or result.memory is None:
        raise ValueError("the result has no trained reward to judge (or no task to judge by)")
    gamma = (params or AtigParams()).training.gamma
    return list(success_on(maps, result.memory, result.training.net_state, gamma,
                           task_judge(judge_by), rollouts, seed))


class _AsksNothing:
    """The demonstrator of a session given everything it needs: never asked."""

    def _never(self, *_: object, **__: object) -> Any:
        raise AssertionError("IRL alone with recorded demonstrations asks nothing")

    answer = demonstrate = alternative = _never
