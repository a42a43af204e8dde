"""What a job may set: the session's parameters and, within them, the trainer's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

#: "irl": IRL alone, on the product with a task given outright (no task inference)
Method = Literal["atig-dirl", "memoryless", "irl-ib", "irl"]
#: the soft Bellman solvers (:data:`~.irl.SOLVERS` builds each)
Solver = Literal["soft-vi", "layered-vi"]
METHODS: tuple[str, ...] = ("atig-dirl", "memoryless", "irl-ib", "irl")


@dataclass(frozen=True)
class TrainingParams:
    """The trainer's budget; these defaults are the service's (every entry point reads them).

    gamma 0.995 so that a terminal goal outweighs lingering in a patch of slightly better
    reward, and at least 100 steps so that the reward grows the scale that makes the soft
    policy decisive on maps it never saw: with them one demonstration transfers (the stopping
    rule alone would stop at step 30; see docs/results.md, "Budget").
    """

    gamma: float = 0.995
    learning_rate: float = 5e-3
    max_steps: int = 150
    min_steps: int = 100
    eval_every: int = 10
    epsilon: float = 0.01
    rollouts: int = 500
    horizon: int | None = None
    vi_tol: float = 1e-4
    #: the soft Bellman solver: both reach the same fixed point and gradient; "layered-vi"
    #: takes about 4x fewer sweeps at gamma 0.995. The default stays "soft-vi" until the
    #: published results (docs/results.md, docs/effort.md) are made again with "layered-vi"
    solver: Solver = "soft-vi"
    #: a checkpoint is ~0.7 MB (weights, Adam's moments, soft VI's warm start): every 50
    #: steps is about a second of training at risk, for a few writes per run
    checkpoint_every: int = 50
    seed: int = 0


@dataclass(frozen=True)
class AtigParams:
    method: Method = "atig-dirl"
    #: demonstrations asked with each membership `yes` (0: a click is the whole answer)
    demonstrations_per_word: int = 0
    #: demonstrations asked with each free-demonstration request
    demonstrations_per_request: int = 1
    training: TrainingParams = field(default_factory=TrainingParams)
    kappa: float = 0.95
    max_iterations: int = 8
    #: no job asks its demonstrator more than this many membership questions (a demonstrator
    #: whose answers keep contradicting each other would otherwise be asked without end)
    max_questions: int = 600
    check_rollouts: int = 200
    explore_rollouts: int = 100
    explore_temperature: float = 3.0
    max_check_questions: int = 30
    max_free_demonstrations: int = 3
    #: a requested demonstration whose actions the current policy already takes with at least
    #: this mean probability would barely move the reward: no more are asked for
    demonstration_agreement: float = 0.9
    #: before a DFA is final, ask about at most this many of the ways it accepts from where
    #: known histories leave it (:func:`~.conformance.accepted_ways`: merges of histories
    #: that entered other types, re-entries once a merge was found, and one repeat a call):
    #: an over-general hypothesis accepts ways the policy, trained on the real ones, never
    #: takes. Asked once the demonstrator has said there is no other way; a yes to one needs
    #: a vote less
    conformance_questions: int = 8
    #: before a DFA is final, ask the demonstrator for a way of doing the task it misses
    alternative_query: bool = True
    #: without that question: the W-method test for this many states more than the
    #: hypothesis, at most ``w_method_questions`` questions per hypothesis
    extra_states: int = 2
    w_method_questions: int = 150
    #: without that question: free demonstrations asked per hypothesis from where its way is
    #: hardest (:meth:`~.final_checks.FinalChecks.probe`)
    probe_demonstrations: int = 3
    max_alternatives: int = 4
    search_questions: int = 20
    #: a word's belief rests on votes from at least this many demonstrators (tokens); words
    #: decided without asking are exempt
    min_demonstrators: int = 1
    seed: int = 0

    @classmethod
    def from_flat(cls, method: str, flat: dict[str, Any]) -> AtigParams:
        """From one flat mapping (a job's ``params``): training fields go to the trainer,
        the rest to the session; ``seed`` seeds both. Unknown keys are ignored."""
        training = {k: v for k, v in flat.items() if k in TrainingParams.__dataclass_fields__}
        session = {k: v for k, v in flat.items()
                   if k in cls.__dataclass_fields__ and k not in ("method", "training")}
        return cls(method=method, training=TrainingParams(**training), **session)  # type: ignore[arg-type]
